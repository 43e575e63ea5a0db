"""When an emulated vehicle becomes able to fly: stage times from boot, and ArduCopter's words.

Real ArduCopter SITL (measured, docs/notes-sitl-readiness.md) goes through these stages from
process start, in simulated seconds (``time_boot_ms``):

==============  ======  =============================================================
stage           time s  what a ground station sees from then on
==============  ======  =============================================================
boot            2.45    telemetry streams (before: HEARTBEAT only, MAV_STATE_BOOT);
                        "ArduPilot Ready"; the flight mode is reset to STABILIZE
ekf_init        4.44    "EKF3 IMU0 initialised", ...; EKF_STATUS_REPORT (UNINITIALIZED)
ekf_align       5.64    tilt / yaw alignment texts; EKF flags 0x0a7 (CONST_POS_MODE;
                        ArduCopter: 0x000 until 6.04)
gps_detect      9.64    "GPS 1: detected u-blox"; GPS_RAW_INT fix type 1 (no fix)
gps_fix         10.04   GPS_RAW_INT fix type 6; GLOBAL_POSITION_INT lat / lon / alt
                        (before: all 0)
accels_ok       12.5    the refusal reason "Accels inconsistent" becomes "Gyros
                        inconsistent" (SITL's IMUs settling)
origin          19.84   "EKF3 IMU0 origin set", "Field Elevation Set: ..m";
                        HOME_POSITION, GPS_GLOBAL_ORIGIN, relative_alt
prearm          22.64   IMUs consistent, AHRS healthy: the pre-arm checks of modes
                        without GPS pass (arming in STABILIZE; SYS_STATUS AHRS and
                        PREARM_CHECK healthy; ArduCopter's bit follows at its next 1 Hz
                        check, 0.2-1.0 s later)
position        41.44   "EKF3 IMU0 is using GPS"; EKF flags 0x33f (POS_HORIZ_ABS,
                        PRED_POS_HORIZ_ABS); LOCAL_POSITION_NED; arming in GUIDED
==============  ======  =============================================================

While arming is refused ArduCopter repeats its reasons as "PreArm: ..." every 30 s
(``prearm_display_s``); an arm command that fails answers with "Arm: ..." lines.

Two profiles: ``arducopter`` (those times) and ``fast`` (the default, for CI): the same
stages scaled so that ``position`` is at ``--ready-delay`` (2 s by default), with no boot
phase (telemetry at once, no mode reset). The PX4 flavour keeps its own two-step profile
(``px4_profile``): position valid (GLOBAL_POSITION_INT, HOME_POSITION) at half the delay,
pre-arm checks pass at the delay.

``px4`` (``--readiness px4``, PX4 flavour only): PX4 SITL's (SIH) measured times
(/work/shared/AUTOPILOTS.md, PX4 section), mapped onto the stages as the PX4 flavour reads
them: nothing at all before ``boot`` (HEARTBEAT first at 1.5 s), HOME_POSITION and the GPS fix
at ``gps_fix`` (2.5 s), GLOBAL_POSITION_INT and LOCAL_POSITION_NED once the position is valid
at ``origin`` (3.5 s), SYS_STATUS pre-arm healthy, arming and "Ready for takeoff!" at
``position`` (6.5 s; measured 5-8 s). Before that PX4's "Preflight Fail: ..." reasons
(``px4_prearm_failures``) are sent once at boot and answer MAV_CMD_RUN_PREARM_CHECKS.
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass, fields, replace
from itertools import pairwise

MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_INFO = 6


@dataclass(frozen=True)
class ReadinessProfile:
    """Simulated seconds from boot at which each stage begins (see the module docstring)."""

    name: str
    boot_s: float
    ekf_init_s: float
    ekf_align_s: float
    gps_detect_s: float
    gps_fix_s: float
    accels_ok_s: float
    origin_s: float
    prearm_s: float
    position_s: float
    prearm_display_s: float = 30.0  # period of the "PreArm: ..." reminders

    def __post_init__(self) -> None:
        stages = astuple(self)[1:-1]
        if not all(math.isfinite(t) and t >= 0.0 for t in stages):
            raise ValueError(f"readiness {self.name}: stage times must be finite and >= 0, got {stages}")
        if not self.prearm_display_s >= 0.0:  # inf: never
            raise ValueError(f"readiness {self.name}: prearm_display_s {self.prearm_display_s!r} < 0")
        if any(b < a for a, b in pairwise(stages)):
            raise ValueError(f"readiness {self.name}: stages out of order: {stages}")

    def scaled(self, total_s: float, name: str | None = None) -> ReadinessProfile:
        """The same stages spread proportionally so that ``position`` comes at ``total_s``."""
        if self.position_s <= 0.0:
            raise ValueError(f"readiness {self.name}: cannot scale a profile ready at 0 s")
        k = total_s / self.position_s
        times = {f.name: getattr(self, f.name) * k for f in fields(self) if f.name != "name"}
        return replace(self, name=name or self.name, **times)

    def stages(self) -> list[tuple[str, float]]:
        """(stage name, start time) in order."""
        return [(f.name.removesuffix("_s"), getattr(self, f.name)) for f in fields(self)[1:-1]]


ARDUCOPTER = ReadinessProfile(
    "arducopter",
    boot_s=2.45,
    ekf_init_s=4.44,
    ekf_align_s=5.64,
    gps_detect_s=9.64,
    gps_fix_s=10.04,
    accels_ok_s=12.5,
    origin_s=19.84,
    prearm_s=22.64,
    position_s=41.44,
)

PX4_SIH = ReadinessProfile(
    "px4", boot_s=1.5, ekf_init_s=1.5, ekf_align_s=1.5, gps_detect_s=2.5, gps_fix_s=2.5,
    accels_ok_s=2.5, origin_s=3.5, prearm_s=6.5, position_s=6.5, prearm_display_s=math.inf,
)  # fmt: skip

DEFAULT_READY_DELAY_S = 2.0
PROFILES = ("fast", "arducopter", "px4")


def fast_profile(ready_delay_s: float = DEFAULT_READY_DELAY_S) -> ReadinessProfile:
    """ArduCopter's stages compressed into ``ready_delay_s`` (no boot phase)."""
    return replace(ARDUCOPTER.scaled(ready_delay_s, "fast"), boot_s=0.0)


