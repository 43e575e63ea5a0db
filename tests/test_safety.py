"""Safety rules (pure): speed clamp, geofence, spacing, link-loss policy on simulated time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_formation.station.safety import LinkAction, LinkLossPolicy, geofence_breaches, limit_speed, too_close


def test_limit_speed_scales_each_vehicle_to_the_limit_keeping_its_direction():
    v = np.array([[3.0, 4.0, 0.0], [0.3, 0.4, 0.0], [0.0, 0.0, -12.0]])
    assert limit_speed(v, 2.5)
    assert np.allclose(np.linalg.norm(v, axis=1), [2.5, 0.5, 2.5])
    assert np.allclose(v[0], [1.5, 2.0, 0.0]) and np.allclose(v[2], [0, 0, -2.5])


def test_limit_speed_leaves_slow_commands_alone_and_zeroes_non_finite_ones():
    v = np.array([[1.0, 0.0, 0.0], [math.nan, 0.0, 0.0], [0.0, math.inf, 0.0]])
    assert limit_speed(v, 3.0)
    assert np.array_equal(v, [[1, 0, 0], [0, 0, 0], [0, 0, 0]])
    w = np.array([[1.0, 0.0, 0.0]] * 3)
    assert not limit_speed(w, None) and not limit_speed(w, 3.0)


def test_geofence_flags_horizontal_distance_and_ceiling_per_vehicle():
    p = [[14.0, 0.0, 2.0], [12.0, 9.0, 2.0], [0.0, 0.0, 10.5]]  # R2 exactly on the 15 m fence: inside
    assert [(x.vehicle, x.what) for x in geofence_breaches(p, 15.0, 10.0)] == [(2, "altitude")]
    p[1] = [12.0, 9.1, 2.0]  # 15.06 m from the origin
    b = geofence_breaches(p, 15.0, 10.0)
    assert [(x.vehicle, x.what) for x in b] == [(1, "horizontal"), (2, "altitude")]
    assert "15.06 m from the world origin (geofence 15 m)" in b[0].describe("R2")
    assert "10.50 m altitude (geofence ceiling 10 m)" in b[1].describe("R3")
    # The same breaches from rows of floats (the lean tick's), an array, and its flat (3N,) form.
    rows = [tuple(r) for r in p]
    for same in (rows, np.array(p), np.array(p).reshape(9)):
        assert geofence_breaches(same, 15.0, 10.0) == b


def test_geofence_without_limits_or_for_skipped_vehicles_is_quiet_but_nan_is_a_breach():
    p = [[100.0, 0.0, 50.0], [0.0, 0.0, 0.0], [math.nan, 0.0, 0.0]]
    assert geofence_breaches(p[:2], None, None) == []
    assert geofence_breaches(p, 15.0, 10.0, skip={0, 2}) == []
    assert {b.vehicle for b in geofence_breaches(p, 15.0, None)} == {0, 2}


def test_too_close_finds_the_same_vehicle_twice():
    assert too_close([[0, 0, 0], [3, 0, 0], [0, 3, 0]], 0.5) is None
    i, j, d = too_close([[0, 0, 0], [3, 0, 0], [3.1, 0, 0]], 0.5)
    assert (i, j) == (1, 2) and d == pytest.approx(0.1)


def test_link_loss_holds_after_the_silence_then_lands_after_the_window():
    pol = LinkLossPolicy(lost_after_s=1.0, land_after_s=3.0)
    assert pol.update(0.0, [0.02, 0.02, 0.02]).action is LinkAction.FLY
    assert pol.update(1.0, [1.0, 0.02, 0.02]).action is LinkAction.FLY  # exactly 1 s: not yet
    d = pol.update(1.05, [1.05, 0.02, 0.02])
    assert d.action is LinkAction.HOLD and d.lost == (0,) and d.held_s == 0.0
    assert pol.holding
    assert pol.update(4.0, [4.0, 0.02, 0.02]).action is LinkAction.HOLD
    d = pol.update(4.06, [4.06, 0.02, 0.02])
    assert d.action is LinkAction.LAND and d.held_s == pytest.approx(3.01)
    # Landing is final, even if the vehicle is heard again.
    assert pol.update(4.1, [0.0, 0.0, 0.0]).action is LinkAction.LAND


def test_link_back_within_the_window_resumes_once():
    pol = LinkLossPolicy(1.0, 3.0)
    pol.update(0.0, [0.0] * 3)
    assert pol.update(2.0, [0.0, 2.0, 0.0]).action is LinkAction.HOLD
    d = pol.update(4.5, [0.0, 0.01, 0.0])  # 2.5 s held: back in time
    assert d.action is LinkAction.FLY and d.resumed
    assert not pol.update(4.6, [0.0] * 3).resumed
    # A new loss starts a new window.
    assert pol.update(10.0, [0.0, 0.0, 1.5]).action is LinkAction.HOLD
    assert pol.update(12.9, [0.0, 0.0, 4.4]).action is LinkAction.HOLD
    assert pol.update(13.0, [0.0, 0.0, 4.5]).action is LinkAction.LAND


def test_a_vehicle_never_heard_is_lost_and_bad_settings_are_refused():
    pol = LinkLossPolicy()
    assert pol.update(0.0, [math.inf, 0.0, 0.0]).action is LinkAction.HOLD
    with pytest.raises(ValueError):
        LinkLossPolicy(0.0, 3.0)
