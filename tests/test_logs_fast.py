"""The formation CSV writer's row cache (logs.FormationCsvWriter.write_row): the same text as
``_format_row``, row for row, whatever the reference does; a malformed row still refused."""

from __future__ import annotations

import random

import numpy as np
import pytest

from gcs_formation.logs import FormationCsvWriter, _format_row, read_formation_csv


def test_rows_are_format_rows_text_across_phase_changes(tmp_path):
    rng = random.Random(0)
    want = []
    with FormationCsvWriter(tmp_path / "f.csv") as w:
        for k in range(400):
            t = k * 0.05
            x = np.array([rng.uniform(-5, 5) for _ in range(9)])
            q = [rng.uniform(-5, 5) for _ in range(9)]  # a list as well as arrays
            tail = [2.0, 2.0, 1.5707963267948966, 0.0, 0.0, 0.0]
            if k >= 150:
                tail = [rng.random() for _ in range(6)]
            if 200 <= k < 215:  # -0.0 then 0.0: equal numbers, not the same text
                tail = [3.0, 3.0, 0.7853981633974483, -0.0 if k < 210 else 0.0, 0.0, 0.0]
            qd = np.array([rng.uniform(-5, 5) for _ in range(3)] + tail)
            want.append(_format_row(t, x, q, qd))
            w.write_row(t, x, q, qd)
    assert (tmp_path / "f.csv").read_text().split("\n", 1)[1] == "".join(want)
    assert len(read_formation_csv(tmp_path / "f.csv").t) == 400


def test_a_row_of_the_wrong_size_is_refused(tmp_path):
    with FormationCsvWriter(tmp_path / "f.csv") as w, pytest.raises(ValueError, match="1 \\+ 9 \\+ 9 \\+ 9"):
        w.write_row(0.0, np.zeros(9), np.zeros(9), np.zeros(8))
