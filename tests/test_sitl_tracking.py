"""The onboard controller flies the airframe: hover, take-off, landing, velocity and position
tracking, limits and anti-windup, yaw, and refusal of non-finite setpoints (limits on)."""

import dataclasses
import math
import random

import pytest

from sitl.frames import wrap_pi
from sitl.quadrotor import Quadrotor, QuadrotorParams
from sitl.shaper import sqrt_controller
from sitl.tracking import Setpoint, TrackingController, TrackingGains

P = QuadrotorParams()
TO = 0.01


def _hover_state(z=2.0, **kw):
    s = [0.0] * 12
    s[4] = z
    for i, v in kw.items():
        s[int(i[1:])] = v
    return s


def _fly(setpoints, seconds, state0=None, rate_hz=100.0, gains=None, params=P, quad=None, ctrl=None):
    """Fly; ``setpoints(t)`` gives the setpoint sent at t (None: send nothing). Returns
    (quad, ctrl, log) with log rows (t after the sample, state, w)."""
    quad = quad or Quadrotor(params, _hover_state() if state0 is None else state0)
    ctrl = ctrl or TrackingController(params, gains)
    every = max(1, round(1.0 / (rate_hz * TO)))
    log = []
    for i in range(round(seconds / TO)):
        if i % every == 0:
            sp = setpoints(i * TO)
            if sp is not None:
                assert ctrl.set_setpoint(sp)
        w = ctrl.update(quad.state)
        assert all(math.isfinite(v) for v in w)
        quad.step(w, TO)
        log.append(((i + 1) * TO, quad.state, w))
    return quad, ctrl, log


def _max(log, f, after=0.0):
    return max(f(s) for t, s, w in log if t >= after)


def _tilt(s):
    return math.acos(math.cos(s[6]) * math.cos(s[8]))


# --- hover, take-off, landing ------------------------------------------------------------------------


def test_position_hold_keeps_altitude_within_10_cm_while_moving_sideways():
    _, _, log = _fly(lambda t: Setpoint(pos_enu=(3.0, -2.0, 2.0)), 8.0)
    assert _max(log, lambda s: abs(s[4] - 2.0)) < 0.1
    assert log[-1][1][0] == pytest.approx(3.0, abs=1e-3) and log[-1][1][2] == pytest.approx(-2.0, abs=1e-3)


def test_no_setpoint_holds_where_it_is():
    _, _, log = _fly(lambda t: None, 5.0, _hover_state(z=4.0))
    assert _max(log, lambda s: math.dist((s[0], s[2], s[4]), (0.0, 0.0, 4.0))) < 1e-9


def test_takes_off_from_the_ground_to_a_position_and_stays():
    quad, _, log = _fly(lambda t: Setpoint(pos_enu=(0.0, 0.0, 2.5)), 6.0, [0.0] * 12)
    assert not quad.landed
    assert quad.position_enu == pytest.approx((0.0, 0.0, 2.5), abs=2e-3)
    assert _max(log, lambda s: s[4]) < 2.5 * 1.05  # no overshoot to speak of
    assert _max(log, lambda s: s[5]) <= P.max_climb_m_s + 1e-6


def test_descends_at_the_commanded_rate_lands_and_stays_landed():
    sp = Setpoint(vel_enu=(0.0, 0.0, -0.8))
    quad, _, log = _fly(lambda t: sp, 5.0, _hover_state(z=2.0))
    assert quad.landed and quad.position_enu[2] == 0.0
    descent = [s[5] for t, s, w in log if 1.0 < t < 2.0]
    assert descent == pytest.approx([-0.8] * len(descent), abs=1e-3)
    assert all(w[0] <= P.weight_n for t, s, w in log[-100:])  # not trying to lift off


def test_velocity_limits_hold_for_excessive_commands():
    _, _, log = _fly(lambda t: Setpoint(vel_enu=(30.0, 40.0, 20.0)), 6.0)
    assert _max(log, lambda s: math.hypot(s[1], s[3])) <= P.max_speed_xy_m_s * 1.01
    assert _max(log, lambda s: s[5]) <= P.max_climb_m_s * 1.01
    _, _, log = _fly(lambda t: Setpoint(vel_enu=(0.0, 0.0, -20.0)), 1.0, _hover_state(z=30.0))
    assert _max(log, lambda s: -s[5]) <= P.max_descent_m_s * 1.01


