"""The flight: preflight -> arm -> take-off -> fixed-rate formation ticks -> land (`gcs-formation fly`).

    mission validated -> --vehicles parsed -> links opened -> HEARTBEATs -> flavours -> streams
    -> common ENU frame (mission origin, else R1's home) -> positions, geofence, spacing
    -> vehicle clock rate measured -> flight parameters -> per vehicle: offboard mode (ArduPilot
    GUIDED; PX4 setpoints streaming, then OFFBOARD) -> arm (waiting for readiness) -> take-off
    (ArduPilot NAV_TAKEOFF; PX4 climbs in OFFBOARD) -> ticks at --rate Hz of mission (simulated)
    time -> LAND all -> disarmed -> parameters restored -> exit 0

Failures and their exit codes: bad input 2 (``UserError``); anything before arming 4
(``PreflightFailed``, nothing armed); a refusal or fault once something armed 3
(``FlightAborted``, what flew lands); geofence breach 3 (all brake and land); a vehicle silent
> 1 s: the others hold (zero-velocity setpoints, mission time paused), still silent 3 s later:
all land, 3; back in time: resume. Ctrl-C / SIGTERM: all brake and land, wait (bounded), 130 /
143 (``Interrupted``); a second Ctrl-C stops waiting for the landing. Landed, but off the final
formation or its positions: 5 (station/verdict.py).

The station composes: maths in ``tick`` (and ``formation``), rules in ``safety``, mission time
in ``station.clock``, bytes in ``mavlink`` and ``vehicles``. docs/notes-station.md has the why.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import signal
import sys
import time
import traceback
from collections.abc import Coroutine, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.errors import FlightAborted, UserError
from gcs_formation.formation.avoidance import SeparationStatus
from gcs_formation.formation.braking import braking_scale
from gcs_formation.frames import LocalTangentPlane
from gcs_formation.logs import (
    SEPARATION_CSV_NAME,
    FormationCsvWriter,
    SeparationCsvWriter,
    formation_csv_name,
)
from gcs_formation.mavlink import Endpoint, Link, TlogWriter, mavlink2, parse_connection_list
from gcs_formation.mavlink.signing import SigningState, load_key
from gcs_formation.mission import Mission, MissionPlan, check_flyable, load_flight_plan, plan_of
from gcs_formation.simulate_plan import plan_summary
from gcs_formation.station.clock import MissionClock
from gcs_formation.station.integral import VehicleIntegral
from gcs_formation.station.plan_tick import SEPARATION_BUFFER_M, PlanCommand, PlanTick, vehicle_names
from gcs_formation.station.regroup import Regroup, RegroupRule
from gcs_formation.station.report import FlightReport, PhaseEnd, default_log_dir, summary_lines
from gcs_formation.station.safety import LinkAction, LinkLossPolicy, geofence_breaches, limit_speed, too_close
from gcs_formation.station.settle import SettleTolerance, SettleWatch
from gcs_formation.station.status import LinkHealth, StatusLine, error_norms, format_status
from gcs_formation.station.tick import TickOutput
from gcs_formation.station.verdict import EXIT_OFF_FORMATION, FormationTolerance, judge
from gcs_formation.vehicles.vehicle import Vehicle, VehicleError

VEHICLE_NAMES = vehicle_names(("",))  # one formation's; a plan's: plan_tick.vehicle_names
TLOG_NAME = "flight.tlog"
SUMMARY_NAME = "summary.json"

EXIT_ABORTED = FlightAborted.exit_code  # 3
EXIT_PREFLIGHT = 4
EXIT_SIGINT = 130
EXIT_SIGTERM = 143

MAX_EXTRAPOLATION_S = 0.1  # sim: a position is moved along its velocity for at most this (_predicted)
FLIGHT_SPEED_CAP_M_S = 3.0  # flight speed limit when the mission's [flight] gives none (flight_speed_limit)
# Set before arming, restored after landing. ArduCopter shapes GUIDED velocity targets with a
# time constant WPNAV_ACCEL / PSC_JERK_XY: 2.5 / 5 = 0.5 s by default, 0.125 s at 20 (MAVLINK.md).
# PX4: MPC_XY_VEL_P_ACC 1.8 -> 4 (m/s^2 per m/s): its velocity loop, fed the acceleration
# feed-forward, then follows 0.08 s late instead of 0.3 s (docs/notes-px4.md, measured on SIH).
DEFAULT_VEHICLE_PARAMS: dict[str, dict[str, float]] = {
    "ardupilot": {"PSC_JERK_XY": 20.0},
    "px4": {"MPC_XY_VEL_P_ACC": 4.0},
}


class PreflightFailed(UserError):
    """Something was wrong before anything armed (no heartbeat, bad position, geofence, ...)."""

    exit_code = EXIT_PREFLIGHT


class Interrupted(FlightAborted):
    """Ctrl-C (SIGINT, exit 130) or SIGTERM (exit 143); what flew was told to land."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.exit_code = EXIT_SIGTERM if signum == signal.SIGTERM else EXIT_SIGINT


class _Abort(Exception):
    """Internal: stop the formation now, brake and land all (geofence, link loss, mode change)."""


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


def check_rate(mission: Mission, rate_hz: float) -> None:
    """--rate: a positive number of Hz, above the largest gain (lambda / rate < 1), at most 200."""
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
        raise UserError(f"--rate must be a positive number of Hz, got {rate_hz!r}")
    lam = float(max(mission.lambda1.max(), mission.lambda2.max()))
    if lam / rate_hz >= 1.0:
        raise UserError(
            f"--rate {rate_hz:g} Hz is too slow for the gains in {mission.source} "
            f"(largest lambda {lam:g} 1/s): need more than {lam:g} Hz"
        )
    if rate_hz > 200:
        raise UserError(f"--rate {rate_hz:g} Hz: at most 200 Hz (autopilots take setpoints at up to ~50 Hz)")


