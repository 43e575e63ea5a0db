"""The avoidance controller's fast engaged step (issue 12 part 3): the structured solve against the
general damped recursion over random engaged scenes of 2-10 formations with obstacles, its two
routes (the Cholesky tests and the eigenvalues) against each other, the Jacobians in the formation's
own frame, and the candidate rows as arrays against the per-row distance functions. World ENU, m,
m/s. No timing here (benchmarks/bench_controller.py times it)."""

import math

import numpy as np
import pytest
from avoidance_scenes import random_obstacles

import gcs_formation.formation.avoidance as av
from gcs_formation.formation import ShapeOrientationTask, formation_state, inverse
from gcs_formation.formation.avoidance import (
    AvoidanceController,
    AvoidanceParams,
    SeparationTask,
    Sphere,
    damper_bound,
    obstacle_distance,
    pair_distance,
)
from gcs_formation.formation.batch import body_shape_jacobians, shape_jacobians

LAMBDA1, LAMBDA2 = np.full(6, 2.0), np.full(3, 1.0)  # 1/s
PARAMS = AvoidanceParams()  # d_safe 1.0 m, d_act 2.5 m


def _random_q(rng: np.random.Generator, spread_m: float, tilt_rad: float = 0.3) -> np.ndarray:
    c = rng.uniform(-spread_m, spread_m, 3)
    c[2] = 3.0 + rng.uniform(-0.5, 0.5)
    tilt = rng.uniform(-tilt_rad, tilt_rad, 2)
    return np.array([*c, *rng.uniform(1.5, 3.0, 2), rng.uniform(0.6, 2.4), *tilt, rng.uniform(-3.0, 3.0)])


def _scene(rng: np.random.Generator, k: int):
    """k random triangles (x (3k, 3) world ENU m), references off them (k, 9), obstacles among them."""
    spread = 1.5 * math.sqrt(k) + 1.5
    qs = [_random_q(rng, spread) for _ in range(k)]
    x = np.concatenate([np.asarray(inverse(q)).reshape(3, 3) for q in qs])
    off = [
        np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.2, 0.2, 3)])
        for _ in qs
    ]
    qd = np.array(qs) + np.array(off)
    obstacles = random_obstacles(rng, spread, 3)
    return x, qd, obstacles


def _pair(k: int, obstacles, max_speed):
    out = []
    for structured in (True, False):
        c = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, PARAMS, max_speed)
        c.structured = structured
        out.append(c)
    return out


def test_the_structured_step_is_the_general_recursions_over_random_engaged_scenes(monkeypatch):
    routes = {"cholesky": 0, "eigen": 0, "general": 0}
    real = av._solve_structured
    real_pd = av._positive_definite

    def pd(G):
        ok = real_pd(G)
        routes["cholesky" if ok else "eigen"] += 1
        return ok

    def counting(*args):
        found = real(*args)
        routes["general"] += found is None
        return found

    monkeypatch.setattr(av, "_positive_definite", pd)
    monkeypatch.setattr(av, "_solve_structured", counting)
    rng = np.random.default_rng(1212)
    engaged, compared, worst = 0, 0, 0.0
    for n in range(80):
        k = int(rng.integers(2, 6))
        x, qd, obstacles = _scene(rng, k)
        fast, general = _pair(k, obstacles, 3.0 if n % 2 else None)
        # Every third scene two steps along the fast controller's flight: warm starts too.
        for _ in range(1 + (n % 3 == 0)):
            a, b = fast.step(x, qd, np.zeros_like(qd)), general.step(x, qd, np.zeros_like(qd))
            engaged += bool(a.engaged)
            assert a.status.satisfied or not b.status.satisfied
            if not any(b.damped):
                compared += bool(a.engaged)
                worst = max(worst, float(np.abs(a.xdot_d - b.xdot_d).max()))
            x = x + 0.05 * a.xdot_d.reshape(-1, 3)
    assert engaged > 60 and compared > 40, (engaged, compared)
    assert worst < 1e-9, worst
    assert routes["cholesky"] > 40 and routes["eigen"] > 10, routes


