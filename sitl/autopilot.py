"""The emulated autopilot: modes, arming, commands, setpoints, failsafes and parameters.

One ``Autopilot`` per vehicle. It owns the airframe (sitl.vehicle_model), steps it once per
control period on simulated time, and answers decoded MAVLink messages. It never touches a
socket: ``handle(msg, link)`` returns the replies for the sender, ``outbox`` collects messages
for every link (STATUSTEXT), and sitl.endpoint moves bytes.

Frames: ENU inside, origin at the vehicle's own home; every NED or geodetic quantity from the
wire goes through sitl.frames. Time: ``t_s`` is simulated seconds since boot, and every timer
here (readiness stages, auto-disarm, setpoint timeouts, link-loss failsafes) runs on it. The
link-loss failsafes (GCS heartbeats, offboard setpoints) are sitl.failsafes; they act through
the ``failsafe_*`` methods here. The readiness stages (GPS
fix, EKF origin and home, pre-arm checks, position estimate) come from a
sitl.readiness.ReadinessProfile.

Untrusted input: every field that reaches the flight logic is checked (finite, in range);
a bad setpoint is counted in ``counters`` and dropped whole, never integrated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import frames
from sitl.failsafes import make_failsafes
from sitl.flavours import (
    GUIDED,
    HOLD,
    LAND,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_UNSUPPORTED,
    OFFBOARD,
    RTL,
    TAKEOFF,
    Flavour,
)
from sitl.frames import Geodetic, TangentPlane
from sitl.params import ParamSpec, ParamTable
from sitl.px4_response import SihVelocityResponse
from sitl.readiness import (
    ReadinessProfile,
    fast_profile,
    prearm_failures,
    px4_prearm_failures,
    px4_profile,
    stage_texts,
)
from sitl.shaper import ReferenceShaper
from sitl.signing import KEY_BYTES, Signing
from sitl.telemetry import build_message
from sitl.vehicle_model import CONTROL_PERIOD_S, GAIN_PARAMS, Setpoint, VehicleModel

FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2: skip the checks
NAV_DIVIDER = 4  # navigation layer at 25 Hz, tracking controller and physics at 100 Hz (To)

MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6

_MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_MSG_HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
_MSG_GPS_GLOBAL_ORIGIN = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN

MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4

# SET_POSITION_TARGET type_mask bits (POSITION_TARGET_TYPEMASK)
_MASK_POS = 0x7
_MASK_VEL = 0x38
_MASK_ACC = 0x1C0
_MASK_YAW = 0x400
_MASK_YAW_RATE = 0x800

_FRAME_LOCAL_NED = 1
_FRAME_LOCAL_OFFSET_NED = 7
_FRAME_BODY_NED = 8
_FRAME_BODY_OFFSET_NED = 9
_FRAME_GLOBAL = 0
_FRAME_GLOBAL_RELATIVE_ALT = 3
_FRAME_GLOBAL_INT = 5
_FRAME_GLOBAL_RELATIVE_ALT_INT = 6

# Sanity bounds on targets: beyond these a value is a bug or an attack, not a command.
MAX_TARGET_DISTANCE_M = 10_000.0
MAX_TARGET_ALT_M = 1_000.0
MAX_TARGET_SPEED_M_S = 100.0
MAX_TARGET_ACCEL_M_S2 = 50.0
MAX_TARGET_YAW_RATE_RAD_S = 20.0

# Navigation sub-states (what the flight logic is doing right now, whatever the mode's name).
NAV_GROUND = "ground"  # on the ground: motors off (disarmed) or idling (armed)
NAV_TAKEOFF = "takeoff"
NAV_HOLD = "hold"  # brake to a stop, then hold that point
NAV_TARGET = "target"  # follow the client's SET_POSITION_TARGET_*
NAV_LAND = "land"
NAV_RTL_CLIMB = "rtl-climb"
NAV_RTL_RETURN = "rtl-return"


@dataclass
class Counters:
    """What the vehicle dropped or refused, for tests, SYS_STATUS and the launcher's exit line."""

    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad: int = 0  # bad CRC, bad prefix, bad length, undecodable
    rx_truncated: int = 0  # a datagram ending inside a message
    rx_unknown: int = 0  # CRC can't be checked: message id not in the dialect
    rx_not_for_us: int = 0
    rx_unhandled: int = 0  # well-formed, for us, but a message type the vehicle ignores
    commands: int = 0
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0  # NaN/inf, out of bounds, unsupported frame or mask
    setpoints_ignored: int = 0  # valid but not applicable now (mode, on the ground)
    params_rejected: int = 0
    tx_datagrams: int = 0
    tx_messages: int = 0
    tx_errors: int = 0  # ICMP port unreachable and friends (nobody listening)
    # MAVLink 2 signing (sitl.signing), while the vehicle has a key: frames dropped as
    rx_unsigned: int = 0  # unsigned (RADIO_STATUS and RADIO excepted)
    rx_bad_signature: int = 0  # signed, but not with this vehicle's key
    rx_replayed: int = 0  # timestamp not newer than its stream's last
    rx_stale: int = 0  # a new stream more than a minute behind the vehicle's timestamp
    rx_signing_streams_full: int = 0  # a 17th stream (MAVLINK_MAX_SIGNING_STREAMS 16)
    signing_setups: int = 0  # SETUP_SIGNING taken (a key set, or signing turned off)
    signing_refused: int = 0  # SETUP_SIGNING refused: armed, or the key could not be saved

    @property
    def rx_dropped(self) -> int:
        """Datagrams or messages dropped as malformed or unknown."""
        return self.rx_bad + self.rx_truncated + self.rx_unknown

    @property
    def rx_signing_dropped(self) -> int:
        """Frames dropped by the signing checks."""
        return (
            self.rx_unsigned + self.rx_bad_signature + self.rx_replayed + self.rx_stale
            + self.rx_signing_streams_full
        )  # fmt: skip


@dataclass
class Target:
    """A client's position target, ENU, converted and checked; None fields were masked out."""

    pos: tuple[float, float, float] | None
    vel: tuple[float, float, float] | None
    acc: tuple[float, float, float] | None
    yaw: float | None  # ENU, rad
    yaw_rate: float | None  # ENU, rad/s
    t_s: float


class LinkContext:
    """What the autopilot needs from the link a message came on (sitl.endpoint provides it)."""

    def set_message_interval(self, msg_id: int, interval_s: float | None) -> bool:
        """Set a stream's interval (None = its default, inf = off); False if not streamable."""
        raise NotImplementedError

    def message_interval(self, msg_id: int) -> float | None:
        """Current interval of a stream, s (inf = off), None if not streamable."""
        raise NotImplementedError

    def request_data_stream(self, stream_id: int, rate_hz: float, start: bool) -> None:
        """Legacy REQUEST_DATA_STREAM (MAVProxy sends it to ArduPilot)."""
        raise NotImplementedError


