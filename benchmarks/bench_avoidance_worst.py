"""The avoidance controller's slowest engaged steps: random piles of 2-10 formations (up to 30
vehicles) close together, some near-collinear triangles, spheres and cylinders among them, each
flown a few kinematic steps (warm starts too); prints the slowest steps (ms), how many working sets
the active set solved in each, which path each solve took (structured / general recursion), and the
general recursion's cost per solve.

    .venv/bin/python benchmarks/bench_avoidance_worst.py [--piles 200] [--steps 6] [--seed 0]
    .venv/bin/python benchmarks/bench_avoidance_worst.py --profile 3    # cProfile the 3 slowest again
    .venv/bin/python benchmarks/bench_avoidance_worst.py --blas-threads 1 --max-solves none

Each engaged step is timed as flown (perf_counter_ns), and the slowest ones again, three times each,
from a copy of the controller as it was before that step (the least of the three is the step's own
cost; the first figure includes whatever preempted it on a shared machine). Counting wraps
`AvoidanceController._solve` and `solve_priority_augmented` (as the avoidance module calls them).
``--blas-threads N`` sets OPENBLAS_NUM_THREADS (and OMP_NUM_THREADS) before numpy is imported:
numpy's OpenBLAS otherwise starts a thread per core for the general recursion's larger products and
SVDs, which on a loaded 2-core machine made each solve 10-20 times slower. World ENU, m, m/s.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import statistics
import sys
import time
from collections import Counter

if "--blas-threads" in sys.argv:  # before numpy's import: OpenBLAS reads it once
    _n = sys.argv[sys.argv.index("--blas-threads") + 1]
    os.environ["OPENBLAS_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = _n

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from avoidance_scenes import random_obstacles

import gcs_formation.formation.avoidance as av
from gcs_formation.formation import inverse
from gcs_formation.formation.avoidance import (
    AvoidanceController,
    AvoidanceParams,
)

LAMBDA1, LAMBDA2 = np.full(6, 2.0), np.full(3, 1.0)  # 1/s, as the tests'
DT_S = 0.05


def pile(rng: np.random.Generator, k: int, apart: bool = False):
    """k formations in a box that keeps them within d_act of each other (x (3k, 3) world ENU m),
    references off them (k, 9), 0-3 obstacles among them. A third of the triangles are nearly
    collinear (beta within 0.12 rad of 0 or pi), as in tests/test_avoidance_structured.py's scenes
    with a denser box; most such piles start with some pair closer than d_safe (breached: a station
    holds and lands). ``apart``: nothing breached (every pair at least d_safe = 1 m apart, every
    vehicle outside every obstacle's margin), each formation drawn again until it fits among the
    ones before it: what a flight meets while it flies on."""
    spread = 1.1 * math.sqrt(k) + 1.0
    if not apart:
        qs = [_formation(rng, spread) for _ in range(k)]
        x = np.concatenate([np.asarray(inverse(q)).reshape(3, 3) for q in qs])
        return x, _references(rng, qs), random_obstacles(rng, spread, 4)
    obstacles = random_obstacles(rng, spread, 4)
    qs, xs = [], np.zeros((0, 3))
    for tries in range(100000):
        q = _formation(rng, spread * (1.0 + tries // 500 * 0.1))  # the box grows if it is full
        xf = np.asarray(inverse(q)).reshape(3, 3)
        x = np.concatenate([xs, xf])
        if not av.separation_status(x, np.zeros_like(x), obstacles).breached:
            qs.append(q)
            xs = x
            if len(qs) == k:
                break
    return xs, _references(rng, qs), obstacles


def _formation(rng: np.random.Generator, spread: float) -> np.ndarray:
    c = rng.uniform(-spread, spread, 3)
    c[2] = 3.0 + rng.uniform(-0.7, 0.7)
    beta = rng.uniform(0.6, 2.4)
    if rng.random() < 1 / 3:
        beta = rng.choice([rng.uniform(0.02, 0.12), math.pi - rng.uniform(0.02, 0.12)])
    tilt = rng.uniform(-0.3, 0.3, 2)
    return np.array([*c, *rng.uniform(1.5, 3.0, 2), beta, *tilt, rng.uniform(-3.0, 3.0)])


def _references(rng: np.random.Generator, qs: list[np.ndarray]) -> np.ndarray:
    off = [np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.2, 0.2, 3)])
           for _ in qs]  # fmt: skip
    qd = np.array(qs) + np.array(off)
    qd[:, 5] = np.clip(qd[:, 5], 0.6, 2.4)  # references well-shaped: the piles start degenerate
    return qd


class Counting:
    """Counts the working sets solved and the paths taken while installed (a context manager)."""

    def __init__(self) -> None:
        self.solves = 0
        self.general = 0
        self.general_s = 0.0
        self.shapes: Counter = Counter()

    def __enter__(self):
        self._solve, self._aug = AvoidanceController._solve, av.solve_priority_augmented
        me = self

        def solve(ctl, cand, W, blocks):
            me.solves += 1
            return me._solve(ctl, cand, W, blocks)

        def aug(jacobians, commands, *a):
            me.general += 1
            me.shapes[(*(np.shape(j)[0] for j in jacobians), np.shape(jacobians[0])[1])] += 1
            t0 = time.perf_counter()
            out = me._aug(jacobians, commands, *a)
            me.general_s += time.perf_counter() - t0
            return out

        AvoidanceController._solve, av.solve_priority_augmented = solve, aug
        return self

    def __exit__(self, *exc):
        AvoidanceController._solve, av.solve_priority_augmented = self._solve, self._aug


def controller(k: int, obstacles, max_solves="default", structured: bool = True) -> AvoidanceController:
    """The piles' controller: the tests' gains, default parameters, 3 m/s, the default `max_solves`."""
    extra = {} if max_solves == "default" else {"max_solves": max_solves}
    ctl = AvoidanceController(LAMBDA1, LAMBDA2, k, obstacles, AvoidanceParams(), 3.0, **extra)
    ctl.structured = structured
    return ctl


def run(
    piles: int,
    steps: int,
    seed: int,
    kmax: int,
    max_solves="default",
    structured: bool = True,
    apart: bool = False,
):
    """Every engaged step as a dict (ms, solves, general solves and their ms, rows, k, pile, step, the
    controller before the step and its inputs)."""
    rng = np.random.default_rng([12, seed])
    rows = []
    for p in range(piles):
        k = int(rng.integers(2, kmax + 1))
        x, qd, obstacles = pile(rng, k, apart)
        ctl = controller(k, obstacles, max_solves, structured)
        qdd = np.zeros_like(qd)
        for s in range(steps):
            before = copy.deepcopy(ctl)
            with Counting() as c:
                t0 = time.perf_counter_ns()
                out = ctl.step(x, qd, qdd)
                ms = (time.perf_counter_ns() - t0) / 1e6
            if out.engaged:
                rows.append(dict(ms=ms, solves=c.solves, general=c.general, general_ms=1e3 * c.general_s,
                                 active=len(out.active), cand=len(out.candidates), k=k, pile=p, step=s,
                                 damped=out.damped, ok=out.status.satisfied, shapes=c.shapes,
                                 complete=getattr(out, "complete", True), breached=out.status.breached,
                                 state=(before, x.copy(), qd)))  # fmt: skip
            x = x + DT_S * out.xdot_d.reshape(-1, 3)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--piles", type=int, default=200)
    ap.add_argument("--steps", type=int, default=6, help="kinematic steps flown per pile (default 6)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kmax", type=int, default=10, help="most formations in a pile (default 10)")
    ap.add_argument("--top", type=int, default=12, help="slowest steps listed (default 12)")
    ap.add_argument("--profile", type=int, default=0, help="cProfile the N slowest steps again")
    ap.add_argument("--max-solves", default="default", help="the controllers' max_solves (an integer, none)")
    ap.add_argument("--apart", action="store_true", help="piles with nothing breached at the start")
    ap.add_argument("--blas-threads", default=None, help="OPENBLAS_NUM_THREADS (set before numpy's import)")
    args = ap.parse_args()
    cap = args.max_solves
    cap = "default" if cap == "default" else None if cap.lower() == "none" else int(cap)
    print(f"max_solves {getattr(av, 'MAX_SOLVES', None) if cap == 'default' else cap}; OPENBLAS_NUM_THREADS "
          f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}; load average "
          + " ".join(f"{v:.2f}" for v in os.getloadavg()))  # fmt: skip
    t0 = time.perf_counter()
    rows = run(args.piles, args.steps, args.seed, args.kmax, cap, apart=args.apart)
    wall = time.perf_counter() - t0
    ms = sorted(r["ms"] for r in rows)
    gen = [r for r in rows if r["general"]]
    apart = " (apart)" if args.apart else ""
    print(f"{args.piles} piles{apart} of 2-{args.kmax} formations, {args.steps} steps each: {len(rows)} "
          f"engaged "
          f"steps in {wall:.1f} s; median {statistics.median(ms):.2f} ms, p99 "
          f"{ms[int(0.99 * (len(ms) - 1))]:.1f} ms, worst {ms[-1]:.1f} ms (as flown); {len(gen)} steps used "
          f"the general recursion; stopped at max_solves {sum(not r['complete'] for r in rows)}; "
          f"unsatisfied {sum(not r['ok'] for r in rows)} (of which breached "
          f"{sum(r['breached'] and not r['ok'] for r in rows)})")  # fmt: skip
    if gen:
        per = sum(r["general_ms"] for r in gen) / sum(r["general"] for r in gen)
        print(
            f"  general recursion: {sum(r['general'] for r in gen)} solves, {per:.2f} ms each on average, "
            f"{sum(r['general_ms'] for r in gen) / sum(r['ms'] for r in gen):.0%} of those steps' time"
        )
    print(
        f"  solves per engaged step: median {statistics.median(r['solves'] for r in rows):.0f}, "
        f"max {max(r['solves'] for r in rows)}"
    )
    structured_only = [r["solves"] for r in rows if not r["general"]]
    if structured_only:
        print(f"  structured steps: solves median {statistics.median(structured_only):.0f}, "
              f"max {max(structured_only)}; general steps: general solves median "
              f"{statistics.median(r['general'] for r in gen) if gen else 0:.0f}, "
              f"max {max((r['general'] for r in gen), default=0)}")  # fmt: skip
    # The slowest as flown, and the most solves, timed again from their state (least of three).
    pool = sorted(rows, key=lambda r: -r["ms"])[: 3 * args.top]
    pool += [r for r in sorted(rows, key=lambda r: -r["solves"])[: args.top] if r not in pool]
    for r in pool:
        before, x, qd = r["state"]
        best = math.inf
        for _ in range(3):
            ctl = copy.deepcopy(before)
            t0 = time.perf_counter_ns()
            ctl.step(x, qd, np.zeros_like(qd))
            best = min(best, (time.perf_counter_ns() - t0) / 1e6)
        r["again_ms"] = best
    worst = sorted(pool, key=lambda r: -r["again_ms"])
    print(f"worst step timed again (least of 3): {worst[0]['again_ms']:.1f} ms; slowest {args.top}:")
    print(
        "   again   flown  solves general  gen ms  rows/cand  k  pile step  damped              "
        "ok    complete"
    )
    for r in worst[: args.top]:
        print(f"  {r['again_ms']:6.1f} {r['ms']:7.1f} {r['solves']:6d} {r['general']:7d} "
              f"{r['general_ms']:7.1f}  "
              f"{r['active']:3d}/{r['cand']:<4d} {r['k']:2d} {r['pile']:4d} {r['step']:4d}  "
              f"{r['damped']!s:19s} {r['ok']!s:5s} {r['complete']}")  # fmt: skip
    if args.profile:
        import cProfile
        import pstats

        for r in worst[: args.profile]:
            before, x, qd = r["state"]
            print(f"\nprofile of pile {r['pile']} step {r['step']} ({r['ms']:.1f} ms; general solves by "
                  f"(rows per level..., columns): {dict(r['shapes'])})")  # fmt: skip
            prof = cProfile.Profile()
            ctl = copy.deepcopy(before)
            prof.enable()
            ctl.step(x, qd, np.zeros_like(qd))
            prof.disable()
            pstats.Stats(prof).sort_stats("tottime").print_stats(10)


if __name__ == "__main__":
    main()
