"""Command line: parse arguments, call one function, map errors to exit codes.

Each subcommand imports its module lazily so `gcs-formation sitl` does not pay for
matplotlib and `simulate` does not pay for pymavlink.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from gcs_formation.errors import FlightAborted, UserError

# numpy's OpenBLAS starts a thread per core for the avoidance solver's larger products and SVDs
# (up to 90 x 90); on a busy 2-core machine those threads wait for cores other processes hold, and
# a damped avoidance step took 5-20 times longer (docs/notes-avoidance.md, "The worst steps"). The
# station's and the simulations' matrices are small, and a sweep runs one process per core: one
# thread each. Set before anything imports numpy (every subcommand imports its module lazily);
# a setting of the user's own wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _cmd_simulate(args: argparse.Namespace) -> int:
    from gcs_formation.simulate_plan import run_simulate_cli

    return run_simulate_cli(Path(args.mission), dt_s=args.dt, out_dir=Path(args.out), plot=args.plot)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from gcs_formation.sweep.command import run_sweep_cli

    return run_sweep_cli(
        Path(args.spec), out=None if args.out is None else Path(args.out), workers=args.workers,
        scheduler=args.scheduler, chunk=args.chunk, restart=args.restart, retry_failed=args.retry_failed,
        plots=not args.no_plots, quiet=args.quiet,
    )  # fmt: skip


def _cmd_plot(args: argparse.Namespace) -> int:
    from gcs_formation.plots import plot_run_dir

    plot_run_dir(Path(args.dir))
    return 0


def _cmd_sitl(args: argparse.Namespace) -> int:
    from sitl.launcher import main as sitl_main

    return sitl_main(args.sitl_args)


def _cmd_fly(args: argparse.Namespace) -> int:
    from gcs_formation.station.flight import run_fly_cli

    return run_fly_cli(args)


def _cmd_demo(args: argparse.Namespace) -> int:
    from gcs_formation.station.demo import run_demo_cli

    return run_demo_cli(args)


def _cmd_arducopter_sitl(args: argparse.Namespace) -> int:
    from gcs_formation.autopilots.ardupilot import run_cli

    return run_cli(args.arducopter_sitl_args)


def _cmd_px4_sitl(args: argparse.Namespace) -> int:
    from gcs_formation.autopilots.px4 import run_cli

    return run_cli(args.px4_sitl_args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gcs-formation", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser(
        "simulate",
        help="offline kinematic simulation of a mission (several formations: with collision avoidance)",
    )
    s.add_argument("mission", help="mission file (TOML); [[formations]] / [[obstacles]]: a plan")
    s.add_argument("--dt", type=float, default=0.01, help="integration step, s (default 0.01)")
    s.add_argument("--out", default="runs/simulate", help="output directory (default runs/simulate)")
    s.add_argument(
        "--plot", action="store_true",
        help="also write errors.png and formation3d.png (a plan: errors-<name>.png per formation, "
        "formation3d.png, topview.png, separation.png)",
    )  # fmt: skip
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser(
        "sweep",
        help="run many kinematic simulations of a mission over grids and random draws of its parameters "
        "(docs/notes-sweep.md)",
    )
    s.add_argument("spec", help="sweep spec (TOML): the base mission, the parameters, the seed, dt, out")
    s.add_argument("--out", default=None, help="output directory (default the spec's [sweep] out)")
    s.add_argument(
        "--workers", type=int, default=None,
        help="local worker processes (default one per core; 1 runs in this process)",
    )  # fmt: skip
    s.add_argument(
        "--scheduler", default=None, metavar="ADDRESS",
        help="run on the Dask cluster of this scheduler, e.g. tcp://127.0.0.1:8786 (needs the dask extra)",
    )  # fmt: skip
    s.add_argument(
        "--chunk", type=int, default=None, help="runs per task (default: about 8 tasks per worker)"
    )
    s.add_argument("--restart", action="store_true", help="discard the output directory's results first")
    s.add_argument(
        "--retry-failed", action="store_true", dest="retry_failed",
        help="run again the runs whose rows hold an error",
    )  # fmt: skip
    s.add_argument("--no-plots", action="store_true", dest="no_plots", help="write results.csv only")
    s.add_argument("--quiet", action="store_true", help="no progress on stderr")
    s.set_defaults(func=_cmd_sweep)

    s = sub.add_parser("plot", help="write the plots of a run directory (errors.png, formation3d.png, ...)")
    s.add_argument("dir", help="directory holding formation.csv, or formation-<name>.csv and separation.csv")
    s.set_defaults(func=_cmd_plot)

    s = sub.add_parser(
        "sitl",
        help="start emulated vehicles (all further arguments go to the emulator)",
        add_help=False,
        prefix_chars="\0",  # no options of its own: REMAINDER then keeps leading "--count" etc.
    )
    s.add_argument("sitl_args", nargs=argparse.REMAINDER)
    s.set_defaults(func=_cmd_sitl)

    s = sub.add_parser("fly", help="fly a mission over MAVLink, three vehicles per formation")
    s.add_argument(
        "--vehicles",
        required=True,
        help="three comma-separated connection strings, e.g. "
        "udpin:127.0.0.1:14550,udpin:127.0.0.1:14560,udpin:127.0.0.1:14570",
    )
    s.add_argument("--mission", required=True, help="mission file (TOML)")
    s.add_argument("--rate", type=float, default=20.0, help="control rate, Hz (default 20)")
    s.add_argument("--log", default=None, help="log directory (default runs/fly-<time>)")
    s.add_argument(
        "--max-speed", type=float, default=None, dest="max_speed",
        help="flight speed limit, m/s, overriding the mission's (default: the mission's [flight] "
        "max_speed_m_s, else 3, at most its [limits] max_speed_m_s)",
    )  # fmt: skip
    s.add_argument(
        "--connect-timeout", type=float, default=15.0, dest="connect_timeout",
        help="seconds to wait for every vehicle's heartbeat and position (default 15)",
    )  # fmt: skip
    s.add_argument(
        "--ready-timeout", type=float, default=None, dest="ready_timeout",
        help="vehicle seconds to wait for every vehicle to report it can fly: GPS fix, position, "
        "home, EKF, pre-arm (default 120; ArduCopter SITL needs ~41 s from start)",
    )  # fmt: skip
    s.add_argument(
        "--braking-accel", type=float, default=None, dest="braking_accel",
        help="m/s^2: error corrections follow the square-root braking curve at this deceleration "
        "(default 1; 0 = eq. 21's linear corrections)",
    )  # fmt: skip
    s.add_argument(
        "--live", default=None, metavar="[HOST:]PORT",
        help="serve a read-only live view of the flight at http://HOST:PORT/ (default host 127.0.0.1; "
        "PORT 0: any free port, printed)",
    )  # fmt: skip
    s.add_argument(
        "--forward", action="append", default=None, metavar="URL",
        help="also relay every vehicle's traffic to another ground station (QGroundControl, MAVProxy) "
        "at URL (udpout:HOST:PORT, udpin:HOST:PORT, tcp:...), and its commands back; repeatable",
    )  # fmt: skip
    s.add_argument(
        "--signing-key-file", default=None, dest="signing_key_file", metavar="FILE",
        help="MAVLink 2 signing with the key in FILE: 64 hex digits, base64 of 32 bytes, or a "
        "passphrase (as MAVProxy's 'signing setup'); default: $GCS_FORMATION_SIGNING_KEY, else off",
    )  # fmt: skip
    s.set_defaults(func=_cmd_fly)

    s = sub.add_parser(
        "demo", help="fly a mission (default the paper's) against bundled SITL vehicles, three per formation"
    )
    s.add_argument("--mission", default=None, help="mission file (default configs/paper.toml)")
    s.add_argument(
        "--speedup", type=float, default=None,
        help="SITL speed-up (default 10 for one formation, 3 for several: the vehicles and the station "
        "share the cores)",
    )  # fmt: skip
    s.add_argument("--flavour", choices=["ardupilot", "px4"], default="ardupilot")
    s.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    s.add_argument(
        "--live", default=None, metavar="[HOST:]PORT",
        help="serve a read-only live view of the flight at http://HOST:PORT/ (default host 127.0.0.1)",
    )  # fmt: skip
    s.set_defaults(func=_cmd_demo)

    s = sub.add_parser(
        "arducopter-sitl",
        help="start ArduCopter SITL instances (your binary) at a mission's start positions "
        "(all further arguments go to it: --binary, --mission, ...)",
        add_help=False,
        prefix_chars="\0",  # its options are parsed by gcs_formation.autopilots.ardupilot (as `sitl`'s)
    )
    s.add_argument("arducopter_sitl_args", nargs=argparse.REMAINDER)
    s.set_defaults(func=_cmd_arducopter_sitl)

    s = sub.add_parser(
        "px4-sitl",
        help="start PX4 SITL SIH instances (your build) at a mission's start positions, fresh parameters "
        "(all further arguments go to it: --build, --mission, ...)",
        add_help=False,
        prefix_chars="\0",  # its options are parsed by gcs_formation.autopilots.px4
    )
    s.add_argument("px4_sitl_args", nargs=argparse.REMAINDER)
    s.set_defaults(func=_cmd_px4_sitl)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        print(f"gcs-formation: error: {e}", file=sys.stderr)
        return e.exit_code
    except FlightAborted as e:
        print(f"gcs-formation: flight aborted: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("gcs-formation: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
