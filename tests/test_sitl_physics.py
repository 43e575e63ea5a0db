"""The emulated airframe: eq. 40's sign facts, ground contact, actuator limits, attitude for MAVLink."""

import dataclasses
import math

import pytest

from sitl.frames import wrap_pi
from sitl.quadrotor import (
    Quadrotor,
    QuadrotorParams,
    attitude_enu_flu,
    attitude_ned_frd,
    body_rates_frd,
    derivative,
)

P = QuadrotorParams()
HOVER = P.weight_n


def _state(z=2.0, phi=0.0, theta=0.0, psi=0.0, **rates):
    s = [0.0] * 12
    s[4], s[6], s[8], s[10] = z, phi, theta, psi
    s[7], s[9], s[11] = rates.get("phid", 0.0), rates.get("thetad", 0.0), rates.get("psid", 0.0)
    return s


def _fly(quad, w, seconds, dt=0.01):
    zs = []
    for _ in range(round(seconds / dt)):
        quad.step(w, dt)
        zs.append(quad.position_enu[2])
    return zs


# --- eq. 40 sign facts (SPEC §5) ---------------------------------------------------------------


def test_positive_theta_accelerates_toward_minus_x():
    quad = Quadrotor(P, _state(theta=0.2))
    quad.step((HOVER / math.cos(0.2), 0.0, 0.0, 0.0), 0.1)
    vx, vy, vz = quad.velocity_enu
    assert vx < -0.1 and abs(vy) < 1e-12 and abs(vz) < 1e-9


def test_positive_phi_accelerates_toward_plus_y():
    quad = Quadrotor(P, _state(phi=0.2))
    quad.step((HOVER / math.cos(0.2), 0.0, 0.0, 0.0), 0.1)
    vx, vy, vz = quad.velocity_enu
    assert vy > 0.1 and abs(vx) < 1e-12 and abs(vz) < 1e-9


def test_yaw_does_not_enter_the_translation():
    a = derivative(_state(theta=0.1, phi=-0.2, psi=0.0), (12.0, 0, 0, 0), P)
    b = derivative(_state(theta=0.1, phi=-0.2, psi=2.5), (12.0, 0, 0, 0), P)
    assert a[:6] == b[:6]


def test_hover_thrust_holds_still_in_the_air():
    quad = Quadrotor(P, _state(z=3.0))
    _fly(quad, (HOVER, 0.0, 0.0, 0.0), 5.0)
    assert quad.position_enu == pytest.approx((0.0, 0.0, 3.0), abs=1e-9)
    assert not quad.landed


def test_sub_steps_converge_to_the_same_answer():
    s0 = _state(z=5.0, phi=0.1, theta=-0.2, phid=1.0, thetad=-2.0, psid=0.5)
    w = (14.0, 30.0, -20.0, 3.0)
    coarse = Quadrotor(P, s0)
    coarse.step(w, 0.01)
    fine = Quadrotor(dataclasses.replace(P, physics_dt_s=0.0001), s0)
    fine.step(w, 0.01)
    assert max(abs(a - b) for a, b in zip(coarse.state, fine.state, strict=True)) < 1e-8


def test_psi_stays_wrapped():
    quad = Quadrotor(P, _state(z=10.0, psi=3.1, psid=2.0))
    quad.step((HOVER, 0.0, 0.0, 0.0), 0.1)
    assert -math.pi < quad.attitude[2] <= math.pi
    assert quad.attitude[2] == pytest.approx(wrap_pi(3.1 + 0.2))


# --- actuator limits ---------------------------------------------------------------------------


def test_thrust_and_angular_acceleration_are_clamped():
    quad = Quadrotor(P, _state(z=10.0))
    quad.step((1e6, 1e6, -1e6, 1e6), 0.01)
    assert quad.last_w == (P.max_thrust_n, P.max_ang_acc_rad_s2, -P.max_ang_acc_rad_s2, P.max_yaw_acc_rad_s2)
    assert quad.velocity_enu[2] == pytest.approx((P.max_thrust_n / P.mass_kg - P.g_m_s2) * 0.01, rel=1e-3)
    quad.step((-50.0, 0.0, 0.0, 0.0), 0.01)
    assert quad.last_w[0] == P.min_thrust_n  # rotors cannot pull


def test_non_finite_input_is_refused_and_the_state_kept():
    quad = Quadrotor(P, _state(z=3.0))
    before = quad.state
    for bad in ((math.nan, 0, 0, 0), (HOVER, math.inf, 0, 0)):
        with pytest.raises(ValueError, match="finite"):
            quad.step(bad, 0.01)
    assert quad.state == before


