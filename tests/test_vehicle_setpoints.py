"""PX4's offboard climb profile (pure): a smoothstep straight up, then a position hold."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_formation.vehicles.setpoints import (
    MASK_POSITION,
    MASK_POSITION_VELOCITY_ACCEL,
    OffboardClimb,
)

START_NED = (1.5, -2.5, -0.1)  # m, the vehicle's own LOCAL_NED, standing 0.1 m above its origin


def test_masks_are_what_autopilots_read():
    assert (MASK_POSITION, MASK_POSITION_VELOCITY_ACCEL) == (3576, 3072)


def test_profile_starts_and_ends_at_rest_and_peaks_at_the_given_speed():
    c = OffboardClimb(START_NED, up_m=2.0, t0_s=100.0, peak_speed_m_s=1.5, lead_s=0.0)
    assert c.duration_s == pytest.approx(1.875 * 2.0 / 1.5)
    assert c.profile(100.0) == (0.0, 0.0, 0.0)
    assert c.profile(99.0) == (0.0, 0.0, 0.0)  # before t0: still on the ground
    end = c.profile(100.0 + c.duration_s)
    assert end == pytest.approx((2.0, 0.0, 0.0), abs=1e-12)
    t = np.linspace(100.0, 100.0 + c.duration_s, 2001)
    h, v, a = np.array([c.profile(x) for x in t]).T
    assert np.all(np.diff(h) >= 0)  # never down, so never above the target
    assert v.max() == pytest.approx(1.5, rel=1e-4)
    assert np.abs(a).max() == pytest.approx(5.7735 * 2.0 / c.duration_s**2, rel=1e-3)
    # Velocity and acceleration are the height's derivatives (what the autopilot is told).
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(h, dt)[1:-1], v[1:-1], atol=2e-3)
    np.testing.assert_allclose(np.gradient(v, dt)[1:-1], a[1:-1], atol=5e-3)


def test_setpoints_climb_straight_up_in_ned_then_hold_the_altitude():
    c = OffboardClimb(START_NED, up_m=2.0, t0_s=10.0, lead_s=0.05)
    mid = c.setpoint(10.0 + c.duration_s / 2 - 0.05)  # the lead moves it to the midpoint
    assert mid.type_mask == MASK_POSITION_VELOCITY_ACCEL
    assert mid.position_ned_m == pytest.approx((1.5, -2.5, -0.1 - 1.0))  # NED: up is -z
    assert mid.velocity_ned_mps == pytest.approx((0.0, 0.0, -1.875 * 2.0 / c.duration_s))
    assert mid.accel_ned_mps2 == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    early = c.setpoint(10.2)
    assert early.accel_ned_mps2[2] < 0 and early.velocity_ned_mps[2] < 0  # speeding up, upward
    late = c.setpoint(10.0 + 0.9 * c.duration_s)
    assert late.accel_ned_mps2[2] > 0 and late.velocity_ned_mps[2] < 0  # braking, still upward
    for t in (10.0 + c.duration_s - 0.05, 10.0 + c.duration_s + 100.0, float("nan")):
        hold = c.setpoint(t)
        assert hold.type_mask == MASK_POSITION
        assert hold.position_ned_m == pytest.approx((1.5, -2.5, -2.1))
    assert c.target_ned_m == pytest.approx((1.5, -2.5, -2.1))


def test_no_climb_left_is_just_the_hold():
    c = OffboardClimb(START_NED, up_m=-0.02, t0_s=0.0)  # already (just) above the altitude
    assert c.duration_s == 0.0 and c.done(0.0)
    assert c.setpoint(0.0).type_mask == MASK_POSITION
    assert c.setpoint(0.0).position_ned_m == pytest.approx((1.5, -2.5, -0.08))
