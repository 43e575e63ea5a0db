"""A pilot (or a failsafe) takes one vehicle away mid-mission: a second ground station, on its own
pymavlink connection and thread, switches R2 from GUIDED to LOITER once the formation is flying.
At its next HEARTBEAT the station sees R2 out of GUIDED, stops the mission, and lands all three:
FlightAborted (exit 3); the vehicles' own telemetry (an independent listener) shows every one of
them landed and disarmed, and the mission ends long before its 20 s.
"""

from __future__ import annotations

import asyncio
import io
import threading

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_fly_helpers import ORIGIN, PAPER, SitlProcess, Watcher, free_out_base, paper_homes, until

from gcs_formation.errors import FlightAborted
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import EXIT_ABORTED, FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine

TAKEN_AFTER_TICKS = 40  # 2 s of mission time, in phase A: the formation is moving
ARDUCOPTER_LOITER = 5
HEARTBEAT_PERIOD_S = 1.0  # simulated; the station sees the new mode at R2's next HEARTBEAT


@pytest.mark.timeout(90)
def test_a_pilot_switching_one_vehicle_to_loiter_mid_mission_lands_all(tmp_path):
    mission = load_mission(PAPER)
    q = free_out_base()
    status = io.StringIO()
    with SitlProcess(homes=paper_homes(), out_base=q) as sitl, Watcher(q) as watcher:
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        station = Station(mission, eps, tmp_path, FlightConfig(origin=ORIGIN), StatusLine(status, tty=False))
        # R2's listen port answers whoever talked last: its COMMAND_ACK and a few telemetry
        # messages may go to the pilot, until the station's next setpoint (one tick later) takes
        # the link back. Whether R2 took the mode is read off the independent listener instead.
        pilot = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{sitl.ports[1]}", source_system=200, source_component=190
        )
        taken: dict[str, float] = {}
        failed: list[BaseException] = []
        flight_over = threading.Event()

        def take_over() -> None:
            try:
                until(
                    lambda: station.report.ticks > TAKEN_AFTER_TICKS or flight_over.is_set(),
                    60,
                    f"{TAKEN_AFTER_TICKS} ticks",
                )
                if flight_over.is_set():
                    return  # ended before the formation flew: the asserts below say so
                taken["mission_time_s"] = station.report.mission_time_s
                taken["ticks"] = station.report.ticks
                pilot.mav.command_long_send(
                    2, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0,
                    mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUCOPTER_LOITER, 0, 0, 0, 0, 0,
                )  # fmt: skip
                # R2's own HEARTBEAT, heard independently of the station: it is in LOITER, armed.
                watcher.wait(
                    lambda v: v[2].custom_mode == ARDUCOPTER_LOITER and v[2].armed, 10, "R2 in LOITER"
                )
            except BaseException as e:  # reported by the main thread
                failed.append(e)

        pilot_thread = threading.Thread(target=take_over, daemon=True)
        pilot_thread.start()
        try:
            with pytest.raises(FlightAborted) as info:
                asyncio.run(fly(station, plots=False))
        finally:
            flight_over.set()
            pilot_thread.join(15)
            pilot.close()
        watcher.wait_all_landed(timeout_s=15)  # the vehicles' word, not the station's
        armed_ever = [watcher.views[i].armed_ever for i in (1, 2, 3)]

    assert not pilot_thread.is_alive() and not failed, failed
    assert taken, f"the flight ended before {TAKEN_AFTER_TICKS} ticks: {info.value}"
    msg = str(info.value)
    assert info.value.exit_code == EXIT_ABORTED == 3
    assert msg.startswith("vehicle R2 (system id 2, "), msg
    assert "left GUIDED (now LOITER, armed): a pilot or a failsafe took over" in msg, msg
    assert "R1 landed" in msg and "R2 landed" in msg and "R3 landed" in msg, msg
    assert all(armed_ever)
    r = station.report
    assert r.outcome == "aborted"
    # It flew the mission until the take-over, and stopped at the next HEARTBEAT (plus a tick or two).
    assert TAKEN_AFTER_TICKS < taken["ticks"] <= r.ticks < 400
    assert r.mission_time_s - taken["mission_time_s"] <= HEARTBEAT_PERIOD_S + 0.3, (r.mission_time_s, taken)
    assert "took over" in status.getvalue()
