"""Frames: ENU <-> NED signs, WGS-84 geodetic <-> ECEF <-> one local ENU plane, known points, round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_formation.frames import (
    WGS84_A_M,
    WGS84_B_M,
    WGS84_E2,
    LocalTangentPlane,
    ecef_to_geodetic,
    enu_to_local_ned,
    enu_to_ned,
    geodetic_to_ecef,
    ned_origin_in_enu,
    ned_to_enu,
    swap_enu_ned,
    wrap_pi,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)

finite = st.floats(-1e4, 1e4, allow_nan=False)


# ---- ENU <-> NED ---------------------------------------------------------------------------
def test_enu_to_ned_signs_north_is_plus_y_enu_and_up_is_minus_d():
    assert enu_to_ned([0.0, 1.0, 0.0]).tolist() == [1.0, 0.0, 0.0]  # north
    assert enu_to_ned([1.0, 0.0, 0.0]).tolist() == [0.0, 1.0, 0.0]  # east
    assert enu_to_ned([0.0, 0.0, 1.0]).tolist() == [0.0, 0.0, -1.0]  # up is d = -1
    assert ned_to_enu([0.0, 0.0, 2.5]).tolist() == [0.0, 0.0, -2.5]  # 2.5 m down is z = -2.5


@given(st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=5))
def test_enu_ned_round_trip_on_arrays(vs):
    a = np.array(vs)
    assert enu_to_ned(a).shape == a.shape
    np.testing.assert_array_equal(ned_to_enu(enu_to_ned(a)), a)


def test_yaw_conversion_north_east_and_wrap():
    # ENU yaw 0 faces east = NED yaw pi/2; ENU pi/2 faces north = NED 0.
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    assert yaw_enu_to_ned(math.pi) == pytest.approx(-math.pi / 2)
    assert abs(wrap_pi(yaw_ned_to_enu(yaw_enu_to_ned(3.0)) - 3.0)) < 1e-12
    assert -math.pi < float(wrap_pi(7 * math.pi)) <= math.pi  # (-pi, pi], SPEC §0
    assert float(wrap_pi(-math.pi)) == math.pi and yaw_enu_to_ned(-math.pi / 2) == pytest.approx(math.pi)


# ---- geodetic <-> ECEF ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("lla", "xyz", "tol_m"),
    [
        ((0.0, 0.0, 0.0), (WGS84_A_M, 0.0, 0.0), 1e-6),
        ((0.0, 90.0, 0.0), (0.0, WGS84_A_M, 0.0), 1e-6),
        ((90.0, 0.0, 0.0), (0.0, 0.0, WGS84_B_M), 1e-6),
        ((-90.0, 0.0, -1.0), (0.0, 0.0, -WGS84_B_M + 1.0), 1e-6),
        # Published values: pymap3d's test point, and a QZSS tool's documented example.
        ((42.0, -82.0, 200.0), (660675.2518247, -4700948.68316, 4245737.66222), 1e-4),
        ((34.4401061, 132.4147804, 233.362), (-3551876.829, 3887786.860, 3586946.387), 2e-3),
    ],
)
def test_geodetic_to_ecef_known_points(lla, xyz, tol_m):
    np.testing.assert_allclose(geodetic_to_ecef(*lla), xyz, atol=tol_m, rtol=0)
    lat, lon, alt = ecef_to_geodetic(xyz)
    tol_deg = max(tol_m, 1e-6) / 1e5  # 1 deg of arc is > 1e5 m
    assert float(lat) == pytest.approx(lla[0], abs=tol_deg)
    if abs(lla[0]) < 90:
        assert float(lon) == pytest.approx(lla[1], abs=tol_deg)
    assert float(alt) == pytest.approx(lla[2], abs=max(tol_m, 1e-6))


@settings(max_examples=200)
@given(st.floats(-89.9, 89.9), st.floats(-180, 180), st.floats(-500, 10000))
def test_geodetic_ecef_round_trip_is_sub_micrometre(lat, lon, alt):
    xyz = geodetic_to_ecef(lat, lon, alt)
    back = geodetic_to_ecef(*ecef_to_geodetic(xyz))
    assert np.linalg.norm(back - xyz) < 1e-6


# ---- local tangent plane -------------------------------------------------------------------
REF = LocalTangentPlane(-35.363262, 149.165237, 584.0)  # ArduPilot SITL's default home (Canberra)


def test_reference_is_the_origin_and_straight_up_is_plus_z():
    np.testing.assert_allclose(REF.to_enu(REF.lat0_deg, REF.lon0_deg, REF.alt0_m), [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(
        REF.to_enu(REF.lat0_deg, REF.lon0_deg, REF.alt0_m + 10.0), [0, 0, 10.0], atol=1e-9
    )


def test_north_is_plus_y_and_east_is_plus_x_with_the_ellipsoids_radii():
    lat = math.radians(REF.lat0_deg)
    s2 = math.sin(lat) ** 2
    # Radii of curvature (meridian, prime vertical) at the reference's height above the ellipsoid.
    m = WGS84_A_M * (1 - WGS84_E2) / (1 - WGS84_E2 * s2) ** 1.5 + REF.alt0_m
    n = WGS84_A_M / math.sqrt(1 - WGS84_E2 * s2) + REF.alt0_m
    d_deg = 1e-5  # ~1.1 m: the linearisation error is micrometres
    north = REF.to_enu(REF.lat0_deg + d_deg, REF.lon0_deg, REF.alt0_m)
    east = REF.to_enu(REF.lat0_deg, REF.lon0_deg + d_deg, REF.alt0_m)
    np.testing.assert_allclose(north, [0.0, math.radians(d_deg) * m, 0.0], atol=1e-5)
    np.testing.assert_allclose(east, [math.radians(d_deg) * n * math.cos(lat), 0.0, 0.0], atol=1e-5)
    assert north[1] > 0 and east[0] > 0


def test_the_surface_curves_away_below_the_plane():
    # 300 m north on the ellipsoid sits below the tangent plane by about d^2 / (2 R) = 7 mm.
    lat = math.radians(REF.lat0_deg)
    m = WGS84_A_M * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(lat) ** 2) ** 1.5 + REF.alt0_m
    d = 300.0
    p = REF.to_enu(REF.lat0_deg + math.degrees(d / m), REF.lon0_deg, REF.alt0_m)
    assert p[1] == pytest.approx(d, abs=1e-3)
    assert p[2] == pytest.approx(-(d**2) / (2 * m), abs=1e-4)


def test_axes_at_the_equator_and_90_east():
    # At (0 deg, 90 deg, -100 m) up is ECEF +y and north is ECEF +z: the ECEF point (0, A, 50)
    # is 100 m up and 50 m north; (-10, A - 100, 0) is 10 m east (east is -x there).
    plane = LocalTangentPlane(0.0, 90.0, -100.0)
    np.testing.assert_allclose(plane.ecef_to_enu([0.0, WGS84_A_M, 50.0]), [0, 50.0, 100.0], atol=1e-6)
    np.testing.assert_allclose(plane.ecef_to_enu([-10.0, WGS84_A_M - 100, 0.0]), [10.0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(plane.enu_to_ecef([0, 50.0, 100.0]), [0.0, WGS84_A_M, 50.0], atol=1e-6)


@settings(max_examples=200)
@given(st.floats(-500, 500), st.floats(-500, 500), st.floats(-50, 200))
def test_enu_geodetic_round_trip_is_sub_millimetre(e, n, u):
    lat, lon, alt = REF.to_geodetic([e, n, u])
    np.testing.assert_allclose(REF.to_enu(lat, lon, alt), [e, n, u], atol=1e-6)


@settings(max_examples=200)
@given(st.floats(-0.01, 0.01), st.floats(-0.01, 0.01), st.floats(-100, 500))
def test_the_scalar_fast_path_equals_the_array_path(dlat, dlon, alt):
    lat, lon = REF.lat0_deg + dlat, REF.lon0_deg + dlon
    np.testing.assert_allclose(REF.point_to_enu(lat, lon, alt), REF.to_enu(lat, lon, alt), atol=1e-8)


def test_scalar_swap_matches_the_array_conversion():
    assert swap_enu_ned(1.0, 2.0, 3.0) == tuple(enu_to_ned([1.0, 2.0, 3.0])) == (2.0, 1.0, -3.0)
    assert swap_enu_ned(*swap_enu_ned(1.0, 2.0, 3.0)) == (1.0, 2.0, 3.0)


def test_vectorised_over_many_points():
    pts = np.array([[10.0, 20.0, 3.0], [-5.0, 400.0, 0.0], [0.0, 0.0, 0.0]])
    lat, lon, alt = REF.to_geodetic(pts)
    assert lat.shape == (3,)
    np.testing.assert_allclose(REF.to_enu(lat, lon, alt), pts, atol=1e-6)


def test_vehicles_with_separate_origins_share_the_plane():
    # Two vehicles, each with LOCAL_NED origin at its own home 30 m apart, report (0, 0, 0)
    # locally; the common frame still puts them 30 m apart, and each origin is recovered.
    home_b = REF.to_geodetic([30.0, 0.0, 0.0])
    a = REF.to_enu(REF.lat0_deg, REF.lon0_deg, REF.alt0_m)
    b = REF.to_enu(*home_b)
    assert np.linalg.norm(b - a) == pytest.approx(30.0, abs=1e-6)
    origin_b = ned_origin_in_enu(
        b + np.array([0.0, 2.0, 1.0]), [2.0, 0.0, -1.0]
    )  # 2 m north, 1 m up of its home
    np.testing.assert_allclose(origin_b, b, atol=1e-9)
    # A common-frame target 5 m east of B's home is (0, 5, 0) in B's own NED.
    np.testing.assert_allclose(
        enu_to_local_ned(b + np.array([5.0, 0.0, 0.0]), origin_b), [0.0, 5.0, 0.0], atol=1e-9
    )


def test_bad_reference_is_refused():
    with pytest.raises(ValueError, match="not a latitude"):
        LocalTangentPlane(95.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        LocalTangentPlane(float("nan"), 0.0, 0.0)
