"""`fly` started right after three vehicles that boot like ArduCopter SITL (the emulator's
``--readiness arducopter`` profile: 0, 0 positions until the GPS fix at 10 s, home at 20 s, the
EKF using GPS at 41.4 s, in simulated seconds, sped up 10x) waits for them by itself, saying what
each lacks, and then flies the paper mission with no second command; nothing is armed before
every vehicle reports it can fly."""

from __future__ import annotations

import asyncio
import io
import re

import pytest
from test_fly_helpers import ORIGIN, PAPER, SitlProcess, Watcher, free_out_base, paper_homes

from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine

ARDUCOPTER_READY_S = 41.44  # sitl/readiness.py's measured ArduCopter profile


@pytest.mark.timeout(120)
def test_fly_started_at_boot_waits_for_arducopter_like_readiness_then_flies(tmp_path):
    q = free_out_base()
    status = io.StringIO()
    sitl = SitlProcess(homes=paper_homes(), out_base=q, speedup=10.0, extra=("--readiness", "arducopter"))
    with sitl, Watcher(q) as watcher:
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        station = Station(load_mission(PAPER), eps, tmp_path, FlightConfig(origin=ORIGIN), StatusLine(status))
        report = asyncio.run(fly(station))
        watcher.wait_all_landed(timeout_s=20)
    assert report.outcome == "landed" and report.exit_code == 0, report.reason
    out = status.getvalue()
    ready = [float(x) for x in re.findall(r"R\d ready after ([0-9.]+) s", out)]
    assert len(ready) == 3
    # counted in vehicle seconds from the station's start, which came after the vehicles' boot
    hold = FlightConfig.ready_hold_s  # every report good for this long without a break
    assert all(ARDUCOPTER_READY_S + hold - 12.0 < t <= ARDUCOPTER_READY_S + hold + 2.0 for t in ready), ready
    waiting = [x for x in out.splitlines() if x.startswith("preflight: waiting for readiness")]
    r1 = re.compile(r"R1 needs ([^|]*?)(?:  R2|$)")
    needs = [set(r1.findall(x)[0].split(", ")) for x in waiting if "R1 needs" in x]
    # the stages clear in ArduCopter's order: the position (GPS fix), then home, then the EKF
    assert any("position" in n for n in needs) and any(n == {"EKF position estimate"} for n in needs)
    first_without = {k: next(i for i, n in enumerate(needs) if k not in n) for k in ("position", "home")}
    assert first_without["position"] <= first_without["home"] < len(needs) - 1
    assert any(": PreArm: " in x or ": Arm: " in x for x in waiting)  # its own words
    assert station.report.wall_s["ready"] > 0.5 * ARDUCOPTER_READY_S / 10.0
