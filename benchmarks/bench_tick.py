"""Station tick latency: telemetry datagram in -> 3 setpoints out, on real UDP sockets. Prints figures.

A separate process plays three armed ArduCopter-like vehicles (GUIDED) on three UDP sockets: each
round it sends one GLOBAL_POSITION_INT per vehicle (the formation of the paper's start, moving a
little) and waits for the three SET_POSITION_TARGET_LOCAL_NED back. The station side is the real
``Station`` (links, vehicle proxies, tlog and formation CSV on): when the datagram that completes a
round arrives, ``Station.fly_tick`` runs (mode and geofence checks, positions predicted to now and
to the look-ahead, the mission reference, eq. 21, 3 setpoints packed and sent, one CSV row).

Figures, printed:
  latency   from the receipt of the datagram that completed the round (timestamp in the
            transport's ``datagram_received``) to the return of the third ``sendto``: p50, p99, max
  CPU       process CPU time of ``fly_tick`` per tick, and of the whole station process per round
            (decoding 3 datagrams, heartbeats, tlog, the tick)
  round trip the vehicle process's view: its third telemetry datagram sent -> third setpoint received

    .venv/bin/python benchmarks/bench_tick.py [--rounds N] [--rate HZ]
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAT, LON, ALT = -35.363261, 149.165230, 584.0
START_ENU = ((0.0, 0.0, 2.0), (3.0, 0.0, 2.0), (0.0, 3.0, 2.0))


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(p / 100 * (len(xs) - 1)))]


# ---- the vehicles' process --------------------------------------------------------------------
def peer(ports: list[int], rounds: int, rate_hz: float) -> None:
    """Three scripted vehicles (system ids 1-3) sending to the station's ``ports``."""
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

    def send(i: int, msg) -> None:
        buf = msg.pack(mavs[i])
        mavs[i].seq = (mavs[i].seq + 1) & 0xFF
        socks[i].sendto(buf, ("127.0.0.1", ports[i]))

    def heartbeats(armed: bool) -> None:
        # Quadrotor, ArduPilot, GUIDED, ACTIVE; disarmed at first (the station refuses armed vehicles).
        for i, m in enumerate(mavs):
            send(i, m.heartbeat_encode(2, 3, 129 if armed else 1, 4, 4))

    def position(i: int, t_ms: int, k: int) -> None:
        e, n, u = START_ENU[i]
        e += 0.001 * (k % 100)  # moving a little, so every round is a new position
        lat, lon, alt = plane.to_geodetic((e, n, u))
        send(
            i,
            mavs[i].global_position_int_encode(
                t_ms, round(float(lat) * 1e7), round(float(lon) * 1e7), int(float(alt) * 1000),
                int(u * 1000), 10, 0, 0, 0,
            ),
        )  # fmt: skip

    period = 1.0 / rate_hz
    sim_ms_per_round = 20  # the vehicles' clock advances 20 ms per round (50 Hz telemetry)
    rtts: list[float] = []
    missing = 0
    last_hb = -1.0
    t_next = time.perf_counter()
    warmup = int(2.0 * rate_hz)  # the station measures the clock rate first
    for k in range(warmup + rounds):
        now = time.perf_counter()
        if now - last_hb > 0.25:
            heartbeats(armed=k > warmup // 2)
            last_hb = now
        for i in range(3):
            position(i, k * sim_ms_per_round, k)
        t_sent = time.perf_counter()
        got = [False, False, False]
        deadline = t_sent + 0.05
        while not all(got):
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            ready, _, _ = select.select(socks, [], [], left)
            for s in ready:
                i = socks.index(s)
                while True:
                    try:
                        data = s.recv(2048)
                    except BlockingIOError:
                        break
                    for m in parsers[i].parse_buffer(data) or []:
                        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                            got[i] = True
        if all(got):
            if k >= warmup:
                rtts.append(time.perf_counter() - t_sent)
        elif k >= warmup:
            missing += 1
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))
    print(json.dumps({"rtt_s": rtts, "missing": missing}), flush=True)


