"""The one place in ``sitl`` where frames change: ENU <-> NED and local <-> geodetic.

Inside the emulator everything is the paper's right-handed ENU, z-up world frame (SPEC §0),
with the origin at the vehicle's own home. On the wire MAVLink wants NED:

    n = y_enu,  e = x_enu,  d = -z_enu        (the same map back: it is its own inverse)

Yaw: ENU yaw is measured from +x (east) counter-clockwise, NED yaw from north clockwise, so
``yaw_ned = pi/2 - yaw_enu`` and ``yaw_rate_ned = -yaw_rate_enu``. Attitude: ZYX Euler angles of
a z-up world with FLU body axes become those of NED with FRD body axes as
``(roll, -pitch, pi/2 - yaw)``. Angles are wrapped into (-pi, pi] (SPEC §0).

Geodetic: each vehicle publishes ``GLOBAL_POSITION_INT`` as its home plus its local offset on
the tangent plane at that home, computed exactly (WGS-84 geodetic -> ECEF -> ENU and back),
so a ground station that projects every vehicle's lat/lon/alt onto one common tangent plane
(the usual way to get a shared frame) recovers the local offsets to float round-off. Altitudes
are AMSL, treated as ellipsoidal height (the geoid offset is constant over a few km and cancels).

Scalar ``math`` on tuples on purpose: this runs for every telemetry message, and numpy's
per-call overhead on 3-vectors would dominate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

Vec3 = tuple[float, float, float]

_TWO_PI = 2.0 * math.pi
_sin, _cos, _atan2, _sqrt, _degrees = math.sin, math.cos, math.atan2, math.sqrt, math.degrees

# WGS-84 ellipsoid.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
_EP2 = WGS84_E2 / (1.0 - WGS84_E2)


def enu_to_ned(v_enu: Sequence[float]) -> Vec3:
    """ENU vector [e, n, u] (position m, velocity m/s, ...) -> NED [n, e, d]."""
    return (float(v_enu[1]), float(v_enu[0]), -float(v_enu[2]))


def ned_to_enu(v_ned: Sequence[float]) -> Vec3:
    """NED vector [n, e, d] -> ENU [e, n, u]; the same axis swap with z negated."""
    return (float(v_ned[1]), float(v_ned[0]), -float(v_ned[2]))


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle (rad) into (-pi, pi]: ``pi - mod(pi - a, 2 pi)`` (SPEC §0).

    Angles already in (-pi, pi] come back unchanged (the formula would round them to multiples
    of ulp(pi), which the central differences of :func:`euler_rates_to_body_frd` would amplify).
    """
    if -math.pi < angle_rad <= math.pi:
        return angle_rad
    return math.pi - (math.pi - angle_rad) % _TWO_PI


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU yaw (from east, counter-clockwise) -> NED yaw (from north, clockwise), rad, wrapped."""
    return wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """NED yaw (from north, clockwise) -> ENU yaw (from east, counter-clockwise), rad, wrapped."""
    return wrap_pi(math.pi / 2.0 - yaw_ned_rad)


def yaw_rate_ned_to_enu(yaw_rate_ned_rad_s: float) -> float:
    """NED yaw rate (clockwise seen from above positive) -> ENU yaw rate, rad/s."""
    return -yaw_rate_ned_rad_s


def attitude_enu_flu_to_ned_frd(roll_rad: float, pitch_rad: float, yaw_enu_rad: float) -> Vec3:
    """ZYX (roll, pitch, yaw) of a z-up ENU world / FLU body attitude -> the NED world / FRD body
    angles MAVLink's ATTITUDE carries, rad: roll kept, pitch negated, yaw = pi/2 - yaw_enu."""
    return (roll_rad, -pitch_rad, yaw_enu_to_ned(yaw_enu_rad))


def euler_rates_to_body_frd(
    roll_rad: float, pitch_rad: float, roll_rate: float, pitch_rate: float, yaw_rate: float
) -> Vec3:
    """ZYX Euler-angle rates (rad/s) at (roll, pitch) -> body rates (p, q, r) about the same
    frame's body axes, rad/s: ``p = rolldot - yawdot s(pitch)``,
    ``q = pitchdot c(roll) + yawdot s(roll) c(pitch)``,
    ``r = -pitchdot s(roll) + yawdot c(roll) c(pitch)``."""
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    return (
        roll_rate - yaw_rate * sp,
        pitch_rate * cr + yaw_rate * sr * cp,
        -pitch_rate * sr + yaw_rate * cr * cp,
    )


def body_xy_to_ned(forward: float, right: float, yaw_ned_rad: float) -> tuple[float, float]:
    """Rotate a horizontal body vector (forward, right) by the heading into (north, east).

    This is how ArduCopter and PX4 read ``MAV_FRAME_BODY_NED`` / ``BODY_OFFSET_NED`` velocities
    and offsets: by yaw only, whatever the roll and pitch (MAVProxy's ``velocity`` command).
    """
    c, s = math.cos(yaw_ned_rad), math.sin(yaw_ned_rad)
    return (forward * c - right * s, forward * s + right * c)


