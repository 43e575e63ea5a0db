"""The live view's plan message from a `MissionPlan`: what each browser is sent when it connects."""

from __future__ import annotations

import math
from typing import Any

from gcs_formation.mission.model import CylinderObstacle, MissionPlan, SphereObstacle


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def obstacle_summary(obstacle: SphereObstacle | CylinderObstacle, name: str) -> dict[str, Any]:
    """One obstacle as the page draws it (an open cylinder end is None)."""
    if isinstance(obstacle, SphereObstacle):
        return {
            "name": name,
            "kind": "sphere",
            "centre_enu_m": [float(c) for c in obstacle.centre_enu_m],
            "radius_m": float(obstacle.radius_m),
            "margin_m": float(obstacle.margin_m),
        }
    return {
        "name": name,
        "kind": "cylinder",
        "x_m": float(obstacle.x_m),
        "y_m": float(obstacle.y_m),
        "radius_m": float(obstacle.radius_m),
        "z_min_m": _finite_or_none(obstacle.z_min_m),
        "z_max_m": _finite_or_none(obstacle.z_max_m),
        "margin_m": float(obstacle.margin_m),
    }


def plan_summary(plan: MissionPlan) -> dict[str, Any]:
    """The ``plan=`` of `LiveView` (schema in the package docstring) for ``plan``."""
    return {
        "name": plan.name,
        "end_s": float(plan.end_s),
        "formations": list(plan.formation_names),
        "vehicles": list(plan.vehicle_names),
        "min_separation_m": float(plan.min_separation_m),
        "obstacles": [
            obstacle_summary(o, name) for o, name in zip(plan.obstacles, plan.obstacle_names, strict=True)
        ],
    }