@pytest.mark.parametrize(
    ("state", "match"),
    [
        ([0.0] * 11, "expected 12"),
        ([0.0] * 4 + [-0.1] + [0.0] * 7, r"z, ENU up"),
        ([math.nan] * 12, "finite"),
    ],
)
def test_bad_initial_state_names_the_problem(state, match):
    with pytest.raises(ValueError, match=match):
        Quadrotor(P, state)


def test_bad_params_name_the_field():
    with pytest.raises(ValueError, match="max_tilt_rad"):
        QuadrotorParams(max_tilt_rad=2.0)
    with pytest.raises(ValueError, match="thrust_to_weight"):
        QuadrotorParams(thrust_to_weight=0.9)
    with pytest.raises(ValueError, match="mass_kg"):
        QuadrotorParams(mass_kg=math.nan)


# --- ground contact ------------------------------------------------------------------------------


def test_dropped_from_1_m_never_goes_below_ground_and_lands():
    quad = Quadrotor(P, _state(z=1.0))
    assert not quad.landed and not quad.in_contact
    zs = _fly(quad, (0.0, 0.0, 0.0, 0.0), 1.0)
    assert min(zs) >= 0.0
    assert quad.landed and quad.on_ground
    assert quad.state == (0.0,) * 12
    # 4.43 m/s: a 1 m fall under standard gravity (a literal, so that the default g is pinned too).
    assert quad.last_touchdown_speed_m_s == pytest.approx(math.sqrt(2 * 9.81 * 1.0), rel=0.02)


def test_touchdown_levels_the_vehicle_and_keeps_position_and_heading():
    s0 = _state(z=0.2, phi=0.3, theta=-0.2, psi=1.0, phid=1.0)
    s0[1], s0[3] = 1.0, -2.0
    quad = Quadrotor(P, s0)
    _fly(quad, (0.0, 0.0, 0.0, 0.0), 1.0)
    s = quad.state
    assert quad.landed
    assert [s[i] for i in (1, 3, 4, 5, 6, 7, 8, 9, 11)] == [0.0] * 9  # level, at rest, z = 0
    assert s[10] == pytest.approx(1.0, abs=0.02)  # it kept yawing only while airborne
    assert 0.0 < s[0] < 0.3 and -0.6 < s[2] < 0.0  # slid no further once down


def test_on_the_ground_without_enough_thrust_it_stays_put():
    quad = Quadrotor(P)
    assert quad.landed and quad.on_ground
    for w in ((0.0, 0.0, 0.0, 0.0), (HOVER, 50.0, -50.0, 5.0), (0.99 * HOVER, 0.0, 0.0, 0.0)):
        _fly(quad, w, 1.0)
        assert quad.state == (0.0,) * 12
        assert quad.landed


def test_takes_off_when_thrust_exceeds_weight_and_landed_clears_with_height():
    quad = Quadrotor(P)
    quad.step((1.2 * HOVER, 0.0, 0.0, 0.0), 0.01)
    assert not quad.on_ground and quad.position_enu[2] > 0.0
    assert quad.landed  # below landed_clear_m: still counts as landed
    zs = _fly(quad, (1.2 * HOVER, 0.0, 0.0, 0.0), 1.0)
    assert zs[-1] > P.landed_clear_m and not quad.landed


def test_at_ground_level_with_thrust_near_weight_it_skims_and_lands_when_thrust_drops():
    s0 = _state(z=0.05, theta=-0.1)  # tilted toward +x, a little above the ground
    s0[1], s0[5] = 2.0, -0.5
    quad = Quadrotor(P, s0)
    _fly(quad, (HOVER, 0.0, 0.0, 0.0), 1.0)  # vertical thrust c(0.1) m g: sinks to z = 0, then skims
    assert quad.in_contact and not quad.on_ground and not quad.landed
    assert quad.position_enu[2] == 0.0 and quad.velocity_enu[2] == 0.0
    assert quad.velocity_enu[0] > 2.0 and quad.position_enu[0] > 2.0  # still flying east
    assert quad.last_touchdown_speed_m_s > 0.5
    _fly(quad, (0.8 * HOVER, 0.0, 0.0, 0.0), 0.02)
    assert quad.landed and quad.on_ground and quad.velocity_enu == (0.0, 0.0, 0.0)
    assert quad.attitude[:2] == (0.0, 0.0)


def test_a_large_dt_is_split_into_sub_steps_and_still_lands():
    quad = Quadrotor(P, _state(z=1.0))
    quad.step((0.0, 0.0, 0.0, 0.0), 2.0)
    assert quad.landed and quad.position_enu[2] == 0.0


# --- attitude for MAVLink ATTITUDE (NED world, FRD body) ---------------------------------------------

