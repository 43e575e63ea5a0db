"""Offline simulation: the paper's mission lands on SPEC §6's exact final formation; the CLI's files."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.errors import UserError
from gcs_formation.logs import read_formation_csv
from gcs_formation.mission import Mission, MissionError, load_mission
from gcs_formation.simulate import Progress, SimulationResult, run_simulation, run_simulation_cli, time_grid

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"

# SPEC §6, exact final formation: centroid 0, d1 = d2 = 3, beta = pi/4, zero orientation.
SPEC_FINAL = np.array(
    [
        [1.8477590650225735, 0.0, 0.0],
        [-0.9238795325112867, 1.1480502970952693, 0.0],
        [-0.9238795325112867, -1.1480502970952693, 0.0],
    ]
)

COLUMNS = (
    "t,x1,y1,z1,x2,y2,z2,x3,y3,z3,xf,yf,zf,d1,d2,beta,phi,theta,psi,"
    "xf_d,yf_d,zf_d,d1_d,d2_d,beta_d,phi_d,theta_d,psi_d"
)


def _cli(*args: str) -> subprocess.CompletedProcess:
    """Run `gcs-formation ARGS` in a fresh interpreter, as a user would."""
    cmd = [sys.executable, "-m", "gcs_formation.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def paper() -> Mission:
    return load_mission(PAPER)


@pytest.fixture(scope="module")
def run(paper: Mission) -> SimulationResult:
    return run_simulation(paper, dt_s=0.01)


def test_paper_mission_ends_on_spec_final_positions(run: SimulationResult):
    err = np.abs(run.final_positions_enu - SPEC_FINAL).max()
    assert err < 0.05  # the acceptance figure
    assert err < 1e-3  # measured 1.8e-5 m with lambda = 2.5 1/s: catches a slower or biased loop
    assert run.t[-1] == 20.0 and len(run.t) == 2001
    assert not run.degenerate.any()


def test_orientation_step_decays_like_exp_minus_lambda_t(run: SimulationResult, paper: Mission):
    """Phase B's orientation step at 5 s: each error follows e(5) exp(-lambda (t - 5)) (SPEC §4)."""
    e = run.error
    in_b = (run.t >= 5.0) & (run.t < 15.0)
    assert not run.saturated[in_b].any()  # the speed limit must not shape the paper's figure here
    k5 = int(np.flatnonzero(in_b)[0])
    tau = run.t[in_b] - 5.0
    for j, lam in zip((6, 7, 8), paper.lambda1[3:6], strict=True):
        step = e[k5, j]
        assert abs(step) > 0.1
        np.testing.assert_allclose(e[in_b, j], step * np.exp(-lam * tau), atol=0.01 * abs(step))


def test_tasks_are_decoupled_the_orientation_step_does_not_move_the_centroid(run: SimulationResult):
    e = run.error
    in_b = (run.t >= 5.0) & (run.t < 15.0)
    assert np.abs(e[in_b, 0:3]).max() < 5e-3  # only the Euler tracking lag of the figure-eight (2 mm)
    assert np.abs(e[in_b, 3:5]).max() < 1e-2


def test_the_reference_is_the_missions(run: SimulationResult, paper: Mission):
    for k in (0, 500, 1234, 1500, 2000):
        np.testing.assert_array_equal(run.q_d[k], paper.reference(run.t[k]).q_d)
    assert list(np.unique(run.phase_index)) == [0, 1, 2]


def test_simulate_cli_writes_exactly_the_csv_columns(tmp_path: Path, capsys, run: SimulationResult):
    assert run_simulation_cli(PAPER, dt_s=0.01, out_dir=tmp_path, plot=False) == 0
    csv = tmp_path / "formation.csv"
    assert csv.read_text(encoding="utf-8").splitlines()[0] == COLUMNS
    log = read_formation_csv(csv)
    np.testing.assert_array_equal(log.t, run.t)
    np.testing.assert_array_equal(log.x, run.x)  # written with repr: exact round trip
    np.testing.assert_array_equal(log.q, run.q)
    np.testing.assert_array_equal(log.q_d, run.q_d)
    captured = capsys.readouterr()
    assert "simulate: 100%" in captured.err
    assert "formation.csv" in captured.out
    assert not (tmp_path / "errors.png").exists()


def test_simulate_command_with_plot_writes_three_files(tmp_path: Path):
    out = tmp_path / "run"
    proc = _cli("simulate", str(PAPER), "--out", str(out), "--plot")
    assert proc.returncode == 0, proc.stderr
    assert (out / "formation.csv").read_text(encoding="utf-8").startswith(COLUMNS + "\n")
    for png in ("errors.png", "formation3d.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("dt", "fragment"),
    [("0", "--dt"), ("-0.1", "--dt"), ("nan", "--dt"), ("0.5", "lambda*dt"), ("30", "longer"),
     ("1e-9", "at most 1,000,000")],
)  # fmt: skip
def test_bad_step_exits_2_with_one_line(tmp_path: Path, dt: str, fragment: str):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gcs_formation.cli",
            "simulate",
            str(PAPER),
            "--dt",
            dt,
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and fragment in proc.stderr, proc.stderr


def test_an_out_dir_that_is_a_file_exits_2_naming_it(tmp_path: Path):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    proc = _cli("simulate", str(PAPER), "--out", str(not_a_dir))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"gcs-formation: error: --out {not_a_dir}: cannot make the directory: File exists"
    ]


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc")
def test_an_out_dir_that_cannot_be_written_fails_before_the_run():
    proc = _cli("simulate", str(PAPER), "--out", "/proc/self")
    assert proc.returncode == 2, proc.stderr
    first = "gcs-formation: error: --out /proc/self: cannot write /proc/self/formation.csv"
    assert proc.stderr.startswith(first), proc.stderr
    assert "simulate: " not in proc.stderr  # no progress: it never ran


def test_mission_without_initial_positions_cannot_be_simulated(tmp_path: Path):
    text = PAPER.read_text(encoding="utf-8")
    start = text.index("[initial_positions]")
    p = tmp_path / "noinit.toml"
    p.write_text(text[:start] + text[text.index("\n\n", start) :], encoding="utf-8")
    with pytest.raises(MissionError) as info:
        run_simulation(load_mission(p))
    assert info.value.key == "initial_positions" and str(p) in str(info.value)


def test_time_grid_includes_the_end_even_when_dt_does_not_divide_it():
    t = time_grid(1.0, 0.3)
    np.testing.assert_allclose(t, [0.0, 0.3, 0.6, 0.9, 1.0])
    assert time_grid(20.0, 0.01)[-1] == 20.0 and len(time_grid(20.0, 0.01)) == 2001


def test_coarser_step_still_converges(paper: Mission):
    r = run_simulation(paper, dt_s=0.05)
    assert np.abs(r.final_positions_enu - SPEC_FINAL).max() < 1e-3


def test_progress_lines_every_10_percent_when_not_a_terminal():
    out = io.StringIO()
    p = Progress("simulate", out)
    for k in range(1001):
        p(k / 1000)
    assert out.getvalue().splitlines() == [f"simulate: {pct}%" for pct in range(0, 101, 10)]


def test_progress_rewrites_one_line_on_a_terminal():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    p = Progress("simulate", out)
    for k in range(201):
        p(k / 200)
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("simulate: 100%\n")
    assert text.count("\r") == 101


def test_user_error_for_step_is_a_user_error(paper: Mission):
    with pytest.raises(UserError):
        run_simulation(paper, dt_s=0.0)
