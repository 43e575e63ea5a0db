"""A made-up flight for the live view: a plan and frames that are known functions of time.

For the tests, the benchmark and a look at the page without flying anything
(``python -m gcs_formation.live``). Two formations circle a pillar, a balloon off their path;
each vehicle wobbles about its reference, and the error norms are simple functions of t
(`synthetic_norms`), so a test can tell which frame a page shows.
"""

from __future__ import annotations

import math
from typing import Any

FORMATIONS = ("alpha", "bravo")
END_S = 60.0


def synthetic_plan() -> dict[str, Any]:
    return {
        "name": "synthetic-two-formations",
        "end_s": END_S,
        "formations": list(FORMATIONS),
        "vehicles": [f"{f}.R{r}" for f in FORMATIONS for r in (1, 2, 3)],
        "min_separation_m": 1.0,
        "obstacles": [
            {"name": "pillar", "kind": "cylinder", "x_m": 0.0, "y_m": 0.0, "radius_m": 0.5,
             "z_min_m": 0.0, "z_max_m": 8.0, "margin_m": 1.0},
            {"name": "balloon", "kind": "sphere", "centre_enu_m": [9.0, 9.0, 5.0], "radius_m": 1.0,
             "margin_m": 0.5},
        ],
    }  # fmt: skip


def synthetic_norms(t: float, f: int) -> list[float]:
    """Formation f's [shape, orientation_rad, centroid_m] at mission time t."""
    return [
        0.1 + 0.05 * math.sin(t + f),
        0.02 * (1.0 + math.cos(0.7 * t + f)),
        0.05 * abs(math.sin(0.5 * t + f)) + 0.001 * f,
    ]


def _centroid(t: float, f: int) -> tuple[float, float, float]:
    a = 0.25 * t + math.pi * f
    return (5.0 * math.cos(a), 5.0 * math.sin(a), 2.0 + 0.5 * math.sin(0.3 * t + f))


def synthetic_frame(t: float) -> dict[str, Any]:
    """The frame at mission time t (the schema of the package docstring)."""
    formations = []
    everyone: list[tuple[str, list[float]]] = []
    for f, name in enumerate(FORMATIONS):
        cx, cy, cz = _centroid(t, f)
        yaw = 0.25 * t + math.pi * f + math.pi / 2
        corners = [yaw + k * 2 * math.pi / 3 for k in range(3)]
        reference = [[cx + 1.2 * math.cos(a), cy + 1.2 * math.sin(a), cz] for a in corners]
        positions = [
            [x + 0.1 * math.sin(3 * t + k), y + 0.1 * math.cos(2 * t + k), z + 0.05 * math.sin(t + k)]
            for k, (x, y, z) in enumerate(reference)
        ]
        shape, orientation, centroid = synthetic_norms(t, f)
        error = [centroid, 0.0, 0.0, shape, 0.0, 0.0, 0.0, 0.0, orientation]
        formations.append(
            {"name": name, "positions_enu": positions, "reference_enu": reference, "error": error,
             "norms": [shape, orientation, centroid]}
        )  # fmt: skip
        everyone += [(f"{name}.R{k + 1}", p) for k, p in enumerate(positions)]
    best = min(
        ((math.dist(p, q), a, b) for i, (a, p) in enumerate(everyone) for b, q in everyone[i + 1 :]),
    )
    clearance, nearest = min((math.hypot(p[0], p[1]) - 0.5, "pillar") for _, p in everyone)
    lost = 20.0 <= t % 40.0 < 22.0  # one link drops out for 2 s every 40 s
    links = [
        {"name": v, "silence_s": (1.0 + t % 40.0 - 20.0 if lost and v == "bravo.R2" else 0.05), "state": "ok"}
        for v, _ in everyone
    ]
    if lost:
        links[4]["state"] = "LOST"
    return {
        "t": t,
        "stage": "mission" if t < END_S else "settle",
        "phase": ("A", "B", "C")[min(int(t // 20.0), 2)] if t < END_S else None,
        "formations": formations,
        "links": links,
        "separation": {"min_m": best[0], "pair": [best[1], best[2]], "clearance_m": clearance,
                       "obstacle": nearest},
    }  # fmt: skip
