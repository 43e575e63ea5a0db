"""Link + vehicle cost of one control tick for 3 vehicles: telemetry in -> 3 setpoints out.

Two figures, printed:
  in-process  the CPU path in this process: 3 GLOBAL_POSITION_INT datagrams decoded into the
              vehicles' ENU snapshots, ``positions_enu`` read, 3 velocity+acceleration setpoints
              packed and sent with ``sendto`` (no control law: that is the formation's cost).
  round trip  a separate process plays 3 vehicles on real UDP: it sends the 3 telemetry
              datagrams, the station answers each tick with 3 setpoints, and the vehicle
              process measures from its first send to the third setpoint received.

    .venv/bin/python benchmarks/bench_link.py [--ticks N]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import socket
import statistics
import time

from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mavlink import Link, mavlink2
from gcs_formation.vehicles.vehicle import Vehicle, positions_enu

LAT, LON, ALT = -35.363262, 149.165237, 584.0


def _packer(sysid: int) -> mavlink2.MAVLink:
    return mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)


def _pack(mav: mavlink2.MAVLink, msg) -> bytes:
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return buf


def _heartbeat(mav):
    return _pack(mav, mav.heartbeat_encode(2, 3, 129, 4, 4))


def _position(mav, t_ms: int, k: int):
    return _pack(
        mav,
        mav.global_position_int_encode(t_ms, int(LAT * 1e7) + k, int(LON * 1e7), 586000, 2000, 1, 2, 3, 0),
    )


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]


async def _station(n_vehicles: int = 3) -> tuple[list[Link], list[Vehicle]]:
    links = [await Link("udpin:127.0.0.1:0", heartbeat_hz=0).open() for _ in range(n_vehicles)]
    plane = LocalTangentPlane(LAT, LON, ALT)
    vehicles = [Vehicle(link, i + 1, frame=plane) for i, link in enumerate(links)]
    return links, vehicles


async def in_process(ticks: int) -> list[float]:
    links, vehicles = await _station()
    # Give each link a peer (a plain socket) so sendto really goes out.
    sinks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in links]
    for s in sinks:
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
    macs = [_packer(i + 1) for i in range(3)]
    for link, s, mav in zip(links, sinks, macs, strict=True):
        s.sendto(_heartbeat(mav), link.local_address)
    await asyncio.gather(*(v.wait_heartbeat(5) for v in vehicles))
    costs = []
    for k in range(ticks):
        datagrams = [_position(mav, k * 50, k) for mav in macs]
        t0 = time.perf_counter_ns()
        for link, d in zip(links, datagrams, strict=True):
            link._on_bytes(d, False)  # what the datagram protocol calls on arrival
        positions_enu(vehicles)
        for v in vehicles:
            v.send_velocity_accel_ned((0.5, -0.2, 0.0), (0.1, 0.0, 0.0))
        costs.append((time.perf_counter_ns() - t0) / 1e3)
        if k % 256 == 0:
            for s in sinks:  # drain so the sink buffers never fill
                try:
                    while s.recv(2048):
                        pass
                except BlockingIOError:
                    pass
    for link in links:
        await link.close()
    return costs


def _vehicles_process(ports: list[int], ticks: int, out: mp.Queue) -> None:
    socks = []
    for _ in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(2.0)
        socks.append(s)
    macs = [_packer(i + 1) for i in range(len(ports))]
    for s, mav, port in zip(socks, macs, ports, strict=True):
        s.sendto(_heartbeat(mav), ("127.0.0.1", port))
    time.sleep(0.3)  # let the station learn the peers before the first tick (benchmark only)
    lat = []
    for k in range(ticks):
        datagrams = [_position(mav, k * 50, k) for mav in macs]
        t0 = time.perf_counter_ns()
        for s, d, port in zip(socks, datagrams, ports, strict=True):
            s.sendto(d, ("127.0.0.1", port))
        try:
            for s in socks:
                s.recv(2048)
        except TimeoutError:
            continue
        lat.append((time.perf_counter_ns() - t0) / 1e3)
        time.sleep(0.002)
    out.put(lat)


async def round_trip(ticks: int) -> list[float]:
    links, vehicles = await _station()
    pending = {v.system_id: False for v in vehicles}

    def on_position(v: Vehicle):
        def handler(m):
            if m.get_type() != "GLOBAL_POSITION_INT":
                return
            pending[v.system_id] = True
            if all(pending.values()):  # all three fresh: one tick
                positions_enu(vehicles)
                for w in vehicles:
                    w.send_velocity_accel_ned((0.5, -0.2, 0.0), (0.1, 0.0, 0.0))
                for key in pending:
                    pending[key] = False

        return handler

    for v in vehicles:
        v.link.add_handler(on_position(v), v.system_id)
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_vehicles_process, args=([lk.local_address[1] for lk in links], ticks, out))
    proc.start()
    while out.empty():
        await asyncio.sleep(0.05)
    lat = out.get()
    proc.join()
    for link in links:
        await link.close()
    return lat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000)
    args = ap.parse_args()
    cpu0 = time.process_time()
    costs = asyncio.run(in_process(args.ticks))
    cpu = (time.process_time() - cpu0) / args.ticks * 1e6
    print(
        f"in-process tick (3 telemetry in -> 3 setpoints out): p50 {statistics.median(costs):.1f} us, "
        f"p99 {_pct(costs, 99):.1f} us, max {max(costs):.1f} us, "
        f"CPU {cpu:.1f} us/tick over {args.ticks} ticks"
    )
    lat = asyncio.run(round_trip(min(args.ticks, 2000)))
    print(
        f"UDP round trip, separate vehicle process (first telemetry sent -> 3rd setpoint back): "
        f"p50 {statistics.median(lat):.0f} us, p99 {_pct(lat, 99):.0f} us over {len(lat)} ticks"
    )


if __name__ == "__main__":
    main()
