"""World frames: ENU <-> NED, and geodetic (WGS-84) <-> one local ENU tangent plane.

The formation works in a right-handed ENU, z-up world frame (SPEC §0); MAVLink's local
frames are NED. This module is the only place in ``gcs_formation`` that flips the sign of z:

    n = y_enu,  e = x_enu,  d = -z_enu        (and the same map back: it is its own inverse)

Vehicles each have their own EKF origin, so their ``LOCAL_POSITION_NED`` do not share a frame.
The common frame is a tangent plane at one reference (lat0, lon0, alt0): geodetic -> ECEF
(WGS-84) -> ENU at the reference, exact (no small-distance approximation), so a point 1 km
away is placed to well under a millimetre (float64 round-off on ECEF coordinates of ~6.4e6 m
is ~1e-9 m). Altitudes are whatever the input carries (MAVLink ``GLOBAL_POSITION_INT.alt`` is
AMSL); the geoid offset is constant over a few km, so using AMSL as ellipsoidal height shifts
every point and the reference alike and cancels in the plane.

All functions are pure; they take scalars or arrays (last axis of length 3 for vectors) and
return numpy arrays. Angles: degrees for latitude/longitude, radians for yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_formation.formation.geometry import wrap_angle

# WGS-84 ellipsoid.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared

Float = NDArray[np.float64]


def enu_to_ned(v_enu: ArrayLike) -> Float:
    """ENU vector(s) (..., 3) [e, n, u] -> NED (..., 3) [n, e, d]; works for positions and rates alike."""
    v = np.asarray(v_enu, dtype=float)
    return np.stack((v[..., 1], v[..., 0], -v[..., 2]), axis=-1)


def ned_to_enu(v_ned: ArrayLike) -> Float:
    """NED vector(s) (..., 3) [n, e, d] -> ENU (..., 3) [e, n, u]."""
    # The axis swap with z negated is an involution, so one map serves both ways.
    return enu_to_ned(v_ned)


def swap_enu_ned(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One vector, ENU -> NED or NED -> ENU (the same map), as plain floats: the per-message path,
    ~20x cheaper than the array functions for a single vector."""
    return (y, x, -z)


def wrap_pi(angle_rad: ArrayLike) -> Float:
    """Wrap angle(s) into (-pi, pi], rad: the formation's SPEC §0 wrap, one convention everywhere."""
    return wrap_angle(angle_rad)


def yaw_enu_to_ned(yaw_enu_rad: ArrayLike) -> Float:
    """ENU yaw (from +x east, counter-clockwise) -> NED yaw (from north, clockwise), rad, wrapped."""
    return wrap_pi(math.pi / 2.0 - np.asarray(yaw_enu_rad, dtype=float))


def yaw_ned_to_enu(yaw_ned_rad: ArrayLike) -> Float:
    """NED yaw (from north, clockwise) -> ENU yaw (from east, counter-clockwise), rad, wrapped."""
    # Same reflection about the 45-degree line both ways.
    return yaw_enu_to_ned(yaw_ned_rad)


def geodetic_to_ecef(lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> Float:
    """WGS-84 geodetic (deg, deg, m above the ellipsoid) -> ECEF (..., 3), m."""
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    h = np.asarray(alt_m, dtype=float)
    slat, clat = np.sin(lat), np.cos(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * slat * slat)  # prime-vertical radius of curvature
    return np.stack(
        ((n + h) * clat * np.cos(lon), (n + h) * clat * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * slat),
        axis=-1,
    )


def ecef_to_geodetic(xyz_m: ArrayLike) -> tuple[Float, Float, Float]:
    """ECEF (..., 3), m -> WGS-84 (lat deg, lon deg, alt m).

    Bowring's parametric-latitude start and two Newton-style refinements: sub-micrometre for
    any point within a few hundred km of the surface.
    """
    p_xyz = np.asarray(xyz_m, dtype=float)
    x, y, z = p_xyz[..., 0], p_xyz[..., 1], p_xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    beta = np.arctan2(z * WGS84_A_M, p * WGS84_B_M)
    for _ in range(3):
        lat = np.arctan2(
            z + _EP2 * WGS84_B_M * np.sin(beta) ** 3,
            p - WGS84_E2 * WGS84_A_M * np.cos(beta) ** 3,
        )
        beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
    slat = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * slat * slat)
    # Height from the projection on the normal: well conditioned at every latitude.
    h = p * np.cos(lat) + (z + WGS84_E2 * n * slat) * slat - n
    return np.degrees(lat), np.degrees(lon), h


