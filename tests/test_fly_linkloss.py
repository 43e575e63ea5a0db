"""Link loss mid-mission: a UDP relay between the station and R2 drops R2's telemetry.

Lost for good: the others hold position (checked on the vehicles' own telemetry), mission time
stops, after 3 s more every vehicle lands (R2 still hears the station: its uplink is intact) and
the flight ends with FlightAborted (exit 3). Back within the window: the mission resumes and ends
landed on the final formation.
"""

from __future__ import annotations

import asyncio
import io
import time

import numpy as np
import pytest
from test_fly_helpers import (
    SPEC6_FINAL_XY,
    enu_of,
    r2_behind_a_relay,
    r2_relayed_station,
    speed_xy,
    wait_until,
)

from gcs_formation.errors import FlightAborted
from gcs_formation.station.flight import EXIT_ABORTED, fly

CUT_AT_S = 6.0  # mission time at which R2's telemetry stops reaching the station
# 5x: R2's traffic goes through the Relay, a thread of this test process, which waits for the
# GIL while the station computes; on a loaded 2-core machine that added tens of ms per datagram,
# i.e. seconds of feedback delay at 10x, enough to upset phase C (seen once with two suites
# running at the same time). At 5x the same wall delay is half the simulated delay.
SPEEDUP = 5.0


@pytest.mark.timeout(90)
def test_a_vehicle_lost_for_good_makes_the_others_hold_then_all_land(tmp_path):
    status = io.StringIO()
    with r2_behind_a_relay(SPEEDUP) as (sitl, watcher, relay):
        station = r2_relayed_station(sitl, relay, tmp_path, status)
        marks: dict[str, float] = {}

        def sim_now() -> float:  # R1's clock, from the independent listener
            return watcher.views[1].history[-1][0]

        async def scenario() -> BaseException:
            task = asyncio.ensure_future(fly(station, plots=False))
            await wait_until(
                lambda: station.report.mission_time_s >= CUT_AT_S or task.done(), 60, "mission t = 6 s"
            )
            relay.drop_down = True
            await wait_until(lambda: station.clock.paused or task.done(), 10, "the hold")
            marks["hold"] = sim_now()
            await wait_until(lambda: station._stage == "emergency landing" or task.done(), 10, "the landing")
            marks["land"] = sim_now()
            try:
                await task
            except BaseException as e:  # the test inspects it
                return e
            raise AssertionError("the flight ended normally although R2 stayed lost")

        err = asyncio.run(scenario())
        watcher.wait_all_landed(timeout_s=15)
        hist = {i: list(watcher.views[i].history) for i in (1, 3)}

    assert isinstance(err, FlightAborted) and err.exit_code == EXIT_ABORTED, repr(err)
    assert (
        "link lost" in str(err) and "R2" in str(err) and "R1 landed" in str(err) and "R3 landed" in str(err)
    )
    r = station.report
    assert r.outcome == "aborted" and r.holds == 1
    assert CUT_AT_S <= r.mission_time_s < CUT_AT_S + 1.5  # mission time stopped while holding
    # Hold after ~1 s of silence, land 3 s later: the station's record, in the vehicles' time (the
    # test's own polling of the two moments lags by up to its poll period times the speed-up).
    events = {e["event"]: e["elapsed_s"] for e in r.events}
    assert set(events) == {"hold", "land"}, r.events
    assert 2.85 <= events["land"] - events["hold"] <= 3.15, r.events
    # The others held position: after 1 s of braking they stood still until the landing.
    for i in (1, 3):
        held = [row for row in hist[i] if marks["hold"] + 1.0 <= row[0] <= marks["land"]]
        assert len(held) > 20
        assert max(speed_xy(row) for row in held) < 0.25, f"R{i} moved while holding"
        drift = np.linalg.norm(enu_of(held[-1])[:2] - enu_of(held[0])[:2])
        assert drift < 0.2, f"R{i} drifted {drift:.2f} m while holding"
    assert "link lost" in status.getvalue() and "hold position" in status.getvalue()


@pytest.mark.timeout(90)
def test_a_vehicle_back_within_the_window_resumes_the_mission(tmp_path):
    with r2_behind_a_relay(SPEEDUP) as (sitl, watcher, relay):
        station = r2_relayed_station(sitl, relay, tmp_path)

        async def scenario():
            task = asyncio.ensure_future(fly(station, plots=False))
            await wait_until(
                lambda: station.report.mission_time_s >= CUT_AT_S or task.done(), 60, "mission t = 6 s"
            )
            relay.drop_down = True
            await wait_until(lambda: station.clock.paused or task.done(), 10, "the hold")
            # Lost for 2 simulated s in all (held for 1 of them), under the 1 + 3 s that lands all.
            await wait_until(
                lambda: station.clock.silence_s(1, time.monotonic()) >= 2.0 or task.done(),
                10,
                "2 s of silence",
            )
            relay.drop_down = False
            return await task

        report = asyncio.run(scenario())
        watcher.wait_all_landed(timeout_s=15)
        final = np.array([enu_of(watcher.views[i].history[-1]) for i in (1, 2, 3)])

    assert report.outcome == "landed" and report.holds == 1
    assert report.mission_time_s > 19.9
    # In the vehicles' time: held while R2 was silent, regrouped on the held formation, resumed.
    hold, regroup, resume = report.events
    assert (hold["event"], regroup["event"], resume["event"]) == ("hold", "regroup", "resume")
    assert resume["mission_time_s"] == pytest.approx(hold["mission_time_s"], abs=0.06)  # time stood still
    assert regroup["mission_time_s"] == hold["mission_time_s"]
    assert 0.5 < regroup["elapsed_s"] - hold["elapsed_s"] < 3.0
    # Back within 0.15 m for 0.5 s before mission time ran again, and not stuck there.
    assert 0.5 <= resume["elapsed_s"] - regroup["elapsed_s"] < 5.0
    assert np.all(np.linalg.norm(final[:, :2] - SPEC6_FINAL_XY, axis=1) <= 0.15)