# ---- the station process ----------------------------------------------------------------------
async def station_side(rounds: int, rate_hz: float) -> None:
    from gcs_formation.frames import LocalTangentPlane
    from gcs_formation.logs import FORMATION_CSV_NAME, FormationCsvWriter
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
    while len(st.links) < 3:
        await asyncio.sleep(0.01)
    ports = [link.local_address[1] for link in st.links]
    proc = subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--peer",
            ",".join(map(str, ports)),
            "--rounds",
            str(rounds),
            "--rate",
            str(rate_hz),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        await asyncio.wait_for(connecting, 10)
        plane = LocalTangentPlane(LAT, LON, ALT)
        for v in st.vehicles:
            v.set_frame(plane)

        # Timestamps at datagram receipt and after each sendto, per link.
        last_rx = [0.0, 0.0, 0.0]
        tx_done = [0.0, 0.0, 0.0]
        perf = time.perf_counter
        for i, link in enumerate(st.links):
            tr = link._transport
            orig_rx, orig_write = tr._received, tr.write

            def rx(data, addr, _i=i, _orig=orig_rx):
                last_rx[_i] = perf()
                _orig(data, addr)

            def write(buf, addr=None, _i=i, _orig=orig_write):
                ok = _orig(buf, addr)
                tx_done[_i] = perf()
                return ok

            tr._received, tr.write = rx, write

        latencies: list[float] = []
        tick_cpu: list[float] = []
        state = {"ticked": -1.0, "started": False, "cpu0": 0.0, "rounds": 0}

        def maybe_tick(_m) -> None:
            if _m._type != "GLOBAL_POSITION_INT" or not state["started"]:
                return
            snaps = [v.snapshot() for v in st.vehicles]
            if any(s is None for s in snaps):
                return
            t_v = snaps[0].time_boot_s
            if any(s.time_boot_s != t_v for s in snaps) or t_v == state["ticked"]:
                return  # not every vehicle has reported this round yet
            state["ticked"] = t_v
            t_in = max(last_rx)
            c0 = time.process_time()
            now = time.monotonic()
            t = st.clock.mission_time(now) % mission.end_s
            st.fly_tick(t, now)
            tick_cpu.append(time.process_time() - c0)
            latencies.append(tx_done[2] - t_in)
            state["rounds"] += 1

        for v in st.vehicles:
            st._unsubscribe.append(v.link.add_handler(maybe_tick, v.system_id))
        while any(vc.speedup is None for vc in st.clock.vehicles) or not all(v.armed for v in st.vehicles):
            await asyncio.sleep(0.05)
        st.csv = FormationCsvWriter(tmp / FORMATION_CSV_NAME)
        st.clock.start(time.monotonic())
        state["started"] = True
        cpu0, wall0 = time.process_time(), time.perf_counter()
        out, _ = await asyncio.get_running_loop().run_in_executor(None, proc.communicate)
        cpu_total, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait()
        await st._close()
    peer_res = json.loads(out.strip().splitlines()[-1])
    rtt = peer_res["rtt_s"]
    us = 1e6
    lat_sorted = latencies[len(latencies) // 10 :]  # drop the first 10 % (warm-up of caches, the CSV file)
    print(
        f"rounds: {len(latencies)} ticks at {rate_hz:g} Hz ({wall:.1f} s), "
        f"setpoints missing: {peer_res['missing']}"
    )
    print(
        f"tick latency (datagram in -> 3rd sendto out): p50 {_pct(lat_sorted, 50) * us:.0f} us, "
        f"p99 {_pct(lat_sorted, 99) * us:.0f} us, max {max(lat_sorted) * us:.0f} us"
    )
    print(
        f"CPU per tick (fly_tick): mean {statistics.fmean(tick_cpu) * us:.0f} us, "
        f"p99 {_pct(tick_cpu, 99) * us:.0f} us; "
        f"whole station process per round: {cpu_total / max(1, state['rounds']) * us:.0f} us "
        f"({100 * cpu_total / wall:.1f} % of one core)"
    )
    if rtt:
        print(
            f"round trip seen by the vehicles (3rd telemetry sent -> 3rd setpoint received): "
            f"p50 {_pct(rtt, 50) * us:.0f} us, p99 {_pct(rtt, 99) * us:.0f} us"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2000, help="measured ticks (default 2000)")
    ap.add_argument("--rate", type=float, default=100.0, help="rounds per wall second (default 100)")
    ap.add_argument("--peer", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.peer:
        peer([int(p) for p in a.peer.split(",")], a.rounds, a.rate)
        return
    asyncio.run(station_side(a.rounds, a.rate))


if __name__ == "__main__":
    main()
