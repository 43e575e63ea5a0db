"""A signed flight against the emulator, and everything a third party on the link tries.

`fly` with a key: SETUP_SIGNING to each disarmed vehicle, then every frame both ways is signed.
While the formation flies, a third client sends the flying R1 unsigned and wrongly signed
COMMAND_LONGs (force-disarm, arm, DO_SET_MODE LAND) and SET_POSITION_TARGET_LOCAL_NED (5 m/s
east), and replays genuine signed frames of the station's captured on the way to R1 (sent from
the station's own path, the relay's vehicle-side socket); unsigned and wrongly signed HEARTBEAT
and GLOBAL_POSITION_INT with R2's system id reach the station's own port from another address.
None of it changes anything: the flight lands in formation; the vehicles' and the station's
counters show each kind rejected. Unsigned, the same forged disarm is obeyed (the control).
"""

from __future__ import annotations

import asyncio
import hashlib
import io
import re
import socket

import numpy as np
import pytest
from test_fly_helpers import (
    ORIGIN,
    PAPER,
    SPEC6_FINAL_XY,
    Relay,
    SitlProcess,
    free_out_base,
    paper_homes,
    wait_until,
)

from gcs_formation.errors import FlightAborted
from gcs_formation.mavlink import mavlink2 as mav2
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mavlink.signing import now_10us
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine

KEY = hashlib.sha256(b"formation flight").digest()
WRONG = hashlib.sha256(b"not the key").digest()
SPEEDUP = 2.0  # the thread relay for R1 shares the GIL with the station: keep its delay small


class CapturingRelay(Relay):
    """The test helpers' relay for R1, keeping every datagram the station sent through it."""

    def __init__(self, vehicle_port: int) -> None:
        super().__init__(vehicle_port)
        self.captured: list[bytes] = []
        self.b = _Recorder(self.b, self.captured)  # the thread sends through it, and selects on it


class _Recorder:
    def __init__(self, sock: socket.socket, into: list[bytes]) -> None:
        self._sock, self._into = sock, into

    def sendto(self, data: bytes, addr) -> int:
        self._into.append(data)
        return self._sock.sendto(data, addr)

    def __getattr__(self, name: str):
        return getattr(self._sock, name)


def _mav(system: int, component: int, key: bytes | None, link_id: int) -> mav2.MAVLink:
    """A third party's encoder: unsigned, or signing with ``key`` (and a timestamp 100 s ahead of
    the clock, newer than anything genuine, so only the signature can refuse it)."""
    mav = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        s = mav.signing
        s.secret_key, s.sign_outgoing, s.link_id, s.timestamp = key, True, link_id, now_10us() + 10**7
    return mav


def _forged(key: bytes | None) -> list[bytes]:
    """The third party's frames to R1, as the station's system id: unsigned, or signed with ``key``."""
    mav = _mav(255, 190, key, 0)
    cmd = mav2.MAV_CMD_COMPONENT_ARM_DISARM
    msgs = [
        mav.command_long_encode(1, 1, cmd, 0, 0, 21196, 0, 0, 0, 0, 0),  # force-disarm in flight
        mav.command_long_encode(1, 1, cmd, 0, 1, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, mav2.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0),  # LAND
        mav.set_position_target_local_ned_encode(
            0, 1, 1, mav2.MAV_FRAME_LOCAL_NED, 0b0000_1111_1100_0111, 0, 0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0
        ),
    ]
    return [bytes(m.pack(mav)) for m in msgs]


def _fake_r2(key: bytes | None) -> list[bytes]:
    """HEARTBEAT and a GLOBAL_POSITION_INT 10 m off, with R2's system id, to the station."""
    mav = _mav(2, 1, key, 9)
    hb = mav.heartbeat_encode(2, 3, 0x81 | 0x08, 4, 4)
    lat, lon = int(ORIGIN[0] * 1e7) + 900, int(ORIGIN[1] * 1e7)
    pos = mav.global_position_int_encode(0, lat, lon, int(ORIGIN[2] * 1000) + 2000, 2000, 0, 0, 0, 0)
    return [bytes(m.pack(mav)) for m in (hb, pos)]


