"""Faults on the station's side: a bug mid-mission still lands every vehicle (exit 3, traceback
on stderr); a disk that fills up mid-flight costs the log, not the flight; a log directory that
cannot be made fails preflight with nothing armed."""

from __future__ import annotations

import asyncio
import io
import json
import os

import pytest
from test_fly_helpers import ORIGIN, PAPER, SitlProcess, Watcher, free_out_base, paper_homes, wait_until

from gcs_formation.errors import FlightAborted
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import EXIT_PREFLIGHT, FlightConfig, PreflightFailed, Station, fly
from gcs_formation.station.status import StatusLine


class FaultyStation(Station):
    """A station whose control tick has a bug that shows up after ``bad_after`` ticks."""

    bad_after = 40

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        tick = self.ticks.fly_tick  # the mission's room (station/ticks.py) calls its own

        def fly_tick(t, now):
            if self.report.ticks >= self.bad_after:
                raise RuntimeError("a bug in the tick")
            return tick(t, now)

        self.ticks.fly_tick = fly_tick


@pytest.mark.timeout(90)
def test_an_unexpected_error_mid_mission_still_lands_every_vehicle(tmp_path, capsys):
    q = free_out_base()
    with SitlProcess(homes=paper_homes(), out_base=q) as sitl, Watcher(q) as watcher:
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        status = io.StringIO()
        station = FaultyStation(
            load_mission(PAPER), eps, tmp_path, FlightConfig(origin=ORIGIN), StatusLine(status)
        )
        with pytest.raises(FlightAborted) as info:
            asyncio.run(fly(station))
        watcher.wait_all_landed(timeout_s=20)  # the vehicles' own word
        flew = [watcher.views[i].armed_ever for i in (1, 2, 3)]
    msg = str(info.value)
    assert info.value.exit_code == 3 and all(flew)
    assert msg.startswith("unexpected RuntimeError during mission: a bug in the tick")
    assert "R1 landed" in msg and "R2 landed" in msg and "R3 landed" in msg
    assert "Traceback" in capsys.readouterr().err  # for whoever fixes the bug
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "aborted" and summary["ticks"] == FaultyStation.bad_after


@pytest.mark.timeout(90)
@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full to fill a disk")
def test_a_full_disk_mid_flight_costs_the_log_not_the_flight(tmp_path):
    (tmp_path / "formation.csv").symlink_to("/dev/full")  # every flush: ENOSPC, a real OS error
    q = free_out_base()
    with SitlProcess(homes=paper_homes(), out_base=q) as sitl, Watcher(q) as watcher:
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        status = io.StringIO()
        station = Station(load_mission(PAPER), eps, tmp_path, FlightConfig(origin=ORIGIN), StatusLine(status))
        report = asyncio.run(fly(station, plots=False))
        watcher.wait_all_landed(timeout_s=10)
    assert report.outcome == "landed" and report.exit_code == 0
    # the whole mission was flown (a starved machine may skip a late tick, never the mission's end)
    assert report.mission_time_s >= 20.0 - 0.05 and report.ticks >= 0.75 * 20 * 20, report.ticks
    assert len(report.log_errors) == 1 and "formation.csv" in report.log_errors[0]
    assert "No space left on device" in report.log_errors[0]
    assert "logging stopped" in status.getvalue()
    assert len(station.csvs) == 1 and station.csvs[0].dropped > 300
    assert (tmp_path / "flight.tlog").stat().st_size > 100_000  # the other log kept going


def test_a_log_directory_that_cannot_be_made_fails_preflight_with_nothing_armed(tmp_path):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    eps = [parse_connection_string("udpin:127.0.0.1:0") for _ in range(3)]
    station = Station(load_mission(PAPER), eps, not_a_dir, FlightConfig(), StatusLine(io.StringIO()))
    with pytest.raises(PreflightFailed) as info:
        asyncio.run(fly(station))
    assert info.value.exit_code == EXIT_PREFLIGHT
    assert str(info.value) == f"preflight: log directory {not_a_dir}: File exists; nothing was armed"


@pytest.mark.timeout(90)
def test_cancelling_the_flight_from_outside_lands_every_vehicle_first(tmp_path):
    # Off the main thread there are no signal handlers: the caller stops a flight by cancelling it.
    q = free_out_base()
    with SitlProcess(homes=paper_homes(), out_base=q) as sitl, Watcher(q) as watcher:
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        station = Station(
            load_mission(PAPER), eps, tmp_path, FlightConfig(origin=ORIGIN), StatusLine(io.StringIO())
        )

        async def scenario() -> None:
            task = asyncio.ensure_future(fly(station, plots=False))
            await wait_until(lambda: station.report.ticks >= 40 or task.done(), 60, "40 mission ticks")
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

        asyncio.run(scenario())
        watcher.wait_all_landed(timeout_s=20)
        flew = [watcher.views[i].armed_ever for i in (1, 2, 3)]
    assert all(flew) and 40 <= station.report.ticks < 400
    assert "landing: R1 landed, R2 landed, R3 landed" in station._landing_summary
