"""The kinematic simulation of several formations with avoidance: configs/showcase.toml, whose
references bring two pairs of formations within 0.02 m of each other, flown with the avoidance
task on top: never below the plan's minimum separation or an obstacle's margin, and every
formation back on its reference by the end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_formation.formation import direct
from gcs_formation.mission import MissionPlan, load_plan
from gcs_formation.simulate_plan import (
    PlanSimulation,
    formation_log_names,
    obstacle_clearances,
    simulate_plan,
)
from gcs_formation.station.status import error_norms

SHOWCASE = Path(__file__).resolve().parents[1] / "configs" / "showcase.toml"


@pytest.fixture(scope="module")
def plan() -> MissionPlan:
    return load_plan(SHOWCASE)


@pytest.fixture(scope="module")
def run(plan: MissionPlan) -> tuple[PlanSimulation, list[float]]:
    done: list[float] = []
    return simulate_plan(plan, dt_s=0.02, progress=done.append), done


def test_the_showcase_keeps_its_minimum_separation_and_every_formation_recovers(plan, run):
    assert plan.closest_approach.distance_m < 0.1  # flown as references, they would collide
    r, _ = run
    assert r.x.shape == (len(r.t), 9, 3)
    assert r.engaged.any(), "the avoidance task never acted: the test proves nothing"
    assert r.min_separation_m.min() >= plan.min_separation_m - 1e-9, r.min_separation_m.min()
    margin = min(o.margin_m for o in plan.obstacles)
    assert r.min_clearance_m.min() >= margin - 1e-9, r.min_clearance_m.min()
    for f, e in enumerate(r.final_error):
        shape, orientation, centroid = error_norms(e)
        assert shape < 0.01 and orientation < 0.01 and centroid < 0.01, (f, shape, orientation, centroid)
    assert np.all(np.isfinite(r.x))


def test_each_step_records_what_the_logs_need(plan: MissionPlan, run):
    """q, q_d per formation (the formation CSV's columns), the closest pair and obstacle (separation.csv)."""
    r, done = run
    k = len(plan.formations)
    assert r.q.shape == r.q_d.shape == (len(r.t), k, 9) and r.closest_pair.shape == (len(r.t), 2)
    for n in (0, 400, 551, len(r.t) - 1):
        for f, m in enumerate(plan.formations):
            np.testing.assert_array_equal(r.q_d[n, f], m.reference(float(r.t[n])).q_d)
            np.testing.assert_allclose(r.q[n, f], direct(r.formation_positions(f)[n]), atol=1e-12)
        a, b = r.closest_pair[n]
        assert r.min_separation_m[n] == pytest.approx(np.linalg.norm(r.x[n, a] - r.x[n, b]), abs=1e-12)
    clearance = obstacle_clearances(plan, r)  # the mission model's distances, the controller's below
    np.testing.assert_allclose(clearance.min(axis=1), r.min_clearance_m, atol=1e-9)
    v, o = r.closest_obstacle.T
    np.testing.assert_allclose(clearance[np.arange(len(r.t)), o], r.min_clearance_m, atol=1e-9)
    assert set(v) <= set(range(9)) and r.satisfied.all()
    assert done[0] == 0.0 and done[-1] == 1.0 and 50 <= len(done) <= 110 and done == sorted(done)
    assert formation_log_names(plan) == ("west", "south", "east")