# --- velocity tracking --------------------------------------------------------------------------------


def test_velocity_setpoint_is_tracked_without_steady_state_error_and_stops_at_zero():
    quad, ctrl, log = _fly(lambda t: Setpoint(vel_enu=(1.5, -1.0, 0.5)), 3.0)
    assert quad.velocity_enu == pytest.approx((1.5, -1.0, 0.5), abs=1e-4)
    quad, _, log = _fly(lambda t: Setpoint(vel_enu=(0.0, 0.0, 0.0)), 3.0, quad=quad, ctrl=ctrl)
    assert quad.velocity_enu == pytest.approx((0.0, 0.0, 0.0), abs=1e-4)
    # velocity-only: nothing pulls it back to where the stop began
    x_stop = log[0][1][0]
    assert quad.position_enu[0] == pytest.approx(x_stop, abs=0.5)


def test_velocity_step_response_is_fast_and_does_not_overshoot():
    _, _, log = _fly(lambda t: Setpoint(vel_enu=(0.5, 0.0, 0.0)), 2.0)
    t90 = next(t for t, s, w in log if s[1] >= 0.45)
    assert t90 < 0.4  # ~0.1 s time constant of k_vel plus the attitude lag
    assert _max(log, lambda s: s[1]) <= 0.5 * 1.02


def test_velocity_only_has_no_position_integrator_to_wind_up():
    """Pushed off course by a long saturated command, it does not come back once it is reachable."""
    quad, ctrl, _ = _fly(lambda t: Setpoint(vel_enu=(50.0, 0.0, 0.0)), 3.0)
    x0 = quad.position_enu[0]
    quad, _, log = _fly(lambda t: Setpoint(vel_enu=(1.0, 0.0, 0.0)), 5.0, quad=quad, ctrl=ctrl)
    assert _max(log, lambda s: s[1], after=4.0) == pytest.approx(1.0, abs=1e-3)
    assert min(s[1] for t, s, w in log) > 0.99  # never slower than commanded: no backlog
    assert quad.position_enu[0] > x0


def _centroid_vel(t):
    """Derivative of the paper's centroid path (4 sin 0.5t, 4 cos 0.25t), m/s."""
    return (2.0 * math.cos(0.5 * t), -math.sin(0.25 * t), 0.0)


def _centroid_acc(t):
    return (-math.sin(0.5 * t), -0.25 * math.cos(0.25 * t), 0.0)


def _vel_rms_error(log, after=3.0):
    e = [math.dist((s[1], s[3], s[5]), _centroid_vel(t)) ** 2 for t, s, w in log if t >= after]
    return math.sqrt(sum(e) / len(e))


@pytest.mark.parametrize("with_acc", [False, True])
def test_a_20_hz_sinusoidal_velocity_command_is_followed_without_lag(with_acc):
    def sp(t):
        return Setpoint(vel_enu=_centroid_vel(t), acc_enu=_centroid_acc(t) if with_acc else None)

    s0 = _hover_state(s1=2.0)
    _, _, log = _fly(sp, 20.0, s0, rate_hz=20.0)
    assert _vel_rms_error(log) < 0.01  # m/s, against the continuous command


def test_without_the_acceleration_estimate_the_loop_lags_but_still_tracks():
    s0 = _hover_state(s1=2.0)
    gains = TrackingGains(estimate_acc_ff=False)
    _, _, log = _fly(lambda t: Setpoint(vel_enu=_centroid_vel(t)), 20.0, s0, rate_hz=20.0, gains=gains)
    assert 0.03 < _vel_rms_error(log) < 0.3  # the ~0.17 s lag of a P velocity loop on a 20 Hz staircase


def test_position_and_velocity_setpoints_follow_the_figure_eight_closely():
    def sp(t):
        return Setpoint(
            pos_enu=(4 * math.sin(0.5 * t), 4 * math.cos(0.25 * t), 2.0), vel_enu=_centroid_vel(t)
        )

    _, _, log = _fly(sp, 20.0, _hover_state(s1=2.0, s2=4.0), rate_hz=20.0)
    err = _max(log, lambda s: 0.0)
    err = max(
        math.dist((s[0], s[2], s[4]), (4 * math.sin(0.5 * t), 4 * math.cos(0.25 * t), 2.0))
        for t, s, w in log
        if t > 1.0
    )
    assert err < 0.01


