"""gcs_formation.figures on a synthetic run directory whose figures are known by construction."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from gcs_formation.figures import SPEC6_FINAL_XY, figures, table_row
from gcs_formation.logs import write_formation_csv
from gcs_formation.station.demo import PAPER_FINAL_XY


def _run(tmp_path, with_summary: bool):
    t = np.arange(0.0, 20.0, 0.05)
    q_d = np.zeros((len(t), 9))
    q = np.zeros((len(t), 9))
    q[:, 0] = np.where(t < 8.0, 1.0, 0.0) + np.where((t >= 8.0) & (t < 12.0), 0.03, 0.0)  # x centroid
    q[:, 1] = np.where(t >= 12.0, 0.04, 0.0)  # y centroid, after 12 s
    q[:, 3] = 0.3  # d1: shape error 0.3 throughout
    q_d[:, 8] = np.pi - 0.01  # psi reference near +pi, measured -pi + 0.01: wrapped error -0.02
    q[:, 8] = -np.pi + 0.01
    write_formation_csv(tmp_path / "formation.csv", t, np.zeros((len(t), 9)), q, q_d)
    if with_summary:
        landed = [[*SPEC6_FINAL_XY[0], 0.0], [SPEC6_FINAL_XY[1][0] + 0.03, SPEC6_FINAL_XY[1][1], 0.0],
                  [*SPEC6_FINAL_XY[2], 0.01]]  # fmt: skip
        ends = [{"phase": "A", "shape": 1.5, "orientation_rad": 0.25, "centroid_m": 0.5},
                {"phase": "B", "shape": 0.01, "orientation_rad": 0.002, "centroid_m": 0.012}]  # fmt: skip
        summary = {"outcome": "landed", "phase_ends": ends, "landed_positions_enu_m": landed}
        (tmp_path / "summary.json").write_text(json.dumps(summary))
    return tmp_path


def test_spec6_final_formation_is_the_demos():
    assert np.array_equal(SPEC6_FINAL_XY, np.array(PAPER_FINAL_XY))


def test_figures_of_a_flown_run_take_the_phase_ends_from_its_summary(tmp_path):
    f = figures(_run(tmp_path, with_summary=True))
    assert f["outcome"] == "landed"
    assert (f["a_end_shape"], f["a_end_orientation_rad"], f["a_end_centroid_m"]) == (1.5, 0.25, 0.5)
    assert (f["b_end_shape"], f["b_end_orientation_rad"], f["b_end_centroid_m"]) == (0.01, 0.002, 0.012)
    t = np.arange(0.0, 20.0, 0.05)  # 8-12 s: 0.03 m, 12-14.9 s: 0.04 m
    n1, n2 = np.sum((t >= 8.0) & (t < 12.0)), np.sum((t >= 12.0) & (t <= 14.9))
    assert n1 > 70 and n2 > 50
    rms = np.sqrt((n1 * 0.03**2 + n2 * 0.04**2) / (n1 + n2))
    assert f["b_rms_centroid_m"] == pytest.approx(rms, rel=1e-9)
    assert f["landed_xy_m"] == pytest.approx([0.0, 0.03, 0.0], abs=1e-12)
    assert f["landed_xy_max_m"] == pytest.approx(0.03)
    row = f"| {tmp_path} | 1.500 | 0.250 | 0.500 | 0.010 | 0.002 | 0.012 | {rms:.3f} | 0.030 |"
    assert table_row(f) == row


def test_figures_of_a_simulated_run_come_from_its_csv(tmp_path):
    f = figures(_run(tmp_path, with_summary=False))
    assert f["outcome"] == "simulated" and f["landed_xy_max_m"] is None
    assert f["a_end_shape"] == pytest.approx(0.3) and f["a_end_centroid_m"] == pytest.approx(1.0)
    assert f["a_end_orientation_rad"] == pytest.approx(0.02)  # wrapped, not 2 pi - 0.02
    assert f["b_end_centroid_m"] == pytest.approx(0.04)
    assert table_row(f).endswith(f"| 0.300 | 0.020 | 0.040 | {f['b_rms_centroid_m']:.3f} | - |")


def test_the_module_prints_one_row_per_run_and_names_a_bad_one(tmp_path):
    (tmp_path / "good").mkdir()
    run = _run(tmp_path / "good", with_summary=True)
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation.figures", str(run), str(tmp_path / "missing")],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 2
    lines = r.stdout.splitlines()
    assert len(lines) == 3 and lines[0].startswith("| run | A shape | A orient rad | A centroid m |")
    assert lines[2].startswith(f"| {run} | 1.500 |")
    assert "missing" in r.stderr and "Traceback" not in r.stderr
