"""The .tlog of a link holds every message in and out, readable by pymavlink and mavlogdump.py."""

from __future__ import annotations

import asyncio
import errno
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_link_peer import PymavlinkPeer, async_test, mav2, mavutil

from gcs_formation.logs import FormationCsvWriter
from gcs_formation.mavlink import Link, TlogWriter


async def _fly_some_traffic(path: Path) -> tuple[float, float, int, int]:
    t_start = time.time()
    with TlogWriter(path) as tlog:
        async with Link("udpin:127.0.0.1:0", heartbeat_hz=20, tlog=tlog) as link:
            got, ack = asyncio.Event(), asyncio.Event()
            rx = []

            def on(m):
                rx.append(m)
                if sum(x.get_type() == "GLOBAL_POSITION_INT" for x in rx) >= 3:
                    got.set()
                if m.get_type() == "COMMAND_ACK":
                    ack.set()

            link.add_handler(on, system_id=1)
            with PymavlinkPeer(f"udpout:127.0.0.1:{link.local_address[1]}", system_id=1, position_hz=20):
                await asyncio.wait_for(got.wait(), 5)
                link.send(
                    link.mav.command_long_encode(1, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)
                )
                await asyncio.wait_for(ack.wait(), 5)
            counters = link.counters
        records = tlog.records
    return t_start, time.time(), counters.rx + counters.tx, records


@async_test
async def test_tlog_is_readable_by_pymavlink_with_timestamps_and_both_directions(tmp_path):
    path = tmp_path / "flight.tlog"
    t_start, t_end, n_msgs, n_records = await _fly_some_traffic(path)
    assert n_records == n_msgs  # every message in and out, nothing else

    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    msgs = []
    while (m := log.recv_match()) is not None:
        msgs.append(m)
    assert len(msgs) == n_records
    assert not [m for m in msgs if m.get_type() == "BAD_DATA"]
    by_src = {(m.get_srcSystem(), m.get_type()) for m in msgs}
    assert {
        (255, "HEARTBEAT"),
        (255, "COMMAND_LONG"),
        (1, "HEARTBEAT"),
        (1, "GLOBAL_POSITION_INT"),
        (1, "COMMAND_ACK"),
    } <= by_src
    stamps = [m._timestamp for m in msgs]
    assert all(t_start - 0.001 <= t <= t_end + 0.001 for t in stamps)
    assert stamps == sorted(stamps)
    assert stamps[-1] - stamps[0] > 0.05  # real times, not one stamp for all


@async_test
async def test_mavlogdump_reads_the_tlog(tmp_path):
    path = tmp_path / "flight.tlog"
    await _fly_some_traffic(path)
    mavlogdump = Path(sys.executable).with_name("mavlogdump.py")
    out = subprocess.run(
        [sys.executable, str(mavlogdump), "--types", "GLOBAL_POSITION_INT,COMMAND_LONG", str(path)],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    lines = out.splitlines()
    assert sum("GLOBAL_POSITION_INT" in ln for ln in lines) >= 3
    assert any("COMMAND_LONG" in ln and "param1 : 242.0" in ln for ln in lines)


def test_tlog_record_format_is_big_endian_microseconds_then_the_packet(tmp_path):
    path = tmp_path / "one.tlog"
    mav = mav2.MAVLink(None, 255, 190)
    packet = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
    with TlogWriter(path) as w:
        w.write(packet, t_s=1_700_000_000.123456)
    data = path.read_bytes()
    assert data[:8] == (1_700_000_000_123456).to_bytes(8, "big")
    assert data[8:] == packet


def test_flush_if_due_writes_out_at_most_once_per_interval(tmp_path):
    path = tmp_path / "two.tlog"
    mav = mav2.MAVLink(None, 255, 190)
    packet = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
    with TlogWriter(path) as w:
        w.write(packet, t_s=1.0)
        assert path.read_bytes() == b""  # buffered
        assert w.flush_if_due(3600.0)  # never flushed yet: due
        assert path.stat().st_size == 8 + len(packet)
        w.write(packet, t_s=2.0)
        assert not w.flush_if_due(3600.0)  # flushed just now: not due, still buffered
        assert path.stat().st_size == 8 + len(packet)
    assert path.stat().st_size == 2 * (8 + len(packet))  # close writes the rest


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
@pytest.mark.parametrize("kind", ["tlog", "csv"])
def test_a_full_disk_gives_the_log_up_once_and_never_raises(tmp_path, kind):
    path = tmp_path / "log"
    path.symlink_to("/dev/full")
    failures = []
    if kind == "tlog":
        w = TlogWriter(path, on_error=lambda p, e: failures.append((p, e.errno)))
        for _ in range(100):
            w.write(b"\xfd" + bytes(20))
        w.flush()  # ENOSPC here
        w.write(b"\xfd" + bytes(20))
    else:
        w = FormationCsvWriter(path, on_error=lambda p, e: failures.append((p, e.errno)))
        for k in range(3):
            w.write_row(k * 0.05, [0.0] * 9, [0.0] * 9, [0.0] * 9)  # flushes each row: ENOSPC
    w.close()
    assert failures == [(path, errno.ENOSPC)]
    assert w.error is not None and w.error.errno == errno.ENOSPC and w.dropped >= 1
