"""`fly --forward` (issue 13 part 1): a real MAVProxy downstream of the station sees every vehicle,
its telemetry and the mode changes the flight makes, and its own requests reach the vehicles
through the station; a mode change it sends mid-formation is a takeover: all land, exit 3."""

from __future__ import annotations

import asyncio
import io
import os
import socket
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil
from test_fly_helpers import ORIGIN, PAPER, SitlProcess, paper_homes, until
from test_sitl_mavproxy import MavProxyProcess

from gcs_formation.errors import FlightAborted
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly, parse_forwards
from gcs_formation.station.status import StatusLine

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
GUIDED, LAND = 4, 9  # ArduCopter custom_mode
MAVPROXY_SYSID = 250  # not the station's 255: two ground stations, two system ids


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DownstreamMavProxy(MavProxyProcess):
    """MAVProxy listening for the station on 127.0.0.1:``port`` (its --master udpin), system id 250."""

    def __init__(self, port: int, state_dir: Path) -> None:
        super().__init__(port, state_dir)
        self.args[1] = f"--master=udpin:127.0.0.1:{port}"
        self.args += [f"--source-system={MAVPROXY_SYSID}", "--default-modules=param,mode,misc"]
        self.args = [a for a in self.args if not a.startswith("--default-modules=ftp")]


def _tlog(state: Path) -> list:
    logs = sorted(state.rglob("*.tlog"))
    assert logs, f"no MAVProxy tlog under {state}: {os.listdir(state)}"
    f = mavutil.mavlink_connection(str(logs[0]), dialect="ardupilotmega")
    out = []
    while (m := f.recv_match()) is not None:
        out.append(m)
    return out


def _last_heartbeats_disarmed(state: Path) -> bool:
    last = {}
    for m in _tlog(state):
        if m.get_type() == "HEARTBEAT" and m.get_srcSystem() in (1, 2, 3):
            last[m.get_srcSystem()] = bool(m.base_mode & 128)
    return len(last) == 3 and not any(last.values())


def _station(sitl, tmp_path, port):
    eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
    cfg = FlightConfig(origin=ORIGIN, forward=parse_forwards([f"udpout:127.0.0.1:{port}"], eps))
    return Station(load_mission(PAPER), eps, tmp_path / "fly", cfg, StatusLine(io.StringIO(), tty=False))


@pytest.mark.timeout(120)
def test_mavproxy_downstream_sees_every_vehicle_and_the_flights_mode_changes(tmp_path):
    assert MAVPROXY.exists(), f"{MAVPROXY} missing: pip install -e '.[test]'"
    port, state = _free_udp_port(), tmp_path / "mavproxy"
    state.mkdir()
    with SitlProcess(homes=paper_homes(), speedup=4.0) as sitl, DownstreamMavProxy(port, state) as mp:
        station = _station(sitl, tmp_path, port)
        report = asyncio.run(fly(station, plots=False))
        assert report.outcome == "landed" and report.exit_code == 0, report.reason
        fwd = report.forwards[f"udpout:127.0.0.1:{port}"]
        assert fwd["up"] > 1000 and fwd["down"] > 0 and fwd["bad"] == 0, fwd
        until(lambda: any("Detected vehicle 3" in line for line in mp.lines), 10, "MAVProxy sees vehicle 3")
        # MAVProxy writes its tlog from a queue: wait, while it runs, for the last forwarded
        # HEARTBEATs (the disarmed ones) to be in it rather than stop it before they are
        until(lambda: _last_heartbeats_disarmed(state), 10, "MAVProxy's tlog shows every vehicle disarmed")
    msgs = _tlog(state)
    seen = {m.get_srcSystem() for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"}
    assert seen >= {1, 2, 3}
    for sid in (1, 2, 3):
        modes = [(m.custom_mode, bool(m.base_mode & 128)) for m in msgs
                 if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sid]  # fmt: skip
        assert (GUIDED, True) in modes and (LAND, True) in modes, (sid, sorted(set(modes)))
        assert modes[-1][1] is False  # landed and disarmed, as MAVProxy saw it
    # MAVProxy's own parameter requests went through the station to vehicle 1 and back.
    assert any(m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 1 for m in msgs)


@pytest.mark.timeout(120)
def test_a_mode_change_from_the_forwarded_station_is_a_takeover_all_land(tmp_path):
    port, state = _free_udp_port(), tmp_path / "mavproxy"
    state.mkdir()
    with SitlProcess(homes=paper_homes(), speedup=4.0) as sitl, DownstreamMavProxy(port, state) as mp:
        station = _station(sitl, tmp_path, port)

        async def main() -> None:
            flight = asyncio.ensure_future(fly(station, plots=False))
            while station.report.ticks < 40 and not flight.done():
                await asyncio.sleep(0.05)
            mp.send("vehicle 2")
            mp.send("mode LOITER")
            await flight

        with pytest.raises(FlightAborted) as e:
            asyncio.run(main())
        assert e.value.exit_code == 3
        assert "left GUIDED (now LOITER" in str(e.value) and "took over" in str(e.value), str(e.value)
        assert station.report.mission_time_s < 15.0
