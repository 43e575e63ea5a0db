"""The UDP transport (mavlink/transport.py, asyncio's datagram endpoint) under a backlog: the
datagrams are read whole and in order, one per turn of the event loop (interleaved with the timers:
the ticks, the heartbeat, the keep-alive); malformed datagrams in it are counted and dropped exactly
as one by one. Real UDP sockets on 127.0.0.1."""

from __future__ import annotations

import asyncio
import itertools
import socket

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_link_peer import async_test

from gcs_formation.mavlink import Link, TlogWriter
from gcs_formation.mavlink.codec import Codec


def _frames(n: int) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(n):
        out.append(mav.attitude_encode(k, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
    return out


async def _until(cond, timeout_s: float = 5.0) -> None:
    async def wait() -> None:
        while not cond():
            await asyncio.sleep(0.002)

    await asyncio.wait_for(wait(), timeout_s)


@async_test
async def test_a_backlog_is_read_whole_in_order_and_malformed_datagrams_are_counted(tmp_path):
    frames = _frames(200)
    garbage = [b"\xfd\x09garbage", b"\x00" * 30, frames[0][:-3], b""]  # bad prefix, zeros, cut off, empty
    datagrams = []
    for k, f in enumerate(frames):
        datagrams.append(f)
        if k % 20 == 0:
            datagrams.append(garbage[(k // 20) % len(garbage)])
    # What the codec makes of the same datagrams one by one (the counters the link must show).
    ref = Codec()
    want = [m.time_boot_ms for d in datagrams for m in ref.decode(d)]
    tlog = TlogWriter(tmp_path / "t.tlog")
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0, tlog=tlog) as link:
        got = []
        link.add_handler(lambda m: got.append(m.time_boot_ms), system_id=1)
        turns = []

        async def count_turns() -> None:  # the loop keeps turning while the backlog is read
            while True:
                turns.append(len(got))
                await asyncio.sleep(0)

        counter = asyncio.ensure_future(count_turns())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            for d in datagrams:  # all sent before the loop reads any: a backlog
                s.sendto(d, link.local_address)
            await _until(lambda: link.counters.rx + link.counters.bad >= len(want) + ref.bad)
        counter.cancel()
        assert got == want == list(range(200))
        assert (link.counters.rx, link.counters.bad) == (len(want), ref.bad)
        assert link.counters.rx_bytes == sum(len(d) for d in datagrams)
        steps = [b - a for a, b in itertools.pairwise(turns) if b > a]
        assert max(steps) == 1  # one per turn of the loop, not the whole backlog at once
    tlog.close()
    assert tlog.records == 200
