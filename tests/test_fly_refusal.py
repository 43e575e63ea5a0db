"""A vehicle that is not ready, or refuses a command, stops the flight before the formation moves.

R3 (its own SITL process, GPS fix after 30 s, ready after 60 s of its time) does not report
that it can fly within the station's 8 s readiness timeout: preflight fails naming R3 and what
it lacks, exit 4, and nothing is armed (the station never arms to probe). A PX4 R3 whose
setpoints never reach it (a relay drops them) refuses OFFBOARD, and is never armed; R1 and R2,
armed by then, land: exit 3."""

from __future__ import annotations

import asyncio
import io

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_fly_helpers import ORIGIN, PAPER, Relay, SitlProcess, Watcher, free_out_base, paper_homes

from gcs_formation.errors import FlightAborted
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, PreflightFailed, Station, fly
from gcs_formation.station.status import StatusLine


@pytest.mark.timeout(90)
def test_a_vehicle_not_ready_in_time_fails_preflight_naming_what_it_lacks_and_nothing_arms(tmp_path):
    homes = paper_homes().split(";")
    qa, qb = free_out_base(), free_out_base()
    status = io.StringIO()
    with (
        SitlProcess(count=2, homes=";".join(homes[:2]), out_base=qa) as ready,
        SitlProcess(count=1, homes=homes[2], out_base=qb, extra=("--ready-delay", "60")) as never,
        Watcher(qa, count=2) as wa,
        Watcher(qb, count=1) as wb,
    ):
        eps = [parse_connection_string(s) for s in (ready.udpout(0), ready.udpout(1), never.udpout(0))]
        cfg = FlightConfig(origin=ORIGIN, ready_timeout_s=8.0)  # simulated s
        station = Station(load_mission(PAPER), eps, tmp_path, cfg, StatusLine(status))
        with pytest.raises(PreflightFailed) as info:
            asyncio.run(fly(station))
        armed = [wa.views[i].armed_ever for i in (1, 2)] + [wb.views[1].armed_ever]
    msg = str(info.value)
    assert info.value.exit_code == 4
    assert msg.startswith("preflight: not ready after 8 s (--ready-timeout): vehicle R3 (system id 1, ")
    assert "vehicle R1" not in msg and "vehicle R2" not in msg
    assert "lacks " in msg and "EKF position estimate" in msg and msg.endswith("nothing was armed")
    # its own words, asked for with MAV_CMD_RUN_PREARM_CHECKS (never by arming)
    assert 'it said "PreArm: ' in msg
    assert armed == [False, False, False]
    lines = status.getvalue().splitlines()
    assert any("R1 ready after" in x for x in lines) and any("R2 ready after" in x for x in lines)
    waiting = [x for x in lines if x.startswith("preflight: waiting for readiness")]
    assert waiting and "R3 needs" in waiting[-1] and "R3: PreArm: " in waiting[-1]
    assert station.report.ticks == 0 and not (tmp_path / "formation.csv").exists()


@pytest.mark.timeout(90)
def test_px4_refusing_offboard_because_no_setpoint_arrives_aborts_before_anything_moves(tmp_path):
    q = free_out_base()
    with SitlProcess("px4", homes=paper_homes(), out_base=q) as sitl, Watcher(q) as watcher:
        with Relay(sitl.ports[2]) as relay:
            relay.drop_up_ids = frozenset({mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED})
            eps = [
                parse_connection_string(s)
                for s in (sitl.udpout(0), sitl.udpout(1), f"udpout:127.0.0.1:{relay.port}")
            ]
            station = Station(
                load_mission(PAPER), eps, tmp_path, FlightConfig(origin=ORIGIN), StatusLine(io.StringIO())
            )
            with pytest.raises(FlightAborted) as info:
                asyncio.run(fly(station))
            dropped = relay.dropped
        watcher.wait_all_landed(timeout_s=15, sysids=(1, 2))
        flew = [watcher.views[i].armed_ever for i in (1, 2, 3)]
    msg = str(info.value)
    assert info.value.exit_code == 3
    assert msg.startswith("before the formation moved: DO_SET_MODE refused by vehicle R3 (system id 3, ")
    assert "TEMPORARILY_REJECTED: Switching to Offboard is currently not available" in msg
    assert "PX4 enters OFFBOARD only while setpoints arrive" in msg
    assert "R1 landed" in msg and "R2 landed" in msg and "R3 not armed" in msg
    assert flew == [True, True, False] and dropped >= 5
    assert station.report.ticks == 0 and not (tmp_path / "formation.csv").exists()
