"""What every real-autopilot SITL launcher shares (ArduCopter, PX4).

* ``mission_homes``: the mission's start positions (``[initial_positions]``, world ENU) as
  geodetic homes, through the same ``LocalTangentPlane`` that ``fly`` builds its frame with,
  around the mission's ``[origin]``, else the given home, else the autopilot's default.
* ``parse_home`` and ``attach_coordinate_values``: ``--home -35.36,149.17,584`` as typed.
* ``ChildGroup``: N child processes, each in its own working directory and its own session (a
  Ctrl-C at the terminal reaches only the launcher, which stops them), stdout and stderr in a
  log file there; ``poll`` reports one that exited by itself, ``stop`` ends each by its PID:
  SIGTERM, then SIGKILL after a grace period.
* ``SitlInstances``: the launcher classes' common part (a ``ChildGroup`` started, polled and
  stopped; the ``fly`` command); ``add_launcher_arguments``, ``parse_launcher_args`` and
  ``serve``: the subcommands' common options, and their run until Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Self

import numpy as np

from gcs_formation.errors import UserError

DEFAULT_HOME = (-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default location (CMAC), deg, deg, m AMSL
DEFAULT_HOME_NAME = "ArduPilot's default home (CMAC)"
STOP_GRACE_S = 5.0  # wall s between SIGTERM and SIGKILL
SETTLE_S = 1.0  # wall s a launcher command watches for an instance exiting at once before "ready"
LOG_TAIL_LINES = 15

_NEGATIVE_START = re.compile(r"^-[0-9.]")


def attach_coordinate_values(argv: Sequence[str], options: Sequence[str] = ("--home",)) -> list[str]:
    """``--home -35.36,149.17,584`` -> ``--home=-35.36,149.17,584`` before argparse sees it.

    argparse takes a value that starts with "-" and is not a plain number for an option, so a
    southern or western coordinate typed after a space fails. A value that starts with "-" and a
    digit or "." right after one of ``options`` is attached with "="; nothing after "--" changes.
    The same 10 lines are in ``sitl/launcher.py``: the emulator never imports ``gcs_formation``
    (MAVLink is the only contract) and launching real autopilots does not need the emulator.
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


def parse_home(text: str, what: str = "--home") -> tuple[float, float, float]:
    """'LAT,LON,ALT' (deg, deg, m AMSL) -> floats; UserError naming ``what`` otherwise."""
    parts = text.split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise UserError(f"{what}: expected LAT,LON,ALT (deg, deg, m AMSL), got {text!r}") from None
    if not (math.isfinite(lat) and -90.0 < lat < 90.0):
        raise UserError(f"{what}: latitude {lat!r} deg is not in (-90, 90), got {text!r}")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise UserError(f"{what}: longitude {lon!r} deg is not in [-180, 180], got {text!r}")
    if not (math.isfinite(alt) and -1000.0 <= alt <= 20000.0):
        raise UserError(f"{what}: altitude {alt!r} m is not in [-1000, 20000], got {text!r}")
    return (lat, lon, alt)


def format_home(home: Sequence[float]) -> str:
    """'LAT,LON,ALT' at 1e-9 deg (0.1 mm) and 0.1 mm of altitude."""
    lat, lon, alt = home
    return f"{lat:.9f},{lon:.9f},{alt:.4f}"


@dataclass(frozen=True)
class StartPlan:
    """Where the vehicles start: the world origin, each start position (world ENU m) and home."""

    origin: tuple[float, float, float]
    origin_source: str
    start_enu_m: np.ndarray  # (count, 3)
    homes: list[tuple[float, float, float]]  # (lat deg, lon deg, alt m AMSL) per vehicle
    notes: list[str] = field(default_factory=list)


