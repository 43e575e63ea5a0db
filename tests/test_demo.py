"""`gcs-formation demo`: the README's first command flies the paper mission against bundled SITL
vehicles it starts and stops itself, writes logs and plots, and reports the final errors."""

from __future__ import annotations

import asyncio
import json
import re
import signal
import subprocess
import sys

import pytest
from test_fly_helpers import PAPER, ROOT

from gcs_formation.errors import UserError
from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mission import load_mission
from gcs_formation.station import demo
from gcs_formation.station.demo import homes_for


@pytest.mark.timeout(120)
def test_demo_flies_writes_outputs_reports_spec_errors_and_stops_its_vehicles(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "demo", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=100,
    )
    assert r.returncode == 0, r.stderr
    for name in ("flight.tlog", "formation.csv", "errors.png", "formation3d.png", "summary.json", "sitl.log"):
        assert (out / name).exists(), name
    errors = [float(x) for x in re.findall(r"final x-y error ([0-9.]+) m against SPEC §6", r.stdout)]
    assert len(errors) == 3 and max(errors) <= 0.15, r.stdout
    assert "phase C end" in r.stdout and f"outputs in {out}/" in r.stdout
    summary = json.loads((out / "summary.json").read_text())
    # Its speed is the vehicles' clock rate it measured (the demo's 10x), not this machine's wall
    # time (the timeout above only guards against a hang).
    assert summary["outcome"] == "landed" and summary["speedup"] == pytest.approx(10, rel=0.05)
    # The SITL was stopped: it printed its counters on the way out (SIGTERM -> clean exit).
    assert "sitl: vehicle 3: rx" in (out / "sitl.log").read_text()


def test_demo_homes_put_the_vehicles_at_the_missions_initial_positions():
    m = load_mission(ROOT / "configs" / "paper.toml")
    origin = (47.0, 8.0, 400.0)
    homes, given = homes_for(m, origin)
    assert given
    plane = LocalTangentPlane(*origin)
    for (lat, lon, alt), p in zip(homes, m.initial_positions_enu, strict=True):
        assert plane.to_enu(lat, lon, alt) == pytest.approx(p, abs=1e-6)


def test_demo_refuses_a_bad_speedup_before_starting_anything(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "demo", "--speedup", "0", "--out", str(tmp_path / "d")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "--speedup must be between" in r.stderr
    assert not (tmp_path / "d").exists()


def test_a_sitl_that_never_gets_ready_is_stopped_not_orphaned(tmp_path, monkeypatch):
    started = []
    make = demo.Sitl.__init__

    def sleeper(self, *args, **kwargs):  # a child that starts but never says "SITL ready"
        make(self, *args, **kwargs)
        self.args = [sys.executable, "-c", "import time; time.sleep(60)"]
        started.append(self)

    monkeypatch.setattr(demo.Sitl, "__init__", sleeper)
    monkeypatch.setattr(demo, "SITL_START_TIMEOUT_S", 0.5)
    with pytest.raises(UserError, match=r"did not start within 0\.5 s"):
        asyncio.run(demo.run_demo(load_mission(PAPER), speedup=10, flavour="ardupilot", out_dir=tmp_path))
    (sitl,) = started
    assert sitl.proc is not None and sitl.proc.returncode == -signal.SIGTERM  # ended by its PID


def test_the_default_mission_is_found_from_any_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = demo.default_mission_path()
    assert path.is_file() and path.samefile(PAPER)