def airframe_param_specs(model: VehicleModel) -> list[tuple[ParamSpec, str, float]]:
    """(spec, field, wire-unit scale) for the airframe's constants, limits and tracking gains.

    The field is a QuadrotorParams or TrackingGains name; wire value = SI value x scale.
    """
    p = model.params
    deg = math.degrees
    rows = [
        ("SIM_MASS", "mass_kg", 1.0, 0.05, 50.0, "vehicle mass, kg"),
        ("SIM_TWR", "thrust_to_weight", 1.0, 1.1, 10.0, "max thrust / weight"),
        (
            "SIM_ANG_ACC_MAX",
            "max_ang_acc_rad_s2",
            1.0,
            1.0,
            1000.0,
            "roll/pitch angular accel limit, rad/s^2",
        ),
        ("SIM_YAW_ACC_MAX", "max_yaw_acc_rad_s2", 1.0, 0.5, 1000.0, "yaw angular accel limit, rad/s^2"),
        ("SIM_TILT_MAX", "max_tilt_rad", deg(1.0), 5.0, 80.0, "tilt limit, deg"),
        ("SIM_RATE_MAX", "max_rate_rad_s", deg(1.0), 10.0, 2000.0, "roll/pitch rate limit, deg/s"),
        ("SIM_YAWRATE_MAX", "max_yaw_rate_rad_s", deg(1.0), 5.0, 1000.0, "yaw rate limit, deg/s"),
        ("SIM_SPEED_XY", "max_speed_xy_m_s", 1.0, 0.5, 50.0, "horizontal speed limit, m/s"),
        ("SIM_CLIMB_MAX", "max_climb_m_s", 1.0, 0.2, 20.0, "climb speed limit, m/s"),
        ("SIM_DESCENT_MAX", "max_descent_m_s", 1.0, 0.2, 20.0, "descent speed limit, m/s"),
        ("SIM_ACC_XY", "max_accel_xy_m_s2", 1.0, 0.5, 50.0, "horizontal acceleration limit, m/s^2"),
        ("SIM_ACC_UP", "max_accel_up_m_s2", 1.0, 0.5, 50.0, "upward acceleration limit, m/s^2"),
        ("SIM_ACC_DOWN", "max_accel_down_m_s2", 1.0, 0.5, 9.8, "downward acceleration limit, m/s^2"),
    ]
    for name, attr in GAIN_PARAMS.items():
        rows.append((name, attr, 1.0, 0.01, 0.999, f"tracking controller {attr} (SPEC §5), per sample"))
    out = []
    for name, attr, scale, lo, hi, doc in rows:
        src = model.gains if name in GAIN_PARAMS else p
        v = getattr(src, attr) * scale
        if not math.isfinite(v):
            continue
        out.append((ParamSpec(name, min(max(v, lo), hi), lo, hi, doc=doc), attr, scale))
    return out


