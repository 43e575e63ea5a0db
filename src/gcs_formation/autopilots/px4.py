"""PX4 SITL instances (SIH: the simulator inside PX4, no Gazebo) from the user's own build,
at a mission's start positions, with fresh parameters each time.

Instance i (0-based vehicle index; PX4 instance N+i with N = ``instance_base``) runs in
``workdir/i``, a run directory of our own, as (AUTOPILOTS.md)::

    PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx \\
    PX4_HOME_LAT=.. PX4_HOME_LON=.. PX4_HOME_ALT=.. PX4_PARAM_MAV_SYS_ID=$((i+1)) \\
        BUILD/bin/px4 -i $((N+i)) -d -w workdir/i BUILD/etc

With the etc/ directory given (the positional argument) and ``-w``, px4 runs in ``workdir/i``
(it links ``etc`` there to BUILD/etc and keeps its parameters.bson, dataman, log/ there) rather
than in BUILD/rootfs/N, so nothing is written into the build tree (but px4's own
/tmp/px4_lock-N and /tmp/px4-sock-N). Stale parameter files in a reused ``workdir/i`` are
removed before the start: every run starts from the airframe's defaults.

It listens on UDP 18570+N+i (``fly --vehicles udpout:127.0.0.1:18570+N+i``, which speaks
first: PX4 answers the first sender) and sends ground truth (HIL_STATE_QUATERNION) from
19450+N+i to 19410+N+i. Until something talks to it, it sends to 127.0.0.1:14550. PX4 keeps
SIH's home (SIH_LOC_LAT0 / LON0 / H0) in 32-bit floats: the home actually used is the
float32-rounded one (``float32_home``), up to ~0.2 m north and ~0.04 m east of the requested
start at 47 deg; each vehicle's line says by how much.

As a library::

    with Px4Sitl(build, homes, speedup=1, workdir=d, instance_base=0) as sitl:
        sitl.pids, sitl.vehicles_arg   # started (not waited for: readiness is fly's business)
        sitl.poll()                    # raises SitlExitedEarly if an instance exited by itself

The command line (``gcs-formation px4-sitl``): ``run_cli``.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import socket
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from gcs_formation.autopilots.common import (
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
from gcs_formation.autopilots.truth import TRUTH_CSV_NAME, TruthRecorder
from gcs_formation.errors import UserError
from gcs_formation.frames import LocalTangentPlane

DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4's default home (SIH_LOC_*0, Zurich), deg, deg, m AMSL
DEFAULT_HOME_NAME = "PX4's default home (Zurich)"
AIRFRAME = 10040  # etc/init.d-posix/airframes/10040_sihsim_quadx
SIM_MODEL = "sihsim_quadx"
LOG_NAME = "px4.log"
MAX_INSTANCE = 249  # px4-rc.mavlink: 13030+N (gimbal, local) meets 13280+M (gimbal, remote) at N = 250
LOCK_FILE = "/tmp/px4_lock-{}"  # platforms/posix/src/px4/common/main.cpp: held by a running instance
SOCKET_FILE = "/tmp/px4-sock-{}"  # px4_daemon/sock_protocol.cpp: its command socket, left at SIGTERM
# Files of a previous run in a run directory: parameters (rcS imports them), the mission store.
STALE_FILES = ("parameters.bson", "parameters_backup.bson", "param_import_fail.bson", "dataman")
# The variables we set (a user's own PX4_PARAM_* pass through to every instance).
OWN_ENV = (
    "PX4_SYS_AUTOSTART", "PX4_SIMULATOR", "PX4_SIM_MODEL", "PX4_HOME_LAT", "PX4_HOME_LON", "PX4_HOME_ALT",
    "PX4_PARAM_MAV_SYS_ID", "PX4_SIM_SPEED_FACTOR",
)  # fmt: skip


def px4_ports(instance: int) -> dict[int, str]:
    """The UDP ports PX4 SITL instance N binds (etc/init.d-posix/px4-rc.mavlink, SIH)."""
    return {
        18570 + instance: "GCS link",
        14580 + instance: "offboard API link",
        14280 + instance: "payload link",
        13030 + instance: "gimbal link",
        19450 + instance: "SIH ground-truth link",
    }


def float32_home(home: Sequence[float]) -> tuple[float, float, float]:
    """The home PX4 uses for ``home``: each of lat, lon, alt rounded to the nearest float32."""
    lat, lon, alt = (float(np.float32(v)) for v in home)
    return (lat, lon, alt)


def float32_bound_enu_m(home: Sequence[float]) -> np.ndarray:
    """(east, north, up) m: the most rounding to float32 (half the spacing of neighbouring float32
    values of lat, lon, alt) can move ``home``."""
    lat, lon, alt = (float(v) for v in home)
    half = [float(np.spacing(np.float32(abs(v)))) / 2 for v in (lat, lon, alt)]
    plane = LocalTangentPlane(lat, lon, alt)
    return np.abs(plane.to_enu(lat + half[0], lon + half[1], alt + half[2]))


def instance_running(instance: int) -> int | None:
    """The pid holding PX4 instance N's lock file (a px4 server runs as instance N), else None."""
    path = LOCK_FILE.format(instance)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        # struct flock (Linux): l_type, l_whence (short), l_start, l_len (off_t), l_pid (pid_t)
        query = struct.pack("hhqqi4x", fcntl.F_WRLCK, os.SEEK_SET, 0, 0, 0)
        answer = fcntl.fcntl(fd, fcntl.F_GETLK, query)
        l_type, _, _, _, l_pid = struct.unpack("hhqqi4x", answer)
    except OSError:
        return None
    finally:
        os.close(fd)
    return None if l_type == fcntl.F_UNLCK else l_pid


