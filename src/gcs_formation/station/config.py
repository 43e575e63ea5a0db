"""The settings of a flight (``FlightConfig``) and its speed limit (``flight_speed_limit``).

Data only: every stage of ``station/flight.py`` reads its settings from one frozen FlightConfig.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gcs_formation.mavlink import Endpoint
from gcs_formation.mission import Mission
from gcs_formation.station.plan_tick import SEPARATION_BUFFER_M
from gcs_formation.station.regroup import RegroupRule
from gcs_formation.station.settle import SettleTolerance
from gcs_formation.station.verdict import FormationTolerance

FLIGHT_SPEED_CAP_M_S = 3.0  # flight speed limit when the mission's [flight] gives none (flight_speed_limit)
# Set before arming, restored after landing. ArduCopter shapes GUIDED velocity targets with a
# time constant WPNAV_ACCEL / PSC_JERK_XY: 2.5 / 5 = 0.5 s by default, 0.125 s at 20 (MAVLINK.md).
# PX4: MPC_XY_VEL_P_ACC 1.8 -> 4 (m/s^2 per m/s): its velocity loop, fed the acceleration
# feed-forward, then follows 0.08 s late instead of 0.3 s (docs/notes-px4.md, measured on SIH).
DEFAULT_VEHICLE_PARAMS: dict[str, dict[str, float]] = {
    "ardupilot": {"PSC_JERK_XY": 20.0},
    "px4": {"MPC_XY_VEL_P_ACC": 4.0},
}


@dataclass(frozen=True)
class FlightConfig:
    """Settings of a flight. "sim" times are the vehicles' (simulated) seconds, turned into wall
    time with the measured speed-up; "wall" times are this computer's."""

    rate_hz: float = 20.0  # control ticks per second of mission (sim) time
    connect_timeout_s: float = 15.0  # wall: every HEARTBEAT, then every first position
    # The flight's speed limit, m/s, overriding the mission's (--max-speed); None: the mission's
    # (see flight_speed_limit).
    max_speed_m_s: float | None = None
    lookahead_s: float = 0.1  # sim: each command is computed for t + this (vehicles trail ~0.1 s)
    lead_s: float = 0.0  # sim: MAVLINK.md's simpler variant, v + lead * a (0: use lookahead_s)
    accel_feedforward: bool = True  # type_mask 3079 with the mission's centroid acceleration
    # PX4 SIH: + drag * v fed forward, EKF2's IMU noise set to SIH's (flavour.simulator_compensation)
    simulator_compensation: bool = True
    # 1/s^2 per flavour: integral action on each vehicle's position error (station/integral.py);
    # PX4's velocity estimate carries a 0.2-0.45 m/s bias for seconds (docs/notes-px4.md).
    # None: lambda^2 / 4 with the mission's largest gain (1.56 for paper.toml): critically damped.
    integral_gain: dict[str, float | None] = field(default_factory=lambda: {"px4": None})
    descent_rate_m_s: float = 0.5  # sim: landing under formation control (flavour.lands_under_control)
    descent_bottom_m: float = -0.3  # the lowest robot's reference, below the ground: press and disarm
    descent_timeout_s: float = 20.0  # sim: then LAND to whatever still flies
    # m/s^2: the error corrections follow the square-root braking curve at this deceleration
    # (formation/braking.py, docs/notes-transients.md); None: eq. 21's linear corrections.
    braking_accel_m_s2: float | None = 1.0
    telemetry_hz: float = 50.0  # sim: GLOBAL_POSITION_INT rate asked of every vehicle
    lost_after_s: float = 1.0  # sim: a vehicle silent for longer is lost; the others hold
    land_after_s: float = 3.0  # sim: still lost after this much holding -> all land
    regroup: RegroupRule = field(default_factory=RegroupRule)  # after a hold (station/regroup.py)
    # Each autopilot's own ground-station-loss failsafe, set for the flight and restored after:
    # land when no station HEARTBEAT for gcs_loss_timeout_s (ArduCopter FS_GCS_ENABLE 5, PX4
    # NAV_DLL_ACT 3). At heartbeat_hz x the timeout = 20 heartbeats, 30 % loss trips it with odds
    # 0.3^20 = 3.5e-11 per window (docs/notes-lossy-links.md). None: the vehicles' own settings.
    gcs_loss_timeout_s: float | None = 5.0
    heartbeat_hz: float = 4.0  # sim: the station's HEARTBEAT to each vehicle
    # sim: a vehicle that stops hearing setpoints brakes after this (ArduCopter GUID_TIMEOUT;
    # PX4 COM_OF_LOSS_T with COM_OBL_RC_ACT Hold); None: the vehicles' own settings.
    setpoint_timeout_s: float | None = 0.5
    # sim: how long preflight waits for every vehicle to report it can fly (GPS fix, position,
    # home, EKF, pre-arm). ArduCopter SITL needs ~41 s from start, a real GPS cold start up to
    # ~60 s more; 120 s is about three times the measured SITL figure (--ready-timeout).
    ready_timeout_s: float = 120.0
    ready_hold_s: float = 2.0  # sim: every report good for this long without a break (estimates settle)
    readiness_timeout_s: float = 90.0  # sim: arming retried while pre-arm checks still refuse
    takeoff_timeout_s: float | None = None  # sim: default 20 + 5 x take-off altitude (m)
    land_timeout_s: float = 60.0  # sim: LAND -> disarmed
    settle: SettleTolerance = field(default_factory=SettleTolerance)  # before LAND (station/settle.py)
    # A landed flight off its final formation exits 5, not 0 (station/verdict.py).
    formation_tolerance: FormationTolerance = field(default_factory=FormationTolerance)
    speedup_timeout_s: float = 5.0  # wall: to measure the vehicles' clock rate
    min_separation_m: float = 0.5  # preflight: vehicles closer than this are refused
    # sim: a plan's avoidance task unable to meet its distance inequalities for this long (a
    # conflict, the speed limit): all hold and land, exit 3 (a breach of the minimum: at once).
    separation_grace_s: float = 0.25
    # m: the avoidance task keeps the mission's minimum + this (station/plan_tick.py: the vehicles
    # trail their setpoints); the hold-and-land rule judges the minimum itself.
    separation_buffer_m: float = SEPARATION_BUFFER_M
    origin: tuple[float, float, float] | None = None  # (lat deg, lon deg, alt m AMSL); else mission/R1 home
    vehicle_params: dict[str, dict[str, float]] = field(default_factory=lambda: dict(DEFAULT_VEHICLE_PARAMS))
    # MAVLink 2 signing (mavlink/signing.py): the 32-byte secret, or None for none. Never printed.
    signing_key: bytes | None = field(default=None, repr=False)
    # Other ground stations (QGroundControl, MAVProxy) that get every vehicle's traffic and whose
    # frames go back to the vehicle they are for (mavlink/forward.py; --forward, repeatable).
    forward: tuple[Endpoint, ...] = ()
    # The live view (station/live.py, --live [HOST:]PORT): (host, port), None for none.
    live: tuple[str, int] | None = None


def flight_speed_limit(mission: Mission, override_m_s: float | None = None) -> tuple[float, str]:
    """The speed limit a flight uses, m/s, and where it comes from: ``override_m_s``
    (--max-speed) when given; else the mission's ``[flight] max_speed_m_s``, or without one
    FLIGHT_SPEED_CAP_M_S, either capped at its ``[limits] max_speed_m_s``.

    3 m/s by default: the figure-eight needs 2.24 m/s, and vehicles that brake at 2.5-3 m/s^2
    overshoot by metres after the reference steps at 5-10 m/s (docs/notes-station.md, measured);
    ``[limits]`` is the kinematic simulation's limit (paper.toml: 10 m/s)."""
    if override_m_s is not None:
        return override_m_s, "--max-speed"
    flight = mission.flight_max_speed_m_s
    value, source = (
        (flight, "mission [flight] max_speed_m_s")
        if flight is not None
        else (FLIGHT_SPEED_CAP_M_S, "the station's default")
    )
    if mission.max_speed_m_s is not None and mission.max_speed_m_s < value:
        return mission.max_speed_m_s, "mission [limits] max_speed_m_s"
    return value, source
