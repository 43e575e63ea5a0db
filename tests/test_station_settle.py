"""Before LAND the formation must be settled on its final reference (station/settle.py): every
vehicle close to its final position and slow, without a break for hold_s; or the timeout."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.station.settle import SettleTolerance, SettleWatch

REF = np.array([[1.85, 0.0, 1.0], [-0.92, 1.15, 1.0], [-0.92, -1.15, 1.0]])
STILL = np.zeros((3, 3))
TOL = SettleTolerance(position_m=0.02, speed_m_s=0.05, drift_m_s=0.01, hold_s=0.5, timeout_s=10.0)
# (speed_m_s 0.05 here, so that a fast sample shows; the default is a gross 0.1)


def test_settles_only_after_holding_inside_the_tolerance_for_hold_s():
    w = SettleWatch(TOL, start_s=20.0)
    x = REF + np.array([[0.01, 0, 0], [0, 0, 0], [0, -0.01, 0]])
    assert not w.update(20.0, x, REF, STILL).settled
    assert not w.update(20.45, x, REF, STILL).settled
    st = w.update(20.5, x, REF, STILL)
    assert st.settled and not st.timed_out and abs(st.worst_position_m - 0.01) < 1e-12


def test_a_vehicle_too_far_or_too_fast_restarts_the_hold():
    w = SettleWatch(TOL, start_s=20.0)
    w.update(20.0, REF, REF, STILL)
    fast = STILL.copy()
    fast[1] = [0.0, 0.06, 0.0]
    assert not w.update(20.3, REF, REF, fast).settled  # R2 at 0.06 m/s
    assert not w.update(20.6, REF, REF, STILL).settled  # the hold restarted at 20.6
    far = REF.copy()
    far[2, 0] += 0.021
    assert not w.update(21.2, far, REF, STILL).settled
    assert not w.update(21.5, REF, REF, STILL).settled
    assert w.update(22.0, REF, REF, STILL).settled


def test_never_settling_times_out_after_timeout_s():
    w = SettleWatch(TOL, start_s=20.0)
    far = REF + 0.5
    st = w.update(29.9, far, REF, STILL)
    assert not st.settled and not st.timed_out
    st = w.update(30.0, far, REF, STILL)
    assert st.timed_out and not st.settled and st.worst_position_m > 0.8


def test_non_finite_positions_never_count_as_settled():
    w = SettleWatch(TOL, start_s=0.0)
    bad = REF.copy()
    bad[0, 0] = np.nan
    for t in (0.0, 0.5, 1.0):
        assert not w.update(t, bad, REF, STILL).settled


def test_a_slow_steady_drift_is_not_settled_but_noisy_velocities_are():
    tol = SettleTolerance(position_m=0.02, speed_m_s=0.1, drift_m_s=0.01, hold_s=1.0, timeout_s=10.0)
    drifting, noisy = SettleWatch(tol, 0.0), SettleWatch(tol, 0.0)
    start = REF + np.array([0.0, 0.015, 0.0])
    results_d, results_n = [], []
    for k in range(60):  # 3 s at 20 Hz
        t = 0.05 * k
        x = start + np.array([0.0, -0.012 * t, 0.0])  # sliding south at 1.2 cm/s, through the reference
        results_d.append(drifting.update(t, x, REF, np.zeros((3, 3))))
        # still, but the reported velocities carry an offset (as ArduCopter SITL's do)
        results_n.append(noisy.update(t, REF, REF, np.full((3, 3), 0.035)))
    assert not any(r.settled for r in results_d[:40])
    assert results_d[39].worst_drift_m_s == pytest.approx(0.012, rel=1e-6)
    first = next(k for k, r in enumerate(results_n) if r.settled)
    assert first == 20  # after hold_s = 1 s of samples
    assert results_n[first].worst_drift_m_s == 0.0
