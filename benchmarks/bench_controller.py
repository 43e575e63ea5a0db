"""Time NullSpaceController.step along the paper's mission (SPEC §6) and the avoidance controller on
30 vehicles, side by side with a baseline revision's formation/ in the same run; prints microseconds
per step and the ratios (issue 12 part 3: 30 vehicles with 10 active rows <= 1 ms a step; the
3-vehicle step at or below 9 us).

    .venv/bin/python benchmarks/bench_controller.py [--dt 0.01] [--passes 5] [--baseline REV]
    .venv/bin/python benchmarks/bench_controller.py --no-baseline      # this tree only

The baseline is ``src/gcs_formation/formation`` of ``--baseline`` (default: formation/ as the
solver speed-up started), read with ``git archive`` into /tmp/gcs-bench-formation-<commit>/ and
imported as its own package (formation/ imports nothing outside itself), so both run in this
process on the same states, each step timed alternately (now, then baseline, then the other way
round): the ratios hold on a loaded machine where the absolute figures do not.

The mission states come from a kinematic run (x += xdot_d dt) of the Section V mission, with the
references of configs/paper.toml when the mission package is there, else those of SPEC §6 written
out here. Each step is timed on its own (perf_counter_ns); median and p99 over all steps of all
passes. Also timed: the general N-task solver on the same states; the avoidance controller with 30
vehicles (10 formations on a ring, held apart by 10 active rows), this tree's structured solve and
the baseline's on the same states, steps alternated, then the general damped recursion (issue 11's
solver) beside a fresh structured controller on a quarter as many (its 100x longer steps perturb
whichever step comes next); and, if `gcs_formation.simulate` exists, the wall time of one simulated
mission.
"""

from __future__ import annotations

import argparse
import importlib
import io
import math
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

from gcs_formation.formation import NullSpaceController

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
BASELINE_REV = "4aa65cb"  # formation/ when issue 12's solver speed-up (part 3, this benchmark) started
TARGET_RING_US = 1000.0  # issue 12 part 3: 30 vehicles, 10 active avoidance rows, per step
TARGET_STEP_US = 9.0  # the 3-vehicle step, "today's" when issue 12 was filed


def baseline_formation(rev: str):
    """formation/ of revision ``rev`` as a package of its own (formation_<commit>), from git archive."""
    sha = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    name = f"formation_{sha[:12]}"
    root = Path(tempfile.gettempdir()) / f"gcs-bench-formation-{sha[:12]}"
    if not (root / name / "__init__.py").is_file():
        cmd = ["git", "-C", str(ROOT), "archive", sha, "src/gcs_formation/formation"]
        tar = subprocess.run(cmd, capture_output=True, check=True).stdout
        with tarfile.open(fileobj=io.BytesIO(tar)) as t:
            for m in t.getmembers():
                if m.isfile() and m.name.endswith(".py"):
                    out = root / name / Path(m.name).name
                    out.parent.mkdir(parents=True, exist_ok=True)
                    out.write_bytes(t.extractfile(m).read())
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return importlib.import_module(name), sha[:12]


def spec_reference(t: float) -> tuple[np.ndarray, np.ndarray]:
    """q_d(t), qdot_d(t) of SPEC §6 (phases A, B, C)."""
    if t < 15.0:
        c = [4 * math.sin(0.5 * t), 4 * math.cos(0.25 * t), 2.0]
        cdot = [2 * math.cos(0.5 * t), -math.sin(0.25 * t), 0.0]
        orient = [0.0, 0.0, 0.0] if t < 5.0 else [math.pi / 8, math.pi / 16, math.pi / 4]
        q_d = [*c, 2.0, 2.0, math.pi / 2, *orient]
        return np.array(q_d), np.array([*cdot, 0, 0, 0, 0, 0, 0])
    return np.array([0, 0, 0, 3.0, 3.0, math.pi / 4, 0, 0, 0]), np.zeros(9)