def check_instances(instance_base: int, count: int) -> None:
    """UserError if an instance number is out of range, already runs, or one of its ports is taken."""
    if not 0 <= instance_base <= MAX_INSTANCE - count + 1:
        raise UserError(f"--instance-base: {instance_base} (+{count - 1}) not in 0..{MAX_INSTANCE}")
    for n in range(instance_base, instance_base + count):
        pid = instance_running(n)
        if pid is not None:
            raise UserError(
                f"--instance-base {instance_base}: PX4 instance {n} is already running (pid {pid} holds "
                f"{LOCK_FILE.format(n)}); choose another --instance-base"
            )
        for port, use in px4_ports(n).items():
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError as e:
                    raise UserError(
                        f"--instance-base {instance_base}: UDP port {port} (PX4 instance {n}'s {use}) is "
                        f"taken ({e.strerror}); choose another --instance-base"
                    ) from None


def check_build(build: Path | str) -> Path:
    """The build directory (absolute) if it holds bin/px4, etc/init.d-posix/rcS and the SIH
    quadrotor's airframe; UserError naming what is missing otherwise."""
    b = Path(build).expanduser()
    hint = "PX4's `make px4_sitl_default` makes PX4-Autopilot/build/px4_sitl_default"
    if not b.exists():
        raise UserError(f"--build: no such directory: {str(build)!r} ({hint})")
    if not b.is_dir():
        up = b.absolute().parent.parent if b.name == "px4" else None
        also = f"; for this binary: --build {up}" if up is not None else ""
        raise UserError(
            f"--build: {str(build)!r} is not a directory: give the build directory{also} ({hint})"
        )
    if not (b / "bin" / "px4").exists():
        raise UserError(f"--build: no bin/px4 in {str(build)!r} ({hint})")
    check_executable(b / "bin" / "px4", "--build", hint)
    if not (b / "etc" / "init.d-posix" / "rcS").is_file():
        raise UserError(f"--build: no etc/init.d-posix/rcS in {str(build)!r} (an incomplete build? {hint})")
    airframes = b / "etc" / "init.d-posix" / "airframes"
    if not (airframes / f"{AIRFRAME}_{SIM_MODEL}").is_file():
        raise UserError(
            f"--build: no SIH quadrotor airframe etc/init.d-posix/airframes/{AIRFRAME}_{SIM_MODEL} in "
            f"{str(build)!r} (a build without SIH?)"
        )
    return b.absolute()