def mission_homes(
    mission,
    count: int | None,
    home: tuple[float, float, float] | None = None,
    *,
    default_home: tuple[float, float, float] = DEFAULT_HOME,
    default_name: str = DEFAULT_HOME_NAME,
) -> StartPlan:
    """Homes that put ``count`` vehicles (None: all of them, three per formation) at ``mission``'s
    start positions (a `Mission` or a `MissionPlan`) in its world frame.

    The world origin is the mission's ``[origin]``, else ``home``, else ``default_home`` (named
    ``default_name``); a home given for a mission with an ``[origin]`` is an error (``fly`` would
    use the mission's). A mission without ``[initial_positions]`` starts from the demo's
    triangle, with a note.
    """
    from gcs_formation.mission import MissionPlan, plan_of
    from gcs_formation.station.demo import homes_for  # the demo's own placement, one formula

    mission = mission if isinstance(mission, MissionPlan) else plan_of(mission)
    n_start = mission.n_vehicles
    count = n_start if count is None else count
    if not 1 <= count <= n_start:
        raise UserError(f"--count: {count} not in 1..{n_start} (the mission has {n_start} vehicles)")
    notes = []
    if mission.origin is not None:
        o = mission.origin
        if home is not None:
            raise UserError(
                f"--home: {mission.source} has an [origin] ({o.lat_deg}, {o.lon_deg}, {o.alt_m}), which is "
                "the world origin fly uses; --home only applies to missions without one"
            )
        origin, source = (o.lat_deg, o.lon_deg, o.alt_m), f"{mission.source} [origin]"
    elif home is not None:
        origin, source = home, "--home"
    else:
        origin, source = default_home, default_name
    homes, given = homes_for(mission, origin)
    if given:
        start = np.asarray(mission.initial_positions_enu, dtype=float).reshape(n_start, 3)
    else:
        from gcs_formation.station.demo import DEFAULT_START_ENU

        start = np.asarray(DEFAULT_START_ENU, dtype=float)
        notes.append(f"{mission.source} has no [initial_positions]; starting from {DEFAULT_START_ENU}")
    if mission.origin is None and np.linalg.norm(start[0]) > 1e-6:
        r1 = ", ".join(f"{v:g}" for v in start[0])
        notes.append(
            f"{mission.source} has no [origin], so fly takes R1's home as its world origin, and R1 starts "
            f"at ({r1}), not 0: fly will see every start shifted by minus that (add an [origin] to keep "
            "the positions exact)"
        )
    return StartPlan(tuple(float(v) for v in origin), source, start[:count], homes[:count], notes)


def fresh_run_dir(stem: str, now: datetime | None = None) -> Path:
    """runs/STEM-YYYYmmdd-HHMMSS (with -2, -3, ... if taken), like ``fly``'s default log directory."""
    base = Path("runs") / f"{stem}-{(now or datetime.now()).strftime('%Y%m%d-%H%M%S')}"
    p, k = base, 2
    while p.exists():
        p, k = Path(f"{base}-{k}"), k + 1
    return p


def check_executable(path: Path | str, what: str, hint: str = "") -> Path:
    """An existing, executable regular file (made absolute), or UserError naming ``what``."""
    p = Path(path).expanduser()
    hint = f" ({hint})" if hint else ""
    if not p.exists():
        raise UserError(f"{what}: no such file: {str(path)!r}{hint}")
    if p.is_dir():
        raise UserError(f"{what}: {str(path)!r} is a directory, not an executable{hint}")
    if not os.access(p, os.X_OK):
        raise UserError(f"{what}: {str(path)!r} is not executable (chmod +x it){hint}")
    return p.absolute()


class SitlExitedEarly(Exception):
    """A child exited by itself while the group was running; ``str()`` ends with its log's tail."""

    def __init__(self, label: str, pid: int, returncode: int, after_s: float, log_path: Path, tail: str):
        self.label, self.pid, self.returncode = label, pid, returncode
        self.after_s, self.log_path, self.tail = after_s, log_path, tail
        how = describe_exit(returncode)
        self.headline = f"{label} exited by itself ({how}) {after_s:.1f} s after start (pid {pid})"
        super().__init__(self.headline)

    def __str__(self) -> str:
        tail = "\n".join(f"  | {ln}" for ln in self.tail.splitlines()) or "  | (empty)"
        return f"{self.headline}; last lines of {self.log_path}:\n{tail}"


def describe_exit(returncode: int | None) -> str:
    """'code 3', 'killed by SIGKILL', or 'still running' (None)."""
    if returncode is None:
        return "still running"
    if returncode >= 0:
        return f"code {returncode}"
    try:
        return f"killed by {signal.Signals(-returncode).name}"
    except ValueError:
        return f"killed by signal {-returncode}"