def mission_setup():
    """(reference(t) -> (q_d, qdot_d), lambda1, lambda2, max_speed_m_s, x0, end_s, source)."""
    try:
        from gcs_formation.mission import load_mission

        m = load_mission(PAPER)

        def reference(t: float):
            r = m.reference(t)
            return np.asarray(r.q_d, float), np.asarray(r.qdot_d, float)

        x0 = np.asarray(m.initial_positions_enu, float).reshape(9)
        return reference, m.lambda1, m.lambda2, m.max_speed_m_s, x0, m.end_s, str(PAPER.relative_to(ROOT))
    except ImportError:
        x0 = np.array([0, 0, 0, 3, 0, 0, 0, 3, 0], dtype=float)
        return spec_reference, np.full(6, 2.5), np.full(3, 2.5), 10.0, x0, 20.0, "SPEC §6 (built in)"


def mission_states(dt: float):
    """The (x, q_d, qdot_d) of every step of one kinematic run, and the controller settings."""
    reference, lam1, lam2, vmax, x, end_s, source = mission_setup()
    ctrl = NullSpaceController(lam1, lam2, max_speed_m_s=vmax)  # this tree's
    states = []
    for k in range(round(end_s / dt) + 1):
        q_d, qdot_d = reference(k * dt)
        states.append((x.copy(), q_d, qdot_d))
        x = x + dt * ctrl.step(x, q_d, qdot_d).xdot_d
    return states, (lam1, lam2, vmax), source


def time_steps(step, states, passes: int) -> list[float]:
    """Microseconds of each call step(x, q_d, qdot_d), over `passes` passes of `states`."""
    clock = time.perf_counter_ns
    us = []
    for _ in range(passes):
        for x, q_d, qdot_d in states:
            t0 = clock()
            step(x, q_d, qdot_d)
            us.append((clock() - t0) / 1e3)
    return us


def summary(name: str, us: list[float]) -> str:
    us = sorted(us)
    p99 = us[min(len(us) - 1, int(0.99 * len(us)))]
    return f"{name:<44s} median {statistics.median(us):7.2f} us   p99 {p99:7.2f} us   ({len(us)} steps)"


