"""The kinematic simulation of several formations with avoidance: configs/showcase.toml, whose
references bring two pairs of formations within 0.02 m of each other, flown with the avoidance
task on top: never below the plan's minimum separation or an obstacle's margin, and every
formation back on its reference by the end."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gcs_formation.mission import load_plan
from gcs_formation.simulate_plan import simulate_plan
from gcs_formation.station.status import error_norms

SHOWCASE = Path(__file__).resolve().parents[1] / "configs" / "showcase.toml"


def test_the_showcase_keeps_its_minimum_separation_and_every_formation_recovers():
    plan = load_plan(SHOWCASE)
    assert plan.closest_approach.distance_m < 0.1  # flown as references, they would collide
    r = simulate_plan(plan, dt_s=0.02)
    assert r.x.shape == (len(r.t), 9, 3)
    assert r.engaged.any(), "the avoidance task never acted: the test proves nothing"
    assert r.min_separation_m.min() >= plan.min_separation_m - 1e-9, r.min_separation_m.min()
    margin = min(o.margin_m for o in plan.obstacles)
    assert r.min_clearance_m.min() >= margin - 1e-9, r.min_clearance_m.min()
    for f, e in enumerate(r.final_error):
        shape, orientation, centroid = error_norms(e)
        assert shape < 0.01 and orientation < 0.01 and centroid < 0.01, (f, shape, orientation, centroid)
    assert np.all(np.isfinite(r.x))
