"""``gcs-formation sitl`` / ``python -m sitl``: start N emulated vehicles in one process.

Vehicle i (0-based) has system id i+1, sends its telemetry to 127.0.0.1:Q+10i (Q = --out-base,
default 14550, 0 = off; --gcs HOST:PORT names one address for all instead), and listens on
127.0.0.1:P+i (P = --base-port, default 15760, 0 = ephemeral ports) for clients that talk first.
With ``--flavour px4 --ports px4`` it has PX4 SITL's layout instead: one socket on
127.0.0.1:B+i (B = --px4-port-base, default 18570), sending to --px4-remote (default
127.0.0.1:14550) until the first peer talks, then to that peer only (sitl.endpoint).

It prints one line per vehicle, then a ``SITL ready`` line, flushes stdout and runs until
Ctrl-C or SIGTERM; then it prints each vehicle's counters on stderr and exits 0. The lines are
``key=value`` tokens (no spaces inside values), for people and for programs::

    SITL vehicle sysid=1 flavour=ardupilot listen=127.0.0.1:15760 out=127.0.0.1:14550 \
        out_src=127.0.0.1:40211 home=-35.3632610,149.1652300,584.000

(one line each; wrapped here).
    SITL ready count=3 flavour=ardupilot ports=emulator speedup=1 readiness=fast ready_delay=2

``ready_delay`` is the simulated time at which arming in GUIDED/OFFBOARD becomes possible
(41.44 with ``--readiness arducopter``).

MAVLink 2 signing (ardupilot flavour, sitl.signing): SETUP_SIGNING sets a vehicle's key. With
``--signing-key-file PATH`` the key and its timestamp are kept there and loaded at start (a
restarted vehicle keeps signing with its key); PATH is a directory (an existing one, or a path
ending in "/", created) holding ``signing-key-<sysid>.bin`` per vehicle, or, for one vehicle, the
file itself. Without it a key lives in memory only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import re
import signal
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from sitl.autopilot import Autopilot
from sitl.endpoint import VehicleEndpoint
from sitl.flavours import FLAVOURS, make_flavour
from sitl.fleet import VECTOR_MIN_VEHICLES
from sitl.frames import Geodetic, homes_along_east
from sitl.px4_response import RESPONSES
from sitl.readiness import ARDUCOPTER, PROFILES, PX4_SIH, ReadinessProfile, make_profile
from sitl.signing import KeyFileError, Signing
from sitl.simclock import SimClock

DEFAULT_HOME = "-35.363261,149.165230,584"  # ArduPilot SITL's default location (CMAC)
DEFAULT_OUT_BASE = 14550
DEFAULT_BASE_PORT = 15760  # clear of 14540-14580 (MAVSDK/QGC/MAVProxy defaults)
PX4_PORT_BASE = 18570  # PX4 SITL: instance i's GCS link listens on 18570+i
PX4_REMOTE = "127.0.0.1:14550"  # ... and sends there until a peer talks (px4-rc.mavlink)
PORT_LAYOUTS = ("emulator", "px4")


class LaunchError(ValueError):
    """A bad command-line value; the message names the option and the value."""


def parse_geodetic(text: str, what: str) -> Geodetic:
    """'LAT,LON,ALT' (deg, deg, m AMSL) -> Geodetic; LaunchError naming ``what`` otherwise."""
    parts = text.split(",")
    if len(parts) != 3:
        raise LaunchError(f"{what}: expected LAT,LON,ALT, got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
        return Geodetic(lat, lon, alt)
    except ValueError as e:
        raise LaunchError(f"{what}: {text!r}: {e}") from None


COORDINATE_OPTIONS = ("--home", "--homes")
_NEGATIVE_START = re.compile(r"^-[0-9.]")


def attach_coordinate_values(argv: Sequence[str], options: Sequence[str] = COORDINATE_OPTIONS) -> list[str]:
    """``--home -35.36,149.17,584`` -> ``--home=-35.36,149.17,584`` before argparse sees it.

    argparse takes a value that starts with "-" and is not a plain number for an option, so a
    southern or western coordinate typed after a space fails. A value that starts with "-" and a
    digit or "." right after one of ``options`` is attached with "="; nothing after "--" changes.
    (gcs_formation.autopilots.common has the same 10 lines: sitl/ never imports gcs_formation.)
    """
    out, args = [], list(argv)
    k = 0
    while k < len(args):
        a = args[k]
        if a == "--":
            return out + args[k:]
        if a in options and k + 1 < len(args) and _NEGATIVE_START.match(args[k + 1]):
            out.append(f"{a}={args[k + 1]}")
            k += 2
            continue
        out.append(a)
        k += 1
    return out


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    """'HOST:PORT' -> (numeric IPv4 address, port), resolving a host name once."""
    host, sep, port_s = text.rpartition(":")
    if not sep or not host:
        raise LaunchError(f"{what}: expected HOST:PORT, got {text!r}")
    try:
        port = int(port_s)
    except ValueError:
        raise LaunchError(f"{what}: port {port_s!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise LaunchError(f"{what}: port {port} not in 1..65535")
    try:
        addr = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
    except OSError as e:
        raise LaunchError(f"{what}: cannot resolve {host!r}: {e}") from None
    return (addr, port)


def build_parser() -> argparse.ArgumentParser:
    a = ARDUCOPTER
    p = argparse.ArgumentParser(
        prog="gcs-formation sitl",
        description="Emulated quadcopters (ArduCopter- or PX4-like) behind MAVLink UDP endpoints.",
        epilog=(
            "Readiness, in simulated s from boot (wall s = that / --speedup). ArduPilot flavour, "
            f"--readiness arducopter, as measured on ArduCopter SITL: telemetry from {a.boot_s:g} "
            f"(HEARTBEAT only before), GPS fix {a.gps_fix_s:g} (GLOBAL_POSITION_INT lat = lon = 0 "
            f"before), EKF origin and HOME_POSITION {a.origin_s:g}, SYS_STATUS pre-arm healthy "
            f"{a.prearm_s:g} in modes without GPS, 'EKF3 IMU0 is using GPS' and arming in GUIDED "
            f"{a.position_s:g}. --readiness fast (default): the same stages in --ready-delay "
            "seconds (default 2), no boot phase. PX4 flavour: position valid at half "
            "--ready-delay, arming at --ready-delay; --readiness px4, as measured on PX4 SITL (SIH): "
            f"HEARTBEAT from {PX4_SIH.boot_s:g} (nothing before), HOME_POSITION {PX4_SIH.gps_fix_s:g}, "
            f"GLOBAL_POSITION_INT {PX4_SIH.origin_s:g}, pre-arm healthy and arming {PX4_SIH.position_s:g}. "
            "Details: docs/notes-sitl-readiness.md."
        ),
    )
    p.add_argument(
        "--count", type=int, default=None, help="number of vehicles (default 3, or as many as --homes)"
    )
    p.add_argument("--flavour", choices=sorted(FLAVOURS), default="ardupilot", help="autopilot flavour")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated time / wall time (default 1)")
    p.add_argument(
        "--home",
        default=DEFAULT_HOME,
        help=f"first home LAT,LON,ALT (deg, deg, m AMSL; default {DEFAULT_HOME})",
    )
    p.add_argument(
        "--homes", default=None, help='explicit homes "LAT,LON,ALT;LAT,LON,ALT;..." (overrides --home)'
    )
    p.add_argument("--spacing", type=float, default=5.0, help="metres between homes, toward east (default 5)")
    p.add_argument(
        "--out-base", type=int, default=DEFAULT_OUT_BASE,
        help=f"vehicle i sends to 127.0.0.1:Q+10i (default {DEFAULT_OUT_BASE}; 0 = off)",
    )  # fmt: skip
    p.add_argument(
        "--base-port", type=int, default=DEFAULT_BASE_PORT,
        help=f"vehicle i listens on 127.0.0.1:P+i (default {DEFAULT_BASE_PORT}; 0 = ephemeral)",
    )  # fmt: skip
    p.add_argument("--gcs", default=None, help="HOST:PORT every vehicle sends to (instead of --out-base)")
    p.add_argument(
        "--ports", choices=PORT_LAYOUTS, default="emulator",
        help="port layout: emulator (default: --out-base / --base-port) or px4 (--flavour px4: "
        "vehicle i listens on --px4-port-base + i, sends to --px4-remote until the first peer "
        "talks, then only to that peer, as PX4 SITL)",
    )  # fmt: skip
    p.add_argument(
        "--px4-port-base", type=int, default=PX4_PORT_BASE,
        help=f"--ports px4: vehicle i listens on 127.0.0.1:B+i (default {PX4_PORT_BASE}; 0 = ephemeral)",
    )  # fmt: skip
    p.add_argument(
        "--px4-remote", default=PX4_REMOTE,
        help=f"--ports px4: HOST:PORT sent to until a peer talks (default {PX4_REMOTE}; none = nowhere)",
    )  # fmt: skip
    p.add_argument(
        "--px4-response", choices=RESPONSES, default="paper",
        help="--flavour px4: offboard velocity response: paper (default: the paper's dynamics and "
        "tracking controller) or sih (PX4 SIH's drag and velocity loop, docs/notes-px4.md; "
        "parameters SIH_KDV, SIH_MASS, MPC_XY_VEL_P_ACC/_I_ACC/_D_ACC)",
    )  # fmt: skip
    p.add_argument(
        "--readiness",
        choices=PROFILES,
        default="fast",
        help="readiness timeline: fast (default, scaled by --ready-delay), arducopter "
        "(ArduCopter SITL's measured stage times; ardupilot flavour only) or px4 (PX4 SITL's; "
        "px4 flavour only)",
    )
    p.add_argument(
        "--ready-delay",
        type=float,
        default=None,
        help="--readiness fast: simulated s until arming in GUIDED/OFFBOARD is allowed (default 2)",
    )
    p.add_argument(
        "--signing-key-file", default=None, metavar="PATH",
        help="ardupilot flavour: keep each vehicle's MAVLink signing key (set by SETUP_SIGNING) and "
        "its timestamp here, and load it at start: a directory (existing, or PATH ending in /) for "
        "signing-key-<sysid>.bin per vehicle, or one file for --count 1 (default: keys in memory only)",
    )  # fmt: skip
    p.add_argument(
        "--vectorise", choices=("auto", "on", "off"), default="auto",
        help="step the airframes and build the telemetry of all vehicles at once with numpy: auto "
        f"(from {VECTOR_MIN_VEHICLES} vehicles, where it is faster), on, off (one vehicle at a time)",
    )  # fmt: skip
    return p


def signing_key_paths(path: str | None, count: int, flavour: str) -> list[Path | None]:
    """Vehicle i's key file for ``--signing-key-file`` (None each without it)."""
    if path is None:
        return [None] * count
    if flavour != "ardupilot":
        raise LaunchError(
            f"--signing-key-file needs --flavour ardupilot (PX4 here has no signing), not {flavour}"
        )
    p = Path(path).expanduser()
    if p.is_dir() or path.endswith(("/", os.sep)):
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise LaunchError(
                f"--signing-key-file {path}: cannot create the directory: {e.strerror or e}"
            ) from None
        return [p / f"signing-key-{i + 1}.bin" for i in range(count)]
    if count != 1:
        raise LaunchError(
            f"--signing-key-file {path}: one file holds one vehicle's key, but --count is {count} "
            "(give a directory: an existing one, or a path ending in /)"
        )
    if not p.parent.is_dir():
        raise LaunchError(f"--signing-key-file {path}: no directory {p.parent}")
    return [p]


