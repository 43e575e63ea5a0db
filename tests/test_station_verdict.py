"""The verdict behind exit 0 or 5: in formation at the end, landed on the final positions."""

from __future__ import annotations

import math

import numpy as np
from test_fly_helpers import SPEC6_FINAL_XY

from gcs_formation.station.verdict import EXIT_OFF_FORMATION, FormationTolerance, judge

FINAL = np.column_stack([SPEC6_FINAL_XY, np.zeros(3)])  # (3, 3) world ENU m


def test_a_flight_on_its_final_formation_is_in_formation():
    err = np.array([0.01, -0.02, 0.0, 0.03, -0.01, 0.02, 0.005, -0.004, 0.003])
    landed = FINAL + np.array([[0.01, -0.01, 0.0], [0.0, 0.02, 0.0], [-0.015, 0.0, 0.0]])
    v = judge(err, landed, FINAL)
    assert v.in_formation and v.reasons == []
    assert v.landed_xy_m == [round(math.hypot(0.01, 0.01), 4), 0.02, 0.015]
    assert v.final_shape == round(math.sqrt(0.03**2 + 0.01**2 + 0.02**2), 4)


def test_a_mirrored_triangle_that_landed_off_its_positions_is_off_formation():
    # issue 9: orientation error 2.5 rad at the end, R3 3.7 m from its final position
    err = np.array([0.2, 0.1, 0.0, 0.05, 0.02, 0.1, 0.1, 0.2, 2.5])
    landed = FINAL.copy()
    landed[2, :2] += (3.0, -2.2)
    v = judge(err, landed, FINAL, names=("R1", "R2", "R3"))
    assert not v.in_formation
    assert any(r.startswith("orientation error 2.5") for r in v.reasons), v.reasons
    assert any(r.startswith("R3 landed 3.72 m") for r in v.reasons), v.reasons
    assert not any(r.startswith(("R1", "R2")) for r in v.reasons)
    assert EXIT_OFF_FORMATION == 5


def test_each_tolerance_is_its_own_check():
    tol = FormationTolerance(shape=0.1, orientation_rad=0.05, centroid_m=0.1, landed_xy_m=0.2)
    on = np.zeros(9)
    for i, what in ((0, "centroid"), (3, "shape"), (6, "orientation")):
        e = on.copy()
        e[i] = 0.11 if what != "orientation" else 0.06
        v = judge(e, FINAL, FINAL, tol)
        assert [r.split()[0] for r in v.reasons] == [what], v.reasons
    assert judge(on, FINAL + np.array([0.0, 0.19, 0.0]), FINAL, tol).in_formation
    assert not judge(on, FINAL + np.array([0.0, 0.21, 0.0]), FINAL, tol).in_formation


def test_no_end_of_mission_or_no_landing_is_off_formation():
    v = judge(None, None, FINAL)
    assert not v.in_formation
    assert v.reasons == ["the formation never reached the end of the mission", "no landed positions"]


def test_a_nan_error_is_never_in_formation():
    e = np.zeros(9)
    e[4] = math.nan
    assert not judge(e, FINAL, FINAL).in_formation