def log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    """The last ``lines`` lines of a log file ('' if it cannot be read)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 16384))
            data = f.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    return "\n".join(data.splitlines()[-lines:])


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: the child gets SIGTERM when the launcher dies (even by SIGKILL)."""
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class ChildGroup:
    """N child processes: ``commands[i]`` runs in ``workdirs[i]``, output to ``workdirs[i]/log_name``.

    Each child has its own session, so a Ctrl-C at the terminal reaches only the launcher;
    ``stop`` ends each child by its PID. ``labels[i]`` names child i in reports. The children's
    environment: ``envs[i]`` (child i's whole environment) if given, else ``env``, else ours.
    """

    def __init__(
        self,
        commands: Sequence[Sequence[str]],
        workdirs: Sequence[Path],
        labels: Sequence[str],
        log_name: str,
        *,
        env: Mapping[str, str] | None = None,
        envs: Sequence[Mapping[str, str]] | None = None,
        stop_grace_s: float = STOP_GRACE_S,
    ) -> None:
        if not len(commands) == len(workdirs) == len(labels):
            raise ValueError("commands, workdirs and labels differ in length")
        if envs is not None and len(envs) != len(commands):
            raise ValueError("envs and commands differ in length")
        self.commands = [list(c) for c in commands]
        self.workdirs = [Path(w) for w in workdirs]
        self.labels = list(labels)
        self.log_paths = [w / log_name for w in self.workdirs]
        self.envs = [dict(e) for e in envs] if envs is not None else [env] * len(self.commands)
        self.stop_grace_s = stop_grace_s
        self.procs: list[subprocess.Popen] = []
        self.returncodes: list[int | None] = []
        self.signalled: list[str | None] = []  # per child: the last signal stop() sent it, if any
        self._logs: list = []
        self._started_at = 0.0

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def start(self, *, settle_s: float = 0.0, die_with_parent: bool = False) -> None:
        """Start every child (then, for ``settle_s`` wall s, watch for one exiting at once: raise
        ``SitlExitedEarly`` after stopping the others). A failure to start stops those started."""
        if self.procs:
            raise RuntimeError("already started")
        self._started_at = time.monotonic()
        preexec = _die_with_parent if die_with_parent and sys.platform.startswith("linux") else None
        try:
            for cmd, wd, log_path, label, env in zip(
                self.commands, self.workdirs, self.log_paths, self.labels, self.envs, strict=True
            ):
                try:
                    wd.mkdir(parents=True, exist_ok=True)
                    log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
                except OSError as e:
                    raise UserError(f"{label}: cannot create its working directory or log: {e}") from None
                self._logs.append(log)
                log.write(f"# {shlex.join(cmd)}\n# cwd {wd.absolute()}\n".encode())
                log.flush()
                try:
                    p = subprocess.Popen(
                        cmd, cwd=wd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                        env=env, start_new_session=True, preexec_fn=preexec,
                    )  # fmt: skip
                except OSError as e:
                    raise UserError(f"{label}: cannot start {cmd[0]!r}: {e.strerror or e}") from None
                self.procs.append(p)
            deadline = time.monotonic() + settle_s
            while time.monotonic() < deadline:
                self.poll()
                time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))
            self.poll()
        except BaseException:
            self.stop()
            raise

    def poll(self) -> None:
        """Raise ``SitlExitedEarly`` for the first child that has exited (the others keep running:
        the caller stops them)."""
        for p, label, log_path in zip(self.procs, self.labels, self.log_paths, strict=False):
            code = p.poll()
            if code is not None:
                for f in self._logs:
                    with contextlib.suppress(OSError, ValueError):
                        f.flush()
                raise SitlExitedEarly(
                    label, p.pid, code, time.monotonic() - self._started_at, log_path, log_tail(log_path)
                )

    def stop(self) -> list[int | None]:
        """SIGTERM each running child by its PID, wait up to ``stop_grace_s`` for all, SIGKILL the
        rest, reap every one; return their exit codes (negative: the signal that ended it)."""
        deadline = time.monotonic() + self.stop_grace_s
        self.signalled += [None] * (len(self.procs) - len(self.signalled))
        for k, p in enumerate(self.procs):
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
                    self.signalled[k] = "SIGTERM"
        for k, p in enumerate(self.procs):
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                    self.signalled[k] = "SIGKILL"
                p.wait()
        for f in self._logs:
            with contextlib.suppress(OSError):
                f.close()
        self._logs = []
        self.returncodes = [p.returncode for p in self.procs]
        return self.returncodes


class SitlInstances:
    """What the launcher classes share: ``self.group`` (a ``ChildGroup``, one child a vehicle),
    ``self.count``, ``self.instances`` (the autopilot's instance numbers) and ``self.sysids``,
    set by the subclass, which gives ``vehicles_arg`` (``fly --vehicles``) and ``vehicle_line``.
    """

    name = "SITL"  # "ArduCopter SITL": starts the command's output lines
    group: ChildGroup
    count: int
    instances: list[int]
    sysids: list[int]
    vehicles_arg: str

    @property
    def log_paths(self) -> list[Path]:
        return self.group.log_paths

    @property
    def pids(self) -> list[int]:
        return self.group.pids

    def fly_command(self, mission_path: Path | str) -> str:
        return f"gcs-formation fly --vehicles {self.vehicles_arg} --mission {shlex.quote(str(mission_path))}"

    def vehicle_line(self, i: int) -> str:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def start(self, *, settle_s: float = 0.0, die_with_parent: bool = False) -> Self:
        """Start every instance (not waiting for anything but, for ``settle_s``, an instance that
        exits at once: ``SitlExitedEarly``, the others stopped). ``die_with_parent``: Linux, each
        instance gets SIGTERM if this process dies (only for a process that stays in its thread)."""
        self.group.start(settle_s=settle_s, die_with_parent=die_with_parent)
        return self

    def poll(self) -> None:
        """``SitlExitedEarly`` if an instance has exited by itself."""
        self.group.poll()

    def stop(self) -> list[int | None]:
        """SIGTERM each instance by its PID, SIGKILL after the grace period; exit codes."""
        return self.group.stop()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def check_speedup(speedup: float) -> float:
    if not (isinstance(speedup, int | float) and 0.1 <= speedup <= 100.0):
        raise UserError(f"--speedup: {speedup!r} not in [0.1, 100]")
    return float(speedup)


