"""The avoidance controller's worst steps (issue 12, the real-time bound): where something is damped
the general recursion decides and its active set could solve hundreds of working sets in one step
(benchmarks/bench_avoidance_worst.py). Here: the working sets split into groups of formations solve
as the whole does, the breached start no longer starts from every candidate, and `max_solves` bounds
the work of a step with a command that still meets every (A1). Counted, never timed. World ENU, m,
m/s."""

import math

import numpy as np
import pytest
from avoidance_scenes import random_obstacles

import gcs_formation.formation.avoidance as av
from gcs_formation.formation import inverse
from gcs_formation.formation.avoidance import AvoidanceController, AvoidanceParams

LAMBDA1, LAMBDA2 = np.full(6, 2.0), np.full(3, 1.0)  # 1/s
PARAMS = AvoidanceParams()  # d_safe 1.0 m, d_act 2.5 m


def _pile(rng: np.random.Generator, k: int, apart: bool):
    """k formations close together (a third nearly collinear), references off them, 0-3 obstacles
    (as benchmarks/bench_avoidance_worst.py draws them). ``apart``: nothing breached at the start."""
    spread = 1.1 * math.sqrt(k) + 1.0
    obstacles = random_obstacles(rng, spread, 4)
    qs, xs = [], np.zeros((0, 3))
    for tries in range(100000):
        c = rng.uniform(-spread, spread, 3) * (1.0 + tries // 500 * 0.1)
        c[2] = 3.0 + rng.uniform(-0.7, 0.7)
        beta = rng.uniform(0.6, 2.4) if rng.random() < 2 / 3 else rng.choice([0.05, math.pi - 0.05])
        q = np.array([*c, *rng.uniform(1.5, 3.0, 2), beta, *rng.uniform(-0.3, 0.3, 2), rng.uniform(-3, 3)])
        x = np.concatenate([xs, np.asarray(inverse(q)).reshape(3, 3)])
        if not apart or not av.separation_status(x, np.zeros_like(x), obstacles, PARAMS).breached:
            qs.append(q)
            xs = x
            if len(qs) == k:
                break
    qd = np.array(qs) + rng.uniform(-0.3, 0.3, (k, 9)) * np.array([6, 6, 6, 1, 1, 1, 0.6, 0.6, 0.6])
    qd[:, 5] = np.clip(qd[:, 5], 0.6, 2.4)
    return xs, qd, obstacles


def _blocks(ctl: AvoidanceController, x, qd):
    """An engaged step's inputs to `_solve` at x (no circulation): (candidates, blocks)."""
    qdd = np.zeros_like(qd)
    outs = ctl._eq21(x, qd, qdd)
    target = np.concatenate([o.xdot_d for o in outs])
    cand, _ = ctl.separation._candidates(x)
    return cand, av._StepBlocks(ctl, x, qd, qdd, np.zeros((ctl.k, 3)), target, outs)


def test_working_sets_in_groups_solve_as_the_whole_does(monkeypatch):
    # Two groups of formations 40 m apart: a near-collinear triangle (its S_f damped: the general
    # recursion) beside a well-shaped one, and two well-shaped ones. The levels are block-diagonal
    # over the groups, so solving each on its own (the second structured) is the general recursion
    # on the whole, damping included.
    structured = {"exact": 0}
    real = av._solve_structured

    def counting(*args):
        found = real(*args)
        structured["exact"] += found is not None
        return found

    monkeypatch.setattr(av, "_solve_structured", counting)
    rng = np.random.default_rng(5)
    compared = 0
    for _ in range(20):
        qs = []
        for g, offset in enumerate((0.0, 40.0)):
            for f in range(2):
                beta = math.pi - 0.05 if (g, f) == (0, 0) else rng.uniform(0.8, 2.2)
                c = np.array([offset + 2.6 * f, 0.0, 3.0]) + rng.uniform(-0.4, 0.4, 3)
                qs.append(np.array([*c, 2.0, 2.0, beta, *rng.uniform(-0.2, 0.2, 2), rng.uniform(-3, 3)]))
        x = np.concatenate([np.asarray(inverse(q)).reshape(3, 3) for q in qs])
        qd = np.array(qs) + rng.uniform(-0.5, 0.5, (4, 9)) * np.array([2, 2, 2, 0, 0, 0, 0.2, 0.2, 0.2])
        grouped = AvoidanceController(LAMBDA1, LAMBDA2, 4, (), PARAMS)
        general = AvoidanceController(LAMBDA1, LAMBDA2, 4, (), PARAMS)
        general.structured = False
        cand, blocks = _blocks(grouped, x, qd)
        fi, fj = blocks.row_formations(cand)
        across = [i for i in range(len(cand)) if fj[i] >= 0 and fi[i] != fj[i]]
        W = tuple(i for i in across if fi[i] in (0, 1))[:2] + tuple(i for i in across if fi[i] in (2, 3))[:1]
        if len({fi[i] < 2 for i in W}) < 2:
            continue  # the draw left one group without a row between its formations
        assert len(av._components(W, fi, fj)) == 2
        before = structured["exact"]
        a = grouped._solve(cand, W, blocks)
        b = general._solve(cand, W, _blocks(general, x, qd)[1])
        assert structured["exact"] > before  # the well-shaped group took the structured solve
        assert a[1] == b[1] and a[1][1]  # level 2 damped (the near-collinear triangle), both ways
        np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-9)
        lam, mu = a[2]  # the structured group's multipliers, NaN where the general one solved
        assert np.isnan(lam).sum() == sum(fi[i] < 2 for i in W) and np.isfinite(mu).sum() == 1
        compared += 1
    assert compared >= 10, compared