def test_the_cholesky_route_is_the_eigenvalue_route(monkeypatch):
    # The same engaged steps with the two Cholesky tests forced to fail: the eigenvalue route (the
    # Ostrowski bound computed, P_c and (S^T S)^+ kept) gives the same commands.
    rng = np.random.default_rng(77)
    worst, n_engaged = 0.0, 0
    for _ in range(40):
        k = int(rng.integers(2, 6))
        x, qd, obstacles = _scene(rng, k)
        fast = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, PARAMS, None)
        eig = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, PARAMS, None)
        a = fast.step(x, qd, np.zeros_like(qd))
        with monkeypatch.context() as m:
            m.setattr(av, "_positive_definite", lambda G: False)
            b = eig.step(x, qd, np.zeros_like(qd))
        n_engaged += bool(a.engaged)
        worst = max(worst, float(np.abs(a.xdot_d - b.xdot_d).max()))
    assert n_engaged > 20 and worst < 1e-9, (n_engaged, worst)


def test_the_benchmark_ring_flies_the_same_with_either_solver():
    # benchmarks/bench_controller.py's ring: 10 formations held ~1 m apart by 10 active rows.
    k = 10
    xs, qd = [], []
    for f in range(k):
        a = 2 * math.pi * f / k
        c = np.array([5.0 * math.cos(a), 5.0 * math.sin(a), 3.0])
        xs.append(
            np.asarray(inverse(np.array([*c, 2.0, 2.0, math.pi / 3, 0.0, 0.0, a + math.pi]))).reshape(3, 3)
        )
        qd.append(np.array([*(0.7 * c[:2]), 3.0, 2.0, 2.0, math.pi / 3, 0.0, 0.0, a + math.pi]))
    x, qd = np.concatenate(xs), np.array(qd)
    fast, general = _pair(k, (), 3.0)
    worst, rows = 0.0, []
    for _ in range(8):
        a, b = fast.step(x, qd, np.zeros_like(qd)), general.step(x, qd, np.zeros_like(qd))
        assert a.status.satisfied and not any(b.damped)
        worst = max(worst, float(np.abs(a.xdot_d - b.xdot_d).max()))
        rows.append(len(a.active))
        x = x + 0.05 * a.xdot_d.reshape(-1, 3)
    assert worst < 1e-9 and rows[-1] == 10, (worst, rows)


def test_the_shape_jacobians_in_either_frame():
    rng = np.random.default_rng(8)
    qs = np.array([_random_q(rng, 5.0, tilt_rad=1.3) for _ in range(40)])
    x = np.array([np.asarray(inverse(q)).reshape(9) for q in qs])
    J1, ok = shape_jacobians(x)
    assert ok.all()
    Jb = body_shape_jacobians(qs)
    for f in range(len(qs)):
        task = ShapeOrientationTask(LAMBDA1).jacobian(formation_state(x[f]))
        np.testing.assert_allclose(J1[f], task, rtol=0, atol=1e-12)
        R = formation_state(x[f]).frame.R
        world = (Jb[f].reshape(6, 3, 3) @ R.T).reshape(6, 9)  # each vehicle's columns rotated back
        np.testing.assert_allclose(world, task, rtol=0, atol=1e-11)
    D, Db = J1 @ J1.transpose(0, 2, 1), Jb @ Jb.transpose(0, 2, 1)
    np.testing.assert_allclose(np.linalg.eigvalsh(Db), np.linalg.eigvalsh(D), rtol=0, atol=1e-11)
    # A degenerate triangle is not "ok": the controller takes its rows from the held frame.
    x_bad = x[:2].copy()
    x_bad[0, 3:6] = x_bad[0, 0:3]
    assert not shape_jacobians(x_bad)[1][0] and shape_jacobians(x_bad)[1][1]