def _vehicle_counters(stderr: str, sysid: int) -> dict[str, int]:
    line = next(x for x in stderr.splitlines() if x.startswith(f"sitl: vehicle {sysid}:"))
    return {k: int(v) for k, v in re.findall(r"(unsigned|bad_signature|replayed|stale)=(\d+)", line)}


def _fly(signed: bool, tmp_path):
    """(station, the flight's report or FlightAborted, the emulator's stderr, each link's unsigned
    frames taken by the time the injection began)."""
    bootstrap: list[int] = []
    q = free_out_base()
    with (
        SitlProcess(homes=paper_homes(), out_base=q, speedup=SPEEDUP) as sitl,
        CapturingRelay(sitl.ports[0]) as relay,
    ):
        eps = [
            parse_connection_string(s)
            for s in (f"udpout:127.0.0.1:{relay.port}", sitl.udpout(1), sitl.udpout(2))
        ]
        cfg = FlightConfig(origin=ORIGIN, signing_key=KEY if signed else None)
        station = Station(load_mission(PAPER), eps, tmp_path, cfg, StatusLine(io.StringIO(), tty=False))
        third = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        third.bind(("127.0.0.1", 0))

        async def scenario():
            task = asyncio.ensure_future(fly(station, plots=False))
            await wait_until(lambda: station.report.mission_time_s >= 5.0 or task.done(), 60, "t = 5 s")
            early = list(relay.captured)  # genuine signed frames of the station's, to replay
            bootstrap[:] = [link.counters.unsigned_accepted for link in station.links]
            for frame in _forged(None) + _forged(WRONG):
                third.sendto(frame, ("127.0.0.1", sitl.ports[0]))  # straight to R1's port
            if signed:
                for frame in early[-40:]:  # replayed from the station's own path
                    relay.b.sendto(frame, relay.vehicle)
            r2 = station.links[1]
            for frame in _fake_r2(None) + _fake_r2(WRONG):  # to the station's port for R2
                third.sendto(frame, ("127.0.0.1", r2.local_address[1]))
            try:
                return await task
            except FlightAborted as e:
                return e

        try:
            result = asyncio.run(scenario())
        finally:
            third.close()
    return station, result, sitl.stderr, bootstrap


@pytest.mark.timeout(120)
def test_a_signed_flight_ignores_forged_replayed_and_injected_traffic_and_lands_in_formation(tmp_path):
    _, report, stderr, bootstrap = _fly(True, tmp_path)
    assert not isinstance(report, BaseException), repr(report)
    assert report.outcome == "landed" and report.exit_code == 0, report.reason
    assert report.verdict["in_formation"], report.verdict
    landed = np.array(report.landed_positions_enu_m)
    assert np.all(np.linalg.norm(landed[:, :2] - SPEC6_FINAL_XY, axis=1) <= 0.15)
    r1 = _vehicle_counters(stderr, 1)
    assert r1["unsigned"] >= 4 and r1["bad_signature"] >= 4, r1  # the third party's, at R1
    assert r1["replayed"] >= 30, r1  # the captured frames, on the station's own stream
    sig = report.signing
    assert sig["signed_ok"] > 1000, sig
    links = report.links
    # At the station: udpout takes only its vehicle's address; the fakes were counted there.
    assert links["R2"]["foreign"] >= 4, links["R2"]
    # Unsigned frames were taken only before each vehicle signed (SETUP_SIGNING's bootstrap, in
    # preflight): none after, whatever reached the links then.
    assert all(n >= 1 for n in bootstrap), bootstrap
    assert [links[n]["unsigned_accepted"] for n in ("R1", "R2", "R3")] == bootstrap, (links, bootstrap)


@pytest.mark.timeout(120)
def test_unsigned_the_same_forged_disarm_is_obeyed(tmp_path):
    _station, result, _, _ = _fly(False, tmp_path)
    assert isinstance(result, FlightAborted) and "R1" in str(result), repr(result)