def check_homes(homes: Sequence[Sequence[float]]) -> list[tuple[float, ...]]:
    """Each home as a float tuple, range-checked like ``--home``; UserError if there are none."""
    if not homes:
        raise UserError("no homes: nothing to start")
    out = [tuple(float(v) for v in h) for h in homes]
    for h in out:
        parse_home(format_home(h), "home")  # range checks
    return out


def add_launcher_arguments(
    p, *, log_name: str, workdir_stem: str, instance_help: str, default_home: Sequence[float]
) -> None:
    """The options every launcher command has: --mission, --count, --speedup, --workdir,
    --instance-base, --home."""
    p.add_argument("--mission", required=True, help="mission file (TOML): [initial_positions], [origin]")
    p.add_argument(
        "--count",
        type=int,
        default=None,
        help="number of instances (default: the mission's, 3 per formation)",
    )
    p.add_argument("--speedup", type=float, default=1.0, help="simulated time / wall time (default 1)")
    p.add_argument(
        "--workdir", default=None,
        help=f"DIR: instance i runs in DIR/i, its output in DIR/i/{log_name} "
        f"(default: a fresh runs/{workdir_stem}-<time>)",
    )  # fmt: skip
    p.add_argument("--instance-base", type=int, default=0, help=instance_help)
    p.add_argument(
        "--home", default=None,
        help="world origin LAT,LON,ALT for a mission without [origin] "
        f"(default {format_short(default_home)})",
    )  # fmt: skip


def format_short(home: Sequence[float]) -> str:
    return ",".join(f"{v:g}" if k == 2 else f"{v:.6f}" for k, v in enumerate(home))


def parse_launcher_args(parser, argv: Sequence[str], default_home, default_name: str):
    """(args, plan, StartPlan) from a launcher command line (``add_launcher_arguments``' options):
    the mission file read as `fly` reads it (a plan of one or several formations)."""
    from gcs_formation.mission import load_flight_plan

    args = parser.parse_args(attach_coordinate_values(argv, ("--home",)))
    home = parse_home(args.home, "--home") if args.home is not None else None
    mission = load_flight_plan(Path(args.mission))
    plan = mission_homes(mission, args.count, home, default_home=default_home, default_name=default_name)
    return args, mission, plan


def serve(
    sitl: SitlInstances, prog: str, ready: str, mission_path: Path | str, notes: Sequence[str] = ()
) -> int:
    """A launcher command's run: start, print a line per instance, ``NAME ready READY`` and the fly
    command, run until Ctrl-C / SIGTERM, stop each instance by its PID.

    0 after a signal (like the bundled ``sitl``); 1 when an instance exited by itself (reported
    with its log's end; the others are stopped).
    """
    for note in notes:
        print(f"{prog}: note: {note}", file=sys.stderr)
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            sitl.start(settle_s=SETTLE_S, die_with_parent=True)
            for i in range(sitl.count):
                print(sitl.vehicle_line(i))
            print(f"{sitl.name} ready {ready}")
            print(f"{sitl.name} fly command: {sitl.fly_command(mission_path)}", flush=True)
            while not stop.wait(0.2):
                sitl.poll()
        except SitlExitedEarly as e:
            print(f"{prog}: error: {e}", file=sys.stderr)
            _print_stopped(sitl, prog, sitl.stop())
            return 1
        _print_stopped(sitl, prog, sitl.stop())
        return 0
    finally:
        sitl.stop()  # a no-op when stopped; stops them on any other exception
        for s, h in old.items():
            signal.signal(s, h)


def _print_stopped(sitl: SitlInstances, prog: str, codes: list[int | None]) -> None:
    for i, (pid, code, sig) in enumerate(zip(sitl.pids, codes, sitl.group.signalled, strict=True)):
        how = f"stopped with {sig}" if sig else "had exited by itself"
        print(
            f"{prog}: instance {sitl.instances[i]} (sysid {sitl.sysids[i]}, pid {pid}) "
            f"{how} ({describe_exit(code)}); log {sitl.log_paths[i]}",
            file=sys.stderr,
        )
