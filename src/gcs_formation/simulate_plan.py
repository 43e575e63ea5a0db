"""Kinematic simulation of a plan of k formations with collision avoidance (issue 11, no I/O).

Every vehicle is a single integrator (xdot = command, world ENU m/s), as in `simulate`; the
command is `formation.avoidance.AvoidanceController`'s: the vehicle-vehicle and obstacle
distance tasks above each formation's shape and orientation, above its centroid (eq. 21 per
formation, bit for bit, while no distance task is engaged). The plan's `min_separation_m` is the
safe distance and each obstacle's margin its clearance. The result records, per step, the
closest pair and the closest obstacle approach, so a caller can check that the run never went
below them, and each formation's final task error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs_formation.formation.avoidance import (
    AvoidanceController,
    AvoidanceParams,
    Sphere,
    VerticalCylinder,
)
from gcs_formation.mission.model import CylinderObstacle, MissionPlan, SphereObstacle
from gcs_formation.simulate import time_grid


@dataclass(frozen=True)
class PlanSimulation:
    """``t`` (M,) s; ``x`` (M, 3k, 3) world ENU m; ``min_separation_m`` and ``min_clearance_m``
    (M,) per step, m (inf without pairs / obstacles); ``engaged`` (M,) steps on which the
    avoidance level acted; ``final_error`` (k, 9) q_d - q at the end (angles wrapped)."""

    t: np.ndarray
    x: np.ndarray
    min_separation_m: np.ndarray
    min_clearance_m: np.ndarray
    engaged: np.ndarray
    final_error: np.ndarray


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


def simulate_plan(plan: MissionPlan, dt_s: float = 0.02) -> PlanSimulation:
    """Fly ``plan`` from its start positions to its end, every ``dt_s`` s (forward Euler)."""
    first = plan.formations[0]
    k = len(plan.formations)
    obstacles = avoidance_obstacles(plan)
    params = AvoidanceParams(safe_distance_m=plan.min_separation_m)
    ctl = AvoidanceController(
        first.lambda1, first.lambda2, k, obstacles, params, first.max_speed_m_s,
        orientation_error=first.orientation_error,
    )  # fmt: skip
    t = time_grid(plan.end_s, dt_s)
    x = np.asarray(plan.initial_positions_enu, dtype=float).reshape(3 * k, 3).copy()
    xs = np.empty((len(t), 3 * k, 3))
    sep, clr = np.empty(len(t)), np.empty(len(t))
    engaged = np.zeros(len(t), dtype=bool)
    err = np.zeros((k, 9))
    for n, tn in enumerate(t):
        refs = [m.reference(float(tn)) for m in plan.formations]
        out = ctl.step(x, np.array([r.q_d for r in refs]), np.array([r.qdot_d for r in refs]))
        s = out.status  # at these positions
        xs[n], sep[n], clr[n], engaged[n], err = (
            x,
            s.min_separation_m,
            s.min_clearance_m,
            bool(out.engaged),
            out.error,
        )
        if n + 1 < len(t):
            x = x + out.xdot_d.reshape(3 * k, 3) * (t[n + 1] - tn)
    return PlanSimulation(t, xs, sep, clr, engaged, np.asarray(err, dtype=float))
