"""Telemetry messages built from an autopilot's state, and the default stream rates.

Every timestamp is simulated time (``Autopilot.t_s``); NED and geodetic values come from
sitl.frames. ``build_message(msg_id, ap)`` returns None when the vehicle cannot send that
message now or does not know it.

What is sent before the vehicle is ready follows the readiness stages (sitl.readiness) the way
the real autopilots do (docs/notes-sitl-readiness.md):

* ArduPilot: only HEARTBEAT (MAV_STATE_BOOT) during the boot phase; then GLOBAL_POSITION_INT
  at once, with lat = lon = alt = relative_alt = 0 until the GPS fix, relative_alt 0 until the
  EKF origin; GPS_RAW_INT fix type 0, 1 (no fix, a position 40 km off, as SITL's GPS reports
  it), then 6; HOME_POSITION and GPS_GLOBAL_ORIGIN from the origin; LOCAL_POSITION_NED only
  once the EKF uses GPS; EKF_STATUS_REPORT from the EKF start; SYS_STATUS with ArduCopter's
  sensor bits, GPS from its detection, AHRS and PREARM_CHECK when the checks pass.
* PX4: GLOBAL_POSITION_INT, LOCAL_POSITION_NED and HOME_POSITION only once the position is
  valid; no EKF_STATUS_REPORT.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import frames, wire
from sitl.flavours import GUIDED, OFFBOARD, RTL, TAKEOFF

if TYPE_CHECKING:  # the autopilot builds its replies here: no import back at run time
    from sitl.autopilot import Autopilot

M = mavlink
MAV_TYPE_QUADROTOR = 2
MAV_STATE_BOOT = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

# Streams sent without being asked, simulated Hz. Positions at 25 Hz serve a 20 Hz ground
# station (a sample is at most 40 ms old); SET_MESSAGE_INTERVAL changes any of them per link.
# Every default interval is a multiple of 40 ms, so what is due in one period shares one
# datagram (25 datagrams per simulated second per link instead of ~32): the odd-looking
# 12.5 and 2.5 Hz are on purpose.
DEFAULT_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 2.5,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 12.5,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 25.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 25.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 2.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.5,  # ardupilot flavour only
}

# Messages that may be streamed on request (SET_MESSAGE_INTERVAL) but are off by default.
OPTIONAL_STREAMS = (
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
)

# Legacy REQUEST_DATA_STREAM groups (MAV_DATA_STREAM), as ArduPilot maps them.
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    1: (M.MAVLINK_MSG_ID_GPS_RAW_INT,),  # RAW_SENSORS (ArduPilot sends more)
    2: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    6: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    10: (M.MAVLINK_MSG_ID_ATTITUDE,),
    11: (M.MAVLINK_MSG_ID_VFR_HUD,),
    12: (M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_EKF_STATUS_REPORT),
}
DATA_STREAMS[0] = tuple(m for ids in DATA_STREAMS.values() for m in ids)

# SYS_STATUS sensor bits
_GYRO, _ACCEL, _MAG, _BARO, _GPS = 0x1, 0x2, 0x4, 0x8, 0x20
_RC, _TERRAIN, _LOGGING, _PROXIMITY, _PROPULSION = 0x10000, 0x400000, 0x1000000, 0x4000000, 0x40000000
_RATE_CTRL, _ATT_STAB, _YAW_POS, _Z_CTRL, _XY_CTRL, _MOTORS = 0x400, 0x800, 0x1000, 0x2000, 0x4000, 0x8000
_GEOFENCE, _AHRS, _BATTERY, _PREARM = 0x100000, 0x200000, 0x2000000, 0x10000000
_SENSORS = (
    _GYRO
    | _ACCEL
    | _MAG
    | _BARO
    | _GPS
    | _RATE_CTRL
    | _ATT_STAB
    | _YAW_POS
    | _Z_CTRL
    | _XY_CTRL
    | _MOTORS
    | _AHRS
    | _BATTERY
    | _PREARM
)


# ArduCopter SITL's SYS_STATUS (measured): present / enabled / health while disarmed on the
# ground in STABILIZE, before the GPS is detected and before the AHRS and pre-arm checks pass.
# Z and XY control are enabled (and healthy) in modes that use them. GEOFENCE and PROXIMITY
# are healthy without being present, as ArduCopter reports them.
_AP_BASE = (
    _GYRO | _ACCEL | _MAG | _BARO | _RATE_CTRL | _ATT_STAB | _YAW_POS | _MOTORS | _RC | _TERRAIN
    | _LOGGING | _BATTERY | _PROPULSION
)  # fmt: skip
_AP_PRESENT = _AP_BASE | _Z_CTRL | _XY_CTRL | _GEOFENCE | _AHRS | _PREARM  # 0x5371fc0f
_AP_ENABLED = _AP_BASE | _PREARM  # 0x53419c0f
_AP_HEALTH = _AP_BASE | _GEOFENCE | _PROXIMITY  # 0x47519c0f
_AP_POSITION_MODES = {4, 5, 6, 9, 16, 17}  # GUIDED LOITER RTL LAND POSHOLD BRAKE: Z and XY control
_AP_ALTITUDE_MODES = {2}  # ALT_HOLD: Z control

# EKF_STATUS_REPORT flags
_EKF_UNINITIALIZED = 0x400
_EKF_ALIGNED = 0x1 | 0x2 | 0x4 | 0x20 | 0x80  # attitude, velocities, vertical; constant position
_EKF_USING_GPS = 0x1 | 0x2 | 0x4 | 0x8 | 0x10 | 0x20 | 0x100 | 0x200  # 0x33f

# GPS_RAW_INT before the fix: what ArduPilot SITL's GPS reports once detected (fix type 1,
# 3 satellites, a position 0.36 deg north, 1.52 deg west and 6 m below the real one).
_NO_FIX_OFFSET = (0.3612542, -1.5238006, -5.97)


def _ardupilot(ap: Autopilot) -> bool:
    return ap.flavour.name == "ardupilot"


def streamable(ap: Autopilot) -> set[int]:
    """Message ids this vehicle can stream."""
    ids = set(DEFAULT_RATES_HZ) | set(OPTIONAL_STREAMS)
    if ap.flavour.name != "ardupilot":
        ids.discard(M.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
    return ids


def default_intervals_s(ap: Autopilot) -> dict[int, float]:
    """Stream -> default interval (s; inf = off) for a new link."""
    out = {mid: 1.0 / hz for mid, hz in DEFAULT_RATES_HZ.items()}
    for mid in OPTIONAL_STREAMS:
        out[mid] = math.inf
    if ap.flavour.name != "ardupilot":
        del out[M.MAVLINK_MSG_ID_EKF_STATUS_REPORT]
    return out


def _clip_i16(v: float) -> int:
    return max(-32768, min(32767, round(v)))


def _u16(n: int) -> int:
    return min(n, 65535)


def _heading_cdeg(ap: Autopilot) -> int:
    yaw_ned = frames.yaw_enu_to_ned(ap.model.state[10])  # psi
    return round(math.degrees(yaw_ned) * 100.0) % 36000


def _heartbeat(ap: Autopilot) -> tuple | None:
    base = 1 | 16 | 64  # CUSTOM_MODE_ENABLED | STABILIZE_ENABLED | MANUAL_INPUT_ENABLED
    if ap.armed:
        base |= 128  # SAFETY_ARMED
    guided_like = ap.flavour.name == "ardupilot" and ap.mode in (5, 16, 17)  # LOITER, POSHOLD, BRAKE
    if guided_like or ap.behaviour in (GUIDED, OFFBOARD, TAKEOFF, RTL):
        base |= 8  # GUIDED_ENABLED
    # ArduCopter: ACTIVE once off the ground; PX4: ACTIVE while armed.
    active = ap.landed_state != 1 if ap.flavour.name == "ardupilot" else ap.armed
    status = MAV_STATE_ACTIVE if active else MAV_STATE_STANDBY if ap.booted else MAV_STATE_BOOT
    if ap.failsafe_active:  # both autopilots: MAV_STATE_CRITICAL while a failsafe is in force
        status = MAV_STATE_CRITICAL
    return (MAV_TYPE_QUADROTOR, ap.flavour.autopilot_type, base, ap.mode, status, 3)


def _sys_status_bits(ap: Autopilot) -> tuple[int, int, int]:
    """(present, enabled, health) of SYS_STATUS now."""
    if not _ardupilot(ap):
        health = _SENSORS | _GEOFENCE  # no fence, so never breached (MAVProxy reads this bit)
        if not ap.gps_fixed:
            health &= ~_GPS
        if not ap.ready:
            health &= ~(_AHRS | _PREARM)
        return _SENSORS, _SENSORS, health
    present, enabled, health = _AP_PRESENT, _AP_ENABLED, _AP_HEALTH
    control = 0
    if ap.mode in _AP_POSITION_MODES:
        control = _Z_CTRL | _XY_CTRL
    elif ap.mode in _AP_ALTITUDE_MODES:
        control = _Z_CTRL
    enabled |= control
    health |= control
    if ap.gps_detected:
        present, enabled, health = present | _GPS, enabled | _GPS, health | _GPS
    if ap.t_s >= ap.readiness.prearm_s:
        enabled, health = enabled | _AHRS, health | _AHRS
    if ap.prearm_ok:
        health |= _PREARM
    return present, enabled, health


def _sys_status(ap: Autopilot) -> tuple | None:
    present, enabled, health = _sys_status_bits(ap)
    c = ap.counters
    return (
        present, enabled, health, 200, 12600, 500, 100, 0,
        _u16(c.rx_dropped), _u16(c.setpoints_rejected), _u16(c.rx_not_for_us),
        _u16(c.setpoints_ignored), _u16(c.params_rejected),
    )  # fmt: skip


def _system_time(ap: Autopilot) -> tuple | None:
    return (int((ap.boot_unix_s + ap.t_s) * 1e6), ap.time_boot_ms)


def _gps_raw_int(ap: Autopilot) -> tuple | None:
    if not ap.gps_fixed:
        if not _ardupilot(ap):
            return (ap.time_usec, 1, 0, 0, 0, 65535, 65535, 65535, 65535, 0)
        if not ap.gps_detected:  # GPS_FIX_TYPE_NO_GPS, every field 0
            return (ap.time_usec, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        lat, lon, alt = ap.geodetic()
        lat, lon, alt = lat + _NO_FIX_OFFSET[0], lon + _NO_FIX_OFFSET[1], alt + _NO_FIX_OFFSET[2]
        return (ap.time_usec, 1, round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), 121, 200, 0, 0, 3)
    fix, eph, epv, sats = (6, 121, 200, 10) if _ardupilot(ap) else (3, 80, 120, 12)
    lat, lon, alt = ap.geodetic()
    ve, vn, _ = ap.model.velocity_enu
    gs = math.hypot(ve, vn)
    cog = round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000 if gs > 0.2 else 65535
    alt_mm = round(alt * 1000.0)
    return (
        ap.time_usec, fix, round(lat * 1e7), round(lon * 1e7), alt_mm, eph, epv,
        round(gs * 100.0), cog, sats, alt_mm, 300, 500, 100, 0, 0,
    )  # fmt: skip


def _attitude(ap: Autopilot) -> tuple | None:
    (r, p, y), (rs, ps, ys) = ap.model.attitude_and_rates_ned_frd()
    return (ap.time_boot_ms, r, p, y, rs, ps, ys)


def _attitude_quaternion(ap: Autopilot) -> tuple | None:
    (r, p, y), (rs, ps, ys) = ap.model.attitude_and_rates_ned_frd()
    cr, sr = math.cos(r / 2), math.sin(r / 2)
    cp, sp = math.cos(p / 2), math.sin(p / 2)
    cy, sy = math.cos(y / 2), math.sin(y / 2)
    q = (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
    return (ap.time_boot_ms, *q, rs, ps, ys)


def _local_position_ned(ap: Autopilot) -> tuple | None:
    # ArduCopter: only once the EKF has a position (it uses GPS); PX4: once it is valid.
    if not (ap.ready if _ardupilot(ap) else ap.origin_set):
        return None
    s = ap.model.state  # frames.enu_to_ned of the position and the velocity, from the state
    return (ap.time_boot_ms, s[2], s[0], -s[4], s[3], s[1], -s[5])


def _global_position_int(ap: Autopilot) -> tuple | None:
    # ArduCopter sends it from boot, lat = lon = alt = 0 until the GPS fix and relative_alt 0
    # until the EKF origin (home) is set; PX4 only once the position is valid.
    if not _ardupilot(ap) and not ap.origin_set:
        return None
    lat, lon, alt = ap.geodetic()
    rel = alt - ap.home.alt_m if ap.origin_set else 0.0
    if not ap.gps_fixed:
        lat = lon = alt = 0.0
    s = ap.model.state
    vn, ve, vd = s[3], s[1], -s[5]  # frames.enu_to_ned of the velocity
    return (
        ap.time_boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), round(rel * 1000.0),
        _clip_i16(vn * 100.0), _clip_i16(ve * 100.0), _clip_i16(vd * 100.0), _heading_cdeg(ap),
    )  # fmt: skip


def _vfr_hud(ap: Autopilot) -> tuple | None:
    ve, vn, vu = ap.model.velocity_enu
    gs = math.hypot(ve, vn)
    alt = ap.home.alt_m + ap.model.position_enu[2]
    throttle = 0 if not ap.armed or ap.setpoint is None else 50
    return (gs, gs, _heading_cdeg(ap) // 100, throttle, alt, vu)


def _home_position(ap: Autopilot) -> tuple | None:
    # PX4 sets home from the GPS fix, before its global position is valid (PX4 SITL: 2.5 s, 3-4 s).
    if not (ap.origin_set if _ardupilot(ap) else ap.gps_fixed):
        return None
    h = ap.home
    return (
        round(h.lat_deg * 1e7), round(h.lon_deg * 1e7), round(h.alt_m * 1000.0),
        0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, ap.time_usec,
    )  # fmt: skip


def _gps_global_origin(ap: Autopilot) -> tuple | None:
    if not ap.origin_set:
        return None
    h = ap.home
    return (round(h.lat_deg * 1e7), round(h.lon_deg * 1e7), round(h.alt_m * 1000.0), ap.time_usec)


def _extended_sys_state(ap: Autopilot) -> tuple | None:
    return (0, ap.landed_state)


def _battery_status(ap: Autopilot) -> tuple | None:
    cells = [4200, 4200, 4200] + [65535] * 7
    return (0, 0, 1, 32767, cells, 500 if ap.armed else 0, -1, -1, 100)


def _ekf_status_report(ap: Autopilot) -> tuple | None:
    if not ap.ekf_started:
        return None
    flags = _EKF_USING_GPS if ap.ready else _EKF_ALIGNED if ap.ekf_aligned else _EKF_UNINITIALIZED
    return (flags, 0.02, 0.02, 0.02, 0.02, 0.0, 0.0)


def _position_target_local_ned(ap: Autopilot) -> tuple | None:
    sp = ap.setpoint
    if sp is None:
        return None
    mask = 0
    pos = sp.pos_enu
    if pos is None:
        mask |= 0x7
        pos = (0.0, 0.0, 0.0)
    vel = sp.vel_enu or (0.0, 0.0, 0.0)
    acc = sp.acc_enu or (0.0, 0.0, 0.0)
    x, y, z = frames.enu_to_ned(pos)
    vx, vy, vz = frames.enu_to_ned(vel)
    ax, ay, az = frames.enu_to_ned(acc)
    yaw = frames.yaw_enu_to_ned(sp.yaw_rad) if sp.yaw_rad is not None else 0.0
    yr = -(sp.yaw_rate_rad_s or 0.0)
    return (ap.time_boot_ms, 1, mask, x, y, z, vx, vy, vz, ax, ay, az, yaw, yr)


def _autopilot_version(ap: Autopilot) -> tuple | None:
    f = ap.flavour
    vendor, product = (0x1209, 0x5740) if f.name == "px4" else (0, 0)
    uid = 0x5117 << 16 | ap.sysid
    return (f.capabilities, f.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, vendor, product, uid)


# Message id -> builder of its constructor arguments (a tuple, or None: not sent now).
ARGS: dict[int, Callable[[Autopilot], tuple | None]] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: _heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: _system_time,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: _gps_raw_int,
    M.MAVLINK_MSG_ID_ATTITUDE: _attitude,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _attitude_quaternion,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position_ned,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position_int,
    M.MAVLINK_MSG_ID_VFR_HUD: _vfr_hud,
    M.MAVLINK_MSG_ID_HOME_POSITION: _home_position,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _gps_global_origin,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _extended_sys_state,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: _battery_status,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: _ekf_status_report,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: _position_target_local_ned,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _autopilot_version,
}

_REQUEST_ONLY = {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}


def _message_builder(msg_id: int):
    args_of = ARGS[msg_id]
    k = wire.kind(msg_id)

    def build(ap: Autopilot):
        a = args_of(ap)
        return None if a is None else k.cls(*a)

    build.__name__ = args_of.__name__[1:]
    build.__doc__ = f"{k.name} as the vehicle would send it now (a pymavlink message), or None."
    return build


heartbeat = _message_builder(M.MAVLINK_MSG_ID_HEARTBEAT)
sys_status = _message_builder(M.MAVLINK_MSG_ID_SYS_STATUS)
system_time = _message_builder(M.MAVLINK_MSG_ID_SYSTEM_TIME)
gps_raw_int = _message_builder(M.MAVLINK_MSG_ID_GPS_RAW_INT)
attitude = _message_builder(M.MAVLINK_MSG_ID_ATTITUDE)
attitude_quaternion = _message_builder(M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
local_position_ned = _message_builder(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
global_position_int = _message_builder(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
vfr_hud = _message_builder(M.MAVLINK_MSG_ID_VFR_HUD)
home_position = _message_builder(M.MAVLINK_MSG_ID_HOME_POSITION)
gps_global_origin = _message_builder(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
extended_sys_state = _message_builder(M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
battery_status = _message_builder(M.MAVLINK_MSG_ID_BATTERY_STATUS)
ekf_status_report = _message_builder(M.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
position_target_local_ned = _message_builder(M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED)
autopilot_version = _message_builder(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)


def build_args(msg_id: int, ap: Autopilot, requested: bool = False) -> tuple | None:
    """Constructor arguments of message ``msg_id`` as the vehicle would send it now, or None
    (unknown or unavailable)."""
    if msg_id in _REQUEST_ONLY and not requested:
        return None
    if msg_id == M.MAVLINK_MSG_ID_EKF_STATUS_REPORT and ap.flavour.name != "ardupilot":
        return None
    if not ap.booted and (msg_id != M.MAVLINK_MSG_ID_HEARTBEAT or not _ardupilot(ap)):  # PX4: nothing
        return None  # ArduCopter's boot phase: HEARTBEAT only
    b = ARGS.get(msg_id)
    return None if b is None else b(ap)


def build_message(msg_id: int, ap: Autopilot, requested: bool = False):
    """The message ``msg_id`` as the vehicle would send it now, or None (unknown or unavailable)."""
    a = build_args(msg_id, ap, requested)
    return None if a is None else wire.kind(msg_id).cls(*a)


def build_payload(msg_id: int, ap: Autopilot) -> bytes | None:
    """The streamed message ``msg_id``'s payload (untruncated, wire order) now, or None."""
    a = build_args(msg_id, ap)
    return None if a is None else wire.kind(msg_id).payload(a)