def ring_start(k: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """k formations (2 m equilateral triangles) on a circle of radius 5 m, each referenced 30 % nearer
    the centre: their neighbours close in until the avoidance task holds them ~1 m apart with one
    active row per neighbour pair (10 for k = 10). (x (3k, 3) world ENU m, q_d (k, 9))."""
    from gcs_formation.formation import inverse

    xs, qd = [], []
    for f in range(k):
        a = 2 * math.pi * f / k
        c = np.array([5.0 * math.cos(a), 5.0 * math.sin(a), 3.0])
        q = np.array([*c, 2.0, 2.0, math.pi / 3, 0.0, 0.0, a + math.pi])
        xs.append(np.asarray(inverse(q)).reshape(3, 3))
        qd.append(np.array([*(0.7 * c[:2]), 3.0, 2.0, 2.0, math.pi / 3, 0.0, 0.0, a + math.pi]))
    return np.concatenate(xs), np.array(qd)


def ring_steps(controllers: dict, steps: int = 80, dt: float = 0.05, k: int = 10) -> dict:
    """AvoidanceController.step of each of ``controllers`` (name -> controller, the first one flies)
    timed on the same states of a kinematic run of the ring (`ring_start`), in turn, the order
    rotated every step. Returns name -> (us per step, active rows per step), and "max_diff": the
    largest difference (m/s) of any controller's command from the first's."""
    x, qd = ring_start(k)
    qdd = np.zeros_like(qd)
    names = list(controllers)
    us: dict[str, list[float]] = {n: [] for n in names}
    active: dict[str, list[int]] = {n: [] for n in names}
    worst = 0.0
    for i in range(steps):
        order = names[i % len(names) :] + names[: i % len(names)]
        outs = {}
        for n in order:
            t0 = time.perf_counter_ns()
            outs[n] = out = controllers[n].step(x, qd, qdd)
            us[n].append((time.perf_counter_ns() - t0) / 1e3)
            active[n].append(len(out.active))
        lead = outs[names[0]].xdot_d
        worst = max([worst] + [float(np.abs(o.xdot_d - lead).max()) for o in outs.values()])
        x = x + dt * lead.reshape(-1, 3)
    return {n: (us[n], active[n]) for n in names} | {"max_diff": worst}


def profile_ring(name: str, controller, steps: int, top: int = 14) -> None:
    """Print where one controller's ring steps spend their time (cProfile, own time per function, us
    per step; the profiler's overhead inflates many small calls)."""
    import cProfile
    import pstats

    ring_steps({name: controller}, steps=5)
    prof = cProfile.Profile()
    prof.enable()
    ring_steps({name: controller}, steps=steps)
    prof.disable()
    st = pstats.Stats(prof)
    rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])  # type: ignore[attr-defined]
    total = sum(v[2] for _, v in rows)
    print(f"profile, {name}: {total / steps * 1e6:.0f} us a step under the profiler; own time per function:")
    parts = [("_eq21", "avoidance"), ("step", "controller.py"), ("_candidates", "avoidance"),
             ("_measure", "avoidance"), ("_circulation", "avoidance"), ("_batch_blocks", "avoidance"),
             ("task_blocks", "batch"), ("_solve", "avoidance"), ("structured", "avoidance"),
             ("body_shape_jacobians", "batch"), ("_solve_structured", "avoidance"),
             ("row", "avoidance")]  # fmt: skip
    step = sum(v[3] for (f, _, n), v in rows if n == "step" and "avoidance" in f)
    shares = []
    for name, where in parts:
        cum = sum(v[3] for (f, _, n), v in rows if n == name and where in f)
        if cum:
            label = "eq. 21 (NullSpaceController.step)" if where == "controller.py" else name
            shares.append(f"{label} {100 * cum / step:.0f} %")
    print("  with callees, share of AvoidanceController.step: " + ", ".join(shares))
    for (file, line, fn), (_, calls, tt, ct, _) in rows[:top]:
        where = f"{Path(file).name}:{line}({fn})" if line else fn
        us, cum = tt / steps * 1e6, ct / steps * 1e6
        print(f"  {us:8.1f} us  {calls / steps:6.1f} calls  cumulative {cum:8.1f} us  {where}")


