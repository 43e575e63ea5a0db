"""Real-time factor of the SITL emulator, today's code and a base commit's side by side.

Vehicles hover at 2 m (GUIDED, after a MAVLink take-off) with the default telemetry
(sitl.telemetry.DEFAULT_RATES_HZ: HEARTBEAT 1 Hz, LOCAL_POSITION_NED and GLOBAL_POSITION_INT
25 Hz, ATTITUDE 12.5 Hz, ...) encoded and sent over UDP to a sink process that reads and counts
it, run flat out (unpaced). Each case runs in a subprocess that imports ``sitl`` from the tree
measured: this checkout, or the base commit checked out with ``git worktree add`` (default
BASE_COMMIT, the emulator before it was vectorised; ``--base DIR`` to use a tree as it is). The
two alternate, ``--repeat`` times each, and the best of each is printed (the machine's speed
varies from minute to minute; best-of is the least disturbed run). Then:

* a cProfile of both at 3 and at 100 vehicles, own time grouped by what it goes to;
* with ``--opcodes``, the bytecodes each tree executes per vehicle-step at 3 vehicles, by file
  (sys.settrace opcode events): a measure of the Python work that the machine's load does not move;
* the same scripted flight (4 vehicles per flavour: take-off, position and velocity targets,
  the velocity timeout, RTL, land) on both trees, every vehicle's byte stream hashed: the
  MAVLink each sends must be the same frames (this tree both one vehicle at a time and
  vectorised; its datagrams are fewer: a run of periods shares them, sitl.simclock.step_all).

    .venv/bin/python benchmarks/bench_sitl_rtf.py [--sim-s 30] [--repeat 3] [--counts 1,3,30,100] [--opcodes]

Prints figures only; no pass/fail. Targets (issue 12): 100 vehicles >= 10x, 3 vehicles >= 200x.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import hashlib
import inspect
import json
import math
import os
import pstats
import socket
import subprocess
import sys
import time
from pathlib import Path

BASE_COMMIT = "ac68511"  # the emulator before issue 12 (one vehicle at a time, pymavlink packing)
HERE = Path(__file__).resolve()
REPO = HERE.parent.parent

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

_GROUPS = (
    ("physics (sitl/quadrotor.py)", ("quadrotor.py",)),
    ("tracking controller (sitl/tracking.py)", ("tracking.py",)),
    ("physics + controller, vectorised (sitl/fleet.py)", ("fleet.py",)),
    ("shaper (sitl/shaper.py)", ("shaper.py",)),
    ("autopilot logic", ("autopilot.py", "vehicle_model.py", "flavours.py", "params.py", "failsafes.py")),
    ("telemetry build (sitl/telemetry*.py, frames.py)", ("telemetry.py", "telemetry_batch.py", "frames.py")),
    ("MAVLink encode (pymavlink, sitl/wire.py)", ("ardupilotmega.py", "mavcrc", "fastcrc", "wire.py")),
    ("schedule + links (sitl/endpoint.py)", ("endpoint.py",)),
    ("UDP send (asyncio/socket)", ("selector_events.py", "sendto", "transports.py")),
    ("clock loop + event loop (sitl/simclock.py, asyncio)", ("simclock.py", "base_events.py", "events.py")),
)


# --- the worker: one case in one tree ------------------------------------------------------------------
def _import_tree(root: str):
    sys.path.insert(0, root)
    import sitl

    if not str(Path(sitl.__file__).resolve()).startswith(str(Path(root).resolve())):
        raise SystemExit(f"sitl imported from {sitl.__file__}, not from {root}")


class _NullLink:
    def set_message_interval(self, msg_id, interval_s):
        return True

    def message_interval(self, msg_id):
        return None

    def request_data_stream(self, stream_id, rate_hz, start):
        pass


def _command(ap, cmd: int, *params: float):
    """A COMMAND_LONG through the vehicle's real handler (packed and parsed like on the wire)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    gcs = mavlink.MAVLink(None, 255, 190)
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    raw = mavlink.MAVLink_command_long_message(ap.sysid, 1, cmd, 0, *p).pack(gcs)
    (msg,) = mavlink.MAVLink(None, ap.sysid, 1).parse_buffer(raw)
    (ack, *_) = ap.handle(msg, _NullLink())
    assert ack.result == 0, (cmd, ack.result)