class Plan:
    """Validated launch settings: one (sysid, home, listen address, out address) per vehicle."""

    def __init__(self, args: argparse.Namespace) -> None:
        if not (math.isfinite(args.speedup) and 0.01 <= args.speedup <= 10000.0):
            raise LaunchError(f"--speedup: {args.speedup!r} not in [0.01, 10000]")
        if args.ready_delay is not None and not (
            math.isfinite(args.ready_delay) and 0.0 <= args.ready_delay <= 3600.0
        ):
            raise LaunchError(f"--ready-delay: {args.ready_delay!r} s not in [0, 3600]")
        try:
            self.readiness: ReadinessProfile = make_profile(args.readiness, args.flavour, args.ready_delay)
        except ValueError as e:
            raise LaunchError(str(e)) from None
        if not (math.isfinite(args.spacing) and 0.0 <= args.spacing <= 10000.0):
            raise LaunchError(f"--spacing: {args.spacing!r} m not in [0, 10000]")
        if args.homes is not None:
            items = [h for h in args.homes.split(";") if h.strip()]
            homes = [parse_geodetic(h.strip(), f"--homes item {k + 1}") for k, h in enumerate(items)]
            if not homes:
                raise LaunchError(f"--homes: no LAT,LON,ALT in {args.homes!r}")
            count = args.count if args.count is not None else len(homes)
            if count != len(homes):
                raise LaunchError(f"--count {count} but --homes lists {len(homes)} homes")
        else:
            count = args.count if args.count is not None else 3
            if not 1 <= count <= 250:
                raise LaunchError(f"--count: {count} not in 1..250")
            homes = homes_along_east(parse_geodetic(args.home, "--home"), count, args.spacing)
        if not 1 <= count <= 250:
            raise LaunchError(f"--count: {count} not in 1..250")
        if args.base_port != 0 and not 1 <= args.base_port <= 65535 - count + 1:
            raise LaunchError(f"--base-port: {args.base_port} (+{count - 1}) not in 1..65535 (0 = ephemeral)")
        if args.out_base != 0 and not 1 <= args.out_base <= 65535 - 10 * (count - 1):
            raise LaunchError(f"--out-base: {args.out_base} (+10 x {count - 1}) not in 1..65535 (0 = off)")
        gcs = parse_hostport(args.gcs, "--gcs") if args.gcs is not None else None
        self.signing_key_paths = signing_key_paths(args.signing_key_file, count, args.flavour)
        self.ports = args.ports
        self.px4_response = args.px4_response
        if args.px4_response != "paper" and args.flavour != "px4":
            raise LaunchError(f"--px4-response {args.px4_response} needs --flavour px4, not {args.flavour}")
        if args.ports == "px4":
            self.homes = homes
            self._px4_ports(args, count)
            return
        self.count = count
        self.flavour = args.flavour
        self.speedup = args.speedup
        self.vectorise = {"auto": None, "on": True, "off": False}[args.vectorise]
        self.ready_delay_s = self.readiness.position_s
        self.homes = homes
        self.out_bind_host = "127.0.0.1" if gcs is None or gcs[0].startswith("127.") else "0.0.0.0"
        self.listen: list[tuple[str, int]] = [
            ("127.0.0.1", 0 if args.base_port == 0 else args.base_port + i) for i in range(count)
        ]
        if gcs is not None:
            self.out: list[tuple[str, int] | None] = [gcs] * count
        elif args.out_base == 0:
            self.out = [None] * count
        else:
            self.out = [("127.0.0.1", args.out_base + 10 * i) for i in range(count)]
        # A vehicle sending its telemetry into another vehicle's listen port would talk to itself.
        local = ("127.0.0.1", "0.0.0.0", "localhost")  # the vehicles listen on 127.0.0.1
        clash = {a[1] for a in self.listen if a[1]} & {a[1] for a in self.out if a and a[0] in local}
        if clash:
            sends = f"--gcs {args.gcs}" if gcs is not None else f"--out-base {args.out_base}"
            raise LaunchError(
                f"--base-port {args.base_port} and {sends}: port {min(clash)} would be both a vehicle's "
                "listen port and where a vehicle sends (choose ports that do not overlap)"
            )

    def _px4_ports(self, args: argparse.Namespace, count: int) -> None:
        """--ports px4: one socket per vehicle on B+i, the pre-peer address for all."""
        if args.flavour != "px4":
            raise LaunchError(f"--ports px4 needs --flavour px4, not {args.flavour}")
        if args.gcs is not None:
            raise LaunchError("--gcs does not apply to --ports px4 (use --px4-remote)")
        base = args.px4_port_base
        if base != 0 and not 1 <= base <= 65535 - count + 1:
            raise LaunchError(f"--px4-port-base: {base} (+{count - 1}) not in 1..65535 (0 = ephemeral)")
        remote = None if args.px4_remote == "none" else parse_hostport(args.px4_remote, "--px4-remote")
        self.count = count
        self.flavour = args.flavour
        self.speedup = args.speedup
        self.vectorise = {"auto": None, "on": True, "off": False}[args.vectorise]
        self.ready_delay_s = self.readiness.position_s
        self.out_bind_host = "127.0.0.1"
        self.listen = [("127.0.0.1", 0 if base == 0 else base + i) for i in range(count)]
        self.out = [remote] * count
        if remote is not None and remote[0].startswith("127.") and remote[1] in {a[1] for a in self.listen}:
            raise LaunchError(
                f"--px4-port-base {base} and --px4-remote {args.px4_remote}: port {remote[1]} would be "
                "both a vehicle's port and where the vehicles send"
            )