def _ecef_to_enu_rotation(lat_deg: float, lon_deg: float) -> Float:
    """Rows are the E, N, U unit vectors at (lat, lon) expressed in ECEF."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array(
        [
            [-so, co, 0.0],
            [-sl * co, -sl * so, cl],
            [cl * co, cl * so, sl],
        ]
    )


@dataclass(frozen=True)
class LocalTangentPlane:
    """One local ENU tangent plane at a WGS-84 reference; the formation's common world frame.

    ``to_enu`` / ``to_geodetic`` are exact inverses (up to float round-off). The reference is
    typically the mission's origin or the first vehicle's home.
    """

    lat0_deg: float
    lon0_deg: float
    alt0_m: float
    _origin_ecef: Float = field(init=False, repr=False, compare=False)
    _rot: Float = field(init=False, repr=False, compare=False)
    _rot_rows: tuple = field(init=False, repr=False, compare=False)
    _origin_xyz: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat0_deg <= 90.0 and -180.0 <= self.lon0_deg <= 180.0):
            raise ValueError(f"reference ({self.lat0_deg}, {self.lon0_deg}) deg is not a latitude/longitude")
        object.__setattr__(self, "_origin_ecef", geodetic_to_ecef(self.lat0_deg, self.lon0_deg, self.alt0_m))
        object.__setattr__(self, "_origin_xyz", tuple(float(x) for x in self._origin_ecef))
        object.__setattr__(self, "_rot", _ecef_to_enu_rotation(self.lat0_deg, self.lon0_deg))
        object.__setattr__(self, "_rot_rows", tuple(tuple(float(x) for x in row) for row in self._rot))

    def ecef_to_enu(self, xyz_m: ArrayLike) -> Float:
        """ECEF (..., 3), m -> ENU in this plane (..., 3), m."""
        return (np.asarray(xyz_m, dtype=float) - self._origin_ecef) @ self._rot.T

    def enu_to_ecef(self, enu_m: ArrayLike) -> Float:
        """ENU in this plane (..., 3), m -> ECEF (..., 3), m."""
        return np.asarray(enu_m, dtype=float) @ self._rot + self._origin_ecef

    def to_enu(self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> Float:
        """Geodetic (deg, deg, m) -> ENU (..., 3), m: east, north, up from the reference."""
        return self.ecef_to_enu(geodetic_to_ecef(lat_deg, lon_deg, alt_m))

    def point_to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """``to_enu`` for one point with plain floats (same formulas, no numpy): the per-message
        path of the vehicle proxy, ~2 us instead of ~9. Tested equal to ``to_enu``."""
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        slat, clat = math.sin(lat), math.cos(lat)
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * slat * slat)
        o = self._origin_xyz
        dx = (n + alt_m) * clat * math.cos(lon) - o[0]
        dy = (n + alt_m) * clat * math.sin(lon) - o[1]
        dz = (n * (1.0 - WGS84_E2) + alt_m) * slat - o[2]
        (r00, r01, _), (r10, r11, r12), (r20, r21, r22) = self._rot_rows
        return (r00 * dx + r01 * dy, r10 * dx + r11 * dy + r12 * dz, r20 * dx + r21 * dy + r22 * dz)

    def to_geodetic(self, enu_m: ArrayLike) -> tuple[Float, Float, Float]:
        """ENU (..., 3), m -> geodetic (lat deg, lon deg, alt m)."""
        return ecef_to_geodetic(self.enu_to_ecef(enu_m))


def ned_origin_in_enu(position_enu_m: ArrayLike, local_ned_m: ArrayLike) -> Float:
    """Where a vehicle's LOCAL_NED origin sits in the common ENU frame, m.

    ``position_enu_m`` is the vehicle's position in the common frame (from GLOBAL_POSITION_INT),
    ``local_ned_m`` its LOCAL_POSITION_NED at the same instant: origin = global - local.
    """
    return np.asarray(position_enu_m, dtype=float) - ned_to_enu(local_ned_m)


def enu_to_local_ned(position_enu_m: ArrayLike, origin_enu_m: ArrayLike) -> Float:
    """A common-frame ENU position -> that vehicle's LOCAL_NED position, m (origin: ``ned_origin_in_enu``)."""
    return enu_to_ned(np.asarray(position_enu_m, dtype=float) - np.asarray(origin_enu_m, dtype=float))
