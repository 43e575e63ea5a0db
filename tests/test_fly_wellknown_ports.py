"""The very command line a user types against three ArduCopter SITL instances, flown against the
bundled vehicles on the launcher's default out ports (14550, 14560, 14570):

    gcs-formation fly --vehicles udpin:127.0.0.1:14550,udpin:127.0.0.1:14560,udpin:127.0.0.1:14570 \
        --mission configs/paper.toml

This is the one test on well-known ports. It is marked ``wellknown_ports``, takes a file lock so
two such tests never run at once (another checkout, another user), and is skipped with the
reason when a port is taken (a ground station or a real SITL is running here).
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from test_fly_helpers import (
    PAPER,
    SPEC6_FINAL_XY,
    SitlProcess,
    paper_homes,
    skip_if_bound,
    wellknown_ports_lock,
)

PORTS = (14550, 14560, 14570)
COMMAND = [
    "fly",
    "--vehicles",
    "udpin:127.0.0.1:14550,udpin:127.0.0.1:14560,udpin:127.0.0.1:14570",
    "--mission",
    "configs/paper.toml",
]


@contextlib.contextmanager
def exclusive_ports():
    """Hold the lock (waiting up to 120 s), then make sure no one is bound to the ports."""
    with wellknown_ports_lock(what=f"ports {PORTS}"):
        for port in PORTS:
            skip_if_bound(port, "UDP")
        yield


@pytest.mark.wellknown_ports
@pytest.mark.timeout(120)
def test_the_users_fly_command_line_flies_the_bundled_vehicles(tmp_path):
    # The user's working directory: configs/paper.toml relative, logs in runs/fly-<time>.
    (tmp_path / "configs").mkdir()
    shutil.copy(PAPER, tmp_path / "configs" / "paper.toml")
    with exclusive_ports(), SitlProcess(homes=paper_homes(), out_base=14550):
        r = subprocess.run(
            [sys.executable, "-m", "gcs_formation.cli", *COMMAND],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=100,
        )
    assert r.returncode == 0, r.stderr
    runs = list((tmp_path / "runs").glob("fly-*"))
    assert len(runs) == 1
    summary = json.loads((runs[0] / "summary.json").read_text())
    assert summary["outcome"] == "landed"
    assert [v["connection"] for v in summary["vehicles"]] == COMMAND[2].split(",")
    landed = np.array(summary["landed_positions_enu_m"])
    assert np.all(np.linalg.norm(landed[:, :2] - SPEC6_FINAL_XY, axis=1) <= 0.15)
    for name in ("flight.tlog", "formation.csv", "errors.png", "formation3d.png"):
        assert (runs[0] / name).exists()
    assert f"logs: runs/{runs[0].name}" in r.stdout
