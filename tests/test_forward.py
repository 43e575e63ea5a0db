"""Forwarding to another ground station (mavlink/forward.py, issue 13 part 1), on real UDP sockets:
two vehicle links in, one forwarded station out; frames go up unchanged and come back to the
vehicle they are for; with signing on only signed frames come back."""

from __future__ import annotations

import asyncio
import hashlib
import socket
import time

from test_link_peer import async_test, mav2

from gcs_formation.mavlink import Link, parse_connection_string
from gcs_formation.mavlink.forward import Forwarder
from gcs_formation.mavlink.signing import SigningState

KEY = hashlib.sha256(b"formation").digest()


class Socket:
    """A plain UDP socket on 127.0.0.1 playing a vehicle or the forwarded station (system ``sid``)."""

    def __init__(self, sid: int, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = mav2.MAVLink(None, srcSystem=sid, srcComponent=1 if sid < 200 else 190)
        if key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.timestamp = key, True, int((time.time() - 1420070400) * 1e5)
        self.got: list[bytes] = []
        self.peer: tuple[str, int] | None = None

    def frame(self, msg) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def send(self, data: bytes, port: int) -> None:
        self.sock.sendto(data, ("127.0.0.1", port))

    def drain(self) -> list[bytes]:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                return self.got
            self.peer = addr
            self.got.append(data)

    async def wait_for(self, pred, timeout_s: float = 5.0) -> list[bytes]:
        deadline = time.monotonic() + timeout_s
        while not pred(self.drain()):
            assert time.monotonic() < deadline, f"timed out; got {len(self.got)} datagrams"
            await asyncio.sleep(0.01)
        return self.got


async def _setup(signing: SigningState | None = None):
    gcs = Socket(250)
    fwd = Forwarder(parse_connection_string(f"udpout:127.0.0.1:{gcs.port}"), signing=signing)
    links = [Link("udpin:127.0.0.1:0", heartbeat_hz=0, signing=signing, link_id=i) for i in (0, 1)]
    for link in links:
        await link.open()
        fwd.attach(link)
    await fwd.open()
    vehicles = [Socket(1), Socket(2)]
    return gcs, fwd, links, vehicles


@async_test
async def test_vehicle_frames_go_up_unchanged_and_replies_come_back_to_their_vehicle():
    gcs, fwd, links, (v1, v2) = await _setup()
    try:
        hb1 = v1.frame(v1.mav.heartbeat_encode(2, 3, 0, 4, 4))
        gp2 = v2.frame(v2.mav.global_position_int_encode(1, 2, 3, 4, 5, 6, 7, 8, 9))
        v1.send(hb1, links[0].local_address[1])
        v2.send(gp2, links[1].local_address[1])
        got = await gcs.wait_for(lambda g: len(g) >= 2)
        assert sorted(got) == sorted([hb1, gp2])  # byte for byte: system ids, sequence, CRC intact
        # The forwarded station's command for system 2 reaches vehicle 2 only, unchanged.
        cmd = gcs.frame(
            gcs.mav.command_long_encode(2, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)
        )
        gcs.send(cmd, gcs.peer[1])
        assert await v2.wait_for(lambda g: cmd in g)
        # Its HEARTBEAT (no target) reaches both; a command for an unknown system, neither.
        hb = gcs.frame(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))
        lost = gcs.frame(gcs.mav.command_long_encode(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        gcs.send(lost, gcs.peer[1])
        gcs.send(b"\xfd\x09garbage", gcs.peer[1])  # malformed: counted, dropped
        gcs.send(hb, gcs.peer[1])
        await v1.wait_for(lambda g: hb in g)
        await v2.wait_for(lambda g: hb in g)
        assert cmd not in v1.drain() and lost not in v1.drain() + v2.drain()
        c = fwd.counters
        assert (c.up, c.down, c.down_no_route) == (2, 3, 1) and c.bad >= 1
        # The links counted what they sent on the station's behalf.
        assert links[1].counters.tx == 2 and links[0].counters.tx == 1
    finally:
        await fwd.close()
        for link in links:
            await link.close()


@async_test
async def test_with_signing_only_frames_signed_with_the_key_reach_a_vehicle():
    gcs, fwd, links, (v1, _) = await _setup(SigningState(KEY))
    try:
        v1.send(v1.frame(v1.mav.heartbeat_encode(2, 3, 0, 4, 4)), links[0].local_address[1])  # bootstrap
        await gcs.wait_for(lambda g: len(g) >= 1)
        plain = gcs.frame(gcs.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # arm, unsigned
        forger = Socket(250, key=hashlib.sha256(b"intruder").digest())
        forged = forger.frame(forger.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        signer = Socket(250, key=KEY)
        genuine = signer.frame(signer.mav.command_long_encode(1, 1, 511, 0, 33, 1e5, 0, 0, 0, 0, 0))
        for f in (plain, forged, genuine):
            gcs.send(f, gcs.peer[1])
        await v1.wait_for(lambda g: genuine in g)
        assert plain not in v1.got and forged not in v1.got
        assert fwd.counters.down_unsigned == 2 and fwd.counters.down == 1
    finally:
        await fwd.close()
        for link in links:
            await link.close()
