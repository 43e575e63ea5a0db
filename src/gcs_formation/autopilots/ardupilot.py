"""ArduCopter SITL instances from the user's own binary, at a mission's start positions.

Instance i (0-based vehicle index; ArduPilot instance N+i with N = ``instance_base``) runs in
``workdir/i`` as (AUTOPILOTS.md)::

    arducopter --model quad --speedup S -I$((N+i)) --sysid $((i+1)) --home LAT,LON,ALT,0 \\
        --defaults copter.parm --serial0 udpclient:127.0.0.1:$((OUT+10*i)) --serial1 none: --serial2 none:

so it sends its MAVLink to 127.0.0.1:OUT+10i and ``fly --vehicles udpin:127.0.0.1:OUT,...``
listens there. Its stdout and stderr go to ``workdir/i/arducopter.log``; its parameters persist
in ``workdir/i/eeprom.bin`` (a fresh working directory starts from the defaults file).

As a library::

    with ArduCopterSitl(binary, defaults, homes, speedup=1, workdir=d, out_base=14550) as sitl:
        sitl.pids, sitl.vehicles_arg   # started (not waited for: readiness is fly's business)
        sitl.poll()                    # raises SitlExitedEarly if an instance exited by itself

The command line (``gcs-formation arducopter-sitl``): ``run_cli``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from gcs_formation.autopilots.common import (
    DEFAULT_HOME,
    DEFAULT_HOME_NAME,
    STOP_GRACE_S,
    ChildGroup,
    SitlInstances,
    add_launcher_arguments,
    check_executable,
    check_homes,
    check_speedup,
    format_home,
    fresh_run_dir,
    parse_launcher_args,
    serve,
)
from gcs_formation.errors import UserError

DEFAULTS_IN_SOURCE = Path("Tools") / "autotest" / "default_params" / "copter.parm"
DEFAULT_OUT_BASE = 14550
LOG_NAME = "arducopter.log"
MAX_INSTANCE = 255  # ArduPilot keeps -I in a uint8_t


def find_defaults(binary: Path | str) -> Path | None:
    """Tools/autotest/default_params/copter.parm of the source tree the binary was built in
    (binary at ardupilot/build/sitl/bin/arducopter), searching the binary's parent directories."""
    b = Path(binary).expanduser().absolute()
    seen = set()
    for start in (b, b.resolve()):
        for d in start.parents:
            if d in seen:
                continue
            seen.add(d)
            if (d / DEFAULTS_IN_SOURCE).is_file():
                return d / DEFAULTS_IN_SOURCE
    return None


def ardupilot_ports(instance: int) -> dict[int, str]:
    """The ports ArduPilot SITL instance I uses itself (AP_HAL_SITL/SITL_cmdline.cpp, each +10 I)."""
    k = 10 * instance
    return {
        5501 + k: "RC input (UDP)",
        5503 + k: "FlightGear view (UDP)",
        5760 + k: "SERIAL0 TCP",
        5762 + k: "SERIAL1 TCP",
        5763 + k: "SERIAL2 TCP",
        9002 + k: "simulator out (UDP)",
        9003 + k: "simulator in (UDP)",
        9005 + k: "IRLock (UDP)",
    }


def check_ports(out_base: int, count: int, instance_base: int) -> None:
    """UserError if an out port is outside 1..65535, or is one of the instances' own ports."""
    if not 0 <= instance_base <= MAX_INSTANCE - count + 1:
        raise UserError(
            f"--instance-base: {instance_base} (+{count - 1}) not in 0..{MAX_INSTANCE} (ArduPilot's -I range)"
        )
    last = out_base + 10 * (count - 1)
    if not (out_base >= 1 and last <= 65535):
        raise UserError(f"--out-base: {out_base} (+10 x {count - 1}) not in 1..65535")
    for i in range(count):
        port = out_base + 10 * i
        for n in range(instance_base, instance_base + count):
            use = ardupilot_ports(n).get(port)
            if use is not None:
                raise UserError(
                    f"--out-base {out_base} and --instance-base {instance_base}: port {port} (where vehicle "
                    f"{i + 1} sends) is also ArduPilot instance {n}'s {use} port (choose ports that do not "
                    "overlap, e.g. --out-base 14550)"
                )