def _positive(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UserError(f"{name} must be a positive number, got {value!r}")


class Station:
    """One flight of k formations of three vehicles (a `Mission` is a plan of one).
    ``await Station(...).run()`` -> FlightReport (or raises)."""

    def __init__(
        self,
        mission: Mission | MissionPlan,
        endpoints: Sequence[Endpoint],
        log_dir: Path,
        config: FlightConfig | None = None,
        status: StatusLine | None = None,
    ) -> None:
        plan = mission if isinstance(mission, MissionPlan) else plan_of(mission)
        n = plan.n_vehicles
        if len(endpoints) != n:
            k = len(plan.formations)
            raise UserError(
                f"--vehicles: need {n} connection strings ({k} formation{'s' if k > 1 else ''} of three, "
                f"in {plan.source}'s order), got {len(endpoints)}"
            )
        for m in plan.formations:
            check_flyable(m)  # a simulation-only file was not checked for flight limits
        self.plan = plan
        # What every formation shares (end time, take-off, limits, geofence, origin) is the first's.
        self.mission = mission = plan.formations[0]
        self.names = vehicle_names(plan.formation_names)
        self.endpoints = list(endpoints)
        self.log_dir = Path(log_dir)
        self.config = cfg = config or FlightConfig()
        self.status = status or StatusLine()
        self.report = FlightReport(log_dir=str(self.log_dir))
        self.speed_limit_m_s, self.speed_limit_source = flight_speed_limit(mission, cfg.max_speed_m_s)
        self.report.speed_limit_m_s = self.speed_limit_m_s
        self.report.speed_limit_source = self.speed_limit_source
        self.plan_tick = PlanTick(
            plan,
            lead_s=cfg.lead_s,
            accel_feedforward=cfg.accel_feedforward,
            max_speed_m_s=self.speed_limit_m_s,
            braking_accel_m_s2=cfg.braking_accel_m_s2,
            separation_buffer_m=cfg.separation_buffer_m,
        )
        self.tick = self.plan_tick.ticks[0]  # the first formation's (one formation: the flight's)
        if self.plan_tick.avoiding:
            self.report.plan = plan_summary(plan)
        self.clock = MissionClock(n)
        self.links: list[Link] = []
        self.vehicles: list[Vehicle] = []
        self.tlog: TlogWriter | None = None
        self.csvs: list[FormationCsvWriter] = []  # one per formation
        self.separation_csv: SeparationCsvWriter | None = None
        self._stage = "preflight"
        self._armed_any = False  # from the first arm command on, an abort lands or disarms
        self._signal: int | None = None
        self._signal_event = asyncio.Event()
        self._last: list[TickOutput] | None = None  # per formation
        self._phase_last: dict[tuple[int, int], TickOutput] = {}  # (formation, phase) -> its last tick
        self._tick_wall: list[float] = []
        self._tick_cpu: list[float] = []
        self._unsubscribe: list = []
        self._restore: list[tuple[Vehicle, str, float]] = []
        self._landing_summary = "the vehicles were told to land"
        self._lost: set[Vehicle] = set()  # not heard from: LAND is sent, no BRAKE first
        self._background: set[asyncio.Task] = set()  # fire-and-forget requests, kept referenced
        self._settle: SettleWatch | None = None  # after end_s: waiting for the formation to settle
        self._x_now = np.zeros((n, 3))  # the latest tick's positions, world ENU m
        self._drag = [0.0] * n  # per vehicle, 1/s: drag * v is added to the acceleration sent
        self._integral: list[VehicleIntegral] | None = None  # per formation (station/integral.py), at launch
        self._closest: dict | None = None  # the closest approach so far (report.separation)
        self._sep_now: SeparationStatus | None = None  # the latest tick's closest pair and obstacle
        self._unsatisfied_since: float | None = None  # mission s: the avoidance level not met since
        self._under_control = False  # land by descending under formation control (flavour), at launch
        self._descent_t0: float | None = None
        self._descent_timeout_s = math.inf  # set when the descent starts: its ramp + 15 s, or more
        self._down: set[Vehicle] = set()  # disarmed by their land detector during the descent
        self._integral_t: float | None = None
        self._final_out: list[TickOutput] | None = None  # the formations when the landing began (verdict)
        self.signing: SigningState | None = None  # with a key: every link's, one clock

    # ---- top level ---------------------------------------------------------------------------
    async def run(self) -> FlightReport:
        """Fly. Returns the report of a landed flight; raises PreflightFailed, FlightAborted,
        Interrupted or UserError otherwise. Links and logs are closed and DIR/summary.json is
        written in every case (``self.report``)."""
        t0 = time.monotonic()
        loop = asyncio.get_running_loop()
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self._on_signal, sig)
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass  # not the main thread: the caller stops the flight by cancelling it
        r = self.report
        try:
            await self._guarded(self._flight())
            r.outcome = "landed"
            self._judge()
            return r
        except (UserError, FlightAborted) as e:
            r.exit_code, r.reason = e.exit_code, str(e)
            r.outcome = (
                "interrupted"
                if isinstance(e, Interrupted)
                else "preflight failed"
                if isinstance(e, PreflightFailed)
                else "aborted"
                if isinstance(e, FlightAborted)
                else "error"
            )
            raise
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)
            self.status.end()
            await self._close()
            r.wall_s["total"] = round(time.monotonic() - t0, 3)
            self._finish_report()

    def _judge(self) -> None:
        """A landed flight: in formation at the end, and landed on the final positions? Else
        exit 5 and the reasons (``report.verdict``)."""
        r, m = self.report, self.mission
        final = self.plan_tick.reference_positions(m.end_s)
        outs, landed = self._final_out, r.landed_positions_enu_m
        verdicts = [
            judge(
                None if outs is None else outs[f].error,
                None if landed is None else landed[3 * f : 3 * f + 3],
                final[3 * f : 3 * f + 3],
                self.config.formation_tolerance,
                self.names[3 * f : 3 * f + 3],
            )
            for f in range(self.plan_tick.k)
        ]
        if len(verdicts) == 1:
            r.verdict = verdicts[0].as_dict()
        else:
            parts = [v.as_dict() for v in verdicts]
            r.verdict = {
                "in_formation": all(v.in_formation for v in verdicts),
                "landed_xy_m": [d for p in parts for d in (p.get("landed_xy_m") or [])],
                "reasons": [
                    f"{name}: {why}"
                    for name, p in zip(self.plan.formation_names, parts, strict=True)
                    for why in p["reasons"]
                ],
                "formations": dict(zip(self.plan.formation_names, parts, strict=True)),
            }
        if not r.verdict["in_formation"]:
            r.outcome, r.exit_code = "landed off formation", EXIT_OFF_FORMATION
            r.reason = "; ".join(r.verdict["reasons"])
            self.status.message(f"fly: landed, but off the formation: {r.reason}")

    def _event(self, what: str, elapsed_s: float, mission_time_s: float) -> None:
        self.report.events.append(
            {"elapsed_s": round(elapsed_s, 3), "mission_time_s": round(mission_time_s, 3), "event": what}
        )

    def _log_failed(self, path: Path, e: OSError) -> None:
        """A log file was given up (disk full, removed): say so once and fly on without it."""
        text = f"{path}: {e.strerror or e}"
        self.report.log_errors.append(text)
        with contextlib.suppress(Exception):  # the terminal may be gone too; the flight is not
            self.status.message(f"fly: warning: logging stopped: {text}; the flight goes on")

    def _on_signal(self, signum: int) -> None:
        if self._signal is None:
            self._signal = signum
        self._signal_event.set()  # the first stops the flight, a second one the landing wait

    async def _guarded(self, flight: Coroutine[Any, Any, None]) -> None:
        """Run the flight; on a fault or a signal, land what flew and raise the matching error."""
        task = asyncio.ensure_future(flight)
        sig_wait = asyncio.ensure_future(self._signal_event.wait())
        try:
            done, _ = await asyncio.wait({task, sig_wait}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            # Our caller stops the flight (run() off the main thread has no signal handlers):
            # what flies lands first; a second cancel stops that wait, like a second Ctrl-C.
            task.cancel()
            sig_wait.cancel()
            with contextlib.suppress(BaseException):
                await task
            if self._armed_any:
                await self._emergency_land("cancelled", hold_first=self._stage != "landing")
            raise
        if task in done:
            sig_wait.cancel()
            exc = (
                asyncio.CancelledError("the flight task was cancelled")
                if task.cancelled()
                else task.exception()
            )
            if exc is None:
                return
            if isinstance(exc, FlightAborted):
                raise exc
            if not self._armed_any:
                if isinstance(exc, VehicleError):
                    await self._restore_params()
                    raise self._fail(str(exc)) from None
                raise exc
            hold_first = self._stage != "landing"  # already descending: LAND again, no BRAKE
            if isinstance(exc, (_Abort, VehicleError, UserError)):
                await self._emergency_land(str(exc), hold_first=hold_first)
                raise FlightAborted(f"{exc}; {self._landing_summary}") from None
            # Anything else once a vehicle is armed (a bug, an OS error) still lands them first;
            # the traceback goes to stderr for whoever has to fix it.
            traceback.print_exception(exc, file=sys.stderr)
            what = f"unexpected {type(exc).__name__} during {self._stage}: {exc}"
            await self._emergency_land(what, hold_first=hold_first)
            raise FlightAborted(f"{what}; {self._landing_summary}") from None
        task.cancel()  # a signal came first
        with contextlib.suppress(BaseException):
            await task
        signum = self._signal or signal.SIGINT
        name = "Ctrl-C (SIGINT)" if signum == signal.SIGINT else "SIGTERM"
        stage = self._stage
        if not self._armed_any:
            await self._restore_params()
            raise Interrupted(f"{name} during {stage}: nothing was armed", signum)
        self._signal_event.clear()
        # Already landing: LAND again, without a BRAKE that would stop the descent first.
        await self._emergency_land(name, hold_first=stage != "landing")
        raise Interrupted(f"{name} during {stage}; {self._landing_summary}", signum)

    async def _flight(self) -> None:
        for name, step in (
            ("preflight", self._preflight),
            ("launch", self._launch),
            ("mission", self._mission),
            ("landing", self._land_all_normally),
        ):
            t = time.monotonic()
            await step()
            self.report.wall_s[name] = round(time.monotonic() - t, 3)

    # ---- preflight ---------------------------------------------------------------------------
    def _fail(self, what: str) -> PreflightFailed:
        return PreflightFailed(f"preflight: {what}; nothing was armed")

    def _stage_is(self, stage: str) -> None:
        self._stage = stage
        self.status.show(format_status(stage, None, None, self.mission.end_s, None, ()), force=True)

    async def _preflight(self) -> None:
        cfg = self.config
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            self.tlog = TlogWriter(self.log_dir / TLOG_NAME, on_error=self._log_failed)
        except OSError as e:
            raise self._fail(f"log directory {self.log_dir}: {e.strerror or e}") from None
        self.status.message(f"fly: {self.plan.name} from {self.plan.source}; logs in {self.log_dir}")
        await self.connect()

        self._stage_is("preflight: readiness")
        await self._all(self._request_streams)
        await self._wait_ready()
        self._stage_is("preflight: positions")
        fixes = await self._all(lambda v: v.wait_position(timeout=cfg.connect_timeout_s))
        for v, g in zip(self.vehicles, fixes, strict=True):
            if not all(math.isfinite(c) for c in (g.lat_deg, g.lon_deg, g.alt_amsl_m)) or (
                g.lat_deg == 0.0 and g.lon_deg == 0.0
            ):
                raise self._fail(
                    f"{v}: no valid global position (lat {g.lat_deg}, lon {g.lon_deg}): GPS fix?"
                )
        frame = await self._world_frame()
        for v in self.vehicles:
            v.set_frame(frame)
        x = self._positions()
        self._check_start(x)
        self.report.vehicles = [
            {
                "name": v.name,
                "system_id": v.system_id,
                "connection": v.link.endpoint.text,
                "flavour": v.flavour.name,
                "initial_position_enu_m": [round(c, 4) for c in p.tolist()],
            }
            for v, p in zip(self.vehicles, x, strict=True)
        ]
        for v, p in zip(self.vehicles, x, strict=True):
            self.status.message(
                f"fly: {v.name}: system id {v.system_id}, {v.flavour.name}, {v.mode}, at "
                f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m ENU, via {v.link.endpoint.text}"
            )

        self._stage_is("preflight: timing the vehicle clocks")
        deadline = time.monotonic() + cfg.speedup_timeout_s
        while any(vc.speedup is None for vc in self.clock.vehicles):
            if time.monotonic() > deadline:
                slow = ", ".join(
                    str(v)
                    for v, vc in zip(self.vehicles, self.clock.vehicles, strict=True)
                    if vc.speedup is None
                )
                raise self._fail(f"no steady GLOBAL_POSITION_INT stream to take the time from: {slow}")
            await asyncio.sleep(0.05)
        s = self.clock.speedup or 1.0
        self.report.speedup = round(s, 4)
        for link in self.links:
            link.set_heartbeat_rate(cfg.heartbeat_hz * s)  # of the vehicles' time: their failsafes count it
        self.status.message(
            f"fly: vehicle clocks run at {s:.3g} x wall time; {cfg.rate_hz:g} ticks per vehicle second; "
            f"speed limit {self.speed_limit_m_s:g} m/s ({self.speed_limit_source})"
        )
        await self._all(self._tune)
        gc.collect()  # the full collection (~25 ms here) now, on the ground (see _mission)

    async def connect(self) -> None:
        """Open the three links (tlog'd when ``self.tlog`` is set) and wait for every autopilot
        HEARTBEAT; refuse unknown autopilots and vehicles already armed."""
        cfg = self.config
        if cfg.signing_key is not None:
            self.signing = SigningState(cfg.signing_key)
        for i, ep in enumerate(self.endpoints):
            link = Link(ep, tlog=self.tlog, signing=self.signing, link_id=i)
            await link.open()  # LinkError (a UserError, exit 2): port in use, bad host, refused
            self.links.append(link)
        flown = frozenset({mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink2.MAV_AUTOPILOT_PX4})
        self.vehicles = [
            Vehicle(link, name=n, autopilots=flown) for link, n in zip(self.links, self.names, strict=True)
        ]

        self._stage_is("preflight: waiting for heartbeats")
        await self._all(lambda v: v.wait_heartbeat(timeout=cfg.connect_timeout_s))
        for v in self.vehicles:
            if v.flavour.offboard_mode is None:
                hb = v.heartbeat.value
                autopilot = hb.autopilot if hb is not None else "?"
                raise self._fail(f"{v}: autopilot type {autopilot} is neither ArduPilot (3) nor PX4 (12)")
            if v.armed:
                raise self._fail(f"{v} is already armed (mode {v.mode}): land and disarm it first")
        for i, v in enumerate(self.vehicles):
            self._unsubscribe.append(v.link.add_handler(self._clock_handler(i), v.system_id))
        if self.signing is not None:
            self._stage_is("preflight: signing")
            await self._all(self._setup_signing)
            for link in self.links:
                link.require_signed = True  # from now on nothing unsigned is taken from anyone
            self.status.message("fly: signing on: every vehicle signs, unsigned frames are dropped")

    async def _setup_signing(self, v: Vehicle) -> None:
        """SETUP_SIGNING with the key to ``v`` (disarmed: ArduPilot takes it only then; it travels
        in clear), resent until the vehicle's own frames arrive signed with it. A vehicle already
        signing with the key needs none."""
        link, sid = v.link, v.system_id
        if sid in link.signed_systems:
            return
        key = list(self.signing.key)
        deadline = time.monotonic() + self.clock.wall_s(v.command_budget_s) + 1.0
        while sid not in link.signed_systems:
            if time.monotonic() > deadline:
                raise VehicleError(
                    f"{v}: did not start signing after SETUP_SIGNING for {v.command_budget_s:g} s "
                    "(is it armed? ArduPilot takes a key only disarmed; PX4 needs MAV_SIGN_CFG)"
                )
            msg = link.mav.setup_signing_encode(sid, v.component_id, key, self.signing.clock.next())
            link.send(msg, sid)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(v.heartbeat.next(), self.clock.wall_s(1.5))

    async def _all(self, fn) -> list:
        """fn(v) for every vehicle concurrently; the first failure(s) raise as one PreflightFailed."""
        results = await asyncio.gather(*(fn(v) for v in self.vehicles), return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        for e in errors:
            if not isinstance(e, Exception):
                raise e
        if errors:
            if all(isinstance(e, VehicleError) for e in errors):
                raise self._fail("; ".join(str(e) for e in errors))
            raise errors[0]
        return results

    def _clock_handler(self, i: int):
        observe = self.clock.observe
        mono = time.monotonic

        def handler(m) -> None:
            if m._type == "GLOBAL_POSITION_INT":
                observe(i, m.time_boot_ms * 1e-3, mono())

        return handler

    async def _request_streams(self, v: Vehicle) -> None:
        """Positions at telemetry_hz, landed state at 5 Hz, the readiness reports at 2 Hz (HOME
        at 1 Hz; EKF_STATUS_REPORT from ArduPilot only); a refusal only costs a note."""
        streams = [
            (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, self.config.telemetry_hz),
            (mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
            (mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, 2.0),
            (mavlink2.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
            (mavlink2.MAVLINK_MSG_ID_HOME_POSITION, 1.0),
        ]
        if v.flavour.name == "ardupilot":
            streams.append((mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 2.0))
        for msg_id, hz in streams:
            try:
                await v.set_message_interval(msg_id, hz)
            except VehicleError as e:
                self.status.message(f"fly: note: {e} (keeping the vehicle's own stream rate)")

    async def _wait_ready(self) -> None:
        """Wait until every vehicle can fly, from its own reports (vehicles/readiness.py): GPS
        fix, a non-zero position, home, ArduPilot's EKF flags, the pre-arm bit. One status line
        says what each still lacks, in the autopilot's words too; after ``ready_timeout_s``
        vehicle seconds (wall seconds x the vehicles' measured clock rate), PreflightFailed
        naming each vehicle not ready and what it lacked. Never arms to probe."""
        cfg, vehicles = self.config, self.vehicles
        t0 = prev = time.monotonic()
        waited = 0.0  # vehicle s, accumulated at each step's rate (a new rate estimate rescales nothing)
        ready_at: dict[Vehicle, float] = {}  # ready, and so for ready_hold_s without a break
        since: dict[Vehicle, float] = {}
        asked_home: dict[Vehicle, float] = {}
        asked_checks: dict[Vehicle, float] = {}
        shown: tuple = ()
        while True:
            now = time.monotonic()
            rate = float(np.median([min(max(v.sim_rate, 1.0), 1000.0) for v in vehicles]))
            waited += (now - prev) * rate  # a vehicle is never slower than real time here
            prev = now
            lacks = {v: v.readiness_missing() for v in vehicles}
            for v, lack in lacks.items():
                if lack:
                    since.pop(v, None)
                    if ready_at.pop(v, None) is not None:
                        self.status.message(f"fly: {v.name} no longer ready: needs {', '.join(lack)}")
                else:
                    since.setdefault(v, waited)
                if not lack and v not in ready_at and waited - since[v] >= cfg.ready_hold_s:
                    ready_at[v] = waited
                    self.status.message(f"fly: {v.name} ready after {waited:.1f} s")
                elif (
                    lack
                    and v.home.value is None
                    and v.gps_fix_type.value is not None
                    and now - asked_home.get(v, -math.inf) > self.clock.wall_s(2.0)
                ):
                    # Some autopilots send HOME_POSITION only when asked (and only once home is set).
                    asked_home[v] = now
                    self._in_background(self._ask(v, mavlink2.MAV_CMD_REQUEST_MESSAGE, 242))
                if lack and now - asked_checks.get(v, -math.inf) > self.clock.wall_s(5.0):
                    # The autopilot's own words on what fails ("PreArm: ..."): ArduPilot reports
                    # its pre-arm failures on request; this is a check, not an arming attempt.
                    asked_checks[v] = now
                    self._in_background(self._ask(v, mavlink2.MAV_CMD_RUN_PREARM_CHECKS))
            if len(ready_at) == len(vehicles):
                self.report.wall_s["ready"] = round(now - t0, 3)
                return
            fresh_s = now - self.clock.wall_s(10.0)  # texts go stale once the checks pass
            if waited > cfg.ready_timeout_s:
                what = "; ".join(
                    self._not_ready(v, lack, fresh_s)
                    for v, lack in lacks.items()
                    if lack or v not in ready_at
                )
                raise self._fail(f"not ready after {cfg.ready_timeout_s:g} s (--ready-timeout): {what}")
            # The line names what is missing; the failure message gives the details.
            parts = [
                f"{v.name} "
                + (
                    ("ready" if v in ready_at else "steady?")
                    if not k
                    else "needs " + ", ".join(x.split(" (")[0] for x in k)
                )
                for v, k in lacks.items()
            ]
            said = [
                f"{v.name}: {v.prearm_text.text}"
                for v in vehicles
                if lacks[v] and v.prearm_text and v.prearm_text.received_s >= fresh_s
            ]
            line = f"preflight: waiting for readiness {waited:4.0f}/{cfg.ready_timeout_s:g} s  " + "  ".join(
                parts
            )
            if said:
                line += "  | " + "  ".join(said)
            changed = (parts, said) != shown
            shown = (parts, said)
            self.status.show(line, force=changed)  # each change at once, else at the line's pace
            await asyncio.sleep(0.1)  # a poll of the reports, not a synchronisation

    @staticmethod
    def _not_ready(v: Vehicle, lack: list[str], fresh_s: float) -> str:
        t = v.prearm_text
        said = f' (it said "{t.text}")' if t is not None and t.received_s >= fresh_s else ""
        if not lack:
            return f"{v} was not ready for long enough without a break{said}"
        return f"{v} lacks {', '.join(lack)}{said}"

    async def _ask(self, v: Vehicle, command: int, *params: float) -> None:
        """A request whose refusal changes nothing (the readiness reports decide)."""
        with contextlib.suppress(VehicleError):
            await v.command_long(command, *params, tries=1)

    def _in_background(self, coro: Coroutine[Any, Any, None]) -> None:
        task = asyncio.ensure_future(coro)
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    async def _world_frame(self) -> LocalTangentPlane:
        """The common ENU frame: the given origin, the mission's [origin], else R1's home."""
        if self.config.origin is not None:
            lat, lon, alt = self.config.origin
            src = "given"
        elif self.mission.origin is not None:
            o = self.mission.origin
            lat, lon, alt = o.lat_deg, o.lon_deg, o.alt_m
            src = f"{self.plan.source} [origin]"
        else:
            v = self.vehicles[0]
            try:
                h = await v.wait_home(timeout=min(5.0, self.config.connect_timeout_s))
                lat, lon, alt = h.lat_deg, h.lon_deg, h.alt_amsl_m
                src = f"{v.name}'s home"
            except VehicleError:
                g = v.global_position.value
                lat, lon, alt = g.lat_deg, g.lon_deg, g.alt_amsl_m
                src = f"{v.name}'s position (no HOME_POSITION)"
        self.report.origin = [lat, lon, alt]
        self.status.message(f"fly: world ENU origin {lat:.7f}, {lon:.7f}, {alt:.2f} m AMSL ({src})")
        return LocalTangentPlane(lat, lon, alt)

    def _check_start(self, x: np.ndarray) -> None:
        """Geofence and spacing of the start positions (3k, 3) world ENU m. With the avoidance task
        on, also the plan's minimum separation and obstacle margins: every take-off is a vertical
        climb from here, so the x-y distances measured now are those of the climb."""
        fence = self.mission.geofence
        if fence is not None:
            breaches = geofence_breaches(x, fence.max_horizontal_m, fence.max_altitude_m)
            if breaches:
                what = "; ".join(b.describe(str(self.vehicles[b.vehicle])) for b in breaches)
                raise self._fail(f"{self.mission.source}: geofence: {what}")
        close = too_close(x, self.config.min_separation_m)
        if close is not None:
            i, j, d = close
            raise self._fail(
                f"{self.vehicles[i]} and {self.vehicles[j]} are {d:.2f} m apart (need "
                f"{self.config.min_separation_m:g} m): the same vehicle twice, or too close for a formation"
            )
        if self.plan_tick.avoiding:
            sep = self.plan_tick.separation(x)
            if sep.breached:
                raise self._fail(f"{self.plan.source}: at the start, {self._describe_separation(sep)}")

    async def _tune(self, v: Vehicle) -> None:
        """Set the flight's parameters for this flavour, remembering the old values; read the
        drag its velocity controller leaves out (PX4 SIH: SIH_KDV / SIH_MASS, fed forward)."""
        cfg = self.config
        params = dict(cfg.vehicle_params.get(v.flavour.name, {}))
        params.update(v.flavour.failsafe_params(cfg.gcs_loss_timeout_s, cfg.setpoint_timeout_s))
        if cfg.simulator_compensation:
            sim = await v.flavour.simulator_compensation(v)
            self._drag[self.vehicles.index(v)] = sim.drag_1_s
            if sim.drag_1_s:
                self.status.message(
                    f"fly: {v.name}: drag {sim.drag_1_s:g} 1/s fed forward (SIH_KDV / SIH_MASS)"
                )
            params.update(sim.params)

        async def one(name: str, value: float) -> None:
            try:
                old = await v.get_param(name)
                if float(np.float32(old)) != float(np.float32(value)):
                    await v.set_param(name, value)
                    self._restore.append((v, name, old))
                    self.status.message(f"fly: {v.name}: {name} = {value:g} for the flight (was {old:g})")
            except VehicleError as e:
                self.status.message(f"fly: note: {v.name}: {name} not set ({e}); flying with its own value")

        # At once: an autopilot without one of them does not answer, for the whole retry budget.
        await asyncio.gather(*(one(n, x) for n, x in params.items()))

    async def _restore_params(self) -> None:
        """Put back what ``_tune`` changed (the vehicles are on the ground, disarmed)."""
        restore, self._restore = self._restore, []
        for v, name, old in restore:
            try:
                await v.set_param(name, old)
            except VehicleError as e:
                self.status.message(f"fly: warning: {v.name}: {name} not restored to {old:g}: {e}")

    def _positions(self) -> np.ndarray:
        """(3, 3) world ENU m, the latest position of each vehicle (VehicleError before the first)."""
        rows = []
        for v in self.vehicles:
            s = v.snapshot()
            if s is None:
                raise VehicleError(f"{v}: no position in the common frame yet")
            rows.append(s.position_enu_m)
        return np.array(rows, dtype=float)

    def _predicted(self, now: float, ahead_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Two (3, 3) world ENU m: each latest position moved along its measured velocity from
        its own timestamp (the vehicle's clock) to now, and to ``ahead_s`` simulated seconds
        after now (the same array when ``ahead_s`` is 0)."""
        rows_now, rows_ahead = [], []
        for v, vc in zip(self.vehicles, self.clock.vehicles, strict=True):
            s = v.snapshot()
            if s is None:
                raise VehicleError(f"{v}: no position in the common frame yet")
            t_v = vc.now(now)
            # Capped: telemetry older than a few periods (a starved process, a burst of late
            # datagrams) is stale, and its velocity is not the one commanded since.
            age = min(max(0.0, t_v - s.time_boot_s), MAX_EXTRAPOLATION_S) if t_v is not None else 0.0
            (px, py, pz), (vx, vy, vz) = s.position_enu_m, s.velocity_enu_mps
            rows_now.append((px + age * vx, py + age * vy, pz + age * vz))
            if ahead_s:
                h = ahead_s + age
                rows_ahead.append((px + h * vx, py + h * vy, pz + h * vz))
        x_now = np.array(rows_now, dtype=float)
        return x_now, (np.array(rows_ahead, dtype=float) if ahead_s else x_now)

    # ---- launch ------------------------------------------------------------------------------
    async def _launch(self) -> None:
        self._stage_is("arming and take-off")
        results = await asyncio.gather(*(self._launch_one(v) for v in self.vehicles), return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        for e in errors:
            if not isinstance(e, Exception):
                raise e
        if errors:
            await self._emergency_land(str(errors[0]), hold_first=False)
            raise FlightAborted(
                f"before the formation moved: {'; '.join(map(str, errors))}; {self._landing_summary}"
            )
        self.status.message(f"fly: all at the take-off altitude ({self.mission.takeoff_altitude_m:g} m)")

    async def _launch_one(self, v: Vehicle) -> None:
        """Offboard mode, arm (retried while pre-arm checks refuse), take off; the flavour says
        how (vehicles/flavours.py). Each vehicle climbs as soon as it is armed (an armed vehicle
        left on the ground disarms itself)."""
        cfg, clock = self.config, self.clock
        alt = self.mission.takeoff_altitude_m
        # Wall-clock budgets from simulated ones (rounded: they appear in error messages).
        mode_s = round(clock.wall_s(v.command_budget_s) + 1.0, 1)
        await v.start_offboard(timeout_s=mode_s)  # ArduPilot GUIDED; PX4 setpoints, then OFFBOARD
        self._armed_any = True
        ready_s = round(clock.wall_s(cfg.readiness_timeout_s) + 1.0, 1)
        await v.arm(readiness_timeout_s=ready_s, retry_s=clock.wall_s(1.0))
        climb = cfg.takeoff_timeout_s if cfg.takeoff_timeout_s is not None else 20.0 + 5.0 * alt
        await v.takeoff(alt, timeout_s=round(clock.wall_s(climb) + 1.0, 1))
        await v.wait_mode(v.flavour.offboard_mode, timeout=mode_s)

    # ---- the mission -------------------------------------------------------------------------
    async def _mission(self) -> None:
        # A full (generation 2) collection walks every object the process holds: 11-50 ms here,
        # 0.1-0.5 s of mission time at 10x without a tick, and the flight's allocations bring one
        # due right around the end of the mission. Frozen objects are skipped, so one in flight
        # walks only what the mission itself allocated (docs/notes-station.md, tick stalls).
        gc.freeze()
        try:
            await self._mission_ticks()
        finally:
            gc.unfreeze()

    async def _mission_ticks(self) -> None:
        cfg, clock, mission, vehicles = self.config, self.clock, self.mission, self.vehicles
        self._stage = "mission"
        self.status.message(f"fly: flying {self.plan.name} ({mission.end_s:g} s)")
        self._under_control = all(v.flavour.lands_under_control for v in vehicles)
        lam = float(max(mission.lambda1.max(), mission.lambda2.max()))

        def integral_gain(v: Vehicle) -> float:  # 0: none; None in the config: lambda^2 / 4
            g = cfg.integral_gain.get(v.flavour.name, 0.0)
            return lam * lam / 4.0 if g is None else g

        gains = {integral_gain(v) for v in vehicles}
        if len(gains) == 1 and (gain := gains.pop()):
            self._integral = [VehicleIntegral(gain) for _ in self.plan_tick.ticks]
            self.status.message(f"fly: integral action on each vehicle's position error, {gain:g} 1/s^2")
        self._open_logs()
        policy = LinkLossPolicy(cfg.lost_after_s, cfg.land_after_s)
        period = 1.0 / cfg.rate_hz
        mono, perf, cpu = time.monotonic, time.perf_counter, time.process_time
        start = mono()
        clock.start(start)
        starts = [vc.now(start) for vc in clock.vehicles]
        self.report.mission_start_time_boot_s = [None if x is None else round(x, 4) for x in starts]
        next_elapsed = 0.0
        regroup: Regroup | None = None  # after a hold: back to the held formation before time runs
        while True:
            w0, c0 = perf(), cpu()
            now = mono()
            elapsed = clock.elapsed(now)
            silences = [clock.silence_s(i, now) for i in range(len(vehicles))]
            decision = policy.update(elapsed, silences)
            if decision.action is LinkAction.LAND:
                self._event("land", elapsed, clock.mission_time(now))
                self._lost = {vehicles[i] for i in decision.lost}
                lost = ", ".join(str(vehicles[i]) for i in decision.lost)
                raise _Abort(f"link lost: {lost} silent for {max(silences):.1f} s")
            t = clock.mission_time(now)
            if decision.action is LinkAction.HOLD:
                if not clock.paused:
                    clock.pause(now)
                    self.report.holds += 1
                    self._event("hold", elapsed, t)
                    lost = ", ".join(str(vehicles[i]) for i in decision.lost)
                    self.status.message(
                        f"fly: link lost: {lost} silent {max(silences):.1f} s: the others hold position, "
                        f"mission time stopped at {t:.2f} s; all land in {cfg.land_after_s:g} s unless "
                        "it returns"
                    )
                v0, a0 = self.plan_tick.hold()
                for i, v in enumerate(vehicles):
                    v.send_velocity_enu(v0[i], None if a0 is None else a0[i])
                self._show_live(t, silences, decision.lost)
            else:
                if decision.resumed:
                    await self._resume(now)
                    now = mono()
                    regroup = Regroup(t, clock.elapsed(now), cfg.regroup)
                    self._event("regroup", clock.elapsed(now), t)
                if regroup is not None:
                    back = regroup.update(clock.elapsed(now), self._regroup_tick(regroup.t_held_s, now))
                    if back is None:
                        raise _Abort(
                            f"not back in formation {cfg.regroup.timeout_s:g} s after the link came back "
                            f"(worst vehicle {regroup.worst_m:.2f} m from its place at t = {t:.2f} s)"
                        )
                    if back:
                        regroup = None
                        clock.resume(now)
                        self._integral_t = None  # no integration across the hold and the regroup
                        self._event("resume", clock.elapsed(now), t)
                        self.status.message(
                            f"fly: back in formation: mission time runs again from t = {t:.2f} s"
                        )
                if regroup is None:  # regrouping: no mission tick (the regroup sent the setpoints)
                    self.fly_tick(t, now)
                    if t >= mission.end_s and self._descent_t0 is None:
                        self._final_out = self._last  # the latest before LAND or the descent: the verdict's
                    if t >= mission.end_s and (
                        self._descended(t) if self._under_control else self._settled(t)
                    ):
                        break
                    self._tick_wall.append(perf() - w0)
                    self._tick_cpu.append(cpu() - c0)
                if self.status.due():
                    self._show_live(t, silences, ())
            # Ticks every `period` of elapsed simulated time (holding and regrouping included),
            # never in bursts.
            next_elapsed += period
            e_now = clock.elapsed(mono())
            if next_elapsed < e_now:
                self.report.late_ticks += 1
                next_elapsed = e_now
            await asyncio.sleep(clock.wall_s(next_elapsed - e_now))

    def _regroup_tick(self, t_held: float, now: float) -> float:
        """After a hold, before mission time runs again: each vehicle straight to its place in the
        formation held at mission time ``t_held`` (zero-rate reference), on the braking curve at
        the flight's speed limit. Per vehicle, not eq. 21: a triangle that came back mirrored
        (orientation error near pi) must pass through the collinear configuration, where the
        formation's Jacobian is singular; straight lines to the places cross it without trouble.
        Returns the worst vehicle's distance to its place, m."""
        x_now, _ = self._predicted(now, 0.0)
        if self.plan_tick.avoiding:
            self._check_separation(t_held, self.plan_tick.separation(x_now), None)
        x_ref = self.plan_tick.reference_positions(t_held)
        err = x_ref - x_now
        corr = self.tick.gain_1_s * err
        accel = self.config.braking_accel_m_s2
        vel = corr * (braking_scale(corr, self.tick.gain_1_s, accel) if accel else 1.0)
        limit_speed(vel, self.speed_limit_m_s)
        zero = np.zeros(3) if self.config.accel_feedforward else None
        for i, v in enumerate(self.vehicles):
            v.send_velocity_enu(vel[i], zero)
        self._x_now = x_now
        return float(np.max(np.linalg.norm(err, axis=1)))

    def _descended(self, t: float) -> bool:
        """After ``end_s``, for autopilots that land under formation control (PX4): the centroid
        altitude reference ramps down at ``descent_rate_m_s`` to below the ground; each vehicle's
        own land detector disarms it on touchdown. True once all are disarmed, or after
        ``descent_timeout_s`` (then LAND goes to what still flies)."""
        cfg = self.config
        if self._descent_t0 is None:
            self._descent_t0 = t
            ramp_s = max(
                tk.descend(t, cfg.descent_rate_m_s, cfg.descent_bottom_m) for tk in self.plan_tick.ticks
            )
            self._descent_timeout_s = max(cfg.descent_timeout_s, ramp_s + 15.0)
            self.status.message(
                f"fly: mission time {t:.2f} s: descending in formation at {cfg.descent_rate_m_s:g} m/s "
                "to touchdown (the autopilots disarm on landing)"
            )
        waited = t - self._descent_t0
        done = len(self._down) == len(self.vehicles)
        if done or waited >= self._descent_timeout_s:
            self.report.descent = {
                "descended": done,
                "waited_s": round(waited, 3),
                "down": sorted(v.name or "?" for v in self._down),
            }
            if not done:
                self.status.message(
                    f"fly: warning: not all down {waited:.1f} s into the descent: LAND for the others"
                )
            return True
        return False

    def _settled(self, t: float) -> bool:
        """After ``end_s``: the formation is held on its final reference until it has settled
        (``station.settle``), so that LAND, which brakes from the current velocity, lands it in
        formation; True once settled or after the settle timeout (noted in the report)."""
        tol = self.config.settle
        if self._settle is None:
            self._settle = SettleWatch(tol, t)
            self.status.message(
                f"fly: mission time {t:.2f} s: holding the final formation until it settles "
                f"(each vehicle within {tol.position_m:g} m, {tol.speed_m_s:g} m/s and a mean drift of "
                f"{tol.drift_m_s:g} m/s for {tol.hold_s:g} s; at most {tol.timeout_s:g} s)"
            )
        x_ref = self.plan_tick.reference_positions(t)
        vel = np.array([v.snapshot().velocity_enu_mps for v in self.vehicles], dtype=float)
        st = self._settle.update(t, self._x_now, x_ref, vel)
        if not (st.settled or st.timed_out):
            return False
        waited = t - self._settle.start_s
        self.report.settle = {
            "settled": st.settled,
            "waited_s": round(waited, 3),
            "worst_position_m": round(st.worst_position_m, 4),
            "worst_speed_m_s": round(st.worst_speed_m_s, 4),
            "worst_drift_m_s": round(st.worst_drift_m_s, 4) if math.isfinite(st.worst_drift_m_s) else None,
        }
        if st.settled:
            self.status.message(
                f"fly: settled {waited:.2f} s after the end (worst {st.worst_position_m:.3f} m)"
            )
        else:
            self.status.message(
                f"fly: warning: not settled {waited:.1f} s after the end (worst {st.worst_position_m:.3f} m, "
                f"{st.worst_speed_m_s:.2f} m/s): landing anyway"
            )
        return True

    def fly_tick(self, t: float, now: float) -> TickOutput:
        """One control tick at mission time ``t`` (s), wall time ``now`` (monotonic s): checks,
        eq. 21 on the positions, three setpoints out, one formation-log row. No awaiting."""
        vehicles, down = self.vehicles, self._down
        descending = self._descent_t0 is not None
        for v in vehicles:
            want = v.flavour.offboard_mode
            if v in down:
                continue  # landed and disarmed by its land detector during the descent
            if descending and not v.armed and v.landed_state.value == "ON_GROUND":
                down.add(v)  # touched down: its land detector disarmed it, as the descent intends
                self.status.message(f"fly: {v.name} touched down and disarmed at t = {t:.2f} s")
                continue
            if v.mode != want or not v.armed:
                state = "armed" if v.armed else "disarmed"
                raise _Abort(f"{v} left {want} (now {v.mode}, {state}): a pilot or a failsafe took over")
        h = self.config.lookahead_s
        pt = self.plan_tick
        # Every position as of now (ages <= one telemetry period), and as of now + h for eq. 21.
        x_now, x_cmd = self._predicted(now, h)
        if descending:
            x_cmd = x_cmd.copy()
            # Landed and disarmed: it stays where it touched down, whatever its estimate does now
            # (PX4 SIH's wanders by decimetres on the ground); the others must not chase that.
            for i, v in enumerate(vehicles):
                if v in down and v.disarmed_snapshot is not None:
                    x_now[i] = x_cmd[i] = v.disarmed_snapshot.position_enu_m
            # The descent's vertical is its rate (below); a centroid altitude error must not shrink
            # the x-y corrections through the braking curve (PX4 SIH's altitude estimates read
            # 0.7-1.2 m on the ground), so the command sees each formation at its reference height.
            for f, ref in enumerate(pt.references(t + h)):
                rows = slice(3 * f, 3 * f + 3)
                x_cmd[rows, 2] += ref.q_d[2] - x_cmd[rows, 2].mean()
        fence = self.mission.geofence
        if fence is not None:
            breaches = geofence_breaches(x_now, fence.max_horizontal_m, fence.max_altitude_m)
            if breaches:
                what = "; ".join(b.describe(str(vehicles[b.vehicle])) for b in breaches)
                raise _Abort(f"geofence breach: {what}")
        cmd = pt.command(t, x_cmd, h)
        sep = pt.separation(x_now) if pt.avoiding else None
        if sep is not None:
            self._check_separation(t, sep, cmd)
        vel, acc = cmd.velocity_enu, cmd.accel_enu
        if self._integral is not None:
            # The integral on each vehicle's own error against its reference formation now.
            x_ref = pt.reference_positions(t)
            dt = t - self._integral_t if self._integral_t is not None else 0.0
            self._integral_t = t
            if descending:
                dt = 0.0  # the descent's vertical is its rate, and on the ground nothing moves
            vel = vel + np.concatenate(
                [
                    g.update(x_now[3 * f : 3 * f + 3], x_ref[3 * f : 3 * f + 3], dt)
                    for f, g in enumerate(self._integral)
                ]
            )
            limit_speed(vel, self.speed_limit_m_s)
        if descending:
            # The descent's vertical command is the rate itself, not a correction on altitude
            # estimates that wander by decimetres on the ground (PX4 SIH): a vehicle whose estimate
            # reads low would be lifted again and never detected as landed. On the ground (its
            # land detector says so) no horizontal command either: it would slide.
            vel = vel.copy()
            vel[:, 2] = -self.config.descent_rate_m_s
            for i, v in enumerate(vehicles):
                if v.landed_state.value == "ON_GROUND":
                    vel[i, :2] = 0.0
            if acc is not None:
                acc = acc.copy()
                acc[:, 2] = 0.0
        drag = self._drag
        for i, v in enumerate(vehicles):
            if v in down:
                continue
            k, a = drag[i], (None if acc is None else acc[i])
            v.send_velocity_enu(vel[i], a + k * vel[i] if k and a is not None else a)
        # Off the latency path: the formations as of now, for the logs and the status line.
        self._x_now = x_now
        outs = pt.observe(t, x_now, cmd)
        self._log_tick(t, x_now, outs, cmd, sep)
        self._last = outs
        if not descending:  # the descent's ticks are logged, not a phase's end
            for f, out in enumerate(outs):
                self._phase_last[(f, out.reference.phase_index)] = out
        self.report.ticks += 1
        self.report.mission_time_s = t
        return outs[0]

    def _check_separation(self, t: float, sep: SeparationStatus, cmd: PlanCommand | None) -> None:
        """The closest approach so far (report.separation), and the hold-and-land rule of a plan
        with the avoidance task: a pair closer than the mission's minimum or a vehicle inside an
        obstacle's margin, now, or a command that has not met the avoidance level (conflicting
        pairs, saturation) for ``separation_grace_s`` mission seconds: all hold and land, exit 3."""
        self._sep_now = sep
        c = self._closest
        if c is None:
            c = self._closest = {
                "min_separation_m": math.inf, "pair": None, "t_s": None,
                "required_m": self.plan.min_separation_m, "min_clearance_m": math.inf, "obstacle": None,
            }  # fmt: skip
        if sep.closest_pair is not None and sep.min_separation_m < c["min_separation_m"]:
            i, j = sep.closest_pair
            c |= {"min_separation_m": sep.min_separation_m, "pair": [self.names[i], self.names[j]], "t_s": t}
        if sep.closest_obstacle is not None and sep.min_clearance_m < c["min_clearance_m"]:
            c |= {
                "min_clearance_m": sep.min_clearance_m,
                "obstacle": self._obstacle_name(sep.closest_obstacle[1]),
            }
        if sep.breached:
            raise _Abort(f"separation lost at t = {t:.2f} s: {self._describe_separation(sep)}")
        if cmd is None or cmd.avoidance is None:
            return
        if cmd.avoidance.status.satisfied:
            self._unsatisfied_since = None
            return
        if self._unsatisfied_since is None:
            self._unsatisfied_since = t
        if t - self._unsatisfied_since >= self.config.separation_grace_s:
            st = cmd.avoidance.status
            raise _Abort(
                f"the avoidance task cannot keep the separation (conflicting pairs or the speed limit) "
                f"since t = {self._unsatisfied_since:.2f} s: distances close {-st.worst_margin_m_s:.2f} m/s "
                f"faster than it allows; closest {st.min_separation_m:.2f} m"
            )

    def _obstacle_name(self, index: int) -> str:
        o = self.plan.obstacles[index]
        return getattr(o, "name", None) or f"obstacles[{index}]"

    def _who(self, i: int) -> str:
        return str(self.vehicles[i]) if self.vehicles else self.names[i]

    def _describe_separation(self, sep) -> str:
        """One line: which pair or obstacle is too close, against the mission's limits."""
        parts = []
        if sep.closest_pair is not None and sep.min_separation_m < self.plan.min_separation_m:
            i, j = sep.closest_pair
            parts.append(
                f"{self._who(i)} and {self._who(j)} are {sep.min_separation_m:.2f} m apart "
                f"(the mission's min_separation_m is {self.plan.min_separation_m:g} m)"
            )
        if sep.closest_obstacle is not None:
            v, k = sep.closest_obstacle
            margin = self.plan.obstacles[k].margin_m
            if sep.min_clearance_m < margin:
                parts.append(
                    f"{self._who(v)} is {sep.min_clearance_m:.2f} m from "
                    f"{self._obstacle_name(k)}'s surface (margin {margin:g} m)"
                )
        return "; ".join(parts) or "separation breached"

    def _open_logs(self) -> None:
        """formation.csv (one formation) or formation-<name>.csv each, and separation.csv with the
        avoidance task on; a file that cannot be opened is reported and the flight goes on."""
        names = self.plan.formation_names if self.plan_tick.k > 1 else (None,)
        for name in names:
            path = self.log_dir / formation_csv_name(name)
            try:
                self.csvs.append(FormationCsvWriter(path, flush_every_s=1.0, on_error=self._log_failed))
            except OSError as e:
                self._log_failed(path, e)  # fly on without it
        if self.plan_tick.avoiding:
            path = self.log_dir / SEPARATION_CSV_NAME
            try:
                self.separation_csv = SeparationCsvWriter(path, flush_every_s=1.0, on_error=self._log_failed)
            except OSError as e:
                self._log_failed(path, e)

    def _log_tick(
        self,
        t: float,
        x_now: np.ndarray,
        outs: list[TickOutput],
        cmd: PlanCommand,
        sep: SeparationStatus | None,
    ) -> None:
        if len(self.csvs) == len(outs):
            for f, (w, out) in enumerate(zip(self.csvs, outs, strict=True)):
                w.write_row(t, x_now[3 * f : 3 * f + 3].reshape(9), out.q, out.reference.q_d)
        w = self.separation_csv
        if w is not None and sep is not None:
            pair = (
                None
                if sep.closest_pair is None
                else (self.names[sep.closest_pair[0]], self.names[sep.closest_pair[1]])
            )
            ob = None if sep.closest_obstacle is None else self._obstacle_name(sep.closest_obstacle[1])
            engaged = cmd.avoidance is not None and bool(cmd.avoidance.engaged)
            w.write_row(t, sep.min_separation_m, pair, sep.min_clearance_m, ob, engaged)

    def _close_logs(self) -> None:
        for w in (*self.csvs, self.separation_csv):
            if w is not None:
                with contextlib.suppress(Exception):  # a failing disk is reported by _log_failed
                    w.close()

    async def _resume(self, now: float) -> None:
        """Every lost vehicle is back: put any that left its offboard mode back into it (PX4 leaves
        OFFBOARD after COM_OF_LOSS_T without setpoints), then the mission goes on."""
        back = [(v, v.flavour.offboard_mode) for v in self.vehicles if v.armed]
        for v, want in back:
            if v.mode == want:
                continue
            try:
                await asyncio.wait_for(v.set_mode(want), self.clock.wall_s(3.0) + 2.0)
            except (VehicleError, TimeoutError) as e:
                raise _Abort(f"{v} came back in {v.mode} and refused {want}: {e}") from None
        self.status.message(
            f"fly: link back: regrouping on the formation of t = {self.clock.mission_time(now):.2f} s "
            f"(within {self.config.regroup.tolerance_m:g} m for {self.config.regroup.hold_s:g} s), "
            "then the mission goes on"
        )

    def _show_live(self, t: float, silences: Sequence[float], lost: Sequence[int]) -> None:
        outs = self._last
        # Several formations: the one furthest off its reference (the sum of its three norms).
        out = None if not outs else max(outs, key=lambda o: sum(error_norms(o.error)))
        note = "saturated" if outs and any(o.command.control.saturated for o in outs) else ""
        if self._sep_now is not None:
            note = f"sep {self._sep_now.min_separation_m:.2f} m" + (f"  {note}" if note else "")
        links = [
            LinkHealth(v.name or "?", silences[i], "LOST" if i in lost else "ok")
            for i, v in enumerate(self.vehicles)
        ]
        line = format_status(
            "HOLD" if lost else "fly",
            out.reference.phase_name if out is not None else None,
            t,
            self.mission.end_s,
            out.error if out is not None else None,
            links,
            note,
        )
        self.status.show(line)

    # ---- landing -----------------------------------------------------------------------------
    async def _land_all_normally(self) -> None:
        """End of the mission: LAND all where they are (vertical descent), wait for disarm."""
        self._stage = "landing"
        self.status.message(f"fly: mission time {self.report.mission_time_s:.2f} s: landing all")
        self._close_logs()
        flying = [v for v in self.vehicles if v not in self._down]
        results = await asyncio.gather(*(v.land() for v in flying), return_exceptions=True)
        errors = [r for r in results if isinstance(r, Exception)]
        if errors:
            await self._emergency_land("LAND refused", hold_first=False)
            raise FlightAborted(f"landing: {'; '.join(map(str, errors))}; {self._landing_summary}")
        timeout = self.clock.wall_s(self.config.land_timeout_s) + 2.0
        results = await asyncio.gather(
            *(v.wait_disarmed(timeout=timeout) for v in self.vehicles), return_exceptions=True
        )
        errors = [r for r in results if isinstance(r, Exception)]
        self._record_landed()
        if errors:
            raise FlightAborted(
                f"landing: {'; '.join(map(str, errors))} (LAND was accepted; check the vehicles)"
            )
        self.status.message("fly: all landed and disarmed")
        await self._restore_params()

    async def _emergency_land(self, reason: str, *, hold_first: bool) -> None:
        """Stop now: zero velocity to all, then (brake and) land every armed vehicle, and wait,
        bounded, for them to disarm. Never raises; ``_landing_summary`` says what happened."""
        self._stage = "emergency landing"
        self.status.message(f"fly: {reason}: stopping and landing all")
        self._close_logs()
        for v in self.vehicles:
            if v.system_id is not None:
                with contextlib.suppress(Exception):
                    v.send_velocity_enu((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        wait_s = self.clock.wall_s(self.config.land_timeout_s) + 2.0

        async def one(v: Vehicle) -> str:
            if v.heartbeat.value is None or not v.armed:
                return f"{v.name} not armed"
            if hold_first and v not in self._lost:
                with contextlib.suppress(VehicleError):
                    await v.hold()
            try:
                await v.land()
            except VehicleError as e:
                g = v.global_position.value
                if g is not None and g.relative_alt_m < 0.3:  # still on the ground: just disarm
                    with contextlib.suppress(VehicleError):
                        await v.disarm()
                        return f"{v.name} disarmed on the ground"
                return f"{v.name}: LAND not confirmed ({e})"
            try:
                await v.wait_disarmed(timeout=wait_s)
                return f"{v.name} landed"
            except VehicleError:
                return f"{v.name} not disarmed within {wait_s:.0f} s"

        task = asyncio.ensure_future(asyncio.gather(*(one(v) for v in self.vehicles), return_exceptions=True))
        sig = asyncio.ensure_future(self._signal_event.wait())
        done, _ = await asyncio.wait({task, sig}, return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            sig.cancel()
            outcomes = [str(r) for r in task.result()]
            await self._restore_params()
        else:  # a second signal: stop waiting (LAND has gone out)
            task.cancel()
            outcomes = ["not waiting for the landing (second signal)"]
        self._record_landed()
        self._landing_summary = "landing: " + ", ".join(outcomes)
        self.status.message(f"fly: {self._landing_summary}")

    def _record_landed(self) -> None:
        """Landed: each vehicle's position when it disarmed (else its latest); final: the latest."""
        with contextlib.suppress(VehicleError, ValueError):
            latest = self._positions()
            self.report.final_positions_enu_m = [[round(c, 4) for c in r] for r in latest.tolist()]
            landed = [
                v.disarmed_snapshot.position_enu_m if v.disarmed_snapshot is not None else tuple(row)
                for v, row in zip(self.vehicles, latest, strict=True)
            ]
            self.report.landed_positions_enu_m = [[round(float(c), 4) for c in r] for r in landed]

    # ---- closing -----------------------------------------------------------------------------
    async def _close(self) -> None:
        """Release everything; each step on its own, so one failure cannot skip the others."""
        for task in list(self._background):
            task.cancel()
        for release in (*self._unsubscribe, *(v.close for v in self.vehicles)):
            with contextlib.suppress(Exception):
                release()
        for link in self.links:
            with contextlib.suppress(Exception):
                await link.close()
        self._close_logs()
        for writer in (self.tlog,):
            if writer is not None:
                with contextlib.suppress(Exception):  # a failing disk is reported by _log_failed
                    writer.close()

    def _finish_report(self) -> None:
        r = self.report
        for name, link in zip(self.names, self.links, strict=False):
            r.links[name] = asdict(link.counters)
        if self.signing is not None:
            r.signing = asdict(self.signing.counters)
        several = self.plan_tick.k > 1
        for f, idx in sorted(self._phase_last):
            out = self._phase_last[(f, idx)]
            s, o, c = error_norms(out.error)
            err = [round(e, 6) for e in out.error.tolist()]
            name = self.plan.formation_names[f] if several else None
            r.phase_ends.append(PhaseEnd(out.reference.phase_name, round(out.t_s, 4), err, s, o, c, name))
        if self._closest is not None:
            r.separation = {
                k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v)
                for k, v in self._closest.items()
            }
        if self._tick_wall:
            w = np.array(self._tick_wall) * 1e6
            r.tick_wall_us_p50 = round(float(np.percentile(w, 50)), 1)
            r.tick_wall_us_p99 = round(float(np.percentile(w, 99)), 1)
            r.tick_cpu_us_mean = round(float(np.mean(self._tick_cpu)) * 1e6, 1)
        if self.log_dir.exists():
            r.files = [
                str(p)
                for p in (
                    self.log_dir / TLOG_NAME,
                    *(Path(w.path) for w in self.csvs),
                    *((Path(self.separation_csv.path),) if self.separation_csv is not None else ()),
                )
                if p.exists()
            ]
            with contextlib.suppress(OSError):
                r.write(self.log_dir / SUMMARY_NAME)


def write_plots(station: Station) -> list[Path]:
    """errors.png and formation3d.png from DIR/formation.csv (none without two mission ticks)."""
    report = station.report
    if report.ticks < 2:
        return []
    from gcs_formation.plots import plot_run_dir

    try:
        paths = list(plot_run_dir(station.log_dir))
    except (UserError, ValueError, OSError) as e:
        station.status.message(f"fly: plots not written: {e}")
        return []
    report.files += [str(p) for p in paths]
    with contextlib.suppress(OSError):
        report.write(station.log_dir / SUMMARY_NAME)
    return paths


async def fly(station: Station, *, plots: bool = True) -> FlightReport:
    """Run ``station``'s flight, then write the plots (whatever the outcome, once it ticked).
    Returns the report or raises as ``Station.run``; ``station.report`` has what happened."""
    try:
        return await station.run()
    finally:
        if plots:
            write_plots(station)


def config_from_args(args, **overrides) -> FlightConfig:
    """FlightConfig from the `fly` options (--rate, --max-speed, --connect-timeout)."""
    max_speed = getattr(args, "max_speed", None)
    timeout = getattr(args, "connect_timeout", None)
    ready = getattr(args, "ready_timeout", None)
    _positive("--max-speed", max_speed)
    _positive("--connect-timeout", timeout)
    _positive("--ready-timeout", ready)
    braking = getattr(args, "braking_accel", None)
    if braking is not None:
        if not (math.isfinite(braking) and braking >= 0):
            raise UserError(f"--braking-accel must be a number of m/s^2 >= 0 (0 = off), got {braking!r}")
        overrides.setdefault("braking_accel_m_s2", braking or None)
    overrides.setdefault("signing_key", load_key(getattr(args, "signing_key_file", None)))
    return FlightConfig(
        rate_hz=float(args.rate),
        max_speed_m_s=max_speed,
        connect_timeout_s=timeout if timeout is not None else FlightConfig.connect_timeout_s,
        ready_timeout_s=ready if ready is not None else FlightConfig.ready_timeout_s,
        **overrides,
    )


def run_fly_cli(args) -> int:
    """`gcs-formation fly --vehicles A,B,C --mission FILE [--rate HZ] [--log DIR] ...` -> 0, or raises."""
    mission = load_flight_plan(Path(args.mission))  # first: a bad mission never opens a socket
    endpoints = parse_connection_list(args.vehicles, count=mission.n_vehicles)
    check_rate(mission.formations[0], args.rate)
    config = config_from_args(args)
    station = Station(mission, endpoints, Path(args.log) if args.log else default_log_dir(), config)
    try:
        asyncio.run(fly(station))
    finally:
        for line in summary_lines(station.report):
            print(line)
        if station.log_dir.exists():
            print(f"logs: {station.log_dir}")
        sys.stdout.flush()
    return station.report.exit_code  # 0, or 5 landed off the formation (station/verdict.py)