def _opcode_tracer(counts: dict, calls: dict):
    """A sys.settrace function counting bytecodes executed (and Python calls) per source file."""

    def tracer(frame, event, arg):
        name = Path(frame.f_code.co_filename).name
        if event == "call":
            frame.f_trace_opcodes = True
            calls[name] = calls.get(name, 0) + 1
        elif event == "opcode":
            counts[name] = counts.get(name, 0) + 1
        return tracer

    return tracer


async def _hover(
    n: int,
    sink_port: int,
    sim_s: float,
    profile: cProfile.Profile | None,
    vectorise: str = "auto",
    opcodes: dict | None = None,
) -> dict:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from sitl.launcher import Plan, build_parser, make_vehicles
    from sitl.simclock import SimClock

    argv = ["--count", str(n), "--base-port", "0", "--gcs", f"127.0.0.1:{sink_port}", "--ready-delay", "0"]
    eps = make_vehicles(Plan(build_parser().parse_args(argv)))
    for ep in eps:
        await ep.start()
    for ep in eps:
        ap = ep.autopilot
        _command(ap, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
        _command(ap, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        _command(ap, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 2.0)
    kw = {"vectorise": {"on": True, "off": False}[vectorise]} if vectorise != "auto" else {}
    clock = SimClock(eps, math.inf, **kw)
    await clock.run(until_s=8.0)  # take off and settle, not timed
    c0 = sum(ep.autopilot.counters.tx_messages for ep in eps)
    d0 = sum(ep.autopilot.counters.tx_datagrams for ep in eps)
    t0, p0 = time.perf_counter(), time.process_time()
    if profile is not None:
        profile.enable()
    if opcodes is not None:  # the bytecodes of the periods themselves (step_all), not the event loop's
        calls: dict = {}
        sys.settrace(_opcode_tracer(opcodes, calls))
        clock.step_all(round(sim_s / clock.dt_s))
        sys.settrace(None)
        opcodes["python calls"] = sum(calls.values())
    else:
        await clock.run(until_s=8.0 + sim_s)
    if profile is not None:
        profile.disable()
    wall, cpu = time.perf_counter() - t0, time.process_time() - p0
    out = {
        "wall": wall,
        "cpu": cpu,
        "msgs": sum(ep.autopilot.counters.tx_messages for ep in eps) - c0,
        "dgrams": sum(ep.autopilot.counters.tx_datagrams for ep in eps) - d0,
        "alts": [ep.autopilot.model.position_enu[2] for ep in eps],
        "vectorised": getattr(clock, "fleet", None) is not None,
    }
    for ep in eps:
        ep.close()
    return out


def _group_of(file: str, func: str) -> str:
    key = f"{file}:{func}"
    for g, pats in _GROUPS:
        if any(p in key for p in pats):
            return g
    return "other"


def _grouped(profile: cProfile.Profile) -> list[tuple[str, float]]:
    """Own time per group; a built-in (min, math.*, numpy ufuncs, ...) counts for its caller."""
    st = pstats.Stats(profile)
    totals = dict.fromkeys([g for g, _ in _GROUPS] + ["other"], 0.0)
    for (file, _line, func), (_cc, _nc, tt, _ct, callers) in st.stats.items():
        if file == "~" and callers and not any(p in func for p in ("sendto", "pack", "mcrf4xx")):
            for (cfile, _cl, cfunc), (_pcc, _pnc, ptt, _pct) in callers.items():
                totals[_group_of(cfile, cfunc)] += ptt
        else:
            totals[_group_of(file, func)] += tt
    return sorted(totals.items(), key=lambda kv: -kv[1])


def _flight_hash(vectorise: bool) -> dict:
    """The scripted flight's datagrams, hashed (SimClock's own choice if it has no ``vectorise``)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from sitl.autopilot import Autopilot
    from sitl.endpoint import VehicleEndpoint
    from sitl.flavours import make_flavour
    from sitl.frames import Geodetic, homes_along_east
    from sitl.simclock import SimClock

    class Wire:
        def __init__(self):
            self.sent = []

        def sendto(self, d, a):
            self.sent.append(bytes(d))

        def get_write_buffer_size(self):
            return 0

        def close(self):
            pass

    def target(ap, mask, x, y, z, vx=0.0, vy=0.0, vz=0.0):
        g = mavlink.MAVLink(None, 255, 190)
        raw = mavlink.MAVLink_set_position_target_local_ned_message(
            0, ap.sysid, 1, 1, mask, x, y, z, vx, vy, vz, 0, 0, 0, 0, 0
        ).pack(g)
        (m,) = mavlink.MAVLink(None, ap.sysid, 1).parse_buffer(raw)
        ap.handle(m, None)

    h = hashlib.sha256()
    total = 0
    kw = {"vectorise": vectorise} if "vectorise" in inspect.signature(SimClock).parameters else {}
    for flavour in ("ardupilot", "px4"):
        eps = []
        for i, home in enumerate(homes_along_east(Geodetic(-35.363261, 149.165230, 584.0), 4, 5.0)):
            ap = Autopilot(i + 1, make_flavour(flavour), home, ready_delay_s=1.0, boot_unix_s=1.7e9)
            ep = VehicleEndpoint(ap, None, ("127.0.0.1", 9))
            ep.out_link.transport = Wire()
            eps.append(ep)
        clock = SimClock(eps, math.inf, **kw)
        clock.step_all(150)
        for i, ep in enumerate(eps):
            ap = ep.autopilot
            if flavour == "px4":
                target(ap, 3576, 0.0, 0.0, -2.0)
                _command(ap, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
                _command(ap, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            else:
                _command(ap, mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
                _command(ap, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                _command(ap, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 2.0 + i)
        for k in range(40):
            for i, ep in enumerate(eps):
                if k < 20:
                    target(ep.autopilot, 3576, 0.5 * k - i, 0.3 * i, -2.0 - 0.2 * k)
                else:
                    target(ep.autopilot, 3527, 0, 0, 0, math.cos(0.3 * k), math.sin(0.2 * k + i), 0.1)
            clock.step_all(25)
        for ep in eps:
            ap = ep.autopilot
            cmd = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH if ap.sysid % 2 else mavlink.MAV_CMD_NAV_LAND
            gcs = mavlink.MAVLink(None, 255, 190)
            raw = mavlink.MAVLink_command_long_message(ap.sysid, 1, cmd, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs)
            (msg,) = mavlink.MAVLink(None, ap.sysid, 1).parse_buffer(raw)
            ap.handle(msg, None)
        clock.step_all(3000)
        for ep in eps:
            for d in ep.out_link.transport.sent:
                h.update(d)
                total += 1
    return {"datagrams": total, "sha256": h.hexdigest()}


def _worker(args: argparse.Namespace) -> int:
    _import_tree(args.root)
    if args.flight is not None:
        out = _flight_hash(args.flight == "on")
    else:
        prof = cProfile.Profile() if args.profile else None
        ops: dict | None = {} if args.opcodes else None
        out = asyncio.run(_hover(args.n, args.sink, args.sim_s, prof, args.vectorise, ops))
        if ops is not None:
            out["opcodes"] = ops
        if prof is not None:
            out["groups"] = _grouped(prof)
            st = pstats.Stats(prof)
            top = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:10]
            out["top"] = [(f"{Path(f).name}:{ln}({fn})", nc, tt) for (f, ln, fn), (_c, nc, tt, _t, _) in top]
    print(json.dumps(out))
    return 0


# --- the driver -----------------------------------------------------------------------------------------
def _base_tree(args: argparse.Namespace) -> str:
    if args.base is not None:
        return args.base
    tree = Path(f"/tmp/sitl-base-{args.base_commit}")
    if not (tree / "sitl").is_dir():
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), args.base_commit],
            check=True,
            capture_output=True,
        )
    return str(tree)


def _run_worker(root: str, *extra: str) -> dict:
    out = subprocess.run(
        [sys.executable, str(HERE), "--worker", "--root", root, *extra], capture_output=True, text=True
    )
    if out.returncode != 0:
        raise SystemExit(f"worker in {root} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--sim-s", type=float, default=30.0, help="simulated s timed per case (default 30; /6 from 30)"
    )
    ap.add_argument("--repeat", type=int, default=3, help="runs per case and tree, best kept (default 3)")
    ap.add_argument("--counts", default="1,3,30,100", help="vehicle counts (default 1,3,30,100)")
    ap.add_argument(
        "--base-commit", default=BASE_COMMIT, help=f"commit to compare with (default {BASE_COMMIT})"
    )
    ap.add_argument(
        "--base", default=None, help="a tree to compare with, as it is (instead of --base-commit)"
    )
    ap.add_argument("--no-profile", action="store_true", help="skip the profiles")
    ap.add_argument("--no-flight", action="store_true", help="skip the traffic comparison")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--root", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=3, help=argparse.SUPPRESS)
    ap.add_argument("--sink", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--profile", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--flight", choices=("on", "off"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--vectorise", choices=("auto", "on", "off"), default="auto", help=argparse.SUPPRESS)
    ap.add_argument("--no-crossover", action="store_true", help="skip vectorised vs one at a time")
    ap.add_argument(
        "--opcodes",
        action="store_true",
        help="also count the bytecodes each tree executes per vehicle-step, 3 vehicles (load-independent)",
    )
    args = ap.parse_args(argv)
    if args.worker:
        return _worker(args)
    base, new = _base_tree(args), str(REPO)
    trees = (("base", base), ("new", new))
    sink = subprocess.Popen(
        [sys.executable, "-c", SINK], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    port = int(sink.stdout.readline())
    print(f"sitl real-time factor, flat out, default telemetry to a UDP sink (pid {sink.pid}, port {port})")
    print(f"base: {base} ({args.base if args.base else args.base_commit}); new: {new}; best of {args.repeat}")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start\n")
    hdr = (
        f"{'vehicles':>8} {'sim s':>6} | {'base RTF':>9} {'us/veh-step':>11} | {'new RTF':>9} "
        f"{'us/veh-step':>11} {'(cpu)':>7} | {'speed-up':>8} | {'new msgs/s':>10} {'dgrams/s':>9}"
        "  hover alt (m)"
    )
    print(hdr)
    try:
        for n in (int(c) for c in args.counts.split(",")):
            sim_s = args.sim_s if n < 30 else args.sim_s / 6
            best: dict[str, dict] = {}
            for _ in range(args.repeat):
                for name, root in trees:
                    r = _run_worker(root, "--n", str(n), "--sink", str(port), "--sim-s", str(sim_s))
                    if name not in best or r["wall"] < best[name]["wall"]:
                        best[name] = r
            b, w = best["base"], best["new"]
            vs = sim_s / 0.01 * n  # vehicle-steps
            print(
                f"{n:>8} {sim_s:>6.1f} | {sim_s / b['wall']:>8.0f}x {b['wall'] / vs * 1e6:>11.1f} | "
                f"{sim_s / w['wall']:>8.0f}x {w['wall'] / vs * 1e6:>11.1f} {w['cpu'] / vs * 1e6:>7.1f} | "
                f"{b['wall'] / w['wall']:>7.2f}x | {w['msgs'] / w['wall']:>10.0f} "
                f"{w['dgrams'] / w['wall']:>9.0f}  "
                f"{min(w['alts']):.3f}..{max(w['alts']):.3f}{'  (vectorised)' if w['vectorised'] else ''}",
                flush=True,
            )
        if not args.no_crossover:
            print("\nthis tree, one vehicle at a time vs vectorised (sitl.fleet.VECTOR_MIN_VEHICLES):")
            for n in (3, 6, 10, 15, 30):
                sim_s = args.sim_s / 3 if n < 30 else args.sim_s / 6
                best = {}
                for _ in range(args.repeat):
                    for mode in ("off", "on"):
                        r = _run_worker(
                            new,
                            "--n",
                            str(n),
                            "--sink",
                            str(port),
                            "--sim-s",
                            str(sim_s),
                            "--vectorise",
                            mode,
                        )
                        if mode not in best or r["wall"] < best[mode]["wall"]:
                            best[mode] = r
                vs = sim_s / 0.01 * n
                off, on = best["off"]["wall"] / vs * 1e6, best["on"]["wall"] / vs * 1e6
                print(
                    f"  {n:3d} vehicles: {off:5.1f} us/vehicle-step one at a time, {on:5.1f} vectorised",
                    flush=True,
                )
        if not args.no_profile:
            for n in (3, 100):
                sim_s = args.sim_s / 3 if n < 30 else args.sim_s / 15
                for name, root in trees:
                    r = _run_worker(
                        root, "--n", str(n), "--sink", str(port), "--sim-s", str(sim_s), "--profile"
                    )
                    total = sum(t for _, t in r["groups"])
                    vs = sim_s / 0.01 * n
                    print(
                        f"\nprofile, {name}, {n} vehicles, {sim_s:.0f} s simulated (under the profiler "
                        f"{sim_s / r['wall']:.0f}x, {total / vs * 1e6:.1f} us per vehicle-step):"
                    )
                    for g, t in r["groups"]:
                        if t > 0.0:
                            print(f"  {100 * t / total:5.1f} %  {t / vs * 1e6:6.2f} us  {g}")
                    print(
                        "  top functions by own time: "
                        + ", ".join(f"{f} {tt * 1e3:.0f} ms" for f, _n, tt in r["top"][:6])
                    )
        if args.opcodes:
            n, sim_s = 3, 2.0
            print(f"\nbytecodes executed per vehicle-step, {n} vehicles, {sim_s:.0f} s simulated (settrace):")
            rows = {}
            for name, root in trees:
                r = _run_worker(root, "--n", str(n), "--sink", str(port), "--sim-s", str(sim_s), "--opcodes")
                rows[name] = {k: v / (sim_s / 0.01 * n) for k, v in r["opcodes"].items()}
            for name in rows:
                ops = rows[name]
                total = sum(v for k, v in ops.items() if k != "python calls")
                top = sorted(((v, k) for k, v in ops.items() if k != "python calls"), reverse=True)[:8]
                print(
                    f"  {name}: {total:.0f} bytecodes, {ops.get('python calls', 0):.1f} Python calls; "
                    + ", ".join(f"{k} {v:.0f}" for v, k in top)
                )
        if not args.no_flight:
            print(
                "\nscripted flight (4 vehicles x 2 flavours: take-off, targets, velocity timeout, RTL, land):"
            )
            hashes = {}
            for label, root, vec in (
                ("base", base, "off"),
                ("new, one at a time", new, "off"),
                ("new, vectorised", new, "on"),
            ):
                r = _run_worker(root, "--flight", vec)
                hashes[label] = r["sha256"]
                print(f"  {label:20s} {r['datagrams']:5d} datagrams, byte stream sha256 {r['sha256'][:16]}")
            same = len(set(hashes.values())) == 1
            print(f"  every frame the same bytes, in the same order: {'yes' if same else 'NO'}")
    finally:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"STOP", ("127.0.0.1", port))
        out, _ = sink.communicate(timeout=10)
        nd, nb = out.split()
        print(f"sink received {int(nd)} datagrams, {int(nb) / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
