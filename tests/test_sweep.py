"""gcs-formation sweep: the spec's validation (one line, exit 2), each run's values (grid order, seeded
draws independent of order, bounds, relative draws, shortcuts), the figures against `figures` of a
`simulate` run, failed runs as rows, local worker processes, resume after a torn table and after a
real Ctrl-C, another sweep's directory refused, --retry-failed, a plan file, the progress line, and
the Dask path on a local cluster (127.0.0.1). Small sweeps (4-40 runs): the 1000-run target is
benchmarks/bench_sweep.py's."""

from __future__ import annotations

import csv
import io
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.figures import figures
from gcs_formation.mission import MissionError
from gcs_formation.simulate import run_simulation_cli
from gcs_formation.sweep.command import columns_of, run_sweep_cli
from gcs_formation.sweep.engine import SweepProgress
from gcs_formation.sweep.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
SHOWCASE = ROOT / "configs" / "showcase.toml"


def _spec(tmp_path: Path, body: str, *, mission: Path = PAPER, sweep: str = "", name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(
        f'[sweep]\nmission = "{mission}"\nout = "{tmp_path / "out"}"\n{sweep}\n{body}', encoding="utf-8"
    )
    return p


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "gcs_formation.cli", "sweep", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "results.csv").open(encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _without_wall(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


GRID = """
[[parameters]]
key = "lambda"
values = [2.0, 2.5]

[[parameters]]
key = "limits.max_speed_m_s"
values = [5.0, 10.0, -1.0]
"""


# -- the spec -------------------------------------------------------------------------------------------
def _p(key: str, **fields: str) -> str:
    """One [[parameters]] table: key = "KEY", then each field as written (TOML)."""
    return f'[[parameters]]\nkey = "{key}"\n' + "".join(f"{k} = {v}\n" for k, v in fields.items())


RAND = "draws = 2\nseed = 1"
ONE = _p("lambda", values="[1]")


@pytest.mark.parametrize(
    ("body", "sweep", "key", "fragment"),
    [
        (GRID, "drawz = 3", "sweep.drawz", "did you mean 'draws'"),
        (_p("gains..lambda1", values="[1]"), "", "parameters[0].key", "key path"),
        (_p("phases[7].shape.d1_m", values="[1]"), "", "parameters[0].key", "3 entries, no [7]"),
        (_p("phases[1].centroid.x", values="[1]"), "", "parameters[0].key", "no 'centroid'"),
        (_p("gains.lamda1", values="[1]"), "", "parameters[0].key", "did you mean 'lambda1'"),
        (_p("lambda"), "", "parameters[0].values", "exactly one of"),
        (_p("lambda", values="[1]", uniform="[1, 2]"), "", "parameters[0].values", "exactly one"),
        (_p("lambda", uniform="[2, 1]"), RAND, "parameters[0].uniform", "low < high"),
        (_p("lambda", normal="[2, 0]"), RAND, "parameters[0].normal", "std > 0"),
        (_p("lambda", uniform="[1, 2]", bounds="[1, 2]"), RAND, "parameters[0].bounds", "normal only"),
        (_p("lambda", normal="[2, 0.1]", bounds="[5, 6]"), RAND, "parameters[0].bounds", "less than"),
        (_p("lambda", uniform="[1, 2]"), "seed = 1", "sweep.draws", "required"),
        (_p("lambda", uniform="[1, 2]"), "draws = 3", "sweep.seed", "required"),
        (_p("lambda", values="[1]"), "draws = 3", "sweep.draws", "must be 1"),
        (ONE + _p("gains.lambda2", values="[1]"), "", "parameters[1].key", "[0] sets too"),
        (ONE + _p("max_speed", values="[1]", name='"lambda"'), "", "parameters[1].name", "must differ"),
        (_p("start_positions", values="[[[0, 0], [3, 0]]]"), "", "parameters[0].values[0]", "array of 3"),
        (_p("mission.name", uniform="[0, 1]", relative="true"), RAND, "parameters[0].relative", "a number"),
        (_p("lambda", values="[1, 2, 3, 4, 5, 6, 7, 8, 9, 10]") + _p("max_speed", uniform="[1, 2]"),
         "draws = 200000\nseed = 1", "parameters", "at most 1,000,000 runs"),
        ("", "dt_s = 0", "sweep.dt_s", "must be > 0"),
    ],
)  # fmt: skip
def test_spec_errors_name_file_key_and_value(tmp_path: Path, body: str, sweep: str, key: str, fragment: str):
    spec = _spec(tmp_path, body or GRID, sweep=sweep)
    with pytest.raises(MissionError) as info:
        load_spec(spec)
    assert info.value.key == key and fragment in info.value.problem, str(info.value)
    assert info.value.file == str(spec) and "\n" not in str(info.value)


def test_bad_spec_on_the_command_line_is_one_line_exit_2_before_any_run(tmp_path: Path):
    spec = _spec(tmp_path, '[[parameters]]\nkey = "gains.lamda1"\nvalues = [1]')
    proc = _cli(str(spec))
    assert proc.returncode == 2 and proc.stdout == "", proc
    assert proc.stderr.count("\n") == 1 and "parameters[0].key" in proc.stderr and "lamda1" in proc.stderr
    assert not (tmp_path / "out").exists()
    bad_mission = tmp_path / "bad.toml"
    bad_mission.write_text(PAPER.read_text(encoding="utf-8").replace("lambda1 = 2.5", "lambda1 = -2.5"))
    proc = _cli(str(_spec(tmp_path, GRID, mission=bad_mission, name="s2.toml")))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc
    assert f"{bad_mission}: gains.lambda1: must be > 0" in proc.stderr


# -- each run's values ----------------------------------------------------------------------------------
RANDOM = """
[[parameters]]
key = "lambda"
values = [2.0, 3.0]

[[parameters]]
key = "start_positions"
normal = [0.0, 0.3]
bounds = [-0.5, 0.5]
relative = true

[[parameters]]
key = "max_speed"
uniform = [4.0, 8.0]
name = "vmax"

[[parameters]]
key = "phases[0].centroid.x.terms[0].amplitude_m"
normal = [4.0, 1.0]
"""


def test_runs_grid_order_and_seeded_draws(tmp_path: Path):
    spec = load_spec(_spec(tmp_path, RANDOM, sweep="draws = 3\nseed = 5"))
    assert spec.n_runs == 6
    runs = [spec.run(i) for i in range(6)]
    assert [r.values[0] for r in runs] == [2.0, 2.0, 2.0, 3.0, 3.0, 3.0]  # draws innermost
    again = load_spec(_spec(tmp_path, RANDOM, sweep="draws = 3\nseed = 5", name="t.toml"))
    assert [again.run(i).values for i in (5, 2, 0)] == [runs[i].values for i in (5, 2, 0)]  # any order
    other = load_spec(_spec(tmp_path, RANDOM, sweep="draws = 3\nseed = 6", name="u.toml"))
    assert other.run(0).values[1] != runs[0].values[1]
    base = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    for r in runs:
        offset = np.array(r.values[1]) - base
        assert np.all(np.abs(offset) <= 0.5) and np.all(offset != 0.0)
        assert math.isclose(r.offset_norms["start_positions.offset_norm"], float(np.linalg.norm(offset)))
        assert 4.0 <= r.values[2] <= 8.0 and isinstance(r.values[2], float)
        o = dict(r.overrides)
        assert o[("gains", "lambda1")] == o[("gains", "lambda2")] == r.values[0]
        assert o[("initial_positions", "r2_enu_m")] == r.values[1][1]
        assert o[("limits", "max_speed_m_s")] == r.values[2]
        assert o[("phases", 0, "centroid", "x", "terms", 0, "amplitude_m")] == r.values[3]
    amplitude = "phases[0].centroid.x.terms[0].amplitude_m"
    assert columns_of(spec)[:7] == ["run", "lambda", "start_positions", "vmax", amplitude,
                                    "start_positions.offset_norm", "error"]  # fmt: skip


def test_truncated_normal_fills_its_bounds(tmp_path: Path):
    body = '[[parameters]]\nkey = "max_speed"\nnormal = [5.0, 2.0]\nbounds = [4.0, 9.0]'
    spec = load_spec(_spec(tmp_path, body, sweep="draws = 400\nseed = 3"))
    v = np.array([spec.run(i).values[0] for i in range(400)])
    assert v.min() >= 4.0 and v.max() <= 9.0
    assert 4.0 < v.min() < 4.1 and 8.0 < v.max() < 9.0  # both tails reached: not clipped
    assert 5.2 < np.median(v) < 6.1  # a normal's median, pushed up by the bound at 4


# -- running ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def grid_sweep(tmp_path_factory) -> Path:
    """The 6-run GRID sweep on 2 local worker processes (2 runs fail: max speed -1)."""
    tmp = tmp_path_factory.mktemp("grid")
    assert run_sweep_cli(_spec(tmp, GRID), workers=2, quiet=True) == 0
    return tmp / "out"


def test_grid_sweep_table(grid_sweep: Path):
    rows = _rows(grid_sweep)
    assert [int(r["run"]) for r in rows] == list(range(6))
    assert [(float(r["lambda"]), float(r["limits.max_speed_m_s"])) for r in rows] == [
        (2.0, 5.0), (2.0, 10.0), (2.0, -1.0), (2.5, 5.0), (2.5, 10.0), (2.5, -1.0),
    ]  # fmt: skip
    for r in rows:
        if float(r["limits.max_speed_m_s"]) < 0:
            assert r["error"] == f"{PAPER}: limits.max_speed_m_s: must be > 0, got -1.0"
            assert r["b_rms_centroid_m"] == "" and float(r["wall_s"]) >= 0
        else:
            assert r["error"] == ""
            assert 0 < float(r["b_rms_centroid_m"]) < 0.01 and float(r["final_position_error_m"]) < 1e-3
            assert float(r["saturated_s"]) > 0
            assert float(r["max_command_m_s"]) <= float(r["limits.max_speed_m_s"]) * (1 + 1e-12)
            assert float(r["min_separation_m"]) > 1.9
    # 5 m/s saturates longer than 10 (docs/notes-mission.md: 1.95 s and 0.57 s at lambda 2.5)
    assert math.isclose(float(rows[4]["saturated_s"]), 0.57, abs_tol=0.015)
    assert math.isclose(float(rows[3]["saturated_s"]), 1.95, abs_tol=0.015)
    for png in ("sweep-lambda.png", "sweep-limits.max_speed_m_s.png", "histograms.png"):
        data = (grid_sweep / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    import json

    manifest = json.loads((grid_sweep / "sweep.json").read_text(encoding="utf-8"))
    assert manifest["status"] == "complete" and manifest["done"] == 6 and manifest["failed"] == 2


def test_figures_match_figures_py_of_a_simulate_run(grid_sweep: Path, tmp_path: Path):
    """Run 4 is the paper mission as it is (lambda 2.5, 10 m/s): its A / B figures are those
    `python -m gcs_formation.figures` gives for `gcs-formation simulate`'s directory."""
    assert run_simulation_cli(PAPER, 0.01, tmp_path, plot=False) == 0
    fig = figures(tmp_path)
    row = _rows(grid_sweep)[4]
    for key in ("a_end_shape", "a_end_orientation_rad", "a_end_centroid_m", "b_end_shape",
                "b_end_orientation_rad", "b_end_centroid_m", "b_rms_centroid_m"):  # fmt: skip
        assert math.isclose(float(row[key]), fig[key], rel_tol=1e-9, abs_tol=1e-15), key
    assert float(row["final_position_error_m"]) < 3e-5  # docs/notes-mission.md: 2.5e-5 m at most


def test_resume_after_a_torn_table_runs_only_the_missing_rows(grid_sweep: Path, tmp_path: Path):
    spec = _spec(tmp_path, GRID)
    out = tmp_path / "out"
    out.mkdir()
    for name in ("sweep.json",):
        (out / name).write_bytes((grid_sweep / name).read_bytes())
    lines = (grid_sweep / "results.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    torn = lines[0] + lines[2] + lines[5] + lines[4][:40]  # runs 1 and 4 kept, run 3 cut mid-line
    (out / "results.csv").write_text(torn, encoding="utf-8")
    proc = _cli(str(spec), "--workers", "1", "--no-plots")
    assert proc.returncode == 0, proc.stderr
    assert "6 runs of paper.toml (dt 0.01 s), 2 done before, 4 to run in this process" in proc.stdout
    assert "(4 new in" in proc.stdout and proc.stderr == ""
    assert _without_wall(_rows(out)) == _without_wall(_rows(grid_sweep))
    # again: nothing to run
    proc = _cli(str(spec), "--no-plots")
    assert proc.returncode == 0 and "6 done before, 0 to run" in proc.stdout, proc


def test_another_sweeps_directory_is_refused_unless_restart(grid_sweep: Path, tmp_path: Path):
    spec = _spec(tmp_path, GRID.replace("[2.0, 2.5]", "[2.0, 2.25]"))
    proc = _cli(str(spec), "--out", str(grid_sweep), "--no-plots")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "another sweep" in proc.stderr, proc
    assert len(_rows(grid_sweep)) == 6
    out = tmp_path / "copy"
    out.mkdir()
    for name in ("results.csv", "sweep.json"):
        (out / name).write_bytes((grid_sweep / name).read_bytes())
    proc = _cli(str(spec), "--out", str(out), "--restart", "--no-plots", "--workers", "1")
    assert proc.returncode == 0 and "0 done before, 6 to run" in proc.stdout, proc
    assert [float(r["lambda"]) for r in _rows(out)] == [2.0] * 3 + [2.25] * 3


def test_retry_failed_runs_only_the_failed_rows(grid_sweep: Path, tmp_path: Path):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("results.csv", "sweep.json"):
        (out / name).write_bytes((grid_sweep / name).read_bytes())
    proc = _cli(str(_spec(tmp_path, GRID)), "--retry-failed", "--no-plots", "--workers", "1")
    assert proc.returncode == 0 and "4 done before, 2 to run" in proc.stdout and "2 failed" in proc.stdout, (
        proc
    )


def test_ctrl_c_keeps_the_finished_rows_and_the_sweep_resumes(tmp_path: Path):
    body = '[[parameters]]\nkey = "max_speed"\nuniform = [5.0, 10.0]'
    spec = _spec(tmp_path, body, sweep="draws = 80\nseed = 2")  # ~2 s on 2 cores: interrupted well before
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "gcs_formation.cli", "sweep", str(spec), "--workers", "2", "--chunk", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if (out / "results.csv").exists() and len((out / "results.csv").read_text().splitlines()) > 4:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "sweep stopped:" in stderr and "run the same command again to resume" in stderr
    assert "Traceback" not in stderr
    kept = _rows(out)
    assert 3 < len(kept) < 80 and all(r["error"] == "" for r in kept)
    proc2 = _cli(str(spec), "--workers", "2", "--no-plots")
    assert proc2.returncode == 0, proc2.stderr
    assert f"{len(kept)} done before, {80 - len(kept)} to run" in proc2.stdout
    rows = _rows(out)
    assert [int(r["run"]) for r in rows] == list(range(80))
    by_run = {r["run"]: r for r in rows}
    assert all(by_run[r["run"]] == r for r in kept)  # the rows kept are not run again


def test_a_plan_file(tmp_path: Path):
    body = '[[parameters]]\nkey = "flight.min_separation_m"\nvalues = [1.0, 1.5]\n'
    body += '[[parameters]]\nkey = "start_positions"\nuniform = [-0.1, 0.1]\nrelative = true'
    spec = _spec(tmp_path, body, mission=SHOWCASE, sweep="dt_s = 0.1\ndraws = 2\nseed = 4")
    assert run_sweep_cli(spec, workers=1, quiet=True) == 0
    rows = _rows(tmp_path / "out")
    assert len(rows) == 4 and all(r["error"] == "" for r in rows)
    for r in rows:
        assert len(__import__("json").loads(r["start_positions"])) == 9  # 3 formations x 3 vehicles
        assert float(r["min_separation_m"]) >= float(r["flight.min_separation_m"]) - 0.05
        assert float(r["engaged_s"]) > 0 and "saturated_s" not in r
        assert r["min_clearance_m"] != "" and float(r["west.final_position_error_m"]) < 0.05
    assert (tmp_path / "out" / "sweep-start_positions.offset_norm.png").exists()


# -- progress ---------------------------------------------------------------------------------------------
class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_redraws_one_line_on_a_terminal_and_is_quiet_otherwise():
    tty = _Tty()
    p = SweepProgress(50, 10, stream=tty)
    for _ in range(40):
        p.update(1, 0)
        p._last = 0.0  # as if 0.1 s had passed
    p.close()
    text = tty.getvalue()
    assert text.count("\n") == 1 and text.count("\r") == 40 and "50/50 100%" in text
    log = io.StringIO()
    p = SweepProgress(50, 0, stream=log)
    for _ in range(50):
        p.update(1, 1)
    p.close()
    assert log.getvalue() == ""  # a short sweep off a terminal: the summary line says it all
    p = SweepProgress(50, 0, stream=log)
    p.update(5, 1)
    p._last -= SweepProgress.LOG_EVERY_S  # a long sweep: a line every LOG_EVERY_S
    p.update(5, 0)
    assert len(log.getvalue().splitlines()) == 1, log.getvalue()
    assert log.getvalue().startswith("sweep: 10/50 runs (20%), ") and log.getvalue().endswith("1 failed\n")


# -- Dask -------------------------------------------------------------------------------------------------
def test_dask_local_cluster_gives_the_local_table(grid_sweep: Path, tmp_path: Path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        out = tmp_path / "dask"
        address = cluster.scheduler_address
        proc = _cli(str(_spec(tmp_path, GRID)), "--scheduler", address, "--out", str(out), "--no-plots")
    assert proc.returncode == 0, proc.stderr
    assert f"on Dask at {address} (2 worker threads)" in proc.stdout
    assert _without_wall(_rows(out)) == _without_wall(_rows(grid_sweep))


def test_dask_scheduler_that_does_not_answer_is_exit_2(tmp_path: Path):
    pytest.importorskip("distributed")
    import socket

    from gcs_formation.errors import UserError
    from gcs_formation.sweep.engine import dask_client

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed once the block ends: nothing listens there
    with pytest.raises(UserError, match=f"--scheduler tcp://127.0.0.1:{port}: cannot connect"):
        dask_client(f"tcp://127.0.0.1:{port}", timeout_s=1.0)
    proc = _cli(str(_spec(tmp_path, GRID)), "--scheduler", "tcp://127.0.0.1:1", "--workers", "2")
    assert proc.returncode == 2 and "--workers is for local runs" in proc.stderr
