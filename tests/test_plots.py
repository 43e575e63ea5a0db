"""Plots of a run directory: Fig. 4 and Fig. 5 for simulated and flown runs; clear errors on bad logs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.errors import UserError
from gcs_formation.logs import read_formation_csv, write_formation_csv
from gcs_formation.mission import load_mission
from gcs_formation.plots import plot_run_dir, reference_changes, task_errors
from gcs_formation.simulate import SimulationResult, run_simulation

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper.toml"
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run() -> SimulationResult:
    return run_simulation(load_mission(PAPER), dt_s=0.01)


def _write_run(d: Path, r: SimulationResult, rows: np.ndarray | slice = slice(None)) -> Path:
    write_formation_csv(d / "formation.csv", r.t[rows], r.x[rows], r.q[rows], r.q_d[rows])
    return d


def _assert_pngs(d: Path, written: list[Path]) -> None:
    assert written == [d / "errors.png", d / "formation3d.png"]
    for p in written:
        assert p.read_bytes()[:8] == PNG


def test_simulated_run_plots_and_reference_changes_are_the_phase_switches(tmp_path: Path, run):
    d = _write_run(tmp_path, run)
    log = read_formation_csv(d / "formation.csv")
    np.testing.assert_array_equal(reference_changes(log), [5.0, 15.0])
    _assert_pngs(d, plot_run_dir(d))


def test_flown_like_run_irregular_samples_and_gaps(tmp_path: Path, run):
    """A flight log: ~20 Hz with jitter, fewer rows, a few ticks without a measurement."""
    rng = np.random.default_rng(7)
    rows = np.unique(np.clip(np.arange(0, 2001, 5) + rng.integers(-2, 3, 401), 0, 2000))
    d = _write_run(tmp_path, run, rows)
    text = (d / "formation.csv").read_text(encoding="utf-8").split("\n")
    for k in (40, 41, 300):  # no position from one vehicle on these ticks
        fields = text[k].split(",")
        fields[1:4] = ["nan"] * 3
        fields[10:19] = ["nan"] * 9
        text[k] = ",".join(fields)
    (d / "formation.csv").write_text("\n".join(text), encoding="utf-8")
    log = read_formation_csv(d / "formation.csv")
    changes = reference_changes(log)
    assert len(changes) == 2
    np.testing.assert_allclose(changes, [5.0, 15.0], atol=0.05)
    _assert_pngs(d, plot_run_dir(d))


def test_single_row_run_still_plots(tmp_path: Path, run):
    d = _write_run(tmp_path, run, slice(0, 1))
    _assert_pngs(d, plot_run_dir(d))


def test_errors_are_wrapped(tmp_path: Path, run):
    d = _write_run(tmp_path, run)
    log = read_formation_csv(d / "formation.csv")
    q = log.q.copy()
    q[:, 8] += 2 * np.pi  # the same yaw, one turn away
    shifted = type(log)(log.path, log.t, log.x, q, log.q_d)
    np.testing.assert_allclose(task_errors(shifted), task_errors(log), atol=1e-9)
    assert np.abs(task_errors(log)[:, 6:9]).max() <= np.pi


@pytest.mark.parametrize(
    "content",
    ["", "hello,world\n1,2\n", "t,x1\n0,1\n", None],
    ids=["empty", "not-formation", "short-header", "missing"],
)
def test_plot_on_bad_csv_is_a_user_error_naming_the_file(tmp_path: Path, content: str | None):
    if content is not None:
        (tmp_path / "formation.csv").write_text(content, encoding="utf-8")
    with pytest.raises(UserError) as info:
        plot_run_dir(tmp_path)
    assert str(info.value).startswith(str(tmp_path / "formation.csv"))
    assert not (tmp_path / "errors.png").exists()


def test_plot_command_on_garbled_csv_exits_2_with_one_line(tmp_path: Path, run):
    d = _write_run(tmp_path, run, slice(0, 10))
    lines = (d / "formation.csv").read_text(encoding="utf-8").split("\n")
    lines[5] = lines[5].replace(",", ";", 3)
    (d / "formation.csv").write_text("\n".join(lines), encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "plot", str(d)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in proc.stderr
    assert f"{d / 'formation.csv'}:6:" in err[0], err[0]
