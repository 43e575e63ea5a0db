"""Ctrl-C (SIGINT) or SIGTERM to a running `gcs-formation fly` mid-mission: all brake and land,
the process waits for the landing and exits 130 / 143; checked on the vehicles' own telemetry."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from test_fly_helpers import PAPER, ROOT, FlyProcess, SitlProcess, Watcher, free_out_base, paper_homes

from gcs_formation.logs import read_formation_csv


@pytest.mark.timeout(90)
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_mid_mission_lands_every_vehicle_and_exits_non_zero(signum, code, tmp_path):
    q = free_out_base()
    with SitlProcess(homes=paper_homes(), out_base=q) as sitl, Watcher(q) as watcher:
        vehicles = ",".join(sitl.udpout(i) for i in range(3))
        with FlyProcess(vehicles, tmp_path) as fly:
            fly.wait_for("fly: flying", 40)
            # 5 s of the vehicles' (simulated) time into the mission: the formation is moving.
            watcher.wait_sim_time(watcher.sim_time_s() + 5.0, 20, "5 s of mission time")
            assert all(watcher.views[i].relative_alt_m > 1.0 for i in (1, 2, 3))
            fly.proc.send_signal(signum)  # the process this test started, by its PID
            code_seen = fly.finish(30)
            out = fly.stdout
        # The vehicles say they are down and disarmed (not only the station).
        watcher.wait_all_landed(timeout_s=5)

    stderr = fly.stderr
    assert code_seen == code, stderr
    name = "Ctrl-C (SIGINT)" if signum == signal.SIGINT else "SIGTERM"
    assert f"flight aborted: {name} during mission" in stderr
    assert "landing: R1 landed, R2 landed, R3 landed" in stderr
    assert "Traceback" not in stderr
    log = read_formation_csv(tmp_path / "formation.csv")
    assert 3.0 < log.t[-1] < 15.0  # stopped mid-mission
    assert "logs: " in out


@pytest.mark.timeout(30)
def test_ctrl_c_before_anything_armed_exits_130_at_once(tmp_path):
    fly = subprocess.Popen(
        [sys.executable, "-m", "gcs_formation.cli", "fly", "--vehicles",
         "udpin:127.0.0.1:0,udpin:127.0.0.1:0,udpin:127.0.0.1:0", "--mission", str(PAPER),
         "--log", str(tmp_path), "--connect-timeout", "60"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        for line in fly.stderr:
            if "waiting for heartbeats" in line:
                break
        t0 = time.monotonic()
        fly.send_signal(signal.SIGINT)
        _, err = fly.communicate(timeout=10)
    finally:
        if fly.poll() is None:
            fly.kill()
            fly.communicate()
    assert fly.returncode == 130
    assert time.monotonic() - t0 < 10  # at once, not after the 60 s connect timeout
    assert "Ctrl-C (SIGINT) during preflight: waiting for heartbeats: nothing was armed" in err
    assert "Traceback" not in err
