"""Random obstacles for the avoidance controller's scenes, shared by its tests and
benchmarks/bench_avoidance_worst.py (the same draws from the same generator: seeded scenes stay
what they were). World ENU, m."""

from __future__ import annotations

import numpy as np

from gcs_formation.formation.avoidance import Obstacle, Sphere, VerticalCylinder


def random_obstacles(rng: np.random.Generator, spread_m: float, below: int) -> list[Obstacle]:
    """0 to ``below - 1`` obstacles within +-``spread_m`` of the origin: spheres at 3 m up and
    vertical cylinders, even odds, radii 0.3-1 m."""
    obstacles: list[Obstacle] = []
    for _ in range(int(rng.integers(0, below))):
        p = rng.uniform(-spread_m, spread_m, 3)
        if rng.random() < 0.5:
            obstacles.append(Sphere((p[0], p[1], 3.0), rng.uniform(0.3, 1.0)))
        else:
            obstacles.append(VerticalCylinder(p[0], p[1], rng.uniform(0.3, 1.0)))
    return obstacles