def px4_profile(ready_delay_s: float = DEFAULT_READY_DELAY_S) -> ReadinessProfile:
    """PX4 flavour: a valid position at half the delay, pre-arm checks pass at the delay."""
    d = ready_delay_s
    return ReadinessProfile(
        "fast", boot_s=0.0, ekf_init_s=0.0, ekf_align_s=0.0, gps_detect_s=0.5 * d, gps_fix_s=0.5 * d,
        accels_ok_s=0.5 * d, origin_s=0.5 * d, prearm_s=d, position_s=d, prearm_display_s=math.inf,
    )  # fmt: skip


def make_profile(name: str, flavour: str, ready_delay_s: float | None) -> ReadinessProfile:
    """The profile a launch asks for; ValueError naming the problem otherwise."""
    measured = {"arducopter": ("ardupilot", ARDUCOPTER), "px4": ("px4", PX4_SIH)}  # fixed times
    if name in measured:
        needs, profile = measured[name]
        if flavour != needs:
            raise ValueError(f"--readiness {name} needs --flavour {needs}, not {flavour}")
        if ready_delay_s is not None:
            raise ValueError(f"--ready-delay scales --readiness fast only ({name} has fixed times)")
        return profile
    if name != "fast":
        raise ValueError(f"--readiness: unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
    d = DEFAULT_READY_DELAY_S if ready_delay_s is None else ready_delay_s
    return px4_profile(d) if flavour == "px4" else fast_profile(d)


# ArduCopter's STATUSTEXTs when a stage begins (all MAV_SEVERITY_INFO), as the real binary
# sends them (IMU1 lines and "Field Elevation Set" follow 0.2 s later there; here at once).
def stage_texts(stage: str, home_alt_m: float) -> list[str]:
    return {
        "boot": [
            "Barometer 1 calibration complete",
            "Barometer 2 calibration complete",
            "ArduPilot Ready",
            "AHRS: DCM active",
        ],
        "ekf_init": ["EKF3 IMU0 initialised", "EKF3 IMU1 initialised", "AHRS: EKF3 active"],
        "ekf_align": [
            "EKF3 IMU0 tilt alignment complete",
            "EKF3 IMU1 tilt alignment complete",
            "EKF3 IMU0 MAG0 initial yaw alignment complete",
            "EKF3 IMU1 MAG0 initial yaw alignment complete",
        ],
        "gps_detect": ["GPS 1: probing for u-blox at 230400 baud", "GPS 1: detected u-blox"],
        "origin": ["EKF3 IMU0 origin set", f"Field Elevation Set: {home_alt_m:.0f}m", "EKF3 IMU1 origin set"],
        "position": ["EKF3 IMU0 is using GPS", "EKF3 IMU1 is using GPS"],
    }.get(stage, [])


def prearm_failures(p: ReadinessProfile, t_s: float, requires_gps: bool) -> list[str]:
    """ArduCopter's failing pre-arm checks at ``t_s`` in a mode that does / does not need GPS,
    in its order; [] when arming is allowed. Shown as "Arm: ..." on a refused arm command and
    as "PreArm: ..." every ``prearm_display_s``."""
    out = []
    if requires_gps and t_s < p.ekf_align_s:
        out.append("Need Alt Estimate")
    if t_s < p.accels_ok_s:
        out.append("Accels inconsistent")
    elif t_s < p.prearm_s:
        out.append("Gyros inconsistent")
    if t_s < p.ekf_align_s:
        out.append("EKF attitude is bad")
    if requires_gps:
        if t_s < p.origin_s:
            out.append("AHRS: waiting for home")
        elif t_s < p.position_s:
            out.append("Need Position Estimate")
    elif t_s < p.ekf_init_s:
        out.append("AHRS: not using configured AHRS type")  # DCM until EKF3 starts
    elif t_s < p.ekf_align_s:
        out.append("AHRS: EKF3 still initialising")
    return out


PX4_NOT_READY = "Preflight Fail: No valid position estimate"


def px4_prearm_failures(p: ReadinessProfile, t_s: float) -> list[str]:
    """The PX4 flavour's failing pre-arm checks at ``t_s``, as PX4's STATUSTEXTs ([] = ready)."""
    out = []
    if t_s < p.gps_fix_s:
        out.append("Preflight Fail: GPS fix too low")
    if t_s < p.origin_s:
        out.append("Preflight Fail: height estimate not stable")
    if t_s < p.position_s:
        out.append(PX4_NOT_READY)
    return out