class Autopilot:
    """One emulated vehicle: flight logic on simulated time plus the MAVLink message handlers."""

    def __init__(
        self,
        sysid: int,
        flavour: Flavour,
        home: Geodetic,
        ready_delay_s: float = 2.0,
        model: VehicleModel | None = None,
        boot_unix_s: float = 0.0,
        readiness: ReadinessProfile | None = None,
        signing: Signing | None = None,
    ) -> None:
        """``readiness``: the stage times (default: the flavour's fast profile scaled to
        ``ready_delay_s``, the simulated seconds until arming in GUIDED/OFFBOARD is allowed).
        ``signing``: the MAVLink 2 signing state (default: no key, kept in memory only)."""
        if not 1 <= sysid <= 255:
            raise ValueError(f"system id {sysid} not in 1..255")
        if not (math.isfinite(ready_delay_s) and ready_delay_s >= 0.0):
            raise ValueError(f"ready delay {ready_delay_s!r} s must be >= 0")
        self.sysid = sysid
        self.compid = 1
        self.flavour = flavour
        self.home = home
        self.plane = TangentPlane(home)
        self._geodetic_of: tuple[float, float, float] | None = None  # position of the kept geodetic
        self._geodetic = (home.lat_deg, home.lon_deg, home.alt_m)
        if readiness is None:
            readiness = px4_profile(ready_delay_s) if flavour.name == "px4" else fast_profile(ready_delay_s)
        self.readiness = readiness
        self.ready_delay_s = readiness.position_s
        self.boot_unix_s = boot_unix_s
        self.model = model if model is not None else VehicleModel()
        self.dt_s = CONTROL_PERIOD_S
        self.t_s = 0.0
        self._steps = 0
        self.counters = Counters()
        # Messages for every link (STATUSTEXT; a message id: that message as it is then),
        # drained by the endpoint.
        self.outbox: list = []
        self._statustext_id = 0  # the id of the last chunked STATUSTEXT
        self._codec = mavlink.MAVLink(None, sysid, 1)  # only for its *_encode helpers

        self._airframe_params = airframe_param_specs(self.model)
        specs = flavour.param_specs(sysid) + [s for s, _, _ in self._airframe_params]
        self.params = ParamTable(specs, bytewise=flavour.bytewise_params)
        self.params.on_change = self._on_param_change

        self.mode = flavour.initial_mode
        self.armed = False
        self.nav = NAV_GROUND
        self._braking = False
        self._hold_pos = (0.0, 0.0, 0.0)
        self._takeoff_alt = 0.0
        self._landed_after_flight = False
        self._land_pause_until = -math.inf  # a failsafe LAND hovers until then (ArduCopter)
        self._land_start_t = 0.0
        self._ground_since = 0.0
        self._airborne = False
        self.target: Target | None = None
        self._last_setpoint_t = -math.inf  # any SET_POSITION_TARGET_* (PX4 offboard signal)
        self._speed_override: float | None = None
        self._stages = readiness.stages()  # (name, start s), announced in order
        self._next_stage = 0
        self._last_prearm_display = 0.0
        self._quiet_until = -math.inf  # _announce has nothing to do before this simulated time
        self.shaper = ReferenceShaper(self._limits())
        y0 = self.model.yaw_enu_rad
        self.shaper.reset(self.model.position_enu, (0.0, 0.0, 0.0), y0)
        self._yaw_target: float | None = y0
        self.setpoint: Setpoint | None = None
        # PX4 flavour, --px4-response sih: SIH's velocity response for velocity setpoints.
        self._sih = SihVelocityResponse() if getattr(flavour, "response", "paper") == "sih" else None
        self.failsafes = make_failsafes(flavour)
        self.signing = signing if signing is not None else Signing()

    # ------------------------------------------------------------------ state read-outs
    @property
    def booted(self) -> bool:
        """Past the boot phase: telemetry streams (ArduPilot sends only HEARTBEAT before)."""
        return self.t_s >= self.readiness.boot_s

    @property
    def ekf_started(self) -> bool:
        return self.t_s >= self.readiness.ekf_init_s

    @property
    def ekf_aligned(self) -> bool:
        return self.t_s >= self.readiness.ekf_align_s

    @property
    def gps_detected(self) -> bool:
        return self.t_s >= self.readiness.gps_detect_s

    @property
    def gps_fixed(self) -> bool:
        """GPS 3D fix: GPS_RAW_INT fix type >= 3 and a geodetic position."""
        return self.t_s >= self.readiness.gps_fix_s

    @property
    def origin_set(self) -> bool:
        """EKF origin and home set: HOME_POSITION, GPS_GLOBAL_ORIGIN (PX4: position valid)."""
        return self.t_s >= self.readiness.origin_s

    @property
    def ready(self) -> bool:
        """Position estimate good (ArduCopter: "EKF3 IMU0 is using GPS"); arming in GUIDED."""
        return self.t_s >= self.readiness.position_s

    def prearm_failures(self) -> list[str]:
        """The pre-arm checks failing now in the current mode ([] = arming allowed).

        ArduCopter: sitl.readiness.prearm_failures (a mode without GPS, e.g. STABILIZE, passes
        before the position estimate is good). PX4: the flavour's one reason until ready."""
        link = self.failsafes.prearm_failures(self.params)  # ArduCopter checks these first
        if self.flavour.name != "ardupilot":
            return px4_prearm_failures(self.readiness, self.t_s) + link
        info = self.mode_info
        return link + prearm_failures(self.readiness, self.t_s, info is not None and info.requires_gps)

    @property
    def prearm_ok(self) -> bool:
        """SYS_STATUS PREARM_CHECK healthy: the pre-arm checks pass in the current mode."""
        return not self.prearm_failures()

    @property
    def mode_info(self):
        return self.flavour.mode_info(self.mode)

    @property
    def behaviour(self) -> str:
        info = self.mode_info
        return info.behaviour if info is not None else HOLD

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE for EXTENDED_SYS_STATE."""
        if not self.armed:
            return MAV_LANDED_STATE_ON_GROUND if self.model.landed else MAV_LANDED_STATE_IN_AIR
        if self.nav == NAV_TAKEOFF:
            return MAV_LANDED_STATE_TAKEOFF
        if self.nav == NAV_GROUND or (self.model.landed and not self._airborne):
            return MAV_LANDED_STATE_ON_GROUND
        if self.nav == NAV_LAND:
            return MAV_LANDED_STATE_LANDING
        return MAV_LANDED_STATE_IN_AIR

    @property
    def failsafe_active(self) -> bool:
        """A link-loss failsafe is in force (HEARTBEAT system_status MAV_STATE_CRITICAL)."""
        return self.failsafes.active(self)

    @property
    def time_boot_ms(self) -> int:
        return int(self.t_s * 1000.0) & 0xFFFFFFFF

    @property
    def time_usec(self) -> int:
        return int(self.t_s * 1e6)

    def geodetic(self) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of the vehicle now (kept for the position it is of:
        GLOBAL_POSITION_INT and GPS_RAW_INT of one period convert once)."""
        pos = self.model.position_enu
        if pos != self._geodetic_of:
            self._geodetic_of = pos
            self._geodetic = self.plane.to_geodetic(pos)
        return self._geodetic

    # ------------------------------------------------------------------ parameters
    def _limits(self):
        p = self.model.params
        lim = self.flavour.shaper_limits(self.params, p.max_speed_xy_m_s, p.max_accel_xy_m_s2)
        lim.speed_up_m_s = min(lim.speed_up_m_s, p.max_climb_m_s)
        lim.speed_down_m_s = min(lim.speed_down_m_s, p.max_descent_m_s)
        lim.accel_z_m_s2 = min(lim.accel_z_m_s2, p.max_accel_up_m_s2, p.max_accel_down_m_s2)
        lim.yaw_rate_rad_s = min(lim.yaw_rate_rad_s, p.max_yaw_rate_rad_s)
        if self._speed_override is not None:
            lim.speed_xy_m_s = min(lim.speed_xy_m_s, self._speed_override)
        return lim

    def _on_param_change(self, name: str, value: float) -> None:
        """Apply a changed parameter; ValueError (an inconsistent airframe) keeps the old value."""
        for spec, attr, scale in self._airframe_params:
            if spec.name == name:
                self.model.set_param(attr, value / scale)
        old = self.params.values[name]
        self.params.values[name] = value
        try:
            self.shaper.limits = self._limits()
        finally:
            self.params.values[name] = old

    # ------------------------------------------------------------------ messages out
    def statustext(self, text: str, severity: int = MAV_SEVERITY_INFO) -> None:
        """Queue a STATUSTEXT for every link. A text longer than the field's 50 characters goes
        in 50-character chunks sharing a non-zero ``id`` (``chunk_seq`` 0, 1, ...), as both
        autopilots send long texts (GCS::send_textv, PX4's STATUSTEXT stream)."""
        raw = text.encode("ascii", "replace")[:200]
        if len(raw) <= 50:
            self.outbox.append(self._codec.statustext_encode(severity, raw))
            return
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        for seq, i in enumerate(range(0, len(raw), 50)):
            self.outbox.append(
                self._codec.statustext_encode(severity, raw[i : i + 50], self._statustext_id, seq)
            )

    def _ack(self, msg, command: int, result: int):
        return self._codec.command_ack_encode(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    # ------------------------------------------------------------------ flight logic
    def step(self) -> None:
        """Advance the vehicle by one control period (To, simulated).

        The tracking controller and the physics run every period; the navigation layer
        (modes, timers, reference shaping) every ``NAV_DIVIDER`` periods, as an autopilot's
        position controller runs slower than its attitude loops. Between navigation ticks the
        tracking controller extrapolates the reference with its velocity and acceleration,
        which is exact for the shaper's piecewise-constant acceleration.
        """
        fresh = self.pre_step()
        self.model.step(self.setpoint, self.dt_s, fresh)
        self.post_step()

    def pre_step(self) -> bool:
        """The navigation layer, on its ticks: ``setpoint`` for this period; True if it is new.

        ``step`` is ``pre_step``, the airframe's step, ``post_step``; sitl.simclock runs the three
        phases for all vehicles in turn, so that their airframes step at once (sitl.fleet)."""
        if self._steps % NAV_DIVIDER == 0:
            self.failsafes.update(self)  # armed or not: ArduCopter latches its GCS failsafe anyway
            self.setpoint = self._flight_logic(self.dt_s * NAV_DIVIDER) if self.armed else None
            return True
        return False

    def post_step(self) -> None:
        """After the airframe's step: the clock, the readiness stages, touchdowns."""
        self._steps += 1
        self.t_s = t_s = self._steps * self.dt_s  # no accumulated round-off in the stream schedule
        if t_s >= self._quiet_until:  # _announce's own early return, without the call
            self._announce()  # readiness stages begin on time (their texts precede that period's telemetry)
        if not self.model.quad._landed:  # model.landed, without its two property calls
            self._airborne = True
        elif self._airborne:
            self._airborne = False
            self._touched_down()

    def _announce(self) -> None:
        """Readiness stages reached since the last call: their STATUSTEXTs (and effects)."""
        t_s = self.t_s
        if t_s < self._quiet_until:
            return  # before the next stage and the next pre-arm display (see the end)
        ardupilot = self.flavour.name == "ardupilot"
        while self._next_stage < len(self._stages) and t_s >= self._stages[self._next_stage][1]:
            stage = self._stages[self._next_stage][0]
            self._next_stage += 1
            if ardupilot:
                if stage == "boot" and self.readiness.boot_s > 0.0 and not self.armed:
                    # ArduCopter ends its start-up in the initial mode, whatever a client set.
                    self._set_mode(self.flavour.initial_mode)
                for text in stage_texts(stage, self.home.alt_m):
                    self.statustext(text)
                if stage == "boot" and self.readiness.boot_s > 0.0:
                    self.outbox.append(_MSG_HEARTBEAT)  # at once: now MAV_STATE_STANDBY
                if stage == "origin":  # ArduPilot sends both at once when home is set
                    self.outbox += [_MSG_HOME_POSITION, _MSG_GPS_GLOBAL_ORIGIN]
            elif stage == "boot" and self.readiness.boot_s > 0.0:
                self.outbox.append(_MSG_HEARTBEAT)  # PX4's first message
                for reason in self.prearm_failures():  # PX4 reports its failing checks at start-up
                    self.statustext(reason, MAV_SEVERITY_CRITICAL)
            elif stage == "gps_fix":
                self.statustext("GPS 1: detected as u-blox at 230400 baud")
            elif stage == "position":
                self.statustext("Ready for takeoff!")
        # ArduCopter repeats its failing pre-arm checks every 30 s (AP_Arming::update).
        if ardupilot:
            every = self.readiness.prearm_display_s
            if t_s - self._last_prearm_display > every:
                self._last_prearm_display = t_s
                if not self.armed and self.params.values.get("ARMING_CHECK", 1.0) != 0.0:
                    for reason in self.prearm_failures():
                        self.statustext(f"PreArm: {reason}", MAV_SEVERITY_CRITICAL)
        # Nothing above can happen before the next stage's time, nor (ArduCopter) before the next
        # pre-arm display is due: the latter less a margin far beyond the subtraction's rounding.
        quiet = self._stages[self._next_stage][1] if self._next_stage < len(self._stages) else math.inf
        if ardupilot:
            if every > 0.0:
                d = self._last_prearm_display + every
                d -= 1e-6 * max(1.0, abs(d))
                quiet = d if d < quiet else quiet
            elif not self.armed:
                return  # due every period (no readiness delays) and shown while disarmed
            # else due every period but armed: nothing shows until _disarm ends the quiet (the
            # display's time then lags, which "t_s - it > 0" alone reads: true all the same)
        self._quiet_until = quiet

    def _touched_down(self) -> None:
        """The airframe reached the ground from the air (or a take-off never lifted)."""
        if self.armed and self.nav != NAV_TAKEOFF:
            self._go_ground(after_flight=True)

    def _go_ground(self, after_flight: bool) -> None:
        self.nav = NAV_GROUND
        self._landed_after_flight = after_flight
        self._ground_since = self.t_s
        self.target = None

    def _flight_logic(self, dt: float) -> Setpoint | None:
        m = self.model
        # Auto-disarm: idling on the ground too long (not taken off, or landed).
        if self.nav == NAV_GROUND:
            delay = self.flavour.disarm_delay_s(
                self.params, self._landed_after_flight, self.behaviour == LAND
            )
            if self.t_s - self._ground_since >= delay:
                self._disarm("auto")
                return None
        if self.nav == NAV_GROUND:
            if self.behaviour == OFFBOARD and self._offboard_wants_up():
                self._start_flying(NAV_TARGET)
            else:
                self.shaper.reset(m.position_enu, (0.0, 0.0, 0.0), m.yaw_enu_rad)
                self._yaw_target = m.yaw_enu_rad
                return None
        sh = self.shaper
        zero2, zero = (0.0, 0.0), 0.0
        if self.nav == NAV_TAKEOFF:
            hp = self._hold_pos
            up = self.flavour.takeoff_speed_m_s(self.params)
            sh.step(dt, (hp[0], hp[1]), zero2, zero2, self._takeoff_alt, zero, zero, speed_up_m_s=up)
            if abs(self._takeoff_alt - sh.p[2]) < 0.05:
                self._takeoff_done()  # the hold takes the last centimetres
        elif self.nav == NAV_HOLD:
            if self._braking:
                sh.step(dt, None, zero2, zero2, None, zero, zero)
                if sh.speed() < 0.05 and math.hypot(sh.a[0], sh.a[1]) < 0.2:
                    self._braking = False
                    self._hold_pos = (sh.p[0], sh.p[1], sh.p[2])
            else:
                hp = self._hold_pos
                sh.step(dt, (hp[0], hp[1]), zero2, zero2, hp[2], zero, zero)
        elif self.nav == NAV_TARGET:
            return self._follow_target(dt)
        elif self.nav == NAV_LAND:
            hp = self._hold_pos
            if self._braking:
                sh.step(dt, None, zero2, zero2, None, zero, zero)
                if sh.speed() < 0.05:
                    self._braking = False
                    self._hold_pos = (sh.p[0], sh.p[1], sh.p[2])
            elif self.t_s < self._land_pause_until:
                sh.step(dt, (hp[0], hp[1]), zero2, zero2, hp[2], zero, zero)  # ModeLand's land_pause
            else:
                vz = -self.flavour.land_speed_m_s(self.params)
                # Faster while high, as both autopilots do; never wind the reference below ground.
                if m.position_enu[2] > 10.0:
                    vz = -sh.limits.speed_down_m_s
                if sh.p[2] < -0.3:
                    vz = 0.0
                sh.step(dt, (hp[0], hp[1]), zero2, zero2, None, vz, zero)
        elif self.nav == NAV_RTL_CLIMB:
            alt = self._takeoff_alt
            sh.step(dt, (self._hold_pos[0], self._hold_pos[1]), zero2, zero2, alt, zero, zero)
            if abs(sh.p[2] - alt) < 0.1 and sh.speed() < 0.2:
                self.nav = NAV_RTL_RETURN
        elif self.nav == NAV_RTL_RETURN:
            alt = self._takeoff_alt
            sh.step(dt, (0.0, 0.0), zero2, zero2, alt, zero, zero)
            if math.hypot(sh.p[0], sh.p[1]) < 0.05 and sh.speed() < 0.05:
                self._hold_pos = (0.0, 0.0, alt)
                self.nav = NAV_LAND
                self._braking = False
        sh.step_yaw(dt, self._yaw_target, 0.0)
        return Setpoint.of(
            (sh.p[0], sh.p[1], sh.p[2]),
            (sh.v[0], sh.v[1], sh.v[2]),
            (sh.a[0], sh.a[1], sh.a[2]),
            sh.yaw,
            sh.yaw_rate,
        )

    def _follow_target(self, dt: float) -> Setpoint:
        sh = self.shaper
        tg = self.target
        if tg is None:  # no target yet: hold where we are
            self._start_hold()
            return self._flight_logic(dt)
        vel = tg.vel if tg.vel is not None else (0.0, 0.0, 0.0)
        acc = tg.acc if tg.acc is not None else (0.0, 0.0, 0.0)
        timeout = self.flavour.guided_timeout_s(self.params)
        if timeout is not None and (tg.vel is not None or tg.acc is not None) and self.t_s - tg.t_s > timeout:
            # ArduCopter (ModeGuided, GUID_TIMEOUT): the velocity and acceleration targets are
            # zeroed and the position controller brings the vehicle to a stop; a velocity-only
            # target becomes a stop (brake, then hold), a position target stays.
            if tg.pos is None:
                self.statustext("Guided: velocity target timed out, stopping", MAV_SEVERITY_NOTICE)
                self._start_hold()
                return self._flight_logic(dt)
            self.target = Target(tg.pos, None, None, tg.yaw, tg.yaw_rate, tg.t_s)
            vel, acc = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        if tg.pos is not None:
            sh.step(dt, (tg.pos[0], tg.pos[1]), (vel[0], vel[1]), (acc[0], acc[1]), tg.pos[2], vel[2], acc[2])
        else:
            sh.step(dt, None, (vel[0], vel[1]), (acc[0], acc[1]), None, vel[2], acc[2])
        if tg.yaw is not None:
            self._yaw_target = tg.yaw
            sh.step_yaw(dt, tg.yaw, 0.0)
        elif tg.yaw_rate is not None:
            self._yaw_target = None
            sh.step_yaw(dt, None, tg.yaw_rate)
        else:
            if self._yaw_target is None:
                self._yaw_target = sh.yaw
            sh.step_yaw(dt, self._yaw_target, 0.0)
        ref_v = (sh.v[0], sh.v[1], sh.v[2])
        ref_a = (sh.a[0], sh.a[1], sh.a[2])
        if tg.pos is None:
            if self._sih is not None:
                # PX4 SIH: the unshaped setpoint through PX4's velocity loop against SIH's drag
                # (sitl.px4_response); the tracking controller follows the result.
                ve, vn, _ = self.model.velocity_enu
                (vx, vy), (ax, ay) = self._sih.step(
                    self.t_s, dt, (vel[0], vel[1]), (acc[0], acc[1]), (ve, vn), self.params
                )
                ref_v, ref_a = (vx, vy, ref_v[2]), (ax, ay, ref_a[2])
            # Velocity-only: no position reference, so nothing to wind up (issue 3, part 2).
            return Setpoint.of(None, ref_v, ref_a, sh.yaw, sh.yaw_rate)
        return Setpoint.of((sh.p[0], sh.p[1], sh.p[2]), ref_v, ref_a, sh.yaw, sh.yaw_rate)

    def _offboard_wants_up(self) -> bool:
        tg = self.target
        if tg is None or self.t_s - self._last_setpoint_t > (
            self.flavour.offboard_loss_s(self.params) or 1.0
        ):
            return False
        if tg.vel is not None and tg.vel[2] > 0.1:
            return True
        return tg.pos is not None and tg.pos[2] > self.model.position_enu[2] + 0.1

    # ------------------------------------------------------------------ failsafe host (sitl.failsafes)
    def on_ground(self) -> bool:
        """Armed and on the ground (ArduCopter's land_complete)."""
        return self.armed and self.landed_state == MAV_LANDED_STATE_ON_GROUND

    def is_landing(self) -> bool:
        """In a landing descent: LAND, or RTL's final stage (ArduCopter's Mode::is_landing)."""
        return self.behaviour == LAND or (self.behaviour == RTL and self.nav == NAV_LAND)

    def offboard_signal_age_s(self) -> float | None:
        """Seconds since the last SET_POSITION_TARGET_* while in OFFBOARD, else None."""
        return self.t_s - self._last_setpoint_t if self.behaviour == OFFBOARD else None

    def failsafe_mode(self, mode: int) -> None:
        """Enter ``mode`` for a failsafe; already in it, nothing restarts (Copter::set_mode)."""
        if mode != self.mode:
            self._set_mode(mode)

    def failsafe_land_with_pause(self, pause_s: float) -> None:
        """Copter::set_mode_land_with_pause: LAND, the descent starting ``pause_s`` after LAND
        began (already landing: counted from then, so a long landing does not stop again)."""
        self.failsafe_mode(self.flavour.land_mode)
        self._land_pause_until = self._land_start_t + pause_s

    def failsafe_disarm(self) -> None:
        """Motors off now (a failsafe's Disarm / Terminate, or ArduCopter's on-ground disarm)."""
        if self.armed:
            self._disarm("failsafe")

    def _start_flying(self, nav: str) -> None:
        m = self.model
        self.shaper.reset(m.position_enu, m.velocity_enu, m.yaw_enu_rad)
        self._yaw_target = m.yaw_enu_rad
        self.nav = nav

    def _start_hold(self) -> None:
        """Brake to a stop, then hold (BRAKE/LOITER/hold behaviour, also after a timeout)."""
        if self.nav == NAV_GROUND:
            return
        self.nav = NAV_HOLD
        self._braking = True
        self.target = None
        # The position reference restarts at the vehicle so a velocity-only phase (which had
        # no position reference) leaves no step behind; velocity and acceleration stay C1.
        self.shaper.reset_position(self.model.position_enu)
        if self._yaw_target is None:
            self._yaw_target = self.shaper.yaw

    def _takeoff_done(self) -> None:
        self._hold_pos = (self._hold_pos[0], self._hold_pos[1], self._takeoff_alt)
        self.nav = NAV_HOLD
        self._braking = False
        if self.flavour.after_takeoff_mode is not None and self.behaviour == TAKEOFF:
            self.mode = self.flavour.after_takeoff_mode

    # ------------------------------------------------------------------ mode / arm changes
    def _set_mode(self, custom_mode: int) -> None:
        """Enter a mode (already validated) and start its behaviour from the current state."""
        old = self.mode
        self.mode = custom_mode
        beh = self.behaviour
        airborne = self.nav != NAV_GROUND
        self._land_pause_until = -math.inf  # ModeLand::init clears land_pause
        self._land_start_t = self.t_s
        if beh == HOLD:
            if airborne:
                self._start_hold()
        elif beh == GUIDED:
            if airborne and not (old == custom_mode and self.nav == NAV_TARGET):
                self._start_hold()
        elif beh == OFFBOARD:
            if airborne:
                self.shaper.reset_position(self.model.position_enu)
                self.nav = NAV_TARGET
        elif beh == TAKEOFF:
            if airborne:
                self._start_hold()
            elif self.armed:
                alt = self.flavour.takeoff_alt_rel_m(math.nan, self.home.alt_m, self.params)
                self._begin_takeoff(alt if alt is not None else 2.5)
        elif beh == LAND:
            if airborne:
                self._start_hold()
                self.nav = NAV_LAND
        elif beh == RTL and airborne:
            sh = self.shaper
            self.nav = NAV_RTL_CLIMB
            self.target = None
            self._hold_pos = (sh.p[0], sh.p[1], sh.p[2])
            self._takeoff_alt = max(sh.p[2], self.flavour.rtl_alt_m(self.params))

    def _begin_takeoff(self, alt_rel_m: float) -> None:
        m = self.model
        self._start_flying(NAV_TAKEOFF)
        self._hold_pos = m.position_enu
        self._takeoff_alt = alt_rel_m
        self.target = None

    def _arm(self) -> None:
        self.armed = True
        self._go_ground(after_flight=False)
        self.statustext("Arming motors" if self.flavour.name == "ardupilot" else "Armed by external command")

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._quiet_until = -math.inf  # _announce: disarmed, the pre-arm display may be due again
        self.nav = NAV_GROUND
        self.target = None
        self.setpoint = None
        if self.flavour.name == "ardupilot":
            self.statustext("Disarming motors")
        elif why == "auto":
            landed = self._landed_after_flight
            self.statustext("Disarmed by landing" if landed else "Disarmed by auto preflight disarming")
        elif why == "failsafe":
            self.statustext("Disarmed by failsafe")
        else:
            self.statustext("Disarmed by external command")

    # ------------------------------------------------------------------ message dispatch
    def handle(self, msg, link: LinkContext) -> list:
        """Act on one decoded message from a client; return the replies for its sender."""
        name = msg.get_type()
        handler = _HANDLERS.get(name)
        if handler is None:
            self.counters.rx_unhandled += 1
            return []
        return handler(self, msg, link)

    def _for_me(self, msg, component_field: bool = True) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0) if component_field else 0
        if ts not in (0, self.sysid) or tc not in (0, self.compid):
            self.counters.rx_not_for_us += 1
            return False
        return True

    def _on_heartbeat(self, msg, link) -> list:
        # The link-loss failsafes' liveness signal (which sender counts is the flavour's rule).
        self.failsafes.heartbeat(self.t_s, msg.get_srcSystem(), msg.type, self.params)
        return []

    def _on_command_long(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        return self._command(msg, link, msg.command, p, None)

    def _on_command_int(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        return self._command(msg, link, msg.command, p, msg.frame)

    def _command(self, msg, link, cmd: int, p: list[float], frame: int | None) -> list:
        self.counters.commands += 1
        replies: list = []
        handler = _COMMANDS.get(cmd)
        result = MAV_RESULT_UNSUPPORTED if handler is None else handler(self, p, frame, replies, link)
        return [self._ack(msg, cmd, result), *replies]

    # --- individual commands: return MAV_RESULT, may append messages to send after the ack
    def _cmd_arm_disarm(self, p, frame, out, link) -> int:
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            if self.armed:
                return MAV_RESULT_ACCEPTED
            if not force:
                failures = self.prearm_failures() if self.params.values.get("ARMING_CHECK", 1.0) else []
                if failures:
                    # ArduCopter: every failing check as "Arm: ..."; PX4: its one reason.
                    for reason in failures:
                        text = f"Arm: {reason}" if self.flavour.name == "ardupilot" else reason
                        self.statustext(text, MAV_SEVERITY_CRITICAL)
                    return self.flavour.refused
                info = self.mode_info
                if info is None or not info.armable:
                    self.statustext(self.flavour.text_mode_not_armable, MAV_SEVERITY_CRITICAL)
                    return self.flavour.refused
                if not self.model.landed:
                    self.statustext(self.flavour.text_mode_not_armable, MAV_SEVERITY_CRITICAL)
                    return self.flavour.refused
            self._arm()
            return MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if not self.armed:
                return MAV_RESULT_ACCEPTED
            if not force and self.nav != NAV_GROUND and not self.model.landed:
                self.statustext(self.flavour.text_disarm_in_air, MAV_SEVERITY_CRITICAL)
                return self.flavour.refused
            self._disarm("command")
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_DENIED

    def _cmd_run_prearm_checks(self, p, frame, out, link) -> int:
        """MAV_CMD_RUN_PREARM_CHECKS: say each failing check (ArduCopter "PreArm: ...", as its
        ``pre_arm_checks(true)``; PX4 "Preflight Fail: ..."); refused while armed."""
        if self.armed:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if self.params.values.get("ARMING_CHECK", 1.0):
            for reason in self.prearm_failures():
                text = f"PreArm: {reason}" if self.flavour.name == "ardupilot" else reason
                self.statustext(text, MAV_SEVERITY_CRITICAL)
        return MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, p, frame, out, link) -> int:
        alt_field = p[6]
        if frame in (_FRAME_GLOBAL_RELATIVE_ALT, _FRAME_GLOBAL_RELATIVE_ALT_INT) and math.isfinite(alt_field):
            alt_field = alt_field + (self.home.alt_m if self.flavour.name == "px4" else 0.0)
        alt = self.flavour.takeoff_alt_rel_m(alt_field, self.home.alt_m, self.params)
        if alt is None:
            self.statustext(f"Takeoff: bad altitude {p[6]!r}", MAV_SEVERITY_WARNING)
            return MAV_RESULT_DENIED
        if not self.armed:
            self.statustext(self.flavour.text_takeoff_disarmed, MAV_SEVERITY_WARNING)
            return self.flavour.refused
        if self.nav != NAV_GROUND:
            self.statustext("Takeoff: already flying", MAV_SEVERITY_WARNING)
            return self.flavour.refused
        if self.flavour.takeoff_mode is not None:
            self.mode = self.flavour.takeoff_mode
        else:
            info = self.mode_info
            if info is None or not info.can_takeoff:
                self.statustext(
                    f"Takeoff: not possible in {self.flavour.mode_name(self.mode)}", MAV_SEVERITY_WARNING
                )
                return self.flavour.refused
        self.failsafes.user_mode_change()
        self._begin_takeoff(alt)
        return MAV_RESULT_ACCEPTED

    def _cmd_land(self, p, frame, out, link) -> int:
        self.failsafes.user_mode_change()
        if self.mode == self.flavour.land_mode and self.nav in (NAV_LAND, NAV_GROUND):
            return MAV_RESULT_ACCEPTED  # a resend: already landing
        self._set_mode(self.flavour.land_mode)
        return MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, p, frame, out, link) -> int:
        self.failsafes.user_mode_change()
        self._set_mode(self.flavour.rtl_mode)
        return MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p, frame, out, link) -> int:
        # param1 carries MAV_MODE_FLAG bits; clients set the armed bit too (129): ignore it.
        if not math.isfinite(p[0]) or not (int(p[0]) & 1):
            return MAV_RESULT_DENIED
        mode = self.flavour.custom_mode_from_command(p[1], p[2])
        if mode is None:
            return MAV_RESULT_DENIED
        return self._request_mode(mode)

    def _request_mode(self, mode: int) -> int:
        info = self.flavour.mode_info(mode)
        if info is None:
            self.statustext(
                f"Mode change failed: {self.flavour.mode_name(mode)} not available", MAV_SEVERITY_WARNING
            )
            return MAV_RESULT_FAILED if self.flavour.name == "ardupilot" else MAV_RESULT_DENIED
        canonical = next(k for k, v in self.flavour.modes.items() if v is info)
        if info.behaviour == OFFBOARD:
            loss = self.flavour.offboard_loss_s(self.params) or 1.0
            if self.t_s - self._last_setpoint_t > min(loss, 1.0):
                self.statustext("Switching to Offboard is currently not available", MAV_SEVERITY_WARNING)
                return self.flavour.refused
        self.failsafes.user_mode_change()  # PX4: a new user intention ends a failsafe's mode
        if canonical != self.mode:
            self._set_mode(canonical)
        return MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, p, frame, out, link) -> int:
        mid, interval_us = p[0], p[1]
        if not (math.isfinite(mid) and math.isfinite(interval_us)) or mid != int(mid) or not 0 <= mid < 2**24:
            return MAV_RESULT_DENIED
        if interval_us == -1:
            interval = math.inf
        elif interval_us == 0:
            interval = None
        elif interval_us > 0:
            interval = interval_us * 1e-6
        else:
            return MAV_RESULT_DENIED
        return (
            MAV_RESULT_ACCEPTED if link.set_message_interval(int(mid), interval) else MAV_RESULT_UNSUPPORTED
        )

    def _cmd_get_message_interval(self, p, frame, out, link) -> int:
        mid = p[0]
        if not math.isfinite(mid) or mid != int(mid) or not 0 <= mid < 2**24:
            return MAV_RESULT_DENIED
        iv = link.message_interval(int(mid))
        us = 0 if iv is None else (-1 if math.isinf(iv) else round(iv * 1e6))
        out.append(self._codec.message_interval_encode(int(mid), us))
        return MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p, frame, out, link) -> int:
        mid = p[0]
        if not math.isfinite(mid) or mid != int(mid) or not 0 <= mid < 2**24:
            return MAV_RESULT_DENIED
        m = build_message(int(mid), self, requested=True)
        if m is None:
            return MAV_RESULT_UNSUPPORTED
        out.append(m)
        return MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, p, frame, out, link) -> int:
        out.append(build_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, self, requested=True))
        return MAV_RESULT_ACCEPTED

    def _cmd_get_home(self, p, frame, out, link) -> int:
        m = build_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION, self, requested=True)
        if m is None:
            return self.flavour.refused
        out.append(m)
        return MAV_RESULT_ACCEPTED

    def _cmd_change_speed(self, p, frame, out, link) -> int:
        speed = p[1]
        if not math.isfinite(speed) or speed > MAX_TARGET_SPEED_M_S:
            return MAV_RESULT_DENIED
        self._speed_override = speed if speed > 0 else None
        self.shaper.limits = self._limits()
        return MAV_RESULT_ACCEPTED

    def _cmd_reposition(self, p, frame, out, link) -> int:
        """DO_REPOSITION (MAVSDK's goto_location): fly to lat/lon (alt AMSL, NaN = keep) and hold.

        COMMAND_INT carries lat/lon as degE7 in x/y; COMMAND_LONG as degrees in param5/6.
        PX4 flies it in AUTO.LOITER, ArduCopter in GUIDED.
        """
        lat, lon, alt = p[4], p[5], p[6]
        if frame is not None:
            lat, lon = lat * 1e-7, lon * 1e-7
        if not (math.isfinite(lat) and math.isfinite(lon) and -90 < lat < 90 and -180 <= lon <= 180):
            return MAV_RESULT_DENIED
        if not self.armed or self.nav == NAV_GROUND:
            self.statustext("Reposition: not flying", MAV_SEVERITY_WARNING)
            return self.flavour.refused
        if frame in (_FRAME_GLOBAL_RELATIVE_ALT, _FRAME_GLOBAL_RELATIVE_ALT_INT) and math.isfinite(alt):
            alt += self.home.alt_m
        e, n, u = self.plane.to_enu(lat, lon, alt if math.isfinite(alt) else self.home.alt_m)
        if not math.isfinite(alt):
            u = self.shaper.p[2]
        tg = self._checked_target((e, n, u), None, None, None, None)
        if tg is None:
            return MAV_RESULT_DENIED
        self.failsafes.user_mode_change()
        if self.flavour.name == "px4":
            self._set_mode(self.flavour.hold_mode)
            self.nav, self._braking, self._hold_pos = NAV_HOLD, False, tg.pos
        else:
            if self.mode != self.flavour.guided_mode:
                self._set_mode(self.flavour.guided_mode)
            self._apply_target(tg)
        return MAV_RESULT_ACCEPTED

    def _cmd_condition_yaw(self, p, frame, out, link) -> int:
        angle, direction, relative = p[0], p[2], p[3]
        if not (math.isfinite(angle) and math.isfinite(direction) and math.isfinite(relative)):
            return MAV_RESULT_DENIED
        if self.behaviour not in (GUIDED, OFFBOARD) or self.nav == NAV_GROUND:
            return self.flavour.refused
        yaw_ned = math.radians(angle)
        if relative:
            cur = frames.yaw_enu_to_ned(self.shaper.yaw)
            yaw_ned = cur + (-yaw_ned if direction < 0 else yaw_ned)
        self._yaw_target = frames.yaw_ned_to_enu(yaw_ned)
        if self.target is not None:
            tg = self.target
            self.target = Target(tg.pos, tg.vel, tg.acc, self._yaw_target, None, tg.t_s)
        return MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ setpoints
    def _on_set_position_target_local_ned(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        tg = self._decode_local_target(msg)
        if tg is not None:
            self._apply_target(tg)
        return []

    def _reject(self) -> None:
        self.counters.setpoints_rejected += 1

    def _decode_local_target(self, msg) -> Target | None:
        frame, mask = msg.coordinate_frame, msg.type_mask
        if frame not in (_FRAME_LOCAL_NED, _FRAME_LOCAL_OFFSET_NED, _FRAME_BODY_NED, _FRAME_BODY_OFFSET_NED):
            self._reject()
            return None
        use_pos, use_vel, use_acc = not (mask & _MASK_POS), not (mask & _MASK_VEL), not (mask & _MASK_ACC)
        use_yaw, use_yaw_rate = not (mask & _MASK_YAW), not (mask & _MASK_YAW_RATE)
        vals = []
        if use_pos:
            vals += [msg.x, msg.y, msg.z]
        if use_vel:
            vals += [msg.vx, msg.vy, msg.vz]
        if use_acc:
            vals += [msg.afx, msg.afy, msg.afz]
        if use_yaw:
            vals.append(msg.yaw)
        if use_yaw_rate:
            vals.append(msg.yaw_rate)
        if not all(math.isfinite(v) for v in vals):
            self._reject()
            return None
        body = frame in (_FRAME_BODY_NED, _FRAME_BODY_OFFSET_NED)
        yaw_now_ned = frames.yaw_enu_to_ned(self.model.yaw_enu_rad)
        pos = vel = acc = None
        if use_pos:
            n, e = frames.body_xy_to_ned(msg.x, msg.y, yaw_now_ned) if body else (msg.x, msg.y)
            pos = frames.ned_to_enu((n, e, msg.z))
            if frame != _FRAME_LOCAL_NED:
                here = self.model.position_enu
                pos = (pos[0] + here[0], pos[1] + here[1], pos[2] + here[2])
        if use_vel:
            n, e = frames.body_xy_to_ned(msg.vx, msg.vy, yaw_now_ned) if body else (msg.vx, msg.vy)
            vel = frames.ned_to_enu((n, e, msg.vz))
        if use_acc:
            n, e = frames.body_xy_to_ned(msg.afx, msg.afy, yaw_now_ned) if body else (msg.afx, msg.afy)
            acc = frames.ned_to_enu((n, e, msg.afz))
        yaw = yaw_rate = None
        if use_yaw:
            yaw_ned = msg.yaw + (yaw_now_ned if frame == _FRAME_BODY_OFFSET_NED else 0.0)
            yaw = frames.yaw_ned_to_enu(yaw_ned)
        if use_yaw_rate:
            yaw_rate = frames.yaw_rate_ned_to_enu(msg.yaw_rate)
        return self._checked_target(pos, vel, acc, yaw, yaw_rate)

    def _checked_target(self, pos, vel, acc, yaw, yaw_rate) -> Target | None:
        if pos is None and vel is None and acc is None and yaw is None and yaw_rate is None:
            self._reject()
            return None
        if pos is not None:
            if math.hypot(pos[0], pos[1]) > MAX_TARGET_DISTANCE_M or abs(pos[2]) > MAX_TARGET_ALT_M:
                self._reject()
                return None
            pos = (pos[0], pos[1], max(pos[2], 0.0))  # never aim below the ground
        if vel is not None and math.sqrt(vel[0] ** 2 + vel[1] ** 2 + vel[2] ** 2) > MAX_TARGET_SPEED_M_S:
            self._reject()
            return None
        if acc is not None:
            if math.sqrt(acc[0] ** 2 + acc[1] ** 2 + acc[2] ** 2) > MAX_TARGET_ACCEL_M_S2:
                self._reject()
                return None
            if pos is None and vel is None:
                self._reject()  # acceleration-only targets are not supported here
                return None
        if yaw_rate is not None and abs(yaw_rate) > MAX_TARGET_YAW_RATE_RAD_S:
            yaw_rate = math.copysign(MAX_TARGET_YAW_RATE_RAD_S, yaw_rate)
        return Target(pos, vel, acc, yaw, yaw_rate, self.t_s)

    def _apply_target(self, tg: Target) -> None:
        """Use a checked target if the mode follows targets and the vehicle may fly it."""
        self._last_setpoint_t = self.t_s
        beh = self.behaviour
        if beh == OFFBOARD:
            pass
        elif beh != GUIDED:
            self.counters.setpoints_ignored += 1
            if self.flavour.name == "px4":
                self._store_target(tg)  # PX4 keeps the latest setpoint for entering OFFBOARD
            return
        elif self.nav == NAV_GROUND:
            # ArduCopter ignores targets on the ground (armed or not): a take-off comes first.
            self.counters.setpoints_ignored += 1
            return
        self._store_target(tg)
        self.counters.setpoints_accepted += 1
        if self.nav not in (NAV_GROUND, NAV_TARGET):
            # A target interrupts take-off, hold or braking (ArduCopter's and dronekit's rule).
            self.nav = NAV_TARGET
            self.shaper.reset_position(self.model.position_enu)

    def _store_target(self, tg: Target) -> None:
        old = self.target
        if tg.pos is None and tg.vel is None and tg.acc is None and old is not None:
            # Yaw-only target: keep the translational part.
            tg = Target(old.pos, old.vel, old.acc, tg.yaw, tg.yaw_rate, old.t_s)
        if old is not None and old.pos is None and tg.pos is not None and self.nav == NAV_TARGET:
            self.shaper.reset_position(self.model.position_enu)
        self.target = tg

    def _on_set_position_target_global_int(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        frame, mask = msg.coordinate_frame, msg.type_mask
        if frame not in (
            _FRAME_GLOBAL_INT,
            _FRAME_GLOBAL_RELATIVE_ALT_INT,
            _FRAME_GLOBAL,
            _FRAME_GLOBAL_RELATIVE_ALT,
        ):
            self._reject()
            return []
        use_pos, use_vel, use_acc = not (mask & _MASK_POS), not (mask & _MASK_VEL), not (mask & _MASK_ACC)
        vals = [msg.alt, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw, msg.yaw_rate]
        if not all(math.isfinite(v) for v in vals):
            self._reject()
            return []
        pos = vel = acc = None
        if use_pos:
            lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
            if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0):
                self._reject()
                return []
            alt = msg.alt + (
                self.home.alt_m
                if frame in (_FRAME_GLOBAL_RELATIVE_ALT_INT, _FRAME_GLOBAL_RELATIVE_ALT)
                else 0.0
            )
            pos = self.plane.to_enu(lat, lon, alt)
        if use_vel:
            vel = frames.ned_to_enu((msg.vx, msg.vy, msg.vz))
        if use_acc:
            acc = frames.ned_to_enu((msg.afx, msg.afy, msg.afz))
        yaw = None if mask & _MASK_YAW else frames.yaw_ned_to_enu(msg.yaw)
        yaw_rate = None if mask & _MASK_YAW_RATE else frames.yaw_rate_ned_to_enu(msg.yaw_rate)
        tg = self._checked_target(pos, vel, acc, yaw, yaw_rate)
        if tg is not None:
            self._apply_target(tg)
        return []

    def _on_set_mode(self, msg, link) -> list:
        # The SET_MODE message (no ack in the protocol); DO_SET_MODE is the command form.
        if msg.target_system != self.sysid:
            self.counters.rx_not_for_us += 1
            return []
        if msg.base_mode & 1:
            mode = msg.custom_mode
            if self.flavour.mode_info(mode) is not None:
                self._request_mode(mode)
        return []

    # ------------------------------------------------------------------ parameters
    def _param_value(self, name: str):
        i = self.params.index[name]
        spec = self.params.specs[i]
        return self._codec.param_value_encode(
            name.encode("ascii"), self.params.encode(name), spec.ptype, len(self.params), i
        )

    def _on_param_request_list(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        return [self._param_value(s.name) for s in self.params.specs]

    @staticmethod
    def _param_name(raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0]

    def _on_param_request_read(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        idx = msg.param_index
        if idx >= 0:
            if idx >= len(self.params):
                self.counters.params_rejected += 1
                return []
            return [self._param_value(self.params.specs[idx].name)]
        name = self._param_name(msg.param_id)
        if self.params.spec(name) is None:
            self.counters.params_rejected += 1
            return []
        return [self._param_value(name)]

    def _on_param_set(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        name = self._param_name(msg.param_id)
        if self.params.spec(name) is None:
            self.counters.params_rejected += 1
            return []
        try:
            self.params.set(name, self.params.decode(name, msg.param_value, msg.param_type))
        except ValueError:
            self.counters.params_rejected += 1
        return [self._param_value(name)]

    # ------------------------------------------------------------------ small protocols
    def _on_file_transfer_protocol(self, msg, link) -> list:
        """MAVFTP: no file system here. NAK every request so clients fall back (MAVProxy)."""
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, self.compid):
            self.counters.rx_not_for_us += 1
            return []
        req = bytes(msg.payload)
        if len(req) < 12:
            return []
        seq = req[0] | (req[1] << 8)
        session, opcode = req[2], req[3]
        if opcode in (1, 2):  # TerminateSession, ResetSessions: nothing to end, say yes
            reply_op, size, data = 128, 0, b""
        else:
            # FileNotFound for opening or listing, UnknownCommand otherwise.
            err = 10 if opcode in (3, 4, 5, 6, 11, 12) else 7
            reply_op, size, data = 129, 1, bytes([err])
        rseq = (seq + 1) & 0xFFFF
        payload = bytes([rseq & 0xFF, rseq >> 8, session, reply_op, size, opcode, 0, 0, 0, 0, 0, 0]) + data
        payload = payload + bytes(251 - len(payload))
        return [
            self._codec.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(), payload)
        ]

    def _on_mission_request_list(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        mtype = getattr(msg, "mission_type", 0)
        return [self._codec.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0, mtype)]

    def _on_mission_count(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        mtype = getattr(msg, "mission_type", 0)
        # MAV_MISSION_UNSUPPORTED: no mission storage on this vehicle.
        return [self._codec.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), 3, mtype)]

    def _on_timesync(self, msg, link) -> list:
        if msg.tc1 != 0:
            return []
        return [self._codec.timesync_encode(int(self.t_s * 1e9), msg.ts1)]

    def _on_setup_signing(self, msg, link) -> list:
        """GCS_MAVLINK::handle_setup_signing (ArduPilot; this PX4 has no signing). No ack exists:
        refused while armed with a STATUSTEXT, else the key and timestamp are saved and in force
        on every link at once; 32 zero bytes and timestamp 0 turn signing off."""
        if self.flavour.name != "ardupilot":
            self.counters.rx_unhandled += 1
            return []
        if not self._for_me(msg):
            return []
        if self.armed:
            self.counters.signing_refused += 1
            self.statustext("ERROR: Won't setup signing when armed", MAV_SEVERITY_WARNING)
            return []
        key = bytes(msg.secret_key)
        if len(key) != KEY_BYTES:  # pymavlink gives the uint8_t[32] as 32 ints
            self.counters.signing_refused += 1
            return []
        try:
            self.signing.setup(key, int(msg.initial_timestamp))
        except OSError:
            self.counters.signing_refused += 1
            self.statustext("ERROR: Failed to save signing key", MAV_SEVERITY_WARNING)
            return []
        self.counters.signing_setups += 1
        return []

    def _on_request_data_stream(self, msg, link) -> list:
        if not self._for_me(msg):
            return []
        link.request_data_stream(msg.req_stream_id, float(msg.req_message_rate), bool(msg.start_stop))
        return []


_HANDLERS = {
    "HEARTBEAT": Autopilot._on_heartbeat,
    "COMMAND_LONG": Autopilot._on_command_long,
    "COMMAND_INT": Autopilot._on_command_int,
    "SET_POSITION_TARGET_LOCAL_NED": Autopilot._on_set_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": Autopilot._on_set_position_target_global_int,
    "SET_MODE": Autopilot._on_set_mode,
    "PARAM_REQUEST_LIST": Autopilot._on_param_request_list,
    "PARAM_REQUEST_READ": Autopilot._on_param_request_read,
    "PARAM_SET": Autopilot._on_param_set,
    "FILE_TRANSFER_PROTOCOL": Autopilot._on_file_transfer_protocol,
    "MISSION_REQUEST_LIST": Autopilot._on_mission_request_list,
    "MISSION_COUNT": Autopilot._on_mission_count,
    "TIMESYNC": Autopilot._on_timesync,
    "REQUEST_DATA_STREAM": Autopilot._on_request_data_stream,
    "SETUP_SIGNING": Autopilot._on_setup_signing,
}

_COMMANDS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: Autopilot._cmd_arm_disarm,
    mavlink.MAV_CMD_RUN_PREARM_CHECKS: Autopilot._cmd_run_prearm_checks,
    mavlink.MAV_CMD_NAV_TAKEOFF: Autopilot._cmd_takeoff,
    mavlink.MAV_CMD_NAV_LAND: Autopilot._cmd_land,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: Autopilot._cmd_rtl,
    mavlink.MAV_CMD_DO_SET_MODE: Autopilot._cmd_set_mode,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: Autopilot._cmd_set_message_interval,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: Autopilot._cmd_get_message_interval,
    mavlink.MAV_CMD_REQUEST_MESSAGE: Autopilot._cmd_request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Autopilot._cmd_request_capabilities,
    mavlink.MAV_CMD_GET_HOME_POSITION: Autopilot._cmd_get_home,
    mavlink.MAV_CMD_DO_CHANGE_SPEED: Autopilot._cmd_change_speed,
    mavlink.MAV_CMD_CONDITION_YAW: Autopilot._cmd_condition_yaw,
    mavlink.MAV_CMD_DO_REPOSITION: Autopilot._cmd_reposition,
}
