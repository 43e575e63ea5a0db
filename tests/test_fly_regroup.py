"""A vehicle cut off and back: it brakes on its own, the station regroups, the mission ends in formation.

Issue 9: with R2's link cut both ways for 2.5 s late in phase B, R2 flew on at its last velocity
(GUIDED keeps it for GUID_TIMEOUT, 3 s by default), the triangle came back mirrored and the
flight landed with R3 3.6 m off: exit 0. Now the station sets GUID_TIMEOUT 0.5 s for the flight
(R2 brakes by itself), and after the hold every vehicle goes straight to its place in the held
formation before mission time runs again (station/regroup.py). The second test mirrors the
triangle on purpose at the same moment: while R2 is cut off, a second ground station flies it
across the R1-R3 line (orientation error near pi: the way back passes the collinear singularity
of the paper's parametrisation). The regroup takes R2 straight back to its place. Measured with
the regroup switched off: eq. 21 alone also brought this exact mirror image back by the end of
phase C (from a mirror at t = 8 s and at 13.4 s), so the test shows the recovery and that the
regroup ran, not that eq. 21 could not have done it.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2
from test_fly_helpers import (
    ORIGIN,
    PAPER,
    SPEC6_FINAL_XY,
    Relay,
    enu_of,
    r2_behind_a_relay,
    r2_relayed_station,
    speed_xy,
    wait_until,
)

from gcs_formation.errors import FlightAborted
from gcs_formation.formation import direct, wrap_angle
from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import fly

SPEEDUP = 5.0  # as test_fly_linkloss: the thread Relay shares the GIL with the station


def _cut(relay: Relay, on: bool) -> None:
    relay.drop_up = relay.drop_down = on


def _assert_landed_in_formation(report, final) -> None:
    assert report.outcome == "landed" and report.exit_code == 0, report.reason
    assert report.verdict["in_formation"], report.verdict
    assert report.mission_time_s > 19.9
    events = [e["event"] for e in report.events]
    assert events == ["hold", "regroup", "resume"], report.events
    hold, regroup, resume = report.events
    assert resume["mission_time_s"] == pytest.approx(hold["mission_time_s"], abs=0.06)  # time stood still
    assert resume["elapsed_s"] - regroup["elapsed_s"] >= 0.5  # within 0.15 m for 0.5 s first
    xy = np.linalg.norm(final[:, :2] - SPEC6_FINAL_XY, axis=1)
    assert np.all(xy <= 0.15), f"landed x-y errors {xy} m"


@pytest.mark.timeout(120)
def test_a_2_5_s_cut_late_in_phase_b_brakes_r2_and_ends_landed_in_formation(tmp_path):
    with r2_behind_a_relay(SPEEDUP) as (sitl, watcher, relay):
        station = r2_relayed_station(sitl, relay, tmp_path)
        marks: dict[str, float] = {}

        async def scenario():
            task = asyncio.ensure_future(fly(station, plots=False))
            await wait_until(lambda: station.report.mission_time_s >= 13.4 or task.done(), 60, "t = 13.4 s")
            _cut(relay, True)
            marks["cut"] = watcher.views[2].history[-1][0]
            # 2.5 s of R2's time without a word either way (R2's own telemetry, heard directly)
            await wait_until(
                lambda: station.clock.silence_s(1, time.monotonic()) >= 2.5 or task.done(), 15, "2.5 s of cut"
            )
            marks["restore"] = watcher.views[2].history[-1][0]
            _cut(relay, False)
            return await task

        report = asyncio.run(scenario())
        watcher.wait_all_landed(timeout_s=15)
        final = np.array([enu_of(watcher.views[i].history[-1]) for i in (1, 2, 3)])
        r2 = list(watcher.views[2].history)

    # R2 heard no setpoint from the cut on: it stopped by itself (GUID_TIMEOUT 0.5 s + braking).
    cut, back = marks["cut"], marks["restore"]
    assert back - cut >= 2.3, marks
    before = [speed_xy(row) for row in r2 if cut - 0.5 <= row[0] <= cut]
    stopped = [speed_xy(row) for row in r2 if cut + 1.5 <= row[0] <= back]
    assert max(before) > 0.5, "R2 was not moving when the cut began: the test proves nothing"
    assert stopped and max(stopped) < 0.3, f"R2 still moving {max(stopped):.2f} m/s 1.5 s into the cut"
    _assert_landed_in_formation(report, final)


def _mirror_xy(p, a, b):
    """``p`` reflected across the line through ``a`` and ``b`` (x-y; z kept), world ENU m."""
    d = (b - a)[:2] / np.linalg.norm((b - a)[:2])
    ap = (p - a)[:2]
    foot = a[:2] + d * float(ap @ d)
    out = p.copy()
    out[:2] = 2 * foot - p[:2]
    return out


@pytest.mark.timeout(120)
def test_a_triangle_mirrored_while_cut_off_is_regrouped_and_the_flight_ends_in_formation(tmp_path):
    mission = load_mission(PAPER)
    plane = LocalTangentPlane(*ORIGIN)
    with r2_behind_a_relay(SPEEDUP) as (sitl, watcher, relay):
        # Long enough for the second ground station to fly R2 across before anyone gives up: the
        # station's land-after and R2's own GCS failsafe (which would land it) are pushed out.
        station = r2_relayed_station(sitl, relay, tmp_path, land_after_s=10.0, gcs_loss_timeout_s=30.0)
        seen: dict[str, object] = {}

        def here(i: int) -> np.ndarray:
            return enu_of(watcher.views[i].history[-1])

        async def scenario():
            task = asyncio.ensure_future(fly(station, plots=False))
            await wait_until(lambda: station.report.mission_time_s >= 13.4 or task.done(), 60, "t = 13.4 s")
            _cut(relay, True)
            await wait_until(lambda: station.clock.paused or task.done(), 10, "the hold")
            seen["t_held"] = station.clock.mission_time(time.monotonic())
            target = _mirror_xy(here(2), here(1), here(3))
            lat, lon, alt = plane.to_geodetic(target)
            msg = mav2.MAVLink_set_position_target_global_int_message(
                0, 2, 1, mav2.MAV_FRAME_GLOBAL_INT, 0b0000_1111_1111_1000,  # position only
                round(float(lat) * 1e7), round(float(lon) * 1e7), float(alt),
                0, 0, 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
            deadline = time.monotonic() + 10
            while np.linalg.norm(here(2)[:2] - target[:2]) > 0.3:
                assert time.monotonic() < deadline and not task.done(), "R2 did not fly to the mirror point"
                watcher.send(1, msg)  # repeated: a GUIDED target, and this link loses nothing
                await asyncio.sleep(0.05)  # the second station's send rate, not a synchronisation
            x = np.array([here(i) for i in (1, 2, 3)])
            seen["error"] = mission.reference(seen["t_held"]).q_d - direct(x.reshape(9))
            _cut(relay, False)
            return await task

        report = asyncio.run(scenario())
        watcher.wait_all_landed(timeout_s=15)
        final = np.array([enu_of(watcher.views[i].history[-1]) for i in (1, 2, 3)])

    # It was mirrored when the link came back: orientation error near pi.
    orient = float(np.linalg.norm(wrap_angle(np.asarray(seen["error"])[6:9])))
    assert orient > 2.0, f"orientation error {orient:.2f} rad when the link came back: not mirrored"
    _assert_landed_in_formation(report, final)
    assert (
        math.isfinite(report.verdict["final_orientation_rad"])
        and report.verdict["final_orientation_rad"] < 0.2
    )


@pytest.mark.timeout(120)
def test_a_vehicle_taken_over_while_cut_off_ends_the_mission_when_its_link_is_back(tmp_path):
    # While R2 is cut off from the station, a second ground station switches it to LOITER. When
    # the link is back the station must not put it back into GUIDED (it did: "back in its
    # offboard mode" was meant for PX4's offboard-loss hold): a takeover, all land, exit 3.
    with r2_behind_a_relay(SPEEDUP) as (sitl, watcher, relay):
        station = r2_relayed_station(sitl, relay, tmp_path, land_after_s=10.0, gcs_loss_timeout_s=30.0)
        loiter = mav2.MAVLink_command_long_message(
            2, 1, mav2.MAV_CMD_DO_SET_MODE, 0, mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5, 0, 0, 0, 0, 0
        )

        async def scenario():
            task = asyncio.ensure_future(fly(station, plots=False))
            await wait_until(lambda: station.report.mission_time_s >= 8.0 or task.done(), 60, "t = 8 s")
            _cut(relay, True)
            await wait_until(lambda: station.clock.paused or task.done(), 10, "the hold")
            deadline = time.monotonic() + 10
            while watcher.views[2].custom_mode != 5:  # R2's own HEARTBEAT, heard directly
                assert time.monotonic() < deadline and not task.done(), "R2 did not take LOITER"
                watcher.send(1, loiter)
                await asyncio.sleep(0.2)  # the second station's resend period, not a synchronisation
            _cut(relay, False)
            with pytest.raises(FlightAborted) as info:
                await task
            return info.value

        err = asyncio.run(scenario())
        watcher.wait_all_landed(timeout_s=15)
        r2_mode = watcher.views[2].custom_mode
    assert "left GUIDED (now LOITER, armed): a pilot or a failsafe took over" in str(err), err
    assert str(err).startswith("vehicle R2 (system id 2, "), err
    assert station.report.outcome == "aborted" and station.report.exit_code == 3
    assert [e["event"] for e in station.report.events][:1] == ["hold"], station.report.events
    assert r2_mode != 4  # never put back into GUIDED (custom mode 4)
