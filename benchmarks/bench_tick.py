"""Station tick cost, side by side with a baseline revision in the same run. Prints figures and ratios.

Two cases, each measured on the code of this tree ("now") and on the code of a baseline revision
("base", default BASELINE_REV: the station before issue 12's speed work) in the same run,
alternating base, now, now, base, ... (the machine's speed varies by the minute: ratios count):

  3   three scripted ArduCopter-like vehicles in a separate process on real UDP sockets, each
      sending ArduCopter's default streams with GLOBAL_POSITION_INT at 50 Hz (one datagram per
      vehicle per 20 ms), the station ticking at 20 Hz: when the datagram that completes a tick
      round arrives (every 50 ms of vehicle time), the real ``Station.fly_tick`` runs (mode and
      geofence checks, positions predicted to now and to the look-ahead, the mission reference,
      eq. 21, 3 setpoints packed and sent, the formation CSV row; tlog on).
        tick CPU     the tick's critical path: ``fly_tick``'s thread CPU from its start to the
                     return of its third ``sendto`` (observe -> command -> send), mean and p99,
                     measured the same way on both trees; beside it, ``tick_log_cpu`` the rest
                     of ``fly_tick`` (the log view, the CSV rows, observers: after the setpoints)
                     and ``tick_total_cpu`` the whole call. Nothing is left out: process CPU
                     counts it all.
        tick wall    receipt of the datagram that completed the round (timestamp in the
                     transport's ``datagram_received``) -> return of the third ``sendto``: p50, p99
        process CPU  the whole station process over the measured flight (decoding every
                     datagram, heartbeats, tlog, the ticks), % of one core
        round trip   the vehicles' view: third telemetry datagram sent -> third setpoint received
                     (the vehicles read their sockets every 1 ms, as ArduCopter SITL's timer
                     does: a setpoint wakes nobody; --peer-poll 0: they sleep in select())
      and the floor under the process CPU: a bare asyncio process receiving the same datagrams;
      then the least a Python station can do (``minimal_case3``: the positions unpacked by hand,
      a proportional velocity, three setpoints framed and sent, nothing else) beside each target's
      budget (its fraction of the base's figure), so what is left for the station's own work shows.
  30  ``python -m sitl --count 30`` (the bundled emulator) flying configs/fleet-30.toml (10
      formations) with ``fly``'s code path (``demo``), 20 Hz ticks of mission time:
        tick CPU     ``fly_tick``'s thread CPU from its start to the return of its last
                     ``sendto`` (the critical path, both trees measured the same way), mean, p99;
                     ``tick_log_cpu`` the rest of ``fly_tick``, ``fly_tick_cpu`` the whole; and
                     the fixed-rate loop's own figures (summary.json's ``tick_cpu_us_mean``: the
                     base's is its whole loop turn on the process's clock, now's the loop turn up
                     to the last setpoint on the thread's, with ``tick_log_cpu_us_mean`` after
                     it); the 2 ms target is judged on now's loop figure to the last setpoint
        lateness     the largest gap between two ticks' starts in vehicle time, in periods (a
                     tick more than one period late leaves a gap over 2 periods), and how many
        rate         the vehicles' clock rate the station measured (the emulator's real-time factor)
        station CPU  the whole station process from the first tick to the last, % of one core

    .venv/bin/python benchmarks/bench_tick.py                      # both cases, against BASELINE_REV
    .venv/bin/python benchmarks/bench_tick.py --case 3 --repeat 3 --baseline HEAD~2
    .venv/bin/python benchmarks/bench_tick.py --no-baseline        # this tree only

The baseline tree is a detached ``git worktree`` at /tmp/gcs-bench-base-<commit> (made on first use,
kept); each measurement is a child process of this script with PYTHONPATH at that tree's (or this
tree's) ``src``. The emulator is the baseline tree's sitl/ for both (``--sitl-tree``). ``--profile
FILE`` writes a cProfile of one measuring child (``--no-baseline`` with it profiles this tree) and
prints where its time went.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import itertools
import json
import math
import os
import select
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE_REV = "2139b60"  # main when issue 12's station part started
FLEET_PLAN = ROOT / "configs" / "fleet-30.toml"
LAT, LON, ALT = -35.363261, 149.165230, 584.0
START_ENU = ((0.0, 0.0, 2.0), (3.0, 0.0, 2.0), (0.0, 3.0, 2.0))
ROUND_S = 0.02  # one telemetry round: 50 Hz
TICK_S = 0.05  # 20 Hz ticks
# ArduCopter's streams as the bundled emulator sends them (sitl/telemetry.py), GLOBAL_POSITION_INT
# at the station's 50 Hz: message -> every how many 20 ms rounds.
STREAMS = {
    "HEARTBEAT": 50,
    "SYS_STATUS": 20,
    "SYSTEM_TIME": 50,
    "GPS_RAW_INT": 10,
    "ATTITUDE": 4,
    "LOCAL_POSITION_NED": 2,
    "GLOBAL_POSITION_INT": 1,
    "VFR_HUD": 20,
    "HOME_POSITION": 50,
    "EXTENDED_SYS_STATE": 10,
    "BATTERY_STATUS": 50,
    "EKF_STATUS_REPORT": 20,
}
TARGETS = {  # figure -> (now / base at most, what)
    "tick_cpu_us_mean": (1 / 5, "tick CPU <= 1/5"),
    "tick_wall_us_p99": (1 / 2, "tick wall p99 <= 1/2"),
    "process_cpu_pct": (1 / 3, "process CPU <= 1/3"),
}


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(p / 100 * (len(xs) - 1)))] if xs else math.nan


# ---- the three vehicles' process (case 3) -----------------------------------------------------
def peer(ports: list[int], seconds: float, warmup_s: float, poll_s: float) -> None:
    """Three scripted vehicles (system ids 1-3) streaming to the station's ``ports`` in real time.
    ``poll_s`` > 0: the sockets are read every ``poll_s`` (ArduCopter SITL reads its UDP ports from
    a 1 kHz timer), so a setpoint wakes nobody; 0: the process sleeps in select() on them (a
    setpoint wakes it, in the station's sendto: 20-150 us of the station's CPU each here)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from gcs_formation.frames import LocalTangentPlane

    plane = LocalTangentPlane(LAT, LON, ALT)
    socks, mavs = [], []
    for sid in (1, 2, 3):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
        mavs.append(mavlink2.MAVLink(None, srcSystem=sid, srcComponent=1))
    parsers = [mavlink2.MAVLink(None) for _ in socks]
    for p in parsers:
        p.robust_parsing = True

    def pack(i: int, msg) -> bytes:
        buf = msg.pack(mavs[i])
        mavs[i].seq = (mavs[i].seq + 1) & 0xFF
        return buf

    def messages(i: int, k: int, armed: bool) -> list:
        """What vehicle i sends in round k (ArduCopter's streams, GUIDED; disarmed at first: the
        station refuses armed vehicles)."""
        m = mavs[i]
        t_ms = k * round(ROUND_S * 1000)
        e, n, u = START_ENU[i]
        e += 0.001 * (k % 100)  # moving a little, so every round is a new position
        lat, lon, alt = (float(c) for c in plane.to_geodetic((e, n, u)))
        lat7, lon7, alt_mm = round(lat * 1e7), round(lon * 1e7), int(alt * 1000)
        out = []
        for name, every in STREAMS.items():
            if (k + i) % every:
                continue
            if name == "HEARTBEAT":
                out.append(m.heartbeat_encode(2, 3, 129 if armed else 1, 4, 4))
            elif name == "SYS_STATUS":
                bits = (0x5371FC2F, 0x53419C2F, 0x47519C2F)
                out.append(m.sys_status_encode(*bits, 150, 12600, 500, 90, 0, 0, 0, 0, 0, 0))
            elif name == "SYSTEM_TIME":
                out.append(m.system_time_encode(1_700_000_000_000_000 + t_ms * 1000, t_ms))
            elif name == "GPS_RAW_INT":
                out.append(m.gps_raw_int_encode(t_ms * 1000, 6, lat7, lon7, alt_mm, 121, 65535, 10, 0, 10))
            elif name == "ATTITUDE":
                out.append(m.attitude_encode(t_ms, 0.01, -0.02, 1.5, 0.001, 0.002, 0.003))
            elif name == "LOCAL_POSITION_NED":
                out.append(m.local_position_ned_encode(t_ms, n, e, -u, 0.0, 0.1, 0.0))
            elif name == "GLOBAL_POSITION_INT":
                out.append(m.global_position_int_encode(t_ms, lat7, lon7, alt_mm, int(u * 1000), 10, 0, 0, 0))
            elif name == "VFR_HUD":
                out.append(m.vfr_hud_encode(0.1, 0.1, 90, 50, 2.0, 0.0))
            elif name == "HOME_POSITION":
                home = (round(LAT * 1e7), round(LON * 1e7), int(ALT * 1000))
                out.append(m.home_position_encode(*home, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
            elif name == "EXTENDED_SYS_STATE":
                out.append(m.extended_sys_state_encode(0, 2 if armed else 1))
            elif name == "BATTERY_STATUS":
                cells = [4200, 4200, 4200] + [65535] * 7
                out.append(m.battery_status_encode(0, 0, 0, 2500, cells, 500, -1, -1, 90))
            elif name == "EKF_STATUS_REPORT":
                out.append(m.ekf_status_report_encode(0x33F, 0.1, 0.1, 0.1, 0.1, 0.0))
        return out  # fmt: skip

    rtts: list[float] = []
    missing = 0
    t0 = time.perf_counter()
    rounds = round((warmup_s + seconds) / ROUND_S)
    warm = round(warmup_s / ROUND_S)
    waiting: dict | None = None  # the tick round awaiting its setpoints: {"sent": t, "got": [..]}
    for k in range(rounds):
        armed = k > warm // 2
        tick_round = math.floor(k * ROUND_S / TICK_S + 1e-9) != math.floor((k - 1) * ROUND_S / TICK_S + 1e-9)
        for i in range(3):
            socks[i].sendto(b"".join(pack(i, msg) for msg in messages(i, k, armed)), ("127.0.0.1", ports[i]))
        if tick_round:
            if waiting is not None and k >= warm:
                missing += 1  # the previous tick round's setpoints did not all come before this one
            waiting = {"sent": time.perf_counter(), "got": [False] * 3}
        deadline = t0 + (k + 1) * ROUND_S
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            if poll_s:  # ArduCopter SITL: its UDP "serial ports" read by a timer, never slept on
                time.sleep(min(left, poll_s))
                ready = socks
            else:
                ready, _, _ = select.select(socks, [], [], left)
            for s in ready:
                i = socks.index(s)
                while True:
                    try:
                        data = s.recv(4096)
                    except BlockingIOError:
                        break
                    for m in parsers[i].parse_buffer(data) or []:
                        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and waiting is not None:
                            waiting["got"][i] = True
            if waiting is not None and all(waiting["got"]):
                if k >= warm:
                    rtts.append(time.perf_counter() - waiting["sent"])
                waiting = None
    print(json.dumps({"rtt_s": rtts, "missing": missing}), flush=True)


def start_peer(ports: list[int], seconds: float, warmup_s: float, poll_s: float) -> subprocess.Popen:
    """The three vehicles (``peer``) in a process of their own, streaming to ``ports``; their
    figures come on its stdout (text) when it ends."""
    cmd = [sys.executable, __file__, "--peer", ",".join(map(str, ports)), "--seconds", str(seconds)]
    cmd += ["--warmup", str(warmup_s), "--peer-poll", str(poll_s)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)


# ---- the station, case 3 ----------------------------------------------------------------------
async def station_case3(seconds: float, warmup_s: float, poll_s: float) -> dict:
    from gcs_formation.frames import LocalTangentPlane
    from gcs_formation.mavlink import TlogWriter, parse_connection_string
    from gcs_formation.mission import load_mission
    from gcs_formation.station.flight import FlightConfig, Station
    from gcs_formation.station.status import StatusLine

    mission = load_mission(ROOT / "configs" / "paper.toml")
    tmp = Path(tempfile.mkdtemp(prefix="bench-tick-"))
    eps = [parse_connection_string("udpin:127.0.0.1:0") for _ in range(3)]
    st = Station(mission, eps, tmp, FlightConfig(), StatusLine(io.StringIO(), tty=False))
    st.tlog = TlogWriter(tmp / "flight.tlog")
    connecting = asyncio.ensure_future(st.connect())
    while len(st.links) < 3 or any(link.local_address is None for link in st.links):
        await asyncio.sleep(0.01)
    ports = [link.local_address[1] for link in st.links]
    proc = start_peer(ports, seconds, warmup_s, poll_s)
    try:
        await asyncio.wait_for(connecting, 10)
        plane = LocalTangentPlane(LAT, LON, ALT)
        for v in st.vehicles:
            v.set_frame(plane)

        # Timestamps at datagram receipt and after each sendto, per link.
        last_rx = [0.0, 0.0, 0.0]
        tx_done = [0.0, 0.0, 0.0]
        tx_cpu = [0.0, 0.0, 0.0]  # the thread's CPU clock after each link's latest sendto
        perf, thread_cpu = time.perf_counter, time.thread_time
        for i, link in enumerate(st.links):
            tr = link._transport
            orig_rx, orig_write = tr._received, tr.write

            def rx(data, addr, _i=i, _orig=orig_rx):
                last_rx[_i] = perf()
                _orig(data, addr)

            def write(buf, addr=None, _i=i, _orig=orig_write):
                ok = _orig(buf, addr)
                tx_done[_i] = perf()
                tx_cpu[_i] = thread_cpu()
                return ok

            tr._received, tr.write = rx, write

        latencies: list[float] = []
        tick_cpu: list[float] = []  # fly_tick's start -> its third sendto's return (the critical path)
        tick_total: list[float] = []  # the whole fly_tick
        state = {"tick": -1, "started": False}

        def maybe_tick(m) -> None:
            if m._type != "GLOBAL_POSITION_INT" or not state["started"]:
                return
            # The latest positions' times, not the snapshots (made on a tick's demand).
            gs = [v.global_position.value for v in st.vehicles]
            times = [None if g is None else g.time_boot_ms for g in gs]
            t_ms = times[0]
            k = None if t_ms is None else math.floor(t_ms * 1e-3 / TICK_S + 1e-9)
            if t_ms is None or any(t != t_ms for t in times) or k == state["tick"]:
                return  # not every vehicle has reported this round yet, or not a tick round
            state["tick"] = k
            t_in = max(last_rx)
            c0 = time.thread_time()  # the tick's thread (the event loop's), read cheaper than the process's
            now = time.monotonic()
            t = st.clock.mission_time(now) % mission.end_s
            tx_cpu[2] = math.nan
            st.fly_tick(t, now)
            tick_total.append(time.thread_time() - c0)
            tick_cpu.append(tx_cpu[2] - c0)
            latencies.append(tx_done[2] - t_in)

        for v in st.vehicles:
            st._unsubscribe.append(v.link.add_handler(maybe_tick, v.system_id))
        while any(vc.speedup is None for vc in st.clock.vehicles) or not all(v.armed for v in st.vehicles):
            await asyncio.sleep(0.05)
        st.ticks._start()  # the mission's start: the formation CSV opened, as in a flight
        st.clock.start(time.monotonic())
        state["started"] = True
        loop = asyncio.get_running_loop()
        await asyncio.sleep(max(0.0, warmup_s - 1.0) / 2)  # the rest of the warm-up (caches, files)
        n0 = len(tick_cpu)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        out, _ = await loop.run_in_executor(None, proc.communicate)
        cpu_total, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait()
        await st._close()
    peer_res = json.loads(out.strip().splitlines()[-1])
    rtt = peer_res["rtt_s"]
    us = 1e6
    cpu, lat, total = tick_cpu[n0:], latencies[n0:], tick_total[n0:]
    after = [b - a for a, b in zip(cpu, total, strict=True)]
    return {
        "ticks": len(cpu),
        "wall_s": wall,
        "setpoints_missing": peer_res["missing"],
        "tick_cpu_us_mean": statistics.fmean(cpu) * us,
        "tick_cpu_us_p99": _pct(cpu, 99) * us,
        "tick_log_cpu_us_mean": statistics.fmean(after) * us,
        "tick_total_cpu_us_mean": statistics.fmean(total) * us,
        "tick_wall_us_p50": _pct(lat, 50) * us,
        "tick_wall_us_p99": _pct(lat, 99) * us,
        "tick_wall_us_max": max(lat) * us,
        "process_cpu_pct": 100 * cpu_total / wall,
        "rtt_us_p50": _pct(rtt, 50) * us,
        "rtt_us_p99": _pct(rtt, 99) * us,
    }


async def floor_case3(seconds: float, warmup_s: float, poll_s: float) -> dict:
    """The floor under case 3's process CPU: an asyncio process that receives the same datagrams
    on three UDP endpoints and does nothing with them (no station at all)."""

    class Count(asyncio.DatagramProtocol):
        n = 0

        def datagram_received(self, data, addr) -> None:
            Count.n += 1

    loop = asyncio.get_running_loop()
    transports = [
        (await loop.create_datagram_endpoint(Count, local_addr=("127.0.0.1", 0)))[0] for _ in range(3)
    ]
    ports = [t.get_extra_info("sockname")[1] for t in transports]
    proc = start_peer(ports, seconds, warmup_s, poll_s)
    await asyncio.sleep(warmup_s)
    cpu0, wall0, n0 = time.process_time(), time.perf_counter(), Count.n
    await loop.run_in_executor(None, proc.communicate)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    for t in transports:
        t.close()
    return {"datagrams_per_s": (Count.n - n0) / wall, "process_cpu_pct": 100 * cpu / wall}


async def minimal_case3(seconds: float, warmup_s: float, poll_s: float) -> dict:
    """The floor under case 3's tick: the least a Python station can do per tick and per datagram,
    and nothing else (no station code, no tlog, no checks, no formation math). One reader per socket
    (``add_reader``, one ``recvfrom`` per wake-up and socket); each datagram's GLOBAL_POSITION_INT
    found by its header and unpacked with ``struct`` (no CRC check); when the datagram completing a
    tick round arrives, a proportional velocity towards a fixed point from a flat-earth ENU (six
    multiplications a vehicle), three SET_POSITION_TARGET_LOCAL_NED framed (``wire.frame``'s CRC
    in C) and sent. Tick CPU and wall are measured as case 3's: from the tick's start (CPU) or the
    round's last receipt (wall) to the third ``sendto``'s return."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from gcs_formation.mavlink import wire

    loop = asyncio.get_running_loop()
    socks = []
    for _ in range(3):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    gpi = struct.Struct("<Iiiii")  # time_boot_ms, lat, lon, alt, relative_alt: the first fields
    mavs = [mavlink2.MAVLink(None, srcSystem=255, srcComponent=190) for _ in socks]
    sp_id = mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
    sp_extra = mavlink2.MAVLink_set_position_target_local_ned_message.crc_extra
    sp = struct.Struct("<I11fHBBB")
    k_lat, k_lon = (
        1e-7 * 6378137.0 * math.pi / 180,
        1e-7 * 6378137.0 * math.pi / 180 * math.cos(math.radians(LAT)),
    )
    lat0, lon0 = round(LAT * 1e7), round(LON * 1e7)
    last: list = [None, None, None]  # (time_boot_ms, lat, lon, alt) per vehicle
    addrs: list = [None, None, None]
    rx_at = [0.0, 0.0, 0.0]
    state = {"tick": -1, "on": False}
    cpu_s: list[float] = []
    wall_s: list[float] = []
    perf, thread_cpu = time.perf_counter, time.thread_time

    def tick() -> None:
        c0 = thread_cpu()
        for i, s in enumerate(socks):
            _, lat, lon, alt = last[i]
            e, n, u = (lon - lon0) * k_lon, (lat - lat0) * k_lat, alt * 1e-3 - ALT
            vx, vy, vz = 0.5 * (1.0 - n), 0.5 * (1.0 - e), -0.5 * (2.0 - u)  # NED velocity
            m = mavs[i]
            payload = sp.pack(0, 0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0, 0xDC7, i + 1, 1, 1)
            s.sendto(wire.frame(m, sp_id, sp_extra, payload), addrs[i])
            m.seq = (m.seq + 1) & 0xFF
        t1, c1 = perf(), thread_cpu()
        if state["on"]:
            cpu_s.append(c1 - c0)
            wall_s.append(t1 - max(rx_at))

    def reader(i: int) -> None:
        try:
            data, addr = socks[i].recvfrom(4096)
        except BlockingIOError:
            return
        rx_at[i] = perf()
        addrs[i] = addr
        at = 0
        while at + 12 <= len(data) and data[at] == 0xFD:  # walk the frames by their headers
            plen = data[at + 1]
            if data[at + 7] == 33 and data[at + 8] == 0 and data[at + 9] == 0:  # GLOBAL_POSITION_INT
                body = data[at + 10 : at + 10 + plen] + bytes(28 - plen)
                last[i] = gpi.unpack_from(body)[:4]
            at += 12 + plen
        t_ms = [None if x is None else x[0] for x in last]
        if None in t_ms or t_ms[0] != t_ms[1] or t_ms[0] != t_ms[2]:
            return
        k = math.floor(t_ms[0] * 1e-3 / TICK_S + 1e-9)
        if k != state["tick"]:
            state["tick"] = k
            tick()

    for i, s in enumerate(socks):
        loop.add_reader(s.fileno(), reader, i)
    proc = start_peer(ports, seconds, warmup_s, poll_s)
    await asyncio.sleep(warmup_s)
    state["on"] = True
    cpu0, wall0 = time.process_time(), time.perf_counter()
    out, _ = await loop.run_in_executor(None, proc.communicate)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    for s in socks:
        loop.remove_reader(s.fileno())
        s.close()
    peer_res = json.loads(out.strip().splitlines()[-1])
    us = 1e6
    return {
        "ticks": len(cpu_s),
        "setpoints_missing": peer_res["missing"],
        "tick_cpu_us_mean": statistics.fmean(cpu_s) * us,
        "tick_cpu_us_p99": _pct(cpu_s, 99) * us,
        "tick_wall_us_p50": _pct(wall_s, 50) * us,
        "tick_wall_us_p99": _pct(wall_s, 99) * us,
        "process_cpu_pct": 100 * cpu / wall,
    }


# ---- the station, case 30 ---------------------------------------------------------------------
async def station_case30(speedup: float, plan_path: Path) -> dict:
    import resource

    from gcs_formation.mavlink import transport as transport_module
    from gcs_formation.mission import load_flight_plan
    from gcs_formation.station import ticks as ticks_module
    from gcs_formation.station.demo import run_demo

    plan = load_flight_plan(plan_path)
    tmp = Path(tempfile.mkdtemp(prefix="bench-tick30-"))
    starts: list[float] = []  # each tick's start, monotonic s (x the vehicles' clock rate: theirs)
    fly_cpu: list[float] = []  # each fly_tick's thread CPU, s
    fly_crit: list[float] = []  # each fly_tick's thread CPU up to its last sendto's return, s
    orig = ticks_module.Ticks.fly_tick
    orig_write = transport_module.UdpTransport.write
    tx_cpu = [0.0]

    def write(self, buf, addr=None):
        ok = orig_write(self, buf, addr)
        tx_cpu[0] = time.thread_time()
        return ok

    proc_cpu: list[float] = []  # the station process's CPU clock at each tick's start, s

    def fly_tick(self, t, now):
        starts.append(now)
        proc_cpu.append(time.process_time())
        c0 = tx_cpu[0] = time.thread_time()
        try:
            return orig(self, t, now)
        finally:
            fly_cpu.append(time.thread_time() - c0)
            fly_crit.append(tx_cpu[0] - c0)

    ticks_module.Ticks.fly_tick = fly_tick
    transport_module.UdpTransport.write = write
    holder: dict = {}
    wall0 = time.perf_counter()
    aborted = None
    try:
        await run_demo(plan, speedup=speedup, flavour="ardupilot", out_dir=tmp, holder=holder)
    except Exception as e:  # a flight that aborted (e.g. separation lost on a starved machine)
        if "station" not in holder or not fly_cpu:
            raise
        aborted = f"aborted: {str(e)[:90]}"  # its ticks' figures still count, marked by the outcome
    finally:
        ticks_module.Ticks.fly_tick = orig
        transport_module.UdpTransport.write = orig_write
    wall = time.perf_counter() - wall0
    st = holder["station"]
    r = st.report
    if aborted:
        r.outcome = aborted
    period = 1.0 / st.context.config.rate_hz
    rate = r.speedup or 1.0
    gaps = [(b - a) * rate for a, b in itertools.pairwise(starts)]
    cpu = st.ticks.tick_cpu
    after = getattr(st.ticks, "tick_log_cpu", None)  # now: tick_cpu is the critical path, this the rest
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {
        "ticks": r.ticks,
        "late_ticks": r.late_ticks,
        "outcome": r.outcome,
        "tick_cpu_us_mean": statistics.fmean(fly_crit) * 1e6,
        "tick_cpu_us_p99": _pct(fly_crit, 99) * 1e6,
        "tick_log_cpu_us_mean": statistics.fmean(f - c for f, c in zip(fly_cpu, fly_crit, strict=True)) * 1e6,
        "fly_tick_cpu_us_mean": statistics.fmean(fly_cpu) * 1e6,
        "loop_tick_cpu_us_mean": statistics.fmean(cpu) * 1e6,
        "loop_tick_log_cpu_us_mean": statistics.fmean(after) * 1e6 if after else None,
        "max_gap_periods": max(gaps) / period,
        "gaps_over_2_periods": sum(g > 2 * period for g in gaps),
        "rate": r.speedup,
        "mission_wall_s": starts[-1] - starts[0],
        "wall_s": wall,
        "station_cpu_pct": 100 * (proc_cpu[-1] - proc_cpu[0]) / (starts[-1] - starts[0]),
        "emulator_cpu_pct": 100 * (children.ru_utime + children.ru_stime) / wall,
    }


# ---- running both trees side by side ----------------------------------------------------------
def baseline_tree(rev: str) -> Path:
    """A detached worktree of ``rev`` at /tmp/gcs-bench-base-<commit> (made once, then reused)."""
    sha = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    path = Path(tempfile.gettempdir()) / f"gcs-bench-base-{sha[:12]}"
    if not (path / "src" / "gcs_formation").is_dir():
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), sha],
            check=True, capture_output=True,
        )  # fmt: skip
    return path


def measure(src: Path, case: str, a: argparse.Namespace, profile: str | None = None) -> dict:
    """One measuring child process on the code in ``src``; its figures. The emulator (``-m sitl``,
    case 30) is ``a.sitl_tree``'s, the same for both sides."""
    sitl = Path(a.sitl_tree)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(src), str(sitl)]))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--side", case]
    cmd += ["--seconds", str(a.seconds), "--warmup", str(a.warmup), "--speedup", str(a.speedup)]
    cmd += ["--peer-poll", str(a.peer_poll)]
    if profile:
        cmd += ["--profile", profile]
    p = subprocess.run(cmd, env=env, cwd=sitl, capture_output=True, text=True)  # cwd: `-m sitl` finds it
    lines = p.stdout.strip().splitlines()
    if p.returncode != 0 or not lines:
        raise SystemExit(
            f"bench_tick: the {case}-vehicle run on {src} failed:\n{p.stdout}\n{p.stderr[-3000:]}"
        )
    return json.loads(lines[-1])


