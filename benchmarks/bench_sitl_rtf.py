"""Real-time factor of the SITL emulator: simulated seconds per wall second, run flat out.

For 1, 3 and 30 vehicles, hovering at 2 m (GUIDED, after a MAVLink take-off), with the default
telemetry (HEARTBEAT 1 Hz, LOCAL_POSITION_NED and GLOBAL_POSITION_INT 25 Hz, ATTITUDE 10 Hz,
... see sitl.telemetry.DEFAULT_RATES_HZ) encoded and sent over UDP to a sink process that
reads and counts it. Then a cProfile of the 3-vehicle case, grouped by what the time goes to.

    .venv/bin/python benchmarks/bench_sitl_rtf.py [--sim-s 60]

Prints figures only; no pass/fail.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import math
import pstats
import subprocess
import sys
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.launcher import Plan, build_parser, make_vehicles
from sitl.simclock import SimClock

SINK = r"""
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
s.settimeout(1.0)
n = b = 0
while True:
    try:
        d = s.recv(65536)
    except socket.timeout:
        if sys.stdin.closed:
            break
        continue
    if d == b"STOP":
        break
    n += 1
    b += len(d)
print(n, b, flush=True)
"""


class _NullLink:
    def set_message_interval(self, msg_id, interval_s):
        return True

    def message_interval(self, msg_id):
        return None

    def request_data_stream(self, stream_id, rate_hz, start):
        pass


def _command(ap, cmd: int, *params: float):
    """Send a COMMAND_LONG through the vehicle's real handler (packed and parsed like on the wire)."""
    gcs = mavlink.MAVLink(None, 255, 190)
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    raw = mavlink.MAVLink_command_long_message(ap.sysid, 1, cmd, 0, *p).pack(gcs)
    parser = mavlink.MAVLink(None, ap.sysid, 1)
    (msg,) = parser.parse_buffer(raw)
    (ack, *_) = ap.handle(msg, _NullLink())
    assert ack.result == 0, (cmd, ack.result)


async def _run(n: int, sink_port: int, sim_s: float, profile: cProfile.Profile | None):
    argv = ["--count", str(n), "--base-port", "0", "--gcs", f"127.0.0.1:{sink_port}", "--ready-delay", "0"]
    eps = make_vehicles(Plan(build_parser().parse_args(argv)))
    for ep in eps:
        await ep.start()
    for ep in eps:
        ap = ep.autopilot
        _command(ap, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
        _command(ap, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        _command(ap, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 2.0)
    clock = SimClock(eps, math.inf)
    await clock.run(until_s=8.0)  # take off and settle, not timed
    c0 = [ep.autopilot.counters.tx_messages for ep in eps]
    d0 = [ep.autopilot.counters.tx_datagrams for ep in eps]
    t0 = time.perf_counter()
    if profile is not None:
        profile.enable()
    await clock.run(until_s=8.0 + sim_s)
    if profile is not None:
        profile.disable()
    wall = time.perf_counter() - t0
    msgs = sum(ep.autopilot.counters.tx_messages for ep in eps) - sum(c0)
    dgrams = sum(ep.autopilot.counters.tx_datagrams for ep in eps) - sum(d0)
    alts = [ep.autopilot.model.position_enu[2] for ep in eps]
    for ep in eps:
        ep.close()
    return wall, msgs, dgrams, alts


_GROUPS = (
    ("physics (sitl/quadrotor.py)", ("quadrotor.py",)),
    ("tracking controller (sitl/tracking.py)", ("tracking.py",)),
    (
        "autopilot logic + shaper",
        ("autopilot.py", "shaper.py", "vehicle_model.py", "flavours.py", "params.py"),
    ),
    ("telemetry build (sitl/telemetry.py, frames.py)", ("telemetry.py", "frames.py")),
    ("MAVLink encode (pymavlink)", ("ardupilotmega.py", "mavcrc", "fastcrc")),
    ("schedule + links (sitl/endpoint.py)", ("endpoint.py",)),
    ("UDP send (asyncio/socket)", ("selector_events.py", "sendto", "transports.py")),
    ("clock loop (sitl/simclock.py)", ("simclock.py",)),
)


def _group_of(file: str, func: str) -> str:
    key = f"{file}:{func}"
    for g, pats in _GROUPS:
        if any(p in key for p in pats):
            return g
    return "other"


def _grouped(profile: cProfile.Profile) -> list[tuple[str, float]]:
    """Own time per group; a built-in (min, max, math.*, ...) counts for the code that called it."""
    st = pstats.Stats(profile)
    totals = dict.fromkeys([g for g, _ in _GROUPS] + ["other"], 0.0)
    for (file, _line, func), (_cc, _nc, tt, _ct, callers) in st.stats.items():
        if file == "~" and callers and not any(p in func for p in ("sendto", "pack")):
            for (cfile, _cl, cfunc), (_pcc, _pnc, ptt, _pct) in callers.items():
                totals[_group_of(cfile, cfunc)] += ptt
        else:
            totals[_group_of(file, func)] += tt
    return sorted(totals.items(), key=lambda kv: -kv[1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=60.0, help="simulated seconds timed per case (default 60)")
    args = ap.parse_args(argv)
    sink = subprocess.Popen(
        [sys.executable, "-c", SINK], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    sink_port = int(sink.stdout.readline())
    print(
        f"sitl real-time factor, flat out, default telemetry to a UDP sink (pid {sink.pid}, port {sink_port})"
    )
    print(
        f"{'vehicles':>8} {'sim s':>7} {'wall s':>7} {'RTF':>8} {'msgs/s':>9} {'dgrams/s':>9}  hover alt (m)"
    )
    try:
        for n in (1, 3, 30):
            sim_s = args.sim_s if n < 30 else args.sim_s / 6
            wall, msgs, dgrams, alts = asyncio.run(_run(n, sink_port, sim_s, None))
            print(
                f"{n:>8} {sim_s:>7.1f} {wall:>7.2f} {sim_s / wall:>7.0f}x {msgs / wall:>9.0f} "
                f"{dgrams / wall:>9.0f}  {min(alts):.3f}..{max(alts):.3f}"
            )
        prof = cProfile.Profile()
        sim_s = args.sim_s / 3
        wall, *_ = asyncio.run(_run(3, sink_port, sim_s, prof))
        print(f"\nprofile, 3 vehicles, {sim_s:.0f} s simulated (RTF under the profiler {sim_s / wall:.0f}x):")
        groups = _grouped(prof)
        total = sum(t for _, t in groups)
        for g, t in groups:
            print(f"  {100 * t / total:5.1f} %  {g}")
        print("\ntop functions by own time:")
        pstats.Stats(prof).sort_stats("tottime").print_stats(12)
    finally:
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"STOP", ("127.0.0.1", sink_port))
        out, _ = sink.communicate(timeout=10)
        n, b = out.split()
        print(f"sink received {int(n)} datagrams, {int(b) / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
