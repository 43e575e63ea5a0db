"""Time NullSpaceController.step along the paper's mission (SPEC §6); prints microseconds per step.

    .venv/bin/python benchmarks/bench_controller.py [--dt 0.01] [--passes 5]

The mission states come from a kinematic run (x += xdot_d dt) of the Section V mission, with the
references of configs/paper.toml when the mission package is there, else those of SPEC §6 written out
here. Each step is timed on its own (perf_counter_ns); median and p99 over all steps of all passes.
Also timed: the general N-task solver on the same states; the avoidance controller with 30 vehicles
(10 formations) held apart by 10 active rows, with the general recursion and the structured solve side
by side in the same run (issue 12, target 1 ms); and, if `gcs_formation.simulate` exists, the wall time
of one simulated mission.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import numpy as np

from gcs_formation.formation import NullSpaceController

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"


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
    ctrl = NullSpaceController(lam1, lam2, max_speed_m_s=vmax)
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


def ring_steps(
    structured: bool, k: int = 10, steps: int = 80, dt: float = 0.05
) -> tuple[list[float], list[int]]:
    """AvoidanceController.step timed along a kinematic run of k formations (2 m equilateral
    triangles) on a circle of radius 5 m, each referenced 30 % nearer the centre: their neighbours
    close in until the avoidance task holds them ~1 m apart with one active row per neighbour pair
    (10 for k = 10). Returns (us per step, active rows per step); structured=False times the general
    recursion alone (issue 11's solver) on the same run."""
    from gcs_formation.formation import inverse
    from gcs_formation.formation.avoidance import AvoidanceController, AvoidanceParams

    xs, qd = [], []
    for f in range(k):
        a = 2 * math.pi * f / k
        c = np.array([5.0 * math.cos(a), 5.0 * math.sin(a), 3.0])
        q = np.array([*c, 2.0, 2.0, math.pi / 3, 0.0, 0.0, a + math.pi])
        xs.append(np.asarray(inverse(q)).reshape(3, 3))
        qd.append(np.array([*(0.7 * c[:2]), 3.0, 2.0, 2.0, math.pi / 3, 0.0, 0.0, a + math.pi]))
    x, qd = np.concatenate(xs), np.array(qd)
    ctl = AvoidanceController(np.full(6, 2.5), np.full(3, 2.5), k, (), AvoidanceParams(), 3.0)
    ctl.structured = structured
    us, active = [], []
    for _ in range(steps):
        t0 = time.perf_counter_ns()
        out = ctl.step(x, qd, np.zeros_like(qd))
        us.append((time.perf_counter_ns() - t0) / 1e3)
        active.append(len(out.active))
        x = x + dt * out.xdot_d.reshape(-1, 3)
    return us, active


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dt", type=float, default=0.01, help="mission step, s (default 0.01)")
    ap.add_argument("--passes", type=int, default=5, help="passes over the mission states (default 5)")
    args = ap.parse_args()

    states, (lam1, lam2, vmax), source = mission_states(args.dt)
    ctrl = NullSpaceController(lam1, lam2, max_speed_m_s=vmax)
    fast = sum(ctrl._fast_step(x.tolist(), q.tolist(), qd.tolist()) is not None for x, q, qd in states)
    print(f"mission: {source}, dt = {args.dt} s, {len(states)} states; fast path on {fast}/{len(states)}")
    time_steps(ctrl.step, states[:500], 1)  # warm-up
    print(summary("NullSpaceController.step", time_steps(ctrl.step, states, args.passes)))

    general = NullSpaceController(lam1, lam2, max_speed_m_s=vmax)

    def general_step(x, q_d, qdot_d):
        return general._general_step(x.tolist(), q_d.tolist(), qdot_d.tolist())

    print(summary("general N-task solver (same eq.)", time_steps(general_step, states[::10], 1)))
    if np.all(np.asarray(lam1)[3:] == np.asarray(lam1)[3]):
        rotation = NullSpaceController(lam1, lam2, max_speed_m_s=vmax, orientation_error="rotation")
        print(summary("rotation-error task 1 (§3.4)", time_steps(rotation.step, states[::10], 1)))

    for structured in (False, True):
        us, active = ring_steps(structured)
        name = "structured" if structured else "general recursion"
        print(summary(f"avoidance, 30 vehicles, {name}", us) + f"   active rows {min(active)}-{max(active)}")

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