PROFILE_ROWS = (  # (label, file suffix, function): cumulative time per call in a cProfile of a child
    ("datagram: Link._on_bytes (with its ticks)", "link.py", "_on_bytes"),
    ("  Codec.decode", "codec.py", "decode"),
    ("  Vehicle._on_message", "vehicle.py", "_on_message"),
    ("  TlogWriter.write", "tlog.py", "write"),
    ("tick: Ticks.fly_tick", "ticks.py", "fly_tick"),
    ("  Ticks._lean_tick (one formation)", "ticks.py", "_lean_tick"),
    ("  PlanTick.command", "plan_tick.py", "command"),
    ("  PlanTick.command_floats", "plan_tick.py", "command_floats"),
    ("    FormationTick.reference (+ _floats)", "tick.py", "reference"),
    ("    NullSpaceController.step", "controller.py", "step"),
    ("    AvoidanceController.step", "avoidance.py", "step"),
    ("  Vehicle.send_velocity_enu", "vehicle.py", "send_velocity_enu"),
    ("    socket sendto", "~", "<method 'sendto' of '_socket.socket' objects>"),
    ("  Ticks._predicted (+ _rows)", "ticks.py", "_predicted"),
    ("  after the last setpoint: Ticks._after_send", "ticks.py", "_after_send"),
    ("    PlanTick.make_command", "plan_tick.py", "make_command"),
    ("    PlanTick.observe", "plan_tick.py", "observe"),
    ("      formation.direct", "geometry.py", "direct"),
    ("    Ticks._log_tick", "ticks.py", "_log_tick"),
    ("      logs._format_row", "logs.py", "_format_row"),
    ("  PlanTick.separation", "plan_tick.py", "separation"),
)
ALSO = {  # a row's function -> the names that count with it (one tree has one, the other another)
    "reference": ("_reference", "_reference_floats"),
    "_predicted": ("_predicted_rows",),
}