def _median(us: list[float]) -> float:
    return statistics.median(us)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dt", type=float, default=0.01, help="mission step, s (default 0.01)")
    ap.add_argument("--passes", type=int, default=5, help="passes over the mission states (default 5)")
    ap.add_argument("--baseline", default=BASELINE_REV, help=f"revision to compare with ({BASELINE_REV})")
    ap.add_argument("--no-baseline", action="store_true", help="measure this tree only")
    ap.add_argument("--ring-steps", type=int, default=80, help="steps of the 30-vehicle ring (default 80)")
    ap.add_argument("--profile", action="store_true", help="cProfile the ring (now, baseline), then exit")
    args = ap.parse_args()
    base, base_sha = (None, None) if args.no_baseline else baseline_formation(args.baseline)
    if base is not None:
        print(f"baseline: formation/ of {args.baseline} ({base_sha}), same process, steps timed alternately")

    states, (lam1, lam2, vmax), source = mission_states(args.dt)
    ctrl = NullSpaceController(lam1, lam2, max_speed_m_s=vmax)
    fast = sum(ctrl._fast_step(x.tolist(), q.tolist(), qd.tolist()) is not None for x, q, qd in states)
    print(f"mission: {source}, dt = {args.dt} s, {len(states)} states; fast path on {fast}/{len(states)}")
    sides = {"now": ctrl}
    if base is not None:
        sides["baseline"] = base.NullSpaceController(lam1, lam2, max_speed_m_s=vmax)
    for c in sides.values():
        time_steps(c.step, states[:500], 1)  # warm-up
    step_us: dict[str, list[float]] = {n: [] for n in sides}
    for p in range(args.passes):  # passes alternate between the sides, the order swapped each pass
        for n in list(sides)[:: 1 if p % 2 == 0 else -1]:
            step_us[n] += time_steps(sides[n].step, states, 1)
    for n, us in step_us.items():
        print(summary(f"NullSpaceController.step ({n})", us))
    if base is not None:
        now, then = _median(step_us["now"]), _median(step_us["baseline"])
        same = (
            Path(base.__file__).with_name("controller.py").read_bytes()
            == (ROOT / "src" / "gcs_formation" / "formation" / "controller.py").read_bytes()
        )
        print(f"  3-vehicle step: now / baseline = {now / then:.3f} (target <= 1; median {now:.2f} us, "
              f"target <= {TARGET_STEP_US:.0f} us on an idle machine)"
              + ("; controller.py is the baseline's, byte for byte" if same else ""))  # fmt: skip

    general = NullSpaceController(lam1, lam2, max_speed_m_s=vmax)

    def general_step(x, q_d, qdot_d):
        return general._general_step(x.tolist(), q_d.tolist(), qdot_d.tolist())

    print(summary("general N-task solver (same eq.)", time_steps(general_step, states[::10], 1)))
    if np.all(np.asarray(lam1)[3:] == np.asarray(lam1)[3]):
        rotation = NullSpaceController(lam1, lam2, max_speed_m_s=vmax, orientation_error="rotation")
        print(summary("rotation-error task 1 (§3.4)", time_steps(rotation.step, states[::10], 1)))

    import gcs_formation.formation.avoidance as avoidance_now

    def avoidance(module, structured: bool = True):
        gains = np.full(6, 2.5), np.full(3, 2.5)
        c = module.AvoidanceController(*gains, 10, (), module.AvoidanceParams(), 3.0)
        c.structured = structured
        return c

    ring = {"structured (now)": avoidance(avoidance_now)}
    if base is not None:
        ring["structured (baseline)"] = avoidance(importlib.import_module(base.__name__ + ".avoidance"))
    if args.profile:
        for n in ring:
            profile_ring(n, ring[n], args.ring_steps)
        return
    ring_steps(ring, steps=5)  # warm-up
    res = ring_steps(ring, steps=args.ring_steps)
    # The general recursion in a run of its own, beside a fresh structured controller: between the
    # two structured ones, its 100x longer steps (SVDs of 60 x 90 matrices) perturbed whichever
    # step came next.
    general = {
        "structured (now, again)": avoidance(avoidance_now),
        "general recursion (now)": avoidance(avoidance_now, structured=False),
    }
    res_g = ring_steps(general, steps=max(10, args.ring_steps // 4))
    for n in [*ring, "general recursion (now)"]:
        us, active = (res | res_g)[n]
        print(summary(f"avoidance, 30 vehicles, {n}", us) + f"   active rows {min(active)}-{max(active)}")
    print(f"  commands agree to {max(res['max_diff'], res_g['max_diff']):.1e} m/s")
    now = _median(res["structured (now)"][0])
    line = f"  30 vehicles, 10 rows: now {now:.0f} us a step (target <= {TARGET_RING_US:.0f} us)"
    if base is not None:
        then = _median(res["structured (baseline)"][0])
        pairs = zip(res["structured (now)"][0], res["structured (baseline)"][0], strict=True)
        per_step = _median([a / b for a, b in pairs])
        r = now / then
        line += (f"; now / baseline = {r:.3f} (medians), {per_step:.3f} (median of each state's "
                 f"ratio); x the baseline's 1.78 ms: {r * 1.78:.2f} ms")  # fmt: skip
    g = _median(res_g["general recursion (now)"][0]) / _median(res_g["structured (now, again)"][0])
    print(line + f"; general / structured = {g:.1f}")

    try:
        from gcs_formation.mission import load_mission
        from gcs_formation.simulate import run_simulation
    except ImportError:
        print("gcs_formation.simulate not available: no mission wall time")
        return
    mission = load_mission(PAPER)
    t0 = time.perf_counter()
    run_simulation(mission, args.dt)
    print(f"run_simulation(paper.toml, dt={args.dt}) wall time: {time.perf_counter() - t0:.3f} s")


if __name__ == "__main__":
    main()