def _fmt_addr(a) -> str:
    return "none" if a is None else f"{a[0]}:{a[1]}"


def vehicle_line(ep: VehicleEndpoint) -> str:
    """The machine-parseable line that announces one vehicle."""
    ap = ep.autopilot
    h = ap.home
    return (
        f"SITL vehicle sysid={ap.sysid} flavour={ap.flavour.name} listen={_fmt_addr(ep.listen_addr)} "
        f"out={_fmt_addr(ep.out_addr)} out_src={_fmt_addr(ep.out_local_addr)} "
        f"home={h.lat_deg:.7f},{h.lon_deg:.7f},{h.alt_m:.3f}"
    )


def counters_line(ep: VehicleEndpoint) -> str:
    c = ep.autopilot.counters
    return (
        f"sitl: vehicle {ep.autopilot.sysid}: rx {c.rx_datagrams} datagrams / {c.rx_messages} messages, "
        f"dropped bad={c.rx_bad} truncated={c.rx_truncated} unknown={c.rx_unknown}, "
        f"setpoints ok={c.setpoints_accepted} rejected={c.setpoints_rejected} ignored={c.setpoints_ignored}, "
        f"tx {c.tx_datagrams} datagrams / {c.tx_messages} messages, tx errors {c.tx_errors}, "
        f"signing={'on' if ep.autopilot.signing.active else 'off'} setups={c.signing_setups} "
        f"refused={c.signing_refused} dropped unsigned={c.rx_unsigned} bad_signature={c.rx_bad_signature} "
        f"replayed={c.rx_replayed} stale={c.rx_stale} streams_full={c.rx_signing_streams_full}"
    )


