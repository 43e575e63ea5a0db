"""Integral action per vehicle (station/integral.py) and the controlled descent's reference
(station/tick.py FormationTick.descend): a bias in a vehicle's velocity loop is removed, a
transient far from the reference winds nothing up, and the descent ramps the centroid down."""

from __future__ import annotations

import numpy as np
import pytest
from test_fly_helpers import PAPER

from gcs_formation.mission import load_mission
from gcs_formation.station.integral import VehicleIntegral
from gcs_formation.station.tick import FormationTick

REF = np.array([[1.85, 0.0, 1.0], [-0.92, 1.15, 1.0], [-0.92, -1.15, 1.0]])


def test_a_velocity_bias_is_removed_by_the_integral_and_left_as_a_steady_error_without_it():
    lam, dt = 2.5, 0.05
    bias = np.array([[0.4, 0.0, 0.0], [0.0, -0.3, 0.0], [0.0, 0.0, 0.0]])  # m/s the vehicle adds
    finals = {}
    for name, integral in (("P", None), ("PI", VehicleIntegral(lam**2 / 4))):
        x = REF.copy()
        for _ in range(400):  # 20 s, each vehicle x' = v_cmd + bias
            v = lam * (REF - x)
            if integral is not None:
                v = v + integral.update(x, REF, dt)
            x = x + dt * (v + bias)
        finals[name] = np.linalg.norm(x - REF, axis=1)
    assert finals["P"][0] == pytest.approx(0.4 / lam, rel=0.02)  # bias / lambda
    assert finals["PI"].max() < 0.005
    np.testing.assert_allclose(integral.value, -bias, atol=0.005)


def test_far_from_the_reference_nothing_is_integrated_and_the_value_is_clamped():
    w = VehicleIntegral(1.5, window_m=0.3, limit_m_s=0.5)
    far = REF + np.array([1.0, 0.0, 0.0])
    for _ in range(100):
        w.update(far, REF, 0.05)
    assert np.all(w.value == 0.0)
    near = REF + np.array([[0.29, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    for _ in range(1000):
        w.update(near, REF, 0.05)
    assert np.linalg.norm(w.value[0]) == pytest.approx(0.5)  # clamped
    assert np.all(w.value[1:] == 0.0)
    held = w.value.copy()
    w.update(near, REF, 0.0)  # dt 0 (frozen): the value still applies, unchanged
    np.testing.assert_array_equal(w.value, held)
    with pytest.raises(ValueError):
        VehicleIntegral(0.0)


def test_the_descent_ramps_the_centroid_down_to_below_the_ground_and_stays():
    mission = load_mission(PAPER)
    tick = FormationTick(mission, max_speed_m_s=3.0)
    before = tick.reference(20.0)
    assert before.q_d[2] == pytest.approx(1.0)  # floored at min_altitude_m (level triangle)
    tick.descend(20.0, 0.5, -0.3)
    r = tick.reference(21.0)
    assert r.q_d[2] == pytest.approx(0.5) and r.qdot_d[2] == pytest.approx(-0.5)
    np.testing.assert_array_equal(r.q_d[3:], before.q_d[3:])  # shape, orientation, x-y kept
    np.testing.assert_array_equal(r.q_d[:2], before.q_d[:2])
    end = tick.reference(30.0)
    assert end.q_d[2] == pytest.approx(-0.3) and end.qdot_d[2] == 0.0


def test_nothing_is_integrated_until_every_vehicle_has_been_near_for_settle_s():
    w = VehicleIntegral(1.5, window_m=0.3, gate_m=0.5, settle_s=1.0)
    near = REF + np.array([0.2, 0.0, 0.0])
    one_far = near.copy()
    one_far[2, 1] += 0.6  # R3 still arriving: the transient is not over
    for _ in range(40):
        w.update(one_far, REF, 0.05)
    assert np.all(w.value == 0.0)
    for _ in range(19):  # 0.95 s near: not yet
        w.update(near, REF, 0.05)
    assert np.all(w.value == 0.0)
    w.update(near, REF, 0.05)
    w.update(near, REF, 0.05)
    assert w.value[0, 0] < 0.0  # toward the reference (x_ref - x = -0.2 m)
    held = w.value.copy()
    w.update(one_far, REF, 0.05)  # a new transient: frozen again, not reset
    np.testing.assert_array_equal(w.value, held)


def test_past_the_end_the_reference_holds_where_the_mission_ended_with_zero_rates():
    mission = load_mission(PAPER)
    tick = FormationTick(mission, max_speed_m_s=3.0)
    end = tick.reference(mission.end_s)
    for t in (mission.end_s + 0.5, mission.end_s + 9.0):
        r = tick.reference(t)
        np.testing.assert_array_equal(r.q_d, end.q_d)
        assert not r.qdot_d.any() and not r.qddot_d.any()
        assert not r.q_d.flags.writeable and not r.qdot_d.flags.writeable