NORTH = math.pi / 2  # paper's psi (ENU, from east, counter-clockwise) of a vehicle facing north


def _accel_enu(state):
    """Translational acceleration (ENU) of a state at hover thrust."""
    d = derivative(state, (HOVER, 0.0, 0.0, 0.0), P)
    return d[1], d[3]


def test_ned_positive_pitch_is_nose_up_and_accelerates_backwards():
    for psi, back in ((NORTH, (0.0, -1.0)), (0.0, (-1.0, 0.0)), (-2.0, (-math.cos(-2.0), -math.sin(-2.0)))):
        for s in (_state(theta=0.2, psi=psi), _state(theta=-0.2, psi=psi), _state(phi=0.2, psi=psi)):
            _, pitch, _ = attitude_ned_frd(s)
            ax, ay = _accel_enu(s)
            along_back = ax * back[0] + ay * back[1]
            if abs(pitch) > 1e-6:
                assert math.copysign(1.0, pitch) == math.copysign(1.0, along_back), (psi, s, pitch)
            else:
                assert abs(along_back) < 1e-9


def test_ned_positive_roll_accelerates_to_the_right():
    s = _state(theta=-0.2, psi=NORTH)  # facing north, thrust tilted east (paper: theta < 0 -> +x)
    roll, pitch, yaw = attitude_ned_frd(s)
    assert roll == pytest.approx(0.2, abs=1e-12) and pitch == pytest.approx(0.0, abs=1e-12)
    assert yaw == pytest.approx(0.0, abs=1e-12)
    ax, ay = _accel_enu(s)
    assert ax > 0.5 and abs(ay) < 1e-12  # right of north is east


def test_ned_yaw_is_heading_from_north_clockwise():
    for psi, heading in (
        (NORTH, 0.0),
        (0.0, NORTH),
        (math.pi, -NORTH),
        (-NORTH, math.pi),
        (math.pi / 4, math.pi / 4),
    ):
        assert attitude_ned_frd(_state(psi=psi))[2] == pytest.approx(heading, abs=1e-12)


def _rot_zyx(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


@pytest.mark.parametrize("seed", range(8))
def test_ned_attitude_puts_the_thrust_where_the_paper_does(seed):
    """-z_body (FRD) in NED equals the paper's thrust axis [-s(th), c(th)s(ph), c(th)c(ph)] (ENU)."""
    r = [math.sin(7.1 * seed + k) for k in range(3)]
    phi, theta, psi = 0.6 * r[0], 0.6 * r[1], 3.0 * r[2]
    roll, pitch, yaw = attitude_ned_frd(_state(phi=phi, theta=theta, psi=psi))
    R = _rot_zyx(roll, pitch, yaw)
    up_ned = (-R[0][2], -R[1][2], -R[2][2])
    d_enu = (-math.sin(theta), math.cos(theta) * math.sin(phi), math.cos(theta) * math.cos(phi))
    assert up_ned == pytest.approx((d_enu[1], d_enu[0], -d_enu[2]), abs=1e-12)
    # and the nose points along the paper's heading when level
    roll0, pitch0, yaw0 = attitude_ned_frd(_state(psi=psi))
    assert (roll0, pitch0) == (0.0, 0.0) and yaw0 == pytest.approx(wrap_pi(math.pi / 2 - psi))


def test_enu_attitude_is_minus_the_paper_angles_to_first_order():
    roll, pitch, yaw = attitude_enu_flu(0.01, 0.02, 0.0)
    assert roll == pytest.approx(-0.01, rel=1e-3) and pitch == pytest.approx(-0.02, rel=1e-3) and yaw == 0.0


@pytest.mark.parametrize("seed", range(6))
def test_body_rates_match_the_rotation_rate(seed):
    r = [math.sin(3.3 * seed + k) for k in range(6)]
    s = _state(phi=0.5 * r[0], theta=0.5 * r[1], psi=3.0 * r[2], phid=r[3], thetad=-2 * r[4], psid=r[5])
    h = 1e-5
    s1 = list(s)
    for i in (6, 8, 10):
        s1[i] += h * s[i + 1]
    R0, R1 = _rot_zyx(*attitude_ned_frd(s)), _rot_zyx(*attitude_ned_frd(s1))
    # R0^T dR/dt = [w]x, w = (p, q, r) about the FRD body axes
    W = [[sum(R0[k][i] * (R1[k][j] - R0[k][j]) / h for k in range(3)) for j in range(3)] for i in range(3)]
    p, q, rr = body_rates_frd(s)
    assert (W[2][1], W[0][2], W[1][0]) == pytest.approx((p, q, rr), abs=1e-4)