def make_vehicles(plan: Plan, boot_unix_s: float | None = None) -> list[VehicleEndpoint]:
    """Autopilots and endpoints for a plan (sockets not yet bound: ``await ep.start()``)."""
    boot = time.time() if boot_unix_s is None else boot_unix_s
    eps = []
    for i in range(plan.count):
        try:
            signing = Signing(plan.signing_key_paths[i])
        except KeyFileError as e:
            raise LaunchError(f"--signing-key-file: {e}") from None
        ap = Autopilot(
            i + 1,
            make_flavour(plan.flavour, plan.px4_response),
            plan.homes[i],
            boot_unix_s=boot,
            readiness=plan.readiness,
            signing=signing,
        )
        eps.append(
            VehicleEndpoint(
                ap, plan.listen[i], plan.out[i], plan.out_bind_host, first_peer=plan.ports == "px4"
            )
        )
    return eps


async def run(plan: Plan, stop: asyncio.Event | None = None) -> int:
    """Start the vehicles, print their lines, run until ``stop`` (or a signal), return 0."""
    stop = stop if stop is not None else asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        # Not possible off the main thread (in-process tests): the caller sets `stop` then.
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
    eps = make_vehicles(plan)
    for ep in eps:
        sg = ep.autopilot.signing
        if sg.active:
            print(f"sitl: vehicle {ep.autopilot.sysid}: signing with the key in {sg.store}", file=sys.stderr)
    try:
        for ep in eps:
            await ep.start()
    except OSError as e:
        for ep in eps:
            ep.close()
        raise LaunchError(f"cannot bind a vehicle socket: {e}") from None
    for ep in eps:
        print(vehicle_line(ep))
    print(
        f"SITL ready count={plan.count} flavour={plan.flavour} ports={plan.ports} speedup={plan.speedup:g} "
        f"readiness={plan.readiness.name} ready_delay={plan.ready_delay_s:g}",
        flush=True,
    )
    clock = SimClock(eps, plan.speedup, vectorise=plan.vectorise)
    try:
        await clock.run(stop)
    finally:
        for ep in eps:
            ep.close()
        for ep in eps:
            print(counters_line(ep), file=sys.stderr)
        if clock.slips:
            print(
                f"sitl: fell behind the wall clock {clock.slips} times (worst {clock.max_lag_s:.2f} s)",
                file=sys.stderr,
            )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse ``argv``, run until Ctrl-C/SIGTERM; 0 on a clean stop, 2 on bad options."""
    args = build_parser().parse_args(attach_coordinate_values(sys.argv[1:] if argv is None else argv))
    try:
        plan = Plan(args)
        return asyncio.run(run(plan))
    except LaunchError as e:
        print(f"gcs-formation sitl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