@pytest.mark.parametrize("with_obstacles", [False, True])
def test_the_candidate_arrays_are_the_distance_rows(with_obstacles):
    rng = np.random.default_rng(4 + with_obstacles)
    for _ in range(30):
        x, _, obstacles = _scene(rng, int(rng.integers(1, 8)))
        if not with_obstacles:
            obstacles = []
        elif not obstacles:
            obstacles = [Sphere((0.0, 0.0, 3.0), 0.5)]
        x[1] = x[0]  # two vehicles at one point: the e_x fallback
        task = SeparationTask(obstacles, PARAMS)
        cand, closest = task._candidates(x)
        rows = task.rows(x)
        assert len(rows) == len(cand) and len(set(cand.code.tolist())) == len(cand)
        n = len(x)
        for i, r in enumerate(rows):
            if r.obstacle is None:
                sigma, J = pair_distance(x, *r.vehicles)
                s, a = PARAMS.safe_distance_m, PARAMS.activation_distance_m
            else:
                sigma, J = obstacle_distance(x, r.vehicles[0], obstacles[r.obstacle])
                s, a = obstacles[r.obstacle].margin_m, obstacles[r.obstacle].activation_m
            assert sigma < a and r.sigma_m == sigma
            np.testing.assert_array_equal(r.jacobian(n), J)
            np.testing.assert_array_equal(cand.J[i], J)
            assert r.bound_m_s == damper_bound(sigma, s, a, PARAMS.approach_speed_m_s)
        xdot = rng.normal(size=x.shape)
        if rows:
            worst = min(r.rate(xdot) - r.bound_m_s for r in rows)
            assert av.separation_status(x, xdot, obstacles, PARAMS).worst_margin_m_s == pytest.approx(
                worst, abs=1e-12
            )
        assert closest.separation_m == pytest.approx(0.0)


def test_the_output_rows_are_made_once():
    rng = np.random.default_rng(2)
    for _ in range(50):
        x, qd, obstacles = _scene(rng, 4)
        out = AvoidanceController(LAMBDA1, LAMBDA2, 4, obstacles, PARAMS, 3.0).step(x, qd, np.zeros_like(qd))
        if out.engaged and out.active:
            break
    else:
        pytest.fail("no engaged step")
    cands = out.candidates
    assert out.candidates is cands
    assert all(any(r is c for c in cands) for r in out.active + out.engaged)
    assert {r.key for r in out.active} <= {r.key for r in cands}


def test_the_rotation_error_formations_take_their_own_tasks_rows():
    # orientation_error="rotation" (SPEC §3 item 4): each formation's J1 from its own task, the same
    # structured solution as the general recursion; off, eq. 21 bit for bit.
    from gcs_formation.formation import NullSpaceController

    rng = np.random.default_rng(31)
    engaged, compared, worst = 0, 0, 0.0
    for _ in range(30):
        k = int(rng.integers(2, 5))
        x, qd, obstacles = _scene(rng, k)
        ctls = []
        for structured in (True, False):
            c = AvoidanceController(
                LAMBDA1, LAMBDA2, k, obstacles, PARAMS, None, orientation_error="rotation"
            )
            c.structured = structured
            ctls.append(c)
        a, b = (c.step(x, qd, np.zeros_like(qd)) for c in ctls)
        engaged += bool(a.engaged)
        if not a.engaged:
            for f in range(k):
                one = NullSpaceController(LAMBDA1, LAMBDA2, orientation_error="rotation")
                np.testing.assert_array_equal(
                    a.xdot_d[9 * f : 9 * f + 9],
                    one.step(x[3 * f : 3 * f + 3].reshape(9), qd[f], np.zeros(9)).xdot_d,
                )
        elif not any(b.damped):
            compared += 1
            worst = max(worst, float(np.abs(a.xdot_d - b.xdot_d).max()))
    assert engaged > 10 and compared > 5 and worst < 1e-9, (engaged, compared, worst)