@dataclass(frozen=True)
class Geodetic:
    """A WGS-84 position: latitude and longitude in degrees, altitude in m AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError(f"latitude {self.lat_deg!r} deg is not in (-90, 90)")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"longitude {self.lon_deg!r} deg is not in [-180, 180]")
        if not (math.isfinite(self.alt_m) and -1000.0 <= self.alt_m <= 20000.0):
            raise ValueError(f"altitude {self.alt_m!r} m is not in [-1000, 20000]")


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> Vec3:
    """WGS-84 geodetic (deg, deg, m) -> ECEF (x, y, z), m."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    slat, clat = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * slat * slat)
    return (
        (n + alt_m) * clat * math.cos(lon),
        (n + alt_m) * clat * math.sin(lon),
        (n * (1.0 - WGS84_E2) + alt_m) * slat,
    )


def ecef_to_geodetic(x: float, y: float, z: float) -> Vec3:
    """ECEF (m) -> WGS-84 geodetic (lat deg, lon deg, alt m); Bowring's start, two Newton refinements.

    Sub-micrometre near the surface, which is far below the 1e-7 deg (~1 cm) of MAVLink's ints.
    """
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    # Bowring's parametric-latitude estimate, then iterate the exact relation twice.
    beta = math.atan2(z * WGS84_A_M, p * WGS84_B_M)
    lat = math.atan2(
        z + _EP2 * WGS84_B_M * math.sin(beta) ** 3, p - WGS84_E2 * WGS84_A_M * math.cos(beta) ** 3
    )
    for _ in range(2):
        slat = math.sin(lat)
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * slat * slat)
        h = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    slat, clat = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * slat * slat)
    # Height from the better-conditioned of the two forms.
    h = p / clat - n if abs(clat) > 1e-3 else z / slat - n * (1.0 - WGS84_E2)
    return (math.degrees(lat), math.degrees(lon), h)


class TangentPlane:
    """The local ENU tangent plane at one geodetic origin (a vehicle's home).

    ``to_geodetic(enu)`` places a local ENU offset (m) on the globe; ``to_enu(geodetic)`` is the
    inverse. Both exact (no small-distance approximation).
    """

    def __init__(self, origin: Geodetic) -> None:
        self.origin = origin
        lat, lon = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
        self._sl, self._cl = math.sin(lat), math.cos(lat)
        self._so, self._co = math.sin(lon), math.cos(lon)
        self._o = geodetic_to_ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)

    def to_geodetic(self, enu_m: Sequence[float]) -> Vec3:
        """Local ENU offset (m) from the origin -> (lat deg, lon deg, alt m AMSL)."""
        e, n, u = float(enu_m[0]), float(enu_m[1]), float(enu_m[2])
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        o = self._o
        x = o[0] - so * e - sl * co * n + cl * co * u
        y = o[1] + co * e - sl * so * n + cl * so * u
        z = o[2] + cl * n + sl * u
        # ecef_to_geodetic(x, y, z), inlined (25 times a simulated second per vehicle): the same
        # operations in the same order (tests/test_sitl_telemetry_scalar.py).
        sin, cos, atan2, sqrt = _sin, _cos, _atan2, _sqrt
        lon = atan2(y, x)
        p = math.hypot(x, y)
        beta = atan2(z * WGS84_A_M, p * WGS84_B_M)
        lat = atan2(z + _EP2 * WGS84_B_M * sin(beta) ** 3, p - WGS84_E2 * WGS84_A_M * cos(beta) ** 3)
        slat = sin(lat)
        nn = WGS84_A_M / sqrt(1.0 - WGS84_E2 * slat * slat)
        h = p / cos(lat) - nn
        lat = atan2(z, p * (1.0 - WGS84_E2 * nn / (nn + h)))
        slat = sin(lat)
        nn = WGS84_A_M / sqrt(1.0 - WGS84_E2 * slat * slat)
        h = p / cos(lat) - nn
        lat = atan2(z, p * (1.0 - WGS84_E2 * nn / (nn + h)))
        slat, clat = sin(lat), cos(lat)
        nn = WGS84_A_M / sqrt(1.0 - WGS84_E2 * slat * slat)
        h = p / clat - nn if abs(clat) > 1e-3 else z / slat - nn * (1.0 - WGS84_E2)
        return (_degrees(lat), _degrees(lon), h)

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> Vec3:
        """(lat deg, lon deg, alt m AMSL) -> local ENU offset (m) from the origin."""
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._o[0], y - self._o[1], z - self._o[2]
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        return (
            -so * dx + co * dy,
            -sl * co * dx - sl * so * dy + cl * dz,
            cl * co * dx + cl * so * dy + sl * dz,
        )


def homes_along_east(first: Geodetic, count: int, spacing_m: float) -> list[Geodetic]:
    """``count`` homes, the first at ``first``, the others ``spacing_m`` apart toward east.

    Each is placed on the first home's tangent plane and keeps the first home's altitude.
    """
    plane = TangentPlane(first)
    homes = [first]
    for i in range(1, count):
        lat, lon, _ = plane.to_geodetic((i * spacing_m, 0.0, 0.0))
        homes.append(Geodetic(lat, lon, first.alt_m))
    return homes
