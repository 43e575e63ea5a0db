"""Kinematic simulation of a plan of k formations with collision avoidance (issue 11).

Every vehicle is a single integrator (xdot = command, world ENU m/s), as in `simulate`; the
command is `formation.avoidance.AvoidanceController`'s: the vehicle-vehicle and obstacle
distance tasks above each formation's shape and orientation, above its centroid (eq. 21 per
formation, bit for bit, while no distance task is engaged). The plan's `min_separation_m` is the
safe distance and each obstacle's margin its clearance. The result records, per step, the
closest pair and the closest obstacle approach, so a caller can check that the run never went
below them, and each formation's final task error. `simulate_plan` and `plan_summary` do no I/O;
`run_simulate_cli` at the end is `gcs-formation simulate` (a plan file here, any other in
`simulate.run_simulation_cli`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs_formation.formation.avoidance import (
    AvoidanceController,
    AvoidanceParams,
    Sphere,
    VerticalCylinder,
)
from gcs_formation.logs import (
    RUN_SUMMARY_NAME,
    SEPARATION_CSV_NAME,
    SeparationCsvWriter,
    formation_csv_name,
    write_formation_csv,
)
from gcs_formation.mission import load_plan
from gcs_formation.mission.model import CylinderObstacle, MissionPlan, Obstacle, SphereObstacle
from gcs_formation.simulate import (
    Progress,
    check_step,
    out_error,
    require_initial_positions,
    run_simulation_cli,
    time_grid,
    writable_out,
)


@dataclass(frozen=True)
class PlanSimulation:
    """``t`` (M,) s; ``x`` (M, 3k, 3) world ENU m; ``min_separation_m`` and ``min_clearance_m``
    (M,) per step, m (inf without pairs / obstacles); ``engaged`` (M,) steps on which the
    avoidance level acted; ``final_error`` (k, 9) q_d - q at the end (angles wrapped).

    Also per step: ``q`` and ``q_d`` (M, k, 9) each formation's measured formation variables and
    reference (SPEC q order, m and rad: the formation CSV's columns); ``closest_pair`` (M, 2) the
    two vehicles (v = 3 f + r) of ``min_separation_m`` and ``closest_obstacle`` (M, 2) the
    (vehicle, obstacle index) of ``min_clearance_m``, -1 where there is none; ``satisfied`` (M,)
    the command met every distance inequality (`SeparationStatus.satisfied`)."""

    t: np.ndarray
    x: np.ndarray
    min_separation_m: np.ndarray
    min_clearance_m: np.ndarray
    engaged: np.ndarray
    final_error: np.ndarray
    q: np.ndarray
    q_d: np.ndarray
    closest_pair: np.ndarray
    closest_obstacle: np.ndarray
    satisfied: np.ndarray

    def formation_positions(self, f: int) -> np.ndarray:
        """(M, 9): formation f's R1, R2, R3 positions per step, world ENU m (x1..z3 of its CSV)."""
        return self.x[:, 3 * f : 3 * f + 3, :].reshape(len(self.t), 9)


def avoidance_obstacles(plan: MissionPlan) -> list[Sphere | VerticalCylinder]:
    """The plan's obstacles as the avoidance task's (same fields, margins kept)."""
    out: list[Sphere | VerticalCylinder] = []
    for o in plan.obstacles:
        if isinstance(o, SphereObstacle):
            out.append(Sphere(tuple(o.centre_enu_m), o.radius_m, margin_m=o.margin_m))
        elif isinstance(o, CylinderObstacle):
            out.append(VerticalCylinder(o.x_m, o.y_m, o.radius_m, o.z_min_m, o.z_max_m, margin_m=o.margin_m))
        else:  # pragma: no cover - the loader knows no other kind
            raise TypeError(f"unknown obstacle {o!r}")
    return out


def simulate_plan(
    plan: MissionPlan, dt_s: float = 0.02, *, progress: Callable[[float], None] | None = None
) -> PlanSimulation:
    """Fly ``plan`` from its start positions to its end, every ``dt_s`` s (forward Euler).

    ``progress(fraction)`` is called now and then with the fraction of mission time done (0..1).
    """
    first = plan.formations[0]
    k = len(plan.formations)
    obstacles = avoidance_obstacles(plan)
    params = AvoidanceParams(safe_distance_m=plan.min_separation_m)
    ctl = AvoidanceController(
        first.lambda1, first.lambda2, k, obstacles, params, first.max_speed_m_s,
        orientation_error=first.orientation_error,
    )  # fmt: skip
    t = time_grid(plan.end_s, dt_s)
    m = len(t)
    x = np.asarray(plan.initial_positions_enu, dtype=float).reshape(3 * k, 3).copy()
    xs = np.empty((m, 3 * k, 3))
    q, q_d = np.empty((m, k, 9)), np.empty((m, k, 9))
    sep, clr = np.empty(m), np.empty(m)
    pair, near = np.full((m, 2), -1), np.full((m, 2), -1)
    engaged, satisfied = np.zeros(m, dtype=bool), np.zeros(m, dtype=bool)
    err = np.zeros((k, 9))
    report_every = max(1, m // 100)
    for n, tn in enumerate(t):
        refs = [f.reference(float(tn)) for f in plan.formations]
        q_d[n] = [r.q_d for r in refs]
        out = ctl.step(x, q_d[n], np.array([r.qdot_d for r in refs]))
        s = out.status  # at these positions
        xs[n], sep[n], clr[n], engaged[n], satisfied[n], err = (
            x, s.min_separation_m, s.min_clearance_m, bool(out.engaged), s.satisfied, out.error,
        )  # fmt: skip
        q[n] = [o.q for o in out.formations]
        if s.closest_pair is not None:
            pair[n] = s.closest_pair
        if s.closest_obstacle is not None:
            near[n] = s.closest_obstacle
        if n + 1 < m:
            x = x + out.xdot_d.reshape(3 * k, 3) * (t[n + 1] - tn)
        if progress is not None and (n % report_every == 0 or n + 1 == m):
            progress(tn / plan.end_s)
    return PlanSimulation(
        t, xs, sep, clr, engaged, np.asarray(err, dtype=float), q, q_d, pair, near, satisfied
    )


def formation_log_names(plan: MissionPlan) -> tuple[str | None, ...]:
    """What `logs.formation_csv_name` takes per formation: (None,) for one formation (its log is
    formation.csv), else each formation's name (formation-<name>.csv)."""
    return (None,) if len(plan.formations) == 1 else plan.formation_names


def plan_summary(plan: MissionPlan) -> dict:
    """summary.json's "plan" entry (JSON types only): the formations' names in order, the minimum
    separation (m) and each obstacle as {"name", "kind", its geometry fields (world ENU m; a
    cylinder's missing caps as null), "margin_m"}."""
    return {
        "formations": list(plan.formation_names),
        "min_separation_m": float(plan.min_separation_m),
        "obstacles": [_obstacle_summary(o) for o in plan.obstacles],
    }


def _obstacle_summary(o: Obstacle) -> dict:
    if isinstance(o, SphereObstacle):
        geometry: dict = {"centre_enu_m": [float(v) for v in o.centre_enu_m], "radius_m": float(o.radius_m)}
    else:
        geometry = {
            "x_m": float(o.x_m), "y_m": float(o.y_m), "radius_m": float(o.radius_m),
            "z_min_m": _finite_or_none(o.z_min_m), "z_max_m": _finite_or_none(o.z_max_m),
        }  # fmt: skip
    return {"name": o.name, "kind": o.kind, **geometry, "margin_m": float(o.margin_m)}


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def obstacle_clearances(plan: MissionPlan, sim: PlanSimulation) -> np.ndarray:
    """(M, n_obstacles): per step, each obstacle's smallest clearance to any vehicle, m (the
    mission model's signed distance to its surface; compare with its ``margin_m``)."""
    m = len(sim.t)
    points = sim.x.reshape(-1, 3)
    out = np.empty((m, len(plan.obstacles)))
    for i, o in enumerate(plan.obstacles):
        out[:, i] = o.clearance_m(points).reshape(m, -1).min(axis=1)
    return out


# -- `gcs-formation simulate` of a plan file -------------------------------------------------------------
_PLAN_ROOT_KEYS = ("formations", "obstacles")
_PLAN_FLIGHT_KEYS = ("min_separation_m", "obstacle_margin_m")


def is_plan_file(data: dict) -> bool:
    """A parsed mission file that only `load_plan` reads: ``[[formations]]``, ``[[obstacles]]`` or
    ``[flight]``'s plan keys (`load_mission` refuses each of them)."""
    flight = data.get("flight")
    return any(k in data for k in _PLAN_ROOT_KEYS) or (
        isinstance(flight, dict) and any(k in flight for k in _PLAN_FLIGHT_KEYS)
    )


def run_simulate_cli(mission_path: Path, dt_s: float, out_dir: Path, plot: bool) -> int:
    """`gcs-formation simulate FILE`: a plan file (`is_plan_file`) runs `run_plan_cli`, any other
    `simulate.run_simulation_cli`, unchanged (formation.csv, the same output)."""
    from gcs_formation.mission.loader import read_toml

    if is_plan_file(read_toml(Path(mission_path))):
        return run_plan_cli(mission_path, dt_s, out_dir, plot)
    return run_simulation_cli(mission_path, dt_s, out_dir, plot)


def run_plan_cli(mission_path: Path, dt_s: float, out_dir: Path, plot: bool) -> int:
    """Load a plan, simulate it, write each formation's CSV, separation.csv and summary.json (and
    the plots) into ``out_dir``; print one line per formation and the closest approaches. Returns 0
    (a run below the minimum separation says so; it is a finding, not an error)."""
    started = time.perf_counter()
    plan = load_plan(mission_path)
    for f in plan.formations:
        require_initial_positions(f)
    check_step(plan.formations[0], dt_s)  # every formation has the file's gains and end
    out_dir = Path(out_dir)
    csv_paths = [out_dir / formation_csv_name(n) for n in formation_log_names(plan)]
    progress = Progress("simulate")
    with writable_out(out_dir, csv_paths[0]):
        sim = simulate_plan(plan, dt_s, progress=progress if progress.tty else None)
    summary = run_summary(plan, sim, dt_s)
    summary["mission"] = str(mission_path)
    try:
        for f, path in enumerate(csv_paths):
            write_formation_csv(path, sim.t, sim.formation_positions(f), sim.q[:, f], sim.q_d[:, f])
        written = [*csv_paths, write_separation_csv(out_dir / SEPARATION_CSV_NAME, plan, sim)]
        summary["files"] = [str(p) for p in written]
        summary_path = out_dir / RUN_SUMMARY_NAME
        summary_path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        written.append(summary_path)
        if plot:
            from gcs_formation.plots import plot_run_dir

            written += plot_run_dir(out_dir)
    except OSError as e:
        raise out_error(out_dir, e, out_dir) from None
    for line in plan_summary_lines(plan, summary, time.perf_counter() - started):
        print(line)
    print(f"wrote {out_dir}: {', '.join(p.name for p in written)}")
    return 0


def write_separation_csv(path: Path, plan: MissionPlan, sim: PlanSimulation) -> Path:
    """DIR/separation.csv of a simulated plan (raises the writer's OSError, if any)."""
    vehicles, obstacles = plan.vehicle_names, plan.obstacle_names
    with SeparationCsvWriter(path) as w:
        for n, tn in enumerate(sim.t):
            (a, b), (v, o) = sim.closest_pair[n], sim.closest_obstacle[n]
            pair = (vehicles[a], vehicles[b]) if a >= 0 else None
            w.write_row(
                tn, sim.min_separation_m[n], pair, sim.min_clearance_m[n], obstacles[o] if v >= 0 else None,
                bool(sim.engaged[n]),
            )  # fmt: skip
    if w.error is not None:
        raise w.error
    return path


def run_summary(plan: MissionPlan, sim: PlanSimulation, dt_s: float) -> dict:
    """summary.json of a simulated plan (JSON types only; no obstacle: clearances null).

    "plan" (`plan_summary`); "min_separation_m_flown" and "min_clearance_m_flown" (the smallest
    over the run, m); "separation": where (the station's report.separation keys: "min_separation_m",
    "pair" (names), "t_s", "required_m", "min_clearance_m", "obstacle", plus "clearance_t_s");
    "obstacles": each one's smallest clearance against its margin; "engaged_s" (s) and
    "engaged_steps"; "formations": each one's final task error (q_d - q, angles wrapped) and its norms.
    """
    from gcs_formation.station.status import error_norms

    vehicles, obstacles = plan.vehicle_names, plan.obstacle_names
    n = int(np.argmin(sim.min_separation_m))
    a, b = sim.closest_pair[n]
    separation: dict = {
        "min_separation_m": _finite_or_none(float(sim.min_separation_m[n])),
        "pair": [vehicles[a], vehicles[b]] if a >= 0 else None,
        "t_s": float(sim.t[n]),
        "required_m": float(plan.min_separation_m),
        "min_clearance_m": None,
        "obstacle": None,
        "clearance_t_s": None,
    }
    per_obstacle = []
    if plan.obstacles:
        c = int(np.argmin(sim.min_clearance_m))
        separation.update(
            min_clearance_m=float(sim.min_clearance_m[c]),
            obstacle=obstacles[sim.closest_obstacle[c][1]],
            clearance_t_s=float(sim.t[c]),
        )
        clear = obstacle_clearances(plan, sim)
        for i, o in enumerate(plan.obstacles):
            j = int(np.argmin(clear[:, i]))
            per_obstacle.append(
                {"name": obstacles[i], "min_clearance_m": float(clear[j, i]), "t_s": float(sim.t[j]),
                 "margin_m": float(o.margin_m)}
            )  # fmt: skip
    steps = np.diff(sim.t, append=sim.t[-1])  # step n lasts until t[n + 1]
    formations = []
    for f, name in enumerate(plan.formation_names):
        e = sim.final_error[f]
        shape, orientation, centroid = error_norms(e)
        formations.append(
            {"name": name, "final_error": [float(v) for v in e], "shape": shape,
             "orientation_rad": orientation, "centroid_m": centroid}
        )  # fmt: skip
    return {
        "command": "simulate",
        "name": plan.name,
        "end_s": float(plan.end_s),
        "dt_s": float(dt_s),
        "rows": len(sim.t),
        "plan": plan_summary(plan),
        "min_separation_m_flown": separation["min_separation_m"],
        "min_clearance_m_flown": separation["min_clearance_m"],
        "separation": separation,
        "obstacles": per_obstacle,
        "engaged_s": float(steps[sim.engaged].sum()),
        "engaged_steps": int(sim.engaged.sum()),
        "separation_satisfied": bool(sim.satisfied.all()),
        "formations": formations,
    }


def plan_summary_lines(plan: MissionPlan, summary: dict, wall_s: float) -> list[str]:
    """What `simulate` prints for a plan: one line for the run, one per formation (final error
    norms), the minimum separation and clearance against the mission's."""
    k = len(plan.formations)
    lines = [
        f"simulated {plan.name} ({k} formation{'s' if k > 1 else ''}, {plan.n_vehicles} vehicles, "
        f"{plan.end_s:g} s, dt {summary['dt_s']:g} s, {summary['rows']} rows); avoidance engaged "
        f"{summary['engaged_s']:.2f} s; wall time {wall_s:.2f} s"
    ]
    width = max(len(f["name"]) for f in summary["formations"])
    lines += [
        f"  {f['name']:<{width}}  final errors: shape {f['shape']:.2e}, "
        f"orientation {f['orientation_rad']:.2e} rad, centroid {f['centroid_m']:.2e} m"
        for f in summary["formations"]
    ]
    sep = summary["separation"]
    if sep["pair"] is not None:
        d, need = sep["min_separation_m"], sep["required_m"]
        lines.append(
            f"min separation {d:.3f} m ({sep['pair'][0]} and {sep['pair'][1]} at t = {sep['t_s']:.2f} s), "
            f"mission minimum {need:g} m: {'ok' if d >= need else 'BELOW THE MINIMUM'}"
        )
    if summary["obstacles"]:
        worst = min(summary["obstacles"], key=lambda o: o["min_clearance_m"] - o["margin_m"])
        d, need = worst["min_clearance_m"], worst["margin_m"]
        lines.append(
            f"min clearance {d:.3f} m ({worst['name']} at t = {worst['t_s']:.2f} s), its margin {need:g} m: "
            f"{'ok' if d >= need else 'BELOW THE MARGIN'}"
        )
    return lines