class Px4Sitl(SitlInstances):
    """N PX4 SITL SIH processes (N = len(homes)), one run directory each, stopped by PID.

    ``homes``: the requested (lat deg, lon deg, alt m AMSL) per vehicle, e.g.
    ``mission_homes(...).homes``; ``homes_used``: as PX4 keeps them (float32). ``fly_origin``:
    the world origin ``fly`` will use (the mission's ``[origin]``), None for a mission without
    one (``fly`` then takes R1's home, as PX4 keeps it); only for ``fly_starts_enu``.
    ``params``: PX4 parameters for every instance (``PX4_PARAM_NAME=value``). Bad input raises
    ``UserError`` here, before anything starts.
    """

    name = "PX4 SITL"

    def __init__(
        self,
        build: Path | str,
        homes: Sequence[Sequence[float]],
        speedup: float = 1.0,
        workdir: Path | str | None = None,
        instance_base: int = 0,
        *,
        fly_origin: Sequence[float] | None = None,
        params: Mapping[str, float | int | str] | None = None,
        env: Mapping[str, str] | None = None,
        stop_grace_s: float = STOP_GRACE_S,
        record_truth: bool = False,
    ) -> None:
        self.build = check_build(build)
        self.binary = self.build / "bin" / "px4"
        self.homes = check_homes(homes)
        self.homes_used = [float32_home(h) for h in self.homes]
        self.speedup = check_speedup(speedup)
        self.count = len(self.homes)
        check_instances(instance_base, self.count)
        self.instance_base = instance_base
        self.fly_origin = tuple(float(v) for v in fly_origin) if fly_origin is not None else None
        self.params = {str(k): str(v) for k, v in (params or {}).items()}
        self.workdir = Path(workdir) if workdir is not None else fresh_run_dir("px4-sitl")
        self.sysids = [i + 1 for i in range(self.count)]
        self.instances = [instance_base + i for i in range(self.count)]
        self.ports = [18570 + n for n in self.instances]
        self.truth_ports = [(19450 + n, 19410 + n) for n in self.instances]
        self.workdirs = [(self.workdir / str(i)).absolute() for i in range(self.count)]
        # SIH's ground truth, one CSV per vehicle in its run directory (autopilots/truth.py).
        self.truth = (
            TruthRecorder([dst for _, dst in self.truth_ports], [wd / TRUTH_CSV_NAME for wd in self.workdirs])
            if record_truth
            else None
        )
        self.commands = [self.command(i) for i in range(self.count)]
        base_env = dict(os.environ if env is None else env)
        for k in OWN_ENV:
            base_env.pop(k, None)
        self.envs = [{**base_env, **self.px4_env(i)} for i in range(self.count)]
        # A previous run's files in the run directories, which start() removes (fresh parameters).
        self.stale = [wd / name for wd in self.workdirs for name in STALE_FILES if (wd / name).is_file()]
        self.group = ChildGroup(
            self.commands,
            self.workdirs,
            [f"PX4 instance {n} (sysid {i + 1})" for i, n in enumerate(self.instances)],
            LOG_NAME,
            envs=self.envs,
            stop_grace_s=stop_grace_s,
        )

    def command(self, i: int) -> list[str]:
        """Vehicle i's command line: daemon mode, our run directory, the build's etc/."""
        return [
            str(self.binary),
            "-i",
            str(self.instances[i]),
            "-d",
            "-w",
            str(self.workdirs[i]),
            str(self.build / "etc"),
        ]

    def px4_env(self, i: int) -> dict[str, str]:
        """The PX4_* variables of vehicle i (AUTOPILOTS.md); the home given exactly as a float32."""
        lat, lon, alt = self.homes_used[i]
        env = {
            "PX4_SYS_AUTOSTART": str(AIRFRAME),
            "PX4_SIMULATOR": "sihsim",
            "PX4_SIM_MODEL": SIM_MODEL,
            "PX4_HOME_LAT": repr(lat),
            "PX4_HOME_LON": repr(lon),
            "PX4_HOME_ALT": repr(alt),
            "PX4_PARAM_MAV_SYS_ID": str(self.sysids[i]),
        }
        if self.speedup != 1.0:  # rcS then also lengthens the link-loss timeouts by this factor
            env["PX4_SIM_SPEED_FACTOR"] = f"{self.speedup:g}"
        env.update({f"PX4_PARAM_{k}": v for k, v in self.params.items()})
        return env

    def home_offsets_enu(self) -> np.ndarray:
        """(count, 3) m: each home used (float32) minus the one requested, ENU at the requested one."""
        return np.array(
            [LocalTangentPlane(*h).to_enu(*u) for h, u in zip(self.homes, self.homes_used, strict=True)]
        )

    def fly_starts_enu(self) -> np.ndarray:
        """(count, 3) m: the start positions as ``fly`` will see them (its world frame: ``fly_origin``,
        else R1's home as PX4 keeps it)."""
        plane = LocalTangentPlane(*(self.fly_origin or self.homes_used[0]))
        return np.array([plane.to_enu(*u) for u in self.homes_used])

    @property
    def vehicles_arg(self) -> str:
        """``fly --vehicles``: one ``udpout:`` per instance, to the port it listens on."""
        return ",".join(f"udpout:127.0.0.1:{p}" for p in self.ports)

    def start(self, *, settle_s: float = 0.0, die_with_parent: bool = False) -> Px4Sitl:
        """Remove a previous run's parameter files and mission store from the run directories
        (``STALE_FILES``, also any that appeared since ``stale`` was listed), then start every
        instance (``SitlInstances.start``)."""
        for wd in self.workdirs:
            for name in STALE_FILES:
                with contextlib.suppress(FileNotFoundError, IsADirectoryError):
                    (wd / name).unlink()
        if self.truth is not None:
            self.truth.start()  # listening before PX4 sends
        try:
            return super().start(settle_s=settle_s, die_with_parent=die_with_parent)
        except BaseException:
            if self.truth is not None:
                self.truth.stop()
            raise

    def stop(self) -> list[int | None]:
        """``SitlInstances.stop``, then remove the command socket each of our instances leaves in
        /tmp (unless another px4 runs as that instance by now)."""
        codes = super().stop()
        if self.truth is not None:
            self.truth.stop()
        for n, code in zip(self.instances, codes, strict=False):
            if code is not None and instance_running(n) is None:
                with contextlib.suppress(OSError):
                    if Path(SOCKET_FILE.format(n)).is_socket():
                        os.unlink(SOCKET_FILE.format(n))
        return codes

    def vehicle_line(self, i: int) -> str:
        """The key=value line announcing vehicle i: the home requested, the one PX4 uses (float32),
        their difference and the start position fly will see (m, ENU), its ports."""
        pid = self.pids[i] if i < len(self.pids) else "none"
        off = self.home_offsets_enu()[i]
        start = self.fly_starts_enu()[i]
        src, dst = self.truth_ports[i]
        return (
            f"{self.name} vehicle sysid={self.sysids[i]} instance={self.instances[i]} pid={pid} "
            f"home={format_home(self.homes[i])} home_used={format_home(self.homes_used[i])} "
            f"float32_offset_enu_m={_vec(off)} fly_start_enu_m={_vec(start)} "
            f"port=127.0.0.1:{self.ports[i]} truth=127.0.0.1:{src}->127.0.0.1:{dst} "
            f"workdir={self.workdirs[i]} log={self.log_paths[i]}"
        )


