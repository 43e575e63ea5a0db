"""The square-root braking curve on eq. 21's corrections (formation/braking.py) and its use in a
tick: the gain near the reference, bounded deceleration far from it, priority kept."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_fly_helpers import PAPER

from gcs_formation.formation import direct, inverse
from gcs_formation.formation.braking import braking_scale, sqrt_curve
from gcs_formation.mission import load_mission
from gcs_formation.station.tick import FormationTick

MISSION = load_mission(PAPER)


def test_linear_near_zero_and_continuous_with_the_same_slope_at_the_join():
    lam, a = 2.5, 1.5
    join = a / lam**2
    assert sqrt_curve(0.1, lam, a) == pytest.approx(0.25)
    left, right = sqrt_curve(join * (1 - 1e-9), lam, a), sqrt_curve(join * (1 + 1e-9), lam, a)
    assert left == pytest.approx(right, rel=1e-6) == pytest.approx(a / lam)
    h = 1e-6
    slope = (sqrt_curve(join + h, lam, a) - sqrt_curve(join, lam, a)) / h
    assert slope == pytest.approx(lam, rel=1e-3)


@given(st.floats(0.01, 20.0), st.floats(0.3, 5.0), st.floats(0.2, 5.0))
def test_approaching_on_the_curve_never_decelerates_faster_than_accel(d, lam, a):
    # along the curve, v = s(D) and dD/dt = -v, so the deceleration is v * ds/dD
    h = 1e-7 * max(d, 1.0)
    v = sqrt_curve(d, lam, a)
    dsdd = (sqrt_curve(d + h, lam, a) - sqrt_curve(d - h, lam, a)) / (2 * h)
    assert v * dsdd <= a * (1 + 1e-4) + 1e-9
    assert v <= lam * d + 1e-12  # never faster than eq. 21's own correction


def test_scale_is_one_near_the_reference_and_set_by_the_farthest_vehicle():
    lam, a = 2.5, 1.5
    near = np.array([[0.5, 0, 0], [0, 0.2, 0], [0, 0, 0.1]])  # distances 0.2, 0.08, 0.04 m < 0.24 m
    assert braking_scale(near, lam, a) == 1.0
    far = np.array([[7.5, 0, 0], [0, 0.2, 0], [0, 0, 0.1]])  # R1 3 m away
    k = braking_scale(far, lam, a)
    assert k == pytest.approx(sqrt_curve(3.0, lam, a) / 7.5)
    assert 0 < k < 0.5
    assert braking_scale(np.zeros((3, 3)), lam, a) == 1.0
    with pytest.raises(ValueError, match="must be > 0"):
        braking_scale(far, lam, 0.0)


def test_at_the_start_of_the_paper_mission_the_corrections_are_braked_and_the_priority_kept():
    x0 = np.array([0, 0, 2.0, 3, 0, 2.0, 0, 3, 2.0])  # paper start at the take-off altitude
    plain = FormationTick(MISSION, max_speed_m_s=100.0).command(0.0, x0)
    braked = FormationTick(MISSION, max_speed_m_s=100.0, braking_accel_m_s2=1.5).command(0.0, x0)
    assert plain.correction_scale == 1.0
    assert 0.2 < braked.correction_scale < 0.6
    # ff + k * correction: the braked command lies between the reference rates and eq. 21
    ref = MISSION.reference(0.0, min_altitude_m=MISSION.min_altitude_m)
    ff = FormationTick(MISSION, max_speed_m_s=100.0)._free.step(x0, direct(x0), ref.qdot_d).xdot_d
    k = braked.correction_scale
    np.testing.assert_allclose(
        braked.velocity_enu.reshape(9), ff + k * (plain.velocity_enu.reshape(9) - ff), atol=1e-9
    )
    # the centroid still moves with its reference's rate plus k times its correction (J2 xdot)
    centroid_rate = braked.velocity_enu.mean(axis=0)
    np.testing.assert_allclose(
        centroid_rate, ref.qdot_d[0:3] + k * MISSION.lambda2 * braked.control.error[0:3], atol=1e-9
    )


def test_on_the_reference_the_braked_tick_is_eq_21_exactly():
    t = 7.3
    ref = MISSION.reference(t, min_altitude_m=MISSION.min_altitude_m)
    x = inverse(ref.q_d) + 0.01 * np.sin(np.arange(9.0))  # 1 cm off: well inside the linear zone
    a = FormationTick(MISSION, max_speed_m_s=3.0).command(t, x)
    b = FormationTick(MISSION, max_speed_m_s=3.0, braking_accel_m_s2=1.5).command(t, x)
    assert b.correction_scale == 1.0
    np.testing.assert_allclose(a.velocity_enu, b.velocity_enu, atol=1e-12)
    assert math.isclose(a.control.speed_scale, b.control.speed_scale)


def test_a_bad_braking_accel_is_refused():
    with pytest.raises(ValueError, match="braking_accel_m_s2"):
        FormationTick(MISSION, braking_accel_m_s2=-1.0)