# --- limits and anti-windup ------------------------------------------------------------------------------


def test_a_5_m_position_step_converges_smoothly_within_the_limits():
    _, _, log = _fly(lambda t: Setpoint(pos_enu=(5.0, 0.0, 2.0)), 6.0)
    assert _max(log, lambda s: s[0]) < 5.0 * 1.01  # overshoot < 1 %
    assert log[-1][1][0] == pytest.approx(5.0, abs=1e-3)
    assert _max(log, _tilt) <= P.max_tilt_rad
    assert _max(log, lambda s: abs(s[9])) <= P.max_rate_rad_s * 1.001
    assert _max(log, lambda s: abs(s[4] - 2.0)) < 0.1


def test_a_3_m_s_velocity_step_converges_without_overshoot():
    _, _, log = _fly(lambda t: Setpoint(vel_enu=(0.0, 3.0, 0.0)), 3.0)
    assert _max(log, lambda s: s[3]) <= 3.0 * 1.01
    assert log[-1][1][3] == pytest.approx(3.0, abs=1e-3)
    assert _max(log, _tilt) <= P.max_tilt_rad


def test_the_literal_dead_beat_controller_would_ask_the_impossible():
    """Why the limits exist: a 5 cm offset asks for >1e4 rad/s^2 in the first sample (vectors' trial 1)."""
    ctrl = TrackingController(QuadrotorParams.unlimited(), limits=False)
    s = _hover_state(z=2.04)
    s[0], s[2] = 0.05, -0.03
    w = ctrl.step_reference(s, (0, 0, 2), (0.02, 0, 2), 0.0, 0.0)
    assert abs(w[1]) > 1e4 or abs(w[2]) > 1e4
    limited = TrackingController(P).step_reference(s, (0, 0, 2), (0.02, 0, 2), 0.0, 0.0)
    assert abs(limited[1]) <= P.max_ang_acc_rad_s2 and abs(limited[2]) <= P.max_ang_acc_rad_s2


def test_random_setpoints_at_20_hz_never_make_it_diverge():
    rng = random.Random(7)
    quad, ctrl = Quadrotor(P, _hover_state(z=5.0)), TrackingController(P)
    for _ in range(60):
        kind = rng.random()
        if kind < 0.35:
            sp = Setpoint(pos_enu=(rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(0, 20)))
        elif kind < 0.7:
            sp = Setpoint(
                vel_enu=tuple(rng.uniform(-15, 15) for _ in range(3)), yaw_rate_rad_s=rng.uniform(-3, 3)
            )
        elif kind < 0.9:
            sp = Setpoint(
                pos_enu=tuple(rng.uniform(-5, 5) for _ in range(3)),
                vel_enu=tuple(rng.uniform(-5, 5) for _ in range(3)),
                acc_enu=tuple(rng.uniform(-20, 20) for _ in range(3)),
                yaw_rad=rng.uniform(-4, 4),
            )
        else:
            sp = None
        quad, ctrl, log = _fly(
            lambda t, sp=sp: sp, 0.05 * rng.randint(1, 40), quad=quad, ctrl=ctrl, rate_hz=20.0
        )
        assert _max(log, _tilt) < P.max_tilt_rad + math.radians(5)
        assert _max(log, lambda s: math.hypot(s[1], s[3])) < P.max_speed_xy_m_s * 1.05
    # and it still settles when finally told to hold
    quad, _, _ = _fly(lambda t: Setpoint(pos_enu=(0.0, 0.0, 3.0)), 25.0, quad=quad, ctrl=ctrl)
    assert quad.position_enu == pytest.approx((0.0, 0.0, 3.0), abs=1e-3)


# --- yaw ------------------------------------------------------------------------------------------------


def test_yaw_turns_the_short_way_across_pi_and_settles():
    _, _, log = _fly(lambda t: Setpoint(pos_enu=(0.0, 0.0, 2.0), yaw_rad=-3.0), 4.0, _hover_state(s10=3.0))
    assert all(abs(s[10]) > 2.9 for t, s, w in log)  # never swung through zero
    assert wrap_pi(log[-1][1][10] + 3.0) == pytest.approx(0.0, abs=1e-3)


