"""The emulator's one frame module: ENU <-> NED on the wire, local tangent plane <-> WGS-84.

North must be north and up must be up in what the vehicle publishes, and a ground station
that projects GLOBAL_POSITION_INT onto one tangent plane must recover LOCAL_POSITION_NED.
"""

from __future__ import annotations

import math

import pytest

from sitl import frames, telemetry
from sitl.autopilot import Autopilot
from sitl.flavours import make_flavour
from sitl.frames import Geodetic, TangentPlane


def test_enu_ned_swap_axes_and_flip_z_both_ways():
    assert frames.enu_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert frames.ned_to_enu((2.0, 1.0, -3.0)) == (1.0, 2.0, 3.0)
    v = (0.3, -4.0, 7.5)
    assert frames.ned_to_enu(frames.enu_to_ned(v)) == v


@pytest.mark.parametrize(
    ("yaw_enu", "yaw_ned"),
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, -math.pi)],
)
def test_yaw_east_ccw_vs_north_cw(yaw_enu, yaw_ned):
    assert frames.wrap_pi(frames.yaw_enu_to_ned(yaw_enu) - yaw_ned) == pytest.approx(0.0, abs=1e-12)
    assert frames.wrap_pi(frames.yaw_ned_to_enu(yaw_ned) - yaw_enu) == pytest.approx(0.0, abs=1e-12)
    assert frames.yaw_rate_ned_to_enu(0.5) == -0.5


def test_wrap_pi_is_half_open_and_keeps_angles_already_in_range():
    assert frames.wrap_pi(-math.pi) == math.pi and frames.wrap_pi(math.pi) == math.pi
    assert frames.wrap_pi(3 * math.pi) == pytest.approx(math.pi) and frames.wrap_pi(1e-300) == 1e-300
    for a in (-7.0, -3.5, 0.1, 4.0, 100.0):
        w = frames.wrap_pi(a)
        assert -math.pi < w <= math.pi and math.cos(w) == pytest.approx(math.cos(a))
        assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-12)


def test_attitude_enu_flu_to_ned_frd_keeps_roll_flips_pitch_and_turns_yaw():
    assert frames.attitude_enu_flu_to_ned_frd(0.1, 0.2, 0.0) == pytest.approx((0.1, -0.2, math.pi / 2))
    assert frames.attitude_enu_flu_to_ned_frd(0.0, 0.0, math.pi / 2)[2] == pytest.approx(0.0)
    # Pure yaw rate: r = yawdot; pure roll rate: p = rolldot, whatever the heading.
    assert frames.euler_rates_to_body_frd(0.0, 0.0, 0.0, 0.0, 0.7) == pytest.approx((0.0, 0.0, 0.7))
    assert frames.euler_rates_to_body_frd(0.3, 0.2, 0.5, 0.0, 0.0) == pytest.approx((0.5, 0.0, 0.0))


def test_body_velocity_is_rotated_by_heading_only():
    n, e = frames.body_xy_to_ned(1.0, 0.0, math.pi / 2)  # facing east, forward
    assert (n, e) == pytest.approx((0.0, 1.0), abs=1e-12)
    n, e = frames.body_xy_to_ned(0.0, 1.0, 0.0)  # facing north, right = east
    assert (n, e) == pytest.approx((0.0, 1.0), abs=1e-12)


@pytest.mark.parametrize("lat", [-35.363261, 0.0, 47.397742, 89.9, -89.9])
def test_geodetic_ecef_round_trip(lat):
    for alt in (-100.0, 0.0, 584.0, 9000.0):
        x, y, z = frames.geodetic_to_ecef(lat, 149.16523, alt)
        la, lo, h = frames.ecef_to_geodetic(x, y, z)
        assert la == pytest.approx(lat, abs=1e-10) and lo == pytest.approx(149.16523, abs=1e-10)
        assert h == pytest.approx(alt, abs=1e-6)


def test_tangent_plane_places_offsets_north_east_up_and_back():
    home = Geodetic(-35.363261, 149.165230, 584.0)
    plane = TangentPlane(home)
    lat, lon, _ = plane.to_geodetic((0.0, 1000.0, 0.0))
    assert lat > home.lat_deg and lon == pytest.approx(home.lon_deg, abs=1e-9)
    assert (lat - home.lat_deg) * 110_950 == pytest.approx(1000.0, rel=2e-3)  # ~m per deg at 35 S
    lat, lon, _ = plane.to_geodetic((1000.0, 0.0, 0.0))
    assert lon > home.lon_deg and abs(lat - home.lat_deg) < 1e-6
    for enu in [(3.0, -4.0, 2.0), (1234.5, -987.6, 55.0), (-20_000.0, 15_000.0, 300.0)]:
        back = plane.to_enu(*plane.to_geodetic(enu))
        assert back == pytest.approx(enu, abs=1e-6)


def test_homes_along_east_are_spacing_apart_at_the_same_altitude():
    first = Geodetic(47.397742, 8.545594, 488.0)
    homes = frames.homes_along_east(first, 4, 5.0)
    plane = TangentPlane(first)
    for i, h in enumerate(homes):
        assert h.alt_m == 488.0
        e, n, _ = plane.to_enu(h.lat_deg, h.lon_deg, h.alt_m)
        assert (e, n) == pytest.approx((5.0 * i, 0.0), abs=1e-6)


@pytest.mark.parametrize("bad", [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (0.0, 0.0, math.nan), (math.inf, 0, 0)])
def test_bad_geodetic_is_refused_with_the_value(bad):
    with pytest.raises(ValueError, match=r"latitude|longitude|altitude"):
        Geodetic(*bad)


def test_published_global_position_projects_back_onto_the_local_position():
    home = Geodetic(-35.363261, 149.165230, 584.0)
    ap = Autopilot(1, make_flavour("ardupilot"), home, ready_delay_s=0.0)
    state = [0.0] * 12
    state[0], state[2], state[4] = 300.0, -400.0, 50.0  # east, north, up (m)
    state[1], state[3], state[5] = 1.5, 2.5, -0.5  # m/s
    ap.model.quad.set_state(state)
    gpi = telemetry.global_position_int(ap)
    lpn = telemetry.local_position_ned(ap)
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((-400.0, 300.0, -50.0))
    assert (lpn.vx, lpn.vy, lpn.vz) == pytest.approx((2.5, 1.5, 0.5))
    assert (gpi.vx, gpi.vy, gpi.vz) == (250, 150, 50)  # cm/s, NED
    # 500 m from home the tangent plane is 2 cm above the ellipsoid (d^2 / 2R): the exact
    # transform keeps that, and a ground station projecting back removes it again (below).
    assert abs(gpi.relative_alt - 50_020) <= 1 and gpi.alt - gpi.relative_alt == 584_000
    e, n, u = TangentPlane(home).to_enu(gpi.lat * 1e-7, gpi.lon * 1e-7, gpi.alt / 1000)
    assert (e, n, u) == pytest.approx((300.0, -400.0, 50.0), abs=0.012)  # 1e-7 deg ~ 1.1 cm