def profile_summary(path: str) -> list[str]:
    """The rows of PROFILE_ROWS found in the cProfile ``path``: calls, cumulative s, us per call."""
    import pstats

    stats = pstats.Stats(path).stats  # (file, line, function) -> (cc, nc, tt, ct, callers)
    out = [f"  {'where':46s} {'calls':>7s} {'cum s':>8s} {'us/call':>9s}"]
    for label, suffix, fn in PROFILE_ROWS:
        hits = [v for (f, _, n), v in stats.items() if n == fn and f.endswith(suffix)]
        for other in ALSO.get(fn, ()):
            hits += [v for (f, _, n), v in stats.items() if n == other and f.endswith(suffix)]
        if hits:
            calls, cum = sum(h[1] for h in hits), sum(h[3] for h in hits)
            out.append(f"  {label:46s} {calls:7d} {cum:8.3f} {cum / max(1, calls) * 1e6:9.1f}")
    return out


def _fmt(x) -> str:
    if isinstance(x, str):
        return x
    if isinstance(x, float):
        return f"{x:.3g}" if abs(x) < 10 else f"{x:.0f}"
    return str(x)


def report(case: str, runs: dict[str, list[dict]]) -> None:
    """A table: each figure's mean over the runs of each side (and the runs), and now / base."""
    sides = [s for s in ("base", "now") if runs.get(s)]
    keys = [k for k in runs[sides[-1]][0] if not isinstance(runs[sides[-1]][0][k], str)]
    print(f"\ncase {case}: " + ", ".join(f"{s} x{len(runs[s])}" for s in sides))
    head = f"  {'figure':22s}" + "".join(f"{s:>26s}" for s in sides)
    print(head + ("    now/base" if len(sides) == 2 else ""))
    for k in keys:
        cells, means = [], {}
        for s in sides:
            vals = [r[k] for r in runs[s] if r.get(k) is not None]
            means[s] = statistics.fmean(vals) if vals else math.nan
            each = "/".join(_fmt(v) for v in vals)
            cells.append(f"{_fmt(means[s])} ({each})"[:25].rjust(26))
        line = f"  {k:22s}" + "".join(cells)
        if len(sides) == 2 and means["base"]:
            ratio = means["now"] / means["base"]
            line += f"    {ratio:8.3f}"
            if case == "3" and k in TARGETS:
                bound, what = TARGETS[k]
                line += f"  {what}: {'met' if ratio <= bound else 'NOT met'}"
        print(line)
    last = runs[sides[-1]]
    for s in sides:
        outcomes = {r.get("outcome") for r in runs[s]} - {None}
        if outcomes:
            print(f"  {s} outcome: {', '.join(sorted(outcomes))}")
    if case == "30":
        cpu = statistics.fmean(r["loop_tick_cpu_us_mean"] for r in last)
        logs = [r.get("loop_tick_log_cpu_us_mean") for r in last]
        after = statistics.fmean(logs) if None not in logs else math.nan
        worst = max(r["max_gap_periods"] for r in last)
        print(
            f"  targets (now): tick CPU mean (the loop's, to the last setpoint) {cpu:.0f} us <= 2000 us: "
            f"{'met' if cpu <= 2000 else 'NOT met'} "
            f"(then {after:.0f} us after it: {cpu + after:.0f} us in all); "
            f"largest gap {worst:.2f} periods <= 2 (no tick more than one period late): "
            f"{'met' if worst <= 2.0 else 'NOT met'}"
        )


