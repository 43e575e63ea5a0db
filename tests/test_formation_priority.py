"""The general priority solver: strict priority for any number of tasks, a bounded damped inverse, and a
saturation that keeps the command's direction (eqs. 6, 21; SPEC §3 item 2)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_formation_geometry import SETTINGS, formation_q

from gcs_formation.formation import (
    CentroidTask,
    ShapeOrientationTask,
    dls_inverse,
    formation_state,
    inverse,
    saturate,
    solve_priority,
    solve_tasks,
)

seeds = st.integers(0, 2**32 - 1)


def _matrix_with_singular_values(rng, m, n, sig):
    U, _ = np.linalg.qr(rng.normal(size=(m, m)))
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    S = np.zeros((m, n))
    S[: len(sig), : len(sig)] = np.diag(sig)
    return U @ S @ V.T


def test_dls_is_the_pseudo_inverse_when_well_conditioned():
    rng = np.random.default_rng(1)
    J = _matrix_with_singular_values(rng, 6, 9, [3.0, 2.0, 1.0, 0.5, 0.2, 0.1])
    J_inv, sigma_min, damped = dls_inverse(J)
    assert not damped and math.isclose(sigma_min, 0.1)
    assert np.allclose(J_inv, np.linalg.pinv(J), atol=1e-12)


@pytest.mark.parametrize("sigma_small", [0.099, 0.05, 1e-3, 1e-12, 0.0])
def test_dls_damps_near_singular_and_stays_bounded(sigma_small):
    rng = np.random.default_rng(2)
    J = _matrix_with_singular_values(rng, 6, 9, [1e4, 2.0, 1.0, 0.5, 0.2, sigma_small])
    J_inv, sigma_min, damped = dls_inverse(J, eps=0.1, lambda_max=0.1)
    assert damped and math.isclose(sigma_min, sigma_small, abs_tol=1e-12)
    assert np.all(np.isfinite(J_inv))
    assert np.linalg.norm(J_inv, 2) <= 1 / 0.1 + 1e-9  # eps = lambda_max gives ||J#|| <= 1/eps


@pytest.mark.parametrize("sigma", [0.0, 0.02, 0.05, 0.08, 0.0999])
def test_dls_damping_follows_the_spec_profile_between_zero_and_eps(sigma):
    # SPEC §3 item 2: lambda^2 = lambda_max^2 (1 - (sigma/eps)^2), so the damped inverse of the
    # small direction is sigma / (sigma^2 + lambda^2); e.g. 5.0 at sigma = eps/2 = 0.05.
    J_inv, _, damped = dls_inverse(np.diag([1.0, sigma]), eps=0.1, lambda_max=0.1)
    lam2 = 0.1**2 * (1.0 - (sigma / 0.1) ** 2)
    assert damped and J_inv[1, 1] == pytest.approx(sigma / (sigma * sigma + lam2), abs=1e-12)
    assert J_inv[0, 0] == pytest.approx(1.0 / (1.0 + lam2), abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(seeds)
def test_lower_priority_tasks_never_disturb_higher_ones(seed):
    rng = np.random.default_rng(seed)
    dims = [3, 4, 4, 2]  # 13 task rows on 9 joints: the lower tasks conflict with the higher ones
    Js = [rng.normal(size=(m, 9)) for m in dims]
    vs = [rng.normal(size=m) for m in dims]
    xdot_all, _ = solve_priority(Js, vs)
    for k in range(1, len(dims) + 1):
        xdot_k, _ = solve_priority(Js[:k], vs[:k])
        for i in range(k):
            assert np.allclose(Js[i] @ xdot_all, Js[i] @ xdot_k, atol=1e-8)
    if np.linalg.svd(Js[0], compute_uv=False)[-1] >= 0.1:
        assert np.allclose(Js[0] @ xdot_all, vs[0], atol=1e-9)  # the first task is met exactly


def test_single_task_is_the_damped_inverse():
    rng = np.random.default_rng(3)
    J, v = rng.normal(size=(4, 9)), rng.normal(size=4)
    xdot, _ = solve_priority([J], [v])
    assert np.allclose(xdot, dls_inverse(J)[0] @ v)


def test_mismatched_tasks_are_rejected():
    with pytest.raises(ValueError, match="one command per Jacobian"):
        solve_priority([np.eye(3)], [])


@SETTINGS
@given(formation_q(size=(0.5, 4.0)), seeds)
def test_two_paper_tasks_are_eq_21(q, seed):
    rng = np.random.default_rng(seed)
    state = formation_state(inverse(q))
    t1, t2 = ShapeOrientationTask(rng.uniform(0.1, 3, 6)), CentroidTask(rng.uniform(0.1, 3, 3))
    q_d, qdot_d = q + rng.normal(size=9) * 0.3, rng.normal(size=9)
    t1.set_target(q_d[3:9], qdot_d[3:9])
    t2.set_target(q_d[0:3], qdot_d[0:3])
    xdot, damped = solve_tasks([t1, t2], state)
    J1, J2 = state.J[3:9], state.J[0:3]
    J1p = np.linalg.pinv(J1)
    v1, v2 = t1.command(state), t2.command(state)
    if not damped:
        expected = J1p @ v1 + (np.eye(9) - J1p @ J1) @ np.linalg.pinv(J2) @ v2
        assert np.allclose(xdot, expected, atol=1e-9 * (1 + np.abs(expected).max()))
    # Whatever the damping, the centroid command passes unchanged (SPEC §4): J2 xdot = v2.
    assert np.allclose(J2 @ xdot, v2, atol=1e-9 * (1 + np.abs(v2).max()))


@given(seeds, st.floats(0.1, 20.0))
def test_saturation_keeps_direction_and_bounds_the_fastest_vehicle(seed, limit):
    xdot = np.random.default_rng(seed).normal(size=9) * 10
    out, saturated = saturate(xdot, limit)
    speeds = np.linalg.norm(out.reshape(3, 3), axis=1)
    fastest_before = np.linalg.norm(xdot.reshape(3, 3), axis=1).max()
    assert saturated == (fastest_before > limit)
    assert speeds.max() <= limit * (1 + 1e-12)
    if saturated:
        assert math.isclose(speeds.max(), limit, rel_tol=1e-12)
        assert np.allclose(out, xdot * (limit / fastest_before))  # one positive factor: same direction
    else:
        assert np.array_equal(out, xdot)


def test_no_speed_limit_leaves_the_command_alone():
    xdot = np.arange(9.0)
    out, saturated = saturate(xdot, None)
    assert not saturated and np.array_equal(out, xdot)