class ArduCopterSitl(SitlInstances):
    """N ArduCopter SITL processes (N = len(homes)), one working directory each, stopped by PID.

    ``homes``: (lat deg, lon deg, alt m AMSL) per vehicle, e.g. ``mission_homes(...).homes``.
    ``defaults`` None: the source tree's copter.parm next to the binary (``find_defaults``).
    Bad input raises ``UserError`` here, before anything starts.
    """

    name = "ArduCopter SITL"

    def __init__(
        self,
        binary: Path | str,
        defaults: Path | str | None,
        homes: Sequence[Sequence[float]],
        speedup: float = 1.0,
        workdir: Path | str | None = None,
        out_base: int = DEFAULT_OUT_BASE,
        instance_base: int = 0,
        *,
        model: str = "quad",
        stop_grace_s: float = STOP_GRACE_S,
        serial: int = 0,
        serial2_base: int | None = None,
    ) -> None:
        """``serial``: the SERIALn port that carries the station's link (0 or 1). ArduPilot takes
        unsigned frames on channel 0 whatever its key (GCS_Signing.cpp accept_unsigned_callback,
        "assumed to be USB"), so a signed flight uses 1 (serial 0 is then left unconnected)."""
        if serial not in (0, 1):
            raise UserError(f"--serial: 0 or 1, got {serial!r}")
        self.serial = serial
        # A second ground station's link on SERIAL2, instance i to 127.0.0.1:serial2_base+10i
        # (e.g. MAVProxy, or a test's third party); None: none.
        self.serial2_base = serial2_base
        self.binary = check_executable(binary, "--binary", "the ArduCopter SITL: build/sitl/bin/arducopter")
        if defaults is None:
            found = find_defaults(self.binary)
            if found is None:
                raise UserError(
                    f"--defaults: not given, and no {DEFAULTS_IN_SOURCE} in a parent directory of "
                    f"{str(binary)!r}; pass --defaults PATH/{DEFAULTS_IN_SOURCE}"
                )
            defaults = found
        d = Path(defaults).expanduser()
        if not d.is_file():
            raise UserError(f"--defaults: no such file: {str(defaults)!r}")
        self.defaults = d.absolute()
        self.homes = check_homes(homes)
        self.speedup = check_speedup(speedup)
        self.count = len(self.homes)
        check_ports(out_base, self.count, instance_base)
        self.out_base, self.instance_base = out_base, instance_base
        self.workdir = Path(workdir) if workdir is not None else fresh_run_dir("arducopter-sitl")
        self.model = model
        self.sysids = [i + 1 for i in range(self.count)]
        self.instances = [instance_base + i for i in range(self.count)]
        self.out_ports = [out_base + 10 * i for i in range(self.count)]
        self.workdirs = [(self.workdir / str(i)).absolute() for i in range(self.count)]
        self.commands = [self.command(i) for i in range(self.count)]
        self.group = ChildGroup(
            self.commands,
            self.workdirs,
            [f"ArduCopter instance {n} (sysid {i + 1})" for i, n in enumerate(self.instances)],
            LOG_NAME,
            stop_grace_s=stop_grace_s,
        )

    def command(self, i: int) -> list[str]:
        """Vehicle i's command line (AUTOPILOTS.md)."""
        return [
            str(self.binary), "--model", self.model, "--speedup", f"{self.speedup:g}",
            f"-I{self.instances[i]}", "--sysid", str(self.sysids[i]),
            "--home", f"{format_home(self.homes[i])},0", "--defaults", str(self.defaults),
            *self._serials(f"udpclient:127.0.0.1:{self.out_ports[i]}"), "--serial2", self._serial2(i),
        ]  # fmt: skip

    def _serial2(self, i: int) -> str:
        return "none:" if self.serial2_base is None else f"udpclient:127.0.0.1:{self.serial2_base + 10 * i}"

    def _serials(self, station: str) -> list[str]:
        links = [station, "none:"] if self.serial == 0 else ["none:", station]
        return ["--serial0", links[0], "--serial1", links[1]]

    @property
    def vehicles_arg(self) -> str:
        """``fly --vehicles``: one ``udpin:`` per instance, where it sends."""
        return ",".join(f"udpin:127.0.0.1:{p}" for p in self.out_ports)

    def vehicle_line(self, i: int) -> str:
        """The key=value line announcing vehicle i (like the bundled ``sitl``'s)."""
        pid = self.pids[i] if i < len(self.pids) else "none"
        return (
            f"{self.name} vehicle sysid={self.sysids[i]} instance={self.instances[i]} pid={pid} "
            f"home={format_home(self.homes[i])} out=127.0.0.1:{self.out_ports[i]} "
            f"workdir={self.workdirs[i]} log={self.log_paths[i]}"
        )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gcs-formation arducopter-sitl",
        description="Start ArduCopter SITL instances (your own binary) at a mission's start positions; "
        "Ctrl-C or SIGTERM stops them.",
    )
    p.add_argument(
        "--binary", required=True, help="the ArduCopter SITL binary (ardupilot/build/sitl/bin/arducopter)"
    )
    p.add_argument(
        "--defaults", default=None,
        help=f"parameter defaults (default: {DEFAULTS_IN_SOURCE} of the binary's source tree)",
    )  # fmt: skip
    add_launcher_arguments(
        p, log_name=LOG_NAME, workdir_stem="arducopter-sitl", default_home=DEFAULT_HOME,
        instance_help="instance i is ArduPilot's -I N+i (default 0)",
    )  # fmt: skip
    p.add_argument(
        "--out-base", type=int, default=DEFAULT_OUT_BASE,
        help=f"instance i sends to 127.0.0.1:OUT+10i (default {DEFAULT_OUT_BASE})",
    )  # fmt: skip
    p.add_argument(
        "--serial", type=int, choices=(0, 1), default=0,
        help="the SERIALn port of the station's link (default 0; 1 for a signed flight: ArduPilot "
        "accepts unsigned frames on 0 whatever its key)",
    )  # fmt: skip
    return p


def run_cli(argv: Sequence[str]) -> int:
    """``gcs-formation arducopter-sitl ...``: start, print, run until Ctrl-C / SIGTERM, stop by PID.

    0 after a signal (like the bundled ``sitl``); 1 when an instance exited by itself (the others
    are stopped); bad input raises ``UserError`` (exit 2) before anything starts.
    """
    args, _, plan = parse_launcher_args(build_parser(), argv, DEFAULT_HOME, DEFAULT_HOME_NAME)
    sitl = ArduCopterSitl(
        args.binary, args.defaults, plan.homes, args.speedup, args.workdir, args.out_base, args.instance_base,
        serial=args.serial,
    )  # fmt: skip
    ready = (
        f"count={sitl.count} speedup={sitl.speedup:g} instance_base={sitl.instance_base} "
        f"out_base={sitl.out_base} workdir={sitl.workdir.absolute()} origin={format_home(plan.origin)}"
    )
    return serve(sitl, "arducopter-sitl", ready, args.mission, plan.notes)
