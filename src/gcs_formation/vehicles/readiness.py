"""Is a vehicle able to fly? Read from what its autopilot reports, never by arming to probe.

ArduCopter SITL, from process start (../shared/MAVLINK.md, measured): GLOBAL_POSITION_INT with
lat = lon = 0 until the GPS locks (~10 s), EKF origin and home at ~20 s, SYS_STATUS pre-arm
healthy at ~24 s, and arming in GUIDED accepted only once "EKF3 IMU0 is using GPS" (~41 s),
when EKF_STATUS_REPORT has POS_HORIZ_ABS and PRED_POS_HORIZ_ABS. PX4 sends GLOBAL_POSITION_INT
only once valid, HOME_POSITION at ~2.5 s and sets the pre-arm bit when its checks pass (5-8 s).

    facts = vehicle.readiness_facts()     # the latest of each report, as data
    missing(facts, "ardupilot")           # -> ["GPS fix (fix type 1)", "HOME_POSITION", ...]

Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# EKF_STATUS_REPORT.flags (ArduPilot's EKF_STATUS_FLAGS)
EKF_ATTITUDE = 0x001
EKF_VELOCITY_HORIZ = 0x002
EKF_POS_HORIZ_ABS = 0x010
EKF_CONST_POS_MODE = 0x080
EKF_PRED_POS_HORIZ_ABS = 0x200
EKF_NEEDED = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_POS_HORIZ_ABS | EKF_PRED_POS_HORIZ_ABS
_EKF_NAMES = {
    EKF_ATTITUDE: "ATTITUDE",
    EKF_VELOCITY_HORIZ: "VELOCITY_HORIZ",
    EKF_POS_HORIZ_ABS: "POS_HORIZ_ABS",
    EKF_PRED_POS_HORIZ_ABS: "PRED_POS_HORIZ_ABS",
}

# SYS_STATUS onboard_control_sensors_* bit: the autopilot's own pre-arm checks pass.
SENSOR_PREARM_CHECK = 0x10000000

GPS_FIX_3D = 3  # GPS_FIX_TYPE_3D_FIX; 4 DGPS, 5 RTK float, 6 RTK fixed are better

# The autopilot's own words for "not yet" (ArduPilot "PreArm: ...", PX4 "Preflight Fail: ...").
PREARM_PREFIXES = ("PreArm:", "Preflight Fail:", "Arm:")


@dataclass(frozen=True, slots=True)
class ReadinessFacts:
    """The latest of each report that says whether a vehicle can fly (None: none received)."""

    gps_fix_type: int | None  # GPS_RAW_INT.fix_type
    lat_deg: float | None  # GLOBAL_POSITION_INT
    lon_deg: float | None
    home: bool  # a HOME_POSITION has arrived
    ekf_flags: int | None  # EKF_STATUS_REPORT.flags (ArduPilot only)
    sensors_present: int | None  # SYS_STATUS.onboard_control_sensors_present
    sensors_health: int | None  # SYS_STATUS.onboard_control_sensors_health
    prearm_text: str | None = None  # the latest STATUSTEXT in PREARM_PREFIXES, for the user
    # On the ground before arming: GLOBAL_POSITION_INT alt - HOME_POSITION alt (m) and its speed
    # (m/s); None until both have arrived.
    height_above_home_m: float | None = None
    speed_m_s: float | None = None


# A PX4 standing on the ground whose estimate puts it higher than this above its home, or moving
# faster, has not settled its estimate: PX4 SIH passed its pre-arm checks once with its altitude
# estimates 1.4-2.0 m up, took off on them and the flight failed (docs/notes-px4.md). Not asked of
# ArduPilot: its EKF flags gate arming, and a real vehicle's barometer may drift that much.
STEADY_HEIGHT_M = 0.5
STEADY_SPEED_M_S = 0.5


def missing(facts: ReadinessFacts, flavour: str) -> list[str]:
    """What keeps the vehicle from flying, in the order it usually clears; [] when ready.

    Every flavour needs a 3D GPS fix, a non-zero GLOBAL_POSITION_INT (ArduCopter sends 0, 0
    before its fix), a HOME_POSITION and, when SYS_STATUS carries the pre-arm bit, that bit
    healthy. ArduPilot also needs EKF_STATUS_REPORT with an absolute horizontal position now and
    predicted (POS_HORIZ_ABS, PRED_POS_HORIZ_ABS) and not in constant-position mode: arming in
    GUIDED is refused ("PreArm: Need Position Estimate") until then.
    """
    out: list[str] = []
    f = facts
    if f.gps_fix_type is None:
        out.append("GPS fix (no GPS_RAW_INT yet)")
    elif f.gps_fix_type < GPS_FIX_3D:
        out.append(f"GPS fix (fix type {f.gps_fix_type})")
    if f.lat_deg is None or f.lon_deg is None:
        out.append("position (no GLOBAL_POSITION_INT yet)")
    elif not (math.isfinite(f.lat_deg) and math.isfinite(f.lon_deg)) or f.lat_deg == f.lon_deg == 0.0:
        out.append(f"position (GLOBAL_POSITION_INT lat {f.lat_deg:g}, lon {f.lon_deg:g})")
    if not f.home:
        out.append("home (no HOME_POSITION yet)")
    elif flavour == "px4" and f.height_above_home_m is not None and f.speed_m_s is not None:
        h, v = f.height_above_home_m, f.speed_m_s
        if not (abs(h) <= STEADY_HEIGHT_M and v <= STEADY_SPEED_M_S):
            out.append(f"a steady position estimate (on the ground at {h:+.2f} m from home, {v:.2f} m/s)")
    if flavour == "ardupilot":
        if f.ekf_flags is None:
            out.append("EKF position estimate (no EKF_STATUS_REPORT yet)")
        else:
            lacking = [name for bit, name in _EKF_NAMES.items() if not f.ekf_flags & bit]
            if f.ekf_flags & EKF_CONST_POS_MODE:
                lacking.append("not CONST_POS_MODE")
            if lacking:
                flags = f"EKF_STATUS_REPORT flags 0x{f.ekf_flags:03x}"
                out.append(f"EKF position estimate ({flags} lack {', '.join(lacking)})")
    if f.sensors_present is None:
        out.append("pre-arm checks (no SYS_STATUS yet)")
    elif f.sensors_present & SENSOR_PREARM_CHECK and not (f.sensors_health or 0) & SENSOR_PREARM_CHECK:
        out.append("pre-arm checks (SYS_STATUS not healthy)")
    return out


def is_prearm_text(text: str) -> bool:
    """A STATUSTEXT in which the autopilot says why it cannot arm yet."""
    return text.startswith(PREARM_PREFIXES)