def test_a_breached_start_does_not_start_from_every_candidate(monkeypatch):
    # The breached rows' solution violating other candidates, the start was every candidate
    # (feasible), then the drop checks of up to 37 rows: ~300 general solves in one step. Now the
    # most violated join the breached rows one by one.
    sizes: list[int] = []
    real = AvoidanceController._solve

    def recording(self, cand, W, blocks):
        sizes.append(len(W) - len(cand))  # 0: every candidate
        return real(self, cand, W, blocks)

    monkeypatch.setattr(AvoidanceController, "_solve", recording)
    rng = np.random.default_rng([12, 0])
    breached_starts = 0
    for _ in range(12):
        k = int(rng.integers(4, 9))
        x, qd, obstacles = _pile(rng, k, apart=False)
        ctl = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, PARAMS, 3.0, max_solves=None)
        for _ in range(3):
            sizes.clear()
            out = ctl.step(x, qd, np.zeros_like(qd))
            if out.status.breached and out.engaged:
                breached_starts += 1
                assert 0 not in sizes or len(out.candidates) == int((out.rows_.bound > 0).sum())
            x = x + 0.05 * out.xdot_d.reshape(-1, 3)
    assert breached_starts >= 10, breached_starts


@pytest.mark.parametrize("budget", [2, 5, 12])
def test_max_solves_bounds_the_work_and_the_command_still_meets_every_inequality(monkeypatch, budget):
    calls = {"n": 0}
    real = AvoidanceController._solve

    def counting(self, cand, W, blocks):
        calls["n"] += 1
        return real(self, cand, W, blocks)

    monkeypatch.setattr(AvoidanceController, "_solve", counting)
    rng = np.random.default_rng([7, budget])
    stopped, complete = 0, 0
    for _ in range(25):
        k = int(rng.integers(3, 8))
        x, qd, obstacles = _pile(rng, k, apart=True)
        bounded = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, PARAMS, None, max_solves=budget)
        free = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, PARAMS, None, max_solves=None)
        for _ in range(3):
            free._last_codes = bounded._last_codes  # the same warm start for both
            calls["n"] = 0
            out = bounded.step(x, qd, np.zeros_like(qd))
            assert calls["n"] == out.solves <= budget
            ref = free.step(x, qd, np.zeros_like(qd))
            if not out.engaged:
                continue
            # Nothing breached: a feasible start exists, so every iterate, the last included, meets
            # every (A1); the working set's rows with equality (no speed limit here).
            assert out.status.satisfied and not out.status.breached
            J = out.rows_.J[list(out.active_index)]
            b = out.rows_.bound[list(out.active_index)]
            np.testing.assert_allclose(J @ out.xdot_d, b, rtol=0, atol=1e-8)
            if out.complete:
                complete += 1
                np.testing.assert_allclose(out.xdot_d, ref.xdot_d, rtol=0, atol=1e-9)
            else:
                stopped += 1
                assert ref.solves > budget or not ref.complete
            x = x + 0.05 * out.xdot_d.reshape(-1, 3)
    assert stopped >= 3 and (complete >= 3 or budget < 5), (stopped, complete)


def test_a_stopped_step_is_continued_by_the_next():
    # Stopped one solve short, the step leaves the next its last working set whose solution was an
    # iterate (feasible): the next step at the same positions starts there and ends on the unbounded
    # step's command.
    rng = np.random.default_rng(3)
    found = 0
    for _ in range(60):
        k = int(rng.integers(4, 8))
        x, qd, obstacles = _pile(rng, k, apart=True)
        free = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, PARAMS, None, max_solves=None)
        ref = free.step(x, qd, np.zeros_like(qd))
        if not (ref.engaged and ref.complete and ref.solves > 3 and not any(ref.damped)):
            continue
        bounded = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, PARAMS, None, max_solves=ref.solves - 1)
        first = bounded.step(x, qd, np.zeros_like(qd))
        second = bounded.step(x, qd, np.zeros_like(qd))
        assert not first.complete and first.status.satisfied
        assert second.complete and second.solves < ref.solves
        np.testing.assert_allclose(second.xdot_d, ref.xdot_d, rtol=0, atol=1e-9)
        found += 1
    assert found >= 5, found


def test_the_ring_and_the_bundled_cases_never_reach_the_bound():
    # 10 formations held apart by 10 rows (benchmarks/bench_controller.py's ring): one structured
    # solve a step once warm, far below the default bound.
    k = 10
    xs, qd = [], []
    for f in range(k):
        a = 2 * math.pi * f / k
        c = np.array([5.0 * math.cos(a), 5.0 * math.sin(a), 3.0])
        xs.append(np.asarray(inverse(np.array([*c, 2.0, 2.0, math.pi / 3, 0, 0, a + math.pi]))).reshape(3, 3))
        qd.append(np.array([*(0.7 * c[:2]), 3.0, 2.0, 2.0, math.pi / 3, 0.0, 0.0, a + math.pi]))
    x, qd = np.concatenate(xs), np.array(qd)
    ctl = AvoidanceController(LAMBDA1, LAMBDA2, k, (), PARAMS, 3.0)
    assert ctl.max_solves == av.MAX_SOLVES is not None
    solves = []
    for _ in range(30):
        out = ctl.step(x, qd, np.zeros_like(qd))
        assert out.complete
        solves.append(out.solves)
        x = x + 0.05 * out.xdot_d.reshape(-1, 3)
    # the cold start: one solve per row that blocks the way in, then one a step (warm)
    assert solves[0] <= 12 and max(solves[1:]) <= 2 and len(out.active) == 10, solves


@pytest.mark.parametrize("bad", [0, 1, 2.5, "3"])
def test_max_solves_is_checked(bad):
    with pytest.raises(ValueError, match="max_solves"):
        AvoidanceController(LAMBDA1, LAMBDA2, 2, (), PARAMS, max_solves=bad)
