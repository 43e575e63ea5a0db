"""Logs and plots of a run of several formations: formation-<name>.csv each, separation.csv and
summary.json's plan (logs.py, simulate_plan.py), `gcs-formation simulate` on a plan file, and the
figures of a plan directory (plots.py); a one-formation run keeps formation.csv exactly."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.errors import UserError
from gcs_formation.logs import (
    FORMATION_CSV_COLUMNS,
    SEPARATION_CSV_COLUMNS,
    SEPARATION_CSV_NAME,
    SeparationCsvWriter,
    formation_csv_name,
    formation_csv_paths,
    read_formation_csv,
    read_run_plan,
    read_separation_csv,
    write_formation_csv,
)
from gcs_formation.mission import load_plan
from gcs_formation.plots import plot_run_dir
from gcs_formation.simulate import run_simulation_cli
from gcs_formation.simulate_plan import (
    plan_summary,
    run_simulate_cli,
    simulate_plan,
)
from gcs_formation.station.status import error_norms

ROOT = Path(__file__).resolve().parents[1]
SHOWCASE = ROOT / "configs" / "showcase.toml"
PAPER = ROOT / "configs" / "paper.toml"
PNG = b"\x89PNG\r\n\x1a\n"
DT_S = 0.02


def test_formation_csv_names():
    assert formation_csv_name(None) == "formation.csv"
    assert formation_csv_name("west") == "formation-west.csv"


# -- separation.csv ---------------------------------------------------------------------------------------
def test_separation_rows_read_back_exactly_names_quoted_and_empty_fields_for_none(tmp_path: Path):
    rows = [
        (0.0, 1.9982686065172621, ("west.R1", "west.R2"), 6.92567978157079, "pillar", False),
        (0.05, 1.0000000000000002, ("west.R2", "south.R3"), float("inf"), None, True),
        (0.1, float("nan"), ("a", "b"), 0.5, 'a "big", odd\nname', True),  # a tick without a measurement
        (0.1, float("inf"), None, 2.0, "  padded ", False),  # one vehicle: no pair
    ]
    with SeparationCsvWriter(tmp_path / SEPARATION_CSV_NAME) as w:
        for r in rows:
            w.write_row(*r)
    assert w.rows == 4 and w.error is None
    text = (tmp_path / SEPARATION_CSV_NAME).read_text(encoding="utf-8")
    lines = text.split("\n")
    assert (
        lines[0]
        == ",".join(SEPARATION_CSV_COLUMNS)
        == ("t,min_separation_m,pair_a,pair_b,min_clearance_m,obstacle,engaged")
    )
    assert lines[1] == "0.0,1.9982686065172621,west.R1,west.R2,6.92567978157079,pillar,0"
    assert lines[2] == "0.05,1.0000000000000002,west.R2,south.R3,,,1"  # no obstacles: empty fields
    assert lines[3] == '0.1,nan,a,b,0.5,"a ""big"", odd\\nname",1'  # one line: the newline escaped
    assert lines[4] == '0.1,,,,2.0,"  padded ",0' and lines[5] == "" and len(lines) == 6
    log = read_separation_csv(tmp_path / SEPARATION_CSV_NAME)
    np.testing.assert_array_equal(log.t, [0.0, 0.05, 0.1, 0.1])
    np.testing.assert_array_equal(log.min_separation_m, [rows[0][1], rows[1][1], np.nan, np.inf])
    np.testing.assert_array_equal(log.min_clearance_m, [rows[0][3], np.inf, 0.5, 2.0])
    np.testing.assert_array_equal(log.engaged, [False, True, True, False])
    assert log.pair_a == ["west.R1", "west.R2", "a", None] and log.pair_b == [
        "west.R2",
        "south.R3",
        "b",
        None,
    ]
    assert log.obstacle == ["pillar", None, 'a "big", odd\\nname', "  padded "]


def test_separation_writer_flushes_like_the_formation_writer(tmp_path: Path):
    now = [10.0]
    path = tmp_path / "s.csv"
    w = SeparationCsvWriter(path, flush_every_s=1.0, clock=lambda: now[0])
    w.write_row(0.0, 2.0, ("R1", "R2"), 3.0, "mast", False)  # the first row goes out at once
    now[0] += 0.5
    w.write_row(0.1, 2.0, ("R1", "R2"), 3.0, "mast", False)
    assert len(read_separation_csv(path).t) == 1  # held back within the interval
    now[0] += 0.5
    w.write_row(0.2, 2.0, ("R1", "R2"), 3.0, "mast", True)
    assert len(read_separation_csv(path).t) == 3
    w.close()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full to fill a disk")
def test_separation_writer_on_a_full_disk_reports_once_and_drops_rows_without_raising(tmp_path: Path):
    path = tmp_path / SEPARATION_CSV_NAME
    path.symlink_to("/dev/full")  # every flush: ENOSPC, a real OS error
    errors: list[tuple[Path, OSError]] = []
    w = SeparationCsvWriter(path, on_error=lambda p, e: errors.append((p, e)))
    for k in range(5):
        w.write_row(0.1 * k, 2.0, ("R1", "R2"), 3.0, None, False)
    w.close()
    assert len(errors) == 1 and errors[0][0] == path and isinstance(w.error, OSError)
    assert w.dropped == 4


def _valid_separation(tmp_path: Path) -> Path:
    path = tmp_path / SEPARATION_CSV_NAME
    with SeparationCsvWriter(path) as w:
        for k in range(4):
            w.write_row(1.0 + 0.1 * k, 2.0 - 0.1 * k, ("a.R1", "b.R2"), 3.0, "pillar", k % 2 == 1)
    return path


def test_an_unterminated_last_row_is_dropped_a_complete_one_kept(tmp_path: Path):
    path = _valid_separation(tmp_path)
    complete = path.read_text(encoding="utf-8")
    path.write_text(complete + "1.4,1.6,a.R1,b.R2,3.0,pil", encoding="utf-8")  # killed mid-row
    assert len(read_separation_csv(path).t) == 4
    path.write_text(complete + "1.4,1.6,a.R1,b.R2,3.0,pillar,", encoding="utf-8")  # engaged missing
    assert len(read_separation_csv(path).t) == 4
    path.write_text(complete + "1.4,1.6,a.R1,b.R2,3.0,pillar,1", encoding="utf-8")  # only the newline
    assert len(read_separation_csv(path).t) == 5


@pytest.mark.parametrize(
    ("mutate", "fragment"),
    [
        (lambda s: "", "empty file, expected a separation CSV header"),
        (lambda s: s.replace("engaged", "engagd", 1), ":1: not a separation CSV header"),
        (lambda s: s.split("\n")[0] + "\n", "no data rows"),
        (
            lambda s: s.replace(",pillar,1\n", ",pillar,yes\n", 1),
            ":3: column engaged: must be 0 or 1, got 'yes'",
        ),
        (lambda s: s.replace("1.1,", "x,", 1), ":3: column t: not a number: 'x'"),
        (lambda s: s.replace(",3.0,", ",far,", 1), ":2: column min_clearance_m: not a number"),
        (lambda s: s.replace("a.R1,b.R2", "a.R1", 1), ":2: expected 7 values, got 6"),
        (lambda s: s + "0.5,2.0,a.R1,b.R2,3.0,,0\n", ":6: column t goes backwards"),
        (lambda s: s.replace("1.1,", ",", 1), ":3: column t: not a number: ''"),
    ],
    ids=[
        "empty",
        "header",
        "no-rows",
        "engaged",
        "bad-t",
        "bad-value",
        "short-row",
        "t-backwards",
        "t-empty",
    ],
)
def test_garbled_separation_csv_is_one_user_error_naming_the_file(tmp_path: Path, mutate, fragment: str):
    path = _valid_separation(tmp_path)
    path.write_text(mutate(path.read_text(encoding="utf-8")), encoding="utf-8")
    with pytest.raises(UserError) as info:
        read_separation_csv(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "\n" not in msg and fragment in msg, msg


def test_a_missing_separation_csv_is_a_user_error(tmp_path: Path):
    with pytest.raises(UserError, match=r"separation\.csv: separation log not found"):
        read_separation_csv(tmp_path / SEPARATION_CSV_NAME)


# -- which formation CSVs a directory holds ------------------------------------------------------------------
def _touch_formation_csv(path: Path) -> Path:
    write_formation_csv(path, np.zeros(1), np.zeros((1, 9)), np.zeros((1, 9)), np.zeros((1, 9)))
    return path


def test_formation_csv_paths_one_formation_several_and_the_summary_order(tmp_path: Path):
    assert formation_csv_paths(tmp_path) == [(None, tmp_path / "formation.csv")]  # nothing yet: names it
    _touch_formation_csv(tmp_path / "formation.csv")
    assert formation_csv_paths(tmp_path) == [(None, tmp_path / "formation.csv")]
    plan = tmp_path / "plan"
    for name in ("west", "south", "east", "extra"):
        _touch_formation_csv(plan / formation_csv_name(name))
    assert [n for n, _ in formation_csv_paths(plan)] == ["east", "extra", "south", "west"]  # sorted
    (plan / "summary.json").write_text(
        json.dumps({"plan": {"formations": ["west", "south", "east", "gone"]}})
    )
    got = formation_csv_paths(plan)
    assert got == [(n, plan / f"formation-{n}.csv") for n in ("west", "south", "east", "extra")]
    (plan / "summary.json").write_text('{"plan": {"formations": ["we')  # a flight killed mid-write
    assert read_run_plan(plan) is None
    assert [n for n, _ in formation_csv_paths(plan)] == ["east", "extra", "south", "west"]


def test_a_directory_holding_both_kinds_is_read_as_the_run_that_wrote_last(tmp_path: Path):
    plan_csv = _touch_formation_csv(tmp_path / "formation-west.csv")
    single = _touch_formation_csv(tmp_path / "formation.csv")
    os.utime(plan_csv, (1_000_000, 1_000_000))
    assert formation_csv_paths(tmp_path) == [(None, single)]
    os.utime(single, (999_000, 999_000))
    assert formation_csv_paths(tmp_path) == [("west", plan_csv)]


# -- plan_summary and the names in the logs --------------------------------------------------------------
def test_plan_summary_of_the_showcase_is_plain_json():
    plan = load_plan(SHOWCASE)
    s = plan_summary(plan)
    assert json.loads(json.dumps(s, allow_nan=False)) == s
    assert s == {
        "formations": ["west", "south", "east"],
        "min_separation_m": 1.0,
        "obstacles": [
            {"name": "pillar", "kind": "cylinder", "x_m": 0.0, "y_m": 0.0, "radius_m": 0.5, "z_min_m": 0.0,
             "z_max_m": 8.0, "margin_m": 1.0},
            {"name": "balloon", "kind": "sphere", "centre_enu_m": [6.0, 6.0, 5.0], "radius_m": 1.0,
             "margin_m": 0.5},
        ],
    }  # fmt: skip
    assert (
        plan.vehicle_names[:4] == ("west.R1", "west.R2", "west.R3", "south.R1")
        and len(plan.vehicle_names) == 9
    )
    assert plan.obstacle_names == ("pillar", "balloon")


def test_an_unnamed_infinite_pillar_is_named_by_its_index_and_its_caps_are_null(tmp_path: Path):
    text = PAPER.read_text(encoding="utf-8") + (
        '\n[[obstacles]]\nkind = "cylinder"\nx_m = 30.0\ny_m = 30.0\nradius_m = 1.0\n'
    )
    (tmp_path / "m.toml").write_text(text, encoding="utf-8")
    plan = load_plan(tmp_path / "m.toml")
    assert plan.vehicle_names == ("R1", "R2", "R3") and plan.obstacle_names == ("obstacles[0]",)
    (o,) = plan_summary(plan)["obstacles"]
    assert o["z_min_m"] is None and o["z_max_m"] is None and o["name"] == ""
    json.dumps(plan_summary(plan), allow_nan=False)


# -- `gcs-formation simulate` on a plan ------------------------------------------------------------------
@pytest.fixture(scope="module")
def showcase_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("showcase") / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "simulate", str(SHOWCASE), "--dt", str(DT_S),
         "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return out, proc


def test_simulate_a_plan_writes_each_formations_csv_separation_and_summary(showcase_run):
    out, _ = showcase_run
    plan = load_plan(SHOWCASE)
    sim = simulate_plan(plan, DT_S)
    for f, name in enumerate(("west", "south", "east")):
        path = out / f"formation-{name}.csv"
        assert path.read_text(encoding="utf-8").split("\n", 1)[0] == ",".join(FORMATION_CSV_COLUMNS)
        log = read_formation_csv(path)
        np.testing.assert_array_equal(log.t, sim.t)
        np.testing.assert_array_equal(log.positions_enu, sim.x[:, 3 * f : 3 * f + 3])  # repr: exact
        np.testing.assert_array_equal(log.q, sim.q[:, f])
        np.testing.assert_array_equal(log.q_d, sim.q_d[:, f])
    assert not (out / "formation.csv").exists()
    sep = read_separation_csv(out / SEPARATION_CSV_NAME)
    np.testing.assert_array_equal(sep.min_separation_m, sim.min_separation_m)
    np.testing.assert_array_equal(sep.min_clearance_m, sim.min_clearance_m)
    np.testing.assert_array_equal(sep.engaged, sim.engaged)
    names = plan.vehicle_names
    assert sep.pair_a == [names[a] for a in sim.closest_pair[:, 0]]
    assert set(sep.obstacle) <= {"pillar", "balloon"}

    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["plan"] == plan_summary(plan)
    assert summary["min_separation_m_flown"] == sim.min_separation_m.min() >= 1.0
    assert summary["min_clearance_m_flown"] == sim.min_clearance_m.min()
    k = int(np.argmin(sim.min_separation_m))
    assert summary["separation"]["pair"] == [names[i] for i in sim.closest_pair[k]]
    assert summary["separation"]["t_s"] == sim.t[k] and summary["separation"]["required_m"] == 1.0
    assert [o["name"] for o in summary["obstacles"]] == ["pillar", "balloon"]
    assert all(o["min_clearance_m"] >= o["margin_m"] for o in summary["obstacles"])
    assert summary["engaged_steps"] == sim.engaged.sum() > 0 and summary["separation_satisfied"] is True
    for f, entry in enumerate(summary["formations"]):
        assert entry["name"] == plan.formation_names[f]
        assert entry["final_error"] == sim.final_error[f].tolist()
        assert (entry["shape"], entry["orientation_rad"], entry["centroid_m"]) == error_norms(
            sim.final_error[f]
        )


def test_simulate_a_plan_prints_a_short_report(showcase_run):
    out, proc = showcase_run
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 7, proc.stdout  # the run, three formations, separation, clearance, files
    assert lines[0].startswith(
        "simulated showcase-three-formations (3 formations, 9 vehicles, 24 s, dt 0.02 s"
    )
    for line, name in zip(lines[1:4], ("west", "south", "east"), strict=True):
        assert line.split()[0] == name and "final errors: shape" in line and "centroid" in line
    assert lines[4].startswith("min separation 1.") and "mission minimum 1 m: ok" in lines[4]
    assert lines[5].startswith("min clearance ") and "pillar" in lines[5] and lines[5].endswith(": ok")
    assert lines[6].startswith(f"wrote {out}: formation-west.csv, formation-south.csv, formation-east.csv")
    assert proc.stderr == ""  # not a terminal: no progress lines


def test_the_plots_of_a_plan_directory(showcase_run):
    """`gcs-formation plot DIR` (simulate --plot calls the same): six figures, in this order."""
    out, _ = showcase_run
    expected = [out / f"errors-{n}.png" for n in ("west", "south", "east")] + [
        out / "formation3d.png", out / "topview.png", out / "separation.png",
    ]  # fmt: skip
    assert plot_run_dir(out) == expected
    for p in expected:
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 20_000, p
    assert not (out / "errors.png").exists()


def test_a_one_formation_file_keeps_simulate_exactly(tmp_path: Path, capsys):
    assert run_simulation_cli(PAPER, 0.01, tmp_path / "a", plot=False) == 0
    before = capsys.readouterr()
    assert run_simulate_cli(PAPER, 0.01, tmp_path / "b", plot=False) == 0
    after = capsys.readouterr()
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["formation.csv"]
    assert (tmp_path / "a" / "formation.csv").read_bytes() == (tmp_path / "b" / "formation.csv").read_bytes()

    def strip(out: str) -> str:  # what differs: the wall time and the directory
        return re.sub(r"; wall time [0-9.]+ s", "", out).replace(str(tmp_path / "b"), str(tmp_path / "a"))

    assert strip(before.out) == strip(after.out) and before.err == after.err


def test_one_formation_with_an_obstacle_logs_formation_csv_and_separation(tmp_path: Path, capsys):
    text = PAPER.read_text(encoding="utf-8") + (
        '\n[[obstacles]]\nname = "mast"\nkind = "cylinder"\nx_m = 6.0\ny_m = 8.0\nradius_m = 0.3\n'
    )
    (tmp_path / "m.toml").write_text(text, encoding="utf-8")
    out = tmp_path / "out"
    assert run_simulate_cli(tmp_path / "m.toml", 0.02, out, plot=True) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["formation.csv", "separation.csv", "summary.json", "errors.png",
                            "formation3d.png", "topview.png", "separation.png"])  # fmt: skip
    sep = read_separation_csv(out / "separation.csv")
    assert set(sep.pair_a) | set(sep.pair_b) <= {"R1", "R2", "R3"} and set(sep.obstacle) == {"mast"}
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["plan"]["formations"] == ["paper-section-v"]  # the mission's name
    assert summary["obstacles"][0]["min_clearance_m"] >= 1.0
    printed = capsys.readouterr().out.strip().splitlines()
    assert len(printed) == 5 and "(1 formation, 3 vehicles" in printed[0], printed


@pytest.mark.parametrize(
    ("args", "fragment"),
    [(["--dt", "0.5"], "lambda*dt"), (["--dt", "0"], "--dt")],
)
def test_simulate_a_plan_with_a_bad_step_exits_2_with_one_line(
    tmp_path: Path, args: list[str], fragment: str
):
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "simulate", str(SHOWCASE), *args,
         "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and fragment in proc.stderr, proc.stderr
    assert not (tmp_path / "o").exists()


def test_a_plan_without_start_positions_is_refused_before_any_output(tmp_path: Path):
    lines = PAPER.read_text(encoding="utf-8").splitlines()
    text = "\n".join(
        ln for ln in lines if not ln.startswith(("[initial_positions]", "r1_enu_m", "r2_enu_m", "r3_enu_m"))
    )
    text += '\n[[obstacles]]\nkind = "sphere"\ncentre_enu_m = [30.0, 0.0, 2.0]\nradius_m = 1.0\n'
    (tmp_path / "m.toml").write_text(text, encoding="utf-8")
    with pytest.raises(UserError, match=r"m\.toml: initial_positions: missing: simulate needs"):
        run_simulate_cli(tmp_path / "m.toml", 0.01, tmp_path / "out", plot=False)
    assert not (tmp_path / "out").exists()


def test_an_out_that_cannot_be_written_costs_no_simulation_and_leaves_nothing(tmp_path: Path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(UserError, match=r"--out .*cannot make the directory"):
        run_simulate_cli(SHOWCASE, 0.02, blocker / "out", plot=False)