def minimal_floor(runs: dict[str, list[dict]], mini: dict) -> None:
    """The least a Python station can do (``minimal_case3``) beside each case-3 target's budget."""
    print(
        "  minimal: the least a Python station can do per datagram and per tick (minimal_case3: no "
        "station code, no tlog, no checks, no formation math)"
    )
    for k, (bound, what) in TARGETS.items():
        base = statistics.fmean(r[k] for r in runs["base"])
        budget, floor = bound * base, mini[k]
        print(
            f"    {k:18s} target {what}: {budget:8.2f}; the minimal process: {floor:8.2f} "
            f"({100 * floor / budget:.0f} % of it); left for the station's own work: {budget - floor:8.2f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=("3", "30", "all"), default="all")
    ap.add_argument("--baseline", default=BASELINE_REV, help=f"revision to compare with ({BASELINE_REV})")
    ap.add_argument("--no-baseline", action="store_true", help="measure this tree only")
    ap.add_argument("--repeat", type=int, default=2, help="runs per side and case (default 2)")
    ap.add_argument("--seconds", type=float, default=30.0, help="case 3: measured wall seconds (default 30)")
    ap.add_argument("--warmup", type=float, default=3.0, help="case 3: wall seconds before measuring")
    ap.add_argument(
        "--speedup", type=float, default=1.0, help="case 30: the emulator's speed-up (1: real time)"
    )
    ap.add_argument("--profile", default=None, help="cProfile one measuring child to FILE (pstats)")
    ap.add_argument(
        "--sitl-tree", default=None,
        help="case 30: the tree whose sitl/ is the emulator (the baseline's; this tree's with --no-baseline)",
    )  # fmt: skip
    ap.add_argument(
        "--peer-poll", type=float, default=0.001,
        help="case 3: the vehicles read their sockets every this many s (default 0.001, as ArduCopter "
        "SITL); 0: they sleep in select() on them, and every setpoint wakes them",
    )  # fmt: skip
    ap.add_argument("--side", choices=("3", "30", "floor", "minimal"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--peer", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.peer:
        peer([int(p) for p in a.peer.split(",")], a.seconds, a.warmup, a.peer_poll)
        return
    if a.side:
        if a.side == "3":
            coro = station_case3(a.seconds, a.warmup, a.peer_poll)
        elif a.side == "floor":
            coro = floor_case3(a.seconds, a.warmup, a.peer_poll)
        elif a.side == "minimal":
            coro = minimal_case3(a.seconds, a.warmup, a.peer_poll)
        else:
            coro = station_case30(a.speedup, FLEET_PLAN)
        if a.profile:
            import cProfile

            prof = cProfile.Profile()
            res = prof.runcall(asyncio.run, coro)
            prof.dump_stats(a.profile)
        else:
            res = asyncio.run(coro)
        print(json.dumps(res), flush=True)
        return
    trees = {"now": ROOT / "src"}
    if not a.no_baseline:
        trees["base"] = baseline_tree(a.baseline) / "src"
        print(f"baseline {a.baseline}: {trees['base'].parent}")
    if a.sitl_tree is None:  # the baseline's emulator: one that does not change under the run
        a.sitl_tree = str(trees["base"].parent if "base" in trees else ROOT)
    print(f"emulator (case 30): {a.sitl_tree}/sitl")
    if a.profile:  # one side: this tree with --no-baseline, else the baseline's
        side = "now" if a.no_baseline else "base"
        print(json.dumps(measure(trees[side], "3" if a.case == "all" else a.case, a, a.profile)))
        print(f"cProfile of {side} ({trees[side]}), {a.profile}:")
        print("\n".join(profile_summary(a.profile)))
        return
    cases = ("3", "30") if a.case == "all" else (a.case,)
    for case in cases:
        runs: dict[str, list[dict]] = {s: [] for s in trees}
        order = [s for s in ("base", "now") if s in trees]
        for k in range(a.repeat):
            for s in order if k % 2 == 0 else order[::-1]:
                runs[s].append(measure(trees[s], case, a))
                figures = json.dumps({x: _fmt(y) for x, y in runs[s][-1].items()})
                print(f"  case {case} run {k + 1} {s}: {figures}", flush=True)
        report(case, runs)
        if case == "3":
            fl = measure(trees["now"], "floor", a)
            print(
                f"  floor: a bare asyncio process receiving the same {fl['datagrams_per_s']:.0f} datagrams/s "
                f"(no station): {fl['process_cpu_pct']:.2f} % of one core"
            )
            if "base" in runs:
                minimal_floor(runs, measure(trees["now"], "minimal", a))


if __name__ == "__main__":
    main()