def test_yaw_rate_setpoint_is_tracked():
    quad, _, _ = _fly(lambda t: Setpoint(vel_enu=(0.0, 0.0, 0.0), yaw_rate_rad_s=-0.7), 3.0)
    assert quad.angle_rates[2] == pytest.approx(-0.7, abs=1e-4)


def test_large_yaw_step_respects_the_yaw_rate_limit():
    _, _, log = _fly(lambda t: Setpoint(pos_enu=(0.0, 0.0, 2.0), yaw_rad=3.0), 4.0)
    assert _max(log, lambda s: abs(s[11])) <= P.max_yaw_rate_rad_s * 1.001
    assert _max(log, lambda s: s[10]) <= 3.0 + 0.01


# --- untrusted setpoints -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        Setpoint(pos_enu=(math.nan, 0.0, 2.0)),
        Setpoint(vel_enu=(0.0, math.inf, 0.0)),
        Setpoint(vel_enu=(1.0, 0.0, 0.0), acc_enu=(0.0, 0.0, -math.inf)),
        Setpoint(pos_enu=(0.0, 0.0, 2.0), yaw_rad=math.nan),
        Setpoint(vel_enu=(0.0, 0.0, 0.0), yaw_rate_rad_s=math.inf),
        Setpoint(pos_enu=(1e300, 0.0, 0.0)),
        Setpoint(acc_enu=(1.0, 0.0, 0.0)),
    ],
)
def test_a_bad_setpoint_is_refused_and_never_integrated(bad):
    good = Setpoint(vel_enu=(1.0, 0.5, 0.0))
    ref_quad, _, _ = _fly(lambda t: good, 2.0)
    ctrl = TrackingController(P)
    ctrl.set_setpoint(good)
    quad = Quadrotor(P, _hover_state())
    for i in range(200):
        if i % 5 == 2:
            assert not ctrl.set_setpoint(bad)
            assert ctrl.setpoint is good
        quad.step(ctrl.update(quad.state), TO)
    assert quad.state == ref_quad.state


def test_setpoint_with_wrong_length_is_a_programming_error():
    with pytest.raises(ValueError, match="pos_enu"):
        Setpoint(pos_enu=(1.0, 2.0))


def test_gains_out_of_range_name_the_field():
    with pytest.raises(ValueError, match="k_vel"):
        TrackingGains(k_vel=1.0)
    with pytest.raises(ValueError, match="period_s"):
        TrackingGains(period_s=0.0)


@pytest.mark.parametrize(
    "sp",
    [Setpoint(pos_enu=(5.0, -2.0, 3.0)), Setpoint(vel_enu=(2.0, 1.0, 0.5)), None, Setpoint(yaw_rad=1.0)],
)
def test_re_sending_the_same_setpoint_at_20_hz_changes_nothing(sp):
    def fly(resend_every):
        quad, ctrl = Quadrotor(P, _hover_state(s1=1.5, s3=-1.0)), TrackingController(P)
        for i in range(400):
            if i == 0 or (resend_every and i % resend_every == 0):
                assert ctrl.set_setpoint(sp)
            quad.step(ctrl.update(quad.state), TO)
        return quad.state

    assert fly(resend_every=5) == fly(resend_every=0)


def test_the_vertical_braking_curve_uses_the_limit_of_the_direction_it_decelerates_in():
    # Closing on a target above means braking a climb, i.e. accelerating downwards (and the
    # reverse below): with 1 m/s^2 down and 5 m/s^2 up the approach from below must be gentler.
    P = dataclasses.replace(QuadrotorParams(), max_accel_up_m_s2=5.0, max_accel_down_m_s2=1.0)
    ctrl = TrackingController(P)
    g = ctrl.gains
    kp, f = (1.0 - g.k_pos) / g.period_s, g.brake_fraction
    up = ctrl._position_feedback(0.0, 0.0, 2.0)[2]
    down = ctrl._position_feedback(0.0, 0.0, -2.0)[2]
    assert up == pytest.approx(sqrt_controller(2.0, kp, f * 1.0))
    assert down == pytest.approx(-sqrt_controller(2.0, kp, f * 5.0))
    assert 0.0 < up < -down