def _vec(v: Sequence[float]) -> str:
    return ",".join(f"{x + 0.0:.3f}" for x in np.round(np.asarray(v, dtype=float), 3))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gcs-formation px4-sitl",
        description="Start PX4 SITL SIH instances (your own PX4 build) at a mission's start positions, "
        "with fresh parameters; Ctrl-C or SIGTERM stops them.",
    )
    p.add_argument(
        "--build", required=True,
        help="the PX4 SITL build directory (PX4-Autopilot/build/px4_sitl_default, with bin/px4 and etc/)",
    )  # fmt: skip
    add_launcher_arguments(
        p, log_name=LOG_NAME, workdir_stem="px4-sitl", default_home=DEFAULT_HOME,
        instance_help="instance i is PX4's -i N+i: it listens on UDP 18570+N+i (default 0)",
    )  # fmt: skip
    p.add_argument(
        "--truth", action="store_true",
        help=f"record SIH's ground truth (HIL_STATE_QUATERNION on 19410+N+i) to DIR/i/{TRUTH_CSV_NAME}",
    )  # fmt: skip
    return p


def run_cli(argv: Sequence[str]) -> int:
    """``gcs-formation px4-sitl ...``: start, print, run until Ctrl-C / SIGTERM, stop by PID.

    0 after a signal; 1 when an instance exited by itself (the others are stopped); bad input
    raises ``UserError`` (exit 2) before anything starts.
    """
    args, mission, plan = parse_launcher_args(build_parser(), argv, DEFAULT_HOME, DEFAULT_HOME_NAME)
    fly_origin = plan.origin if mission.origin is not None else None
    sitl = Px4Sitl(
        args.build,
        plan.homes,
        args.speedup,
        args.workdir,
        args.instance_base,
        fly_origin=fly_origin,
        record_truth=args.truth,
    )
    worst = float(np.max(np.linalg.norm(sitl.home_offsets_enu(), axis=1)))
    ready = (
        f"count={sitl.count} speedup={sitl.speedup:g} instance_base={sitl.instance_base} "
        f"workdir={sitl.workdir.absolute()} origin={format_home(plan.origin)} "
        f"float32_offset_max_m={worst:.3f}"
    )
    notes = list(plan.notes)
    notes.append(
        f"PX4 keeps its home in float32: the homes used are up to {worst:.3f} m from the start positions "
        "asked for (home_used, float32_offset_enu_m); fly will see the starts at fly_start_enu_m"
    )
    for wd in sitl.workdirs:
        names = [p.name for p in sitl.stale if p.parent == wd]
        if names:
            notes.append(f"removing {', '.join(names)} of a previous run from {wd} (fresh parameters)")
    return serve(sitl, "px4-sitl", ready, args.mission, notes)
