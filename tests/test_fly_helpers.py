"""Helpers for the flight tests (no tests here): the bundled SITL as a subprocess, an independent
pymavlink listener on the SITL's telemetry, and a UDP relay that can cut one vehicle's link."""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import io
import math
import queue
import random
import re
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_formation.figures import SPEC6_FINAL_XY  # noqa: F401 - SPEC §6's final x-y, for the tests
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station
from gcs_formation.station.status import StatusLine
from gcs_formation.station.status import error_norms as norms  # noqa: F401 - likewise

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
ORIGIN = (-35.363261, 149.165230, 584.0)
SPEEDUP = 10.0


def paper_homes() -> str:
    """--homes value putting the vehicles at paper.toml's initial positions around ORIGIN."""
    from gcs_formation.mission import load_mission
    from gcs_formation.station.demo import homes_for

    homes, _ = homes_for(load_mission(PAPER), ORIGIN)
    return ";".join(f"{a:.9f},{b:.9f},{c:.3f}" for a, b, c in homes)


def until(pred, timeout_s: float, what: str, poll_s: float = 0.002) -> None:
    """Block until ``pred()`` holds, polling; AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


async def wait_until(pred, timeout_s: float, what: str, poll_s: float = 0.005) -> None:
    """``until`` inside an event loop: the flight under test keeps running while it polls."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(poll_s)


WELLKNOWN_LOCK = Path(tempfile.gettempdir()) / "gcs-formation-wellknown-ports.lock"


@contextlib.contextmanager
def wellknown_ports_lock(wait_s: float = 120.0, what: str = "ports 14550-14570"):
    """Hold the lock that serialises the tests using 14550-14570 (waiting up to ``wait_s``,
    else skip): two processes can bind one UDP port with SO_REUSEADDR and steal traffic."""
    import pytest

    with open(WELLKNOWN_LOCK, "w") as f:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    pytest.skip(f"another test holds {WELLKNOWN_LOCK} ({what})")
                time.sleep(0.2)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def skip_if_bound(port: int, what: str, kind: int = socket.SOCK_DGRAM) -> None:
    """Skip the test if anything is bound to 127.0.0.1:``port`` (``what`` names its use)."""
    import pytest

    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))  # no SO_REUSEADDR: fails if anyone is bound there
    except OSError as e:
        pytest.skip(f"{what} port {port} is taken ({e.strerror}): another SITL or ground station runs here")
    finally:
        s.close()


def free_out_base() -> int:
    """A base port Q with Q, Q+10, Q+20 free for UDP (outside 14540-14580)."""
    rng = random.Random()
    for _ in range(200):
        q = rng.randrange(20000, 40000)
        socks = []
        try:
            for i in range(3):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", q + 10 * i))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        return q
    raise RuntimeError("no free UDP base port found")


class SitlProcess:
    """`python -m sitl` with ephemeral listen ports; ``out_base`` sends telemetry to Q+10i too."""

    def __init__(
        self,
        flavour: str = "ardupilot",
        *,
        count: int = 3,
        speedup: float = SPEEDUP,
        homes: str | None = None,
        out_base: int = 0,
        extra: tuple[str, ...] = (),
    ) -> None:
        self.args = [
            sys.executable, "-m", "sitl", "--count", str(count), "--flavour", flavour,
            "--speedup", f"{speedup:g}", "--base-port", "0", "--out-base", str(out_base), *extra,
        ]  # fmt: skip
        if homes is not None:
            self.args.append(f"--homes={homes}")
        self.proc: subprocess.Popen | None = None
        self.ports: list[int] = []
        self.stderr = ""

    def __enter__(self) -> SitlProcess:
        self.proc = subprocess.Popen(
            self.args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(x) for x in self.proc.stdout], daemon=True).start()
        deadline = time.monotonic() + 15
        while True:
            line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
            m = re.search(r"listen=127\.0\.0\.1:(\d+)", line)
            if m:
                self.ports.append(int(m.group(1)))
            if line.startswith("SITL ready"):
                return self

    def __exit__(self, *exc: object) -> None:
        p = self.proc
        if p is not None and p.poll() is None:
            p.terminate()  # the process this helper started, by its PID
            try:
                _, self.stderr = p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()

    def udpout(self, i: int) -> str:
        return f"udpout:127.0.0.1:{self.ports[i]}"


@dataclass
class VehicleView:
    """What the independent listener last heard from one system id."""

    armed: bool | None = None
    custom_mode: int | None = None
    landed_state: int | None = None
    relative_alt_m: float | None = None
    armed_ever: bool = False
    history: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
    # (time_boot_s, lat deg, lon deg, alt m AMSL, vx m/s north, vy m/s east)


class Watcher:
    """Independent listener (pymavlink parser, its own sockets) on the SITL's out ports Q+10i."""

    def __init__(self, out_base: int, count: int = 3) -> None:
        self.socks = []
        for i in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", out_base + 10 * i))
            self.socks.append(s)
        self.views: dict[int, VehicleView] = {i + 1: VehicleView() for i in range(count)}
        self._parsers = [mavlink2.MAVLink(None) for _ in self.socks]
        self.sources: dict[int, tuple[str, int]] = {}  # socket index -> the vehicle's telemetry source
        for p in self._parsers:
            p.robust_parsing = True
        self._stop = threading.Event()
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Watcher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        for s in self.socks:
            s.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select(self.socks, [], [], 0.1)
            for s in ready:
                data, addr = s.recvfrom(65536)
                i = self.socks.index(s)
                self.sources[i] = addr
                for m in self._parsers[i].parse_buffer(data) or []:
                    self._note(m)

    def send(self, i: int, msg) -> None:
        """Send ``msg`` (a pymavlink message, system 254) to vehicle ``i`` (0-based) on its own
        telemetry socket, as a second ground station would: not through the station's link."""
        mav = mavlink2.MAVLink(None, srcSystem=254, srcComponent=190)
        self.socks[i].sendto(msg.pack(mav), self.sources[i])

    def _note(self, m) -> None:
        v = self.views.get(m.get_srcSystem())
        if v is None or m.get_srcComponent() != 1:
            return
        t = m.get_type()
        with self._cv:
            if t == "HEARTBEAT":
                v.armed = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                v.armed_ever |= v.armed
                v.custom_mode = m.custom_mode
            elif t == "EXTENDED_SYS_STATE":
                v.landed_state = m.landed_state
            elif t == "GLOBAL_POSITION_INT":
                if m.lat == 0 and m.lon == 0:
                    return  # no fix yet: ArduCopter (and the emulator's ArduPilot flavour) send 0, 0
                v.relative_alt_m = m.relative_alt * 1e-3
                v.history.append(
                    (
                        m.time_boot_ms * 1e-3,
                        m.lat * 1e-7,
                        m.lon * 1e-7,
                        m.alt * 1e-3,
                        m.vx * 0.01,
                        m.vy * 0.01,
                    )
                )
            self._cv.notify_all()

    def wait(self, pred, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not pred(self.views):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}: {self.views}")
                self._cv.wait(left)

    def sim_time_s(self, sysids=(1, 2, 3)) -> float:
        """The vehicles' clock (time_boot, simulated s) as last heard: the least over ``sysids``
        (-inf before every one has sent a position)."""
        with self._cv:
            return min((self.views[i].history[-1][0] if self.views[i].history else -math.inf) for i in sysids)

    def wait_sim_time(self, t_s: float, timeout_s: float, what: str, sysids=(1, 2, 3)) -> None:
        """Until every vehicle in ``sysids`` has reported a clock (simulated s) of at least ``t_s``."""
        assert math.isfinite(t_s), f"no telemetry heard yet to count {what} from"
        self.wait(lambda v: all(v[i].history and v[i].history[-1][0] >= t_s for i in sysids), timeout_s, what)

    def all_landed_disarmed(self, sysids=(1, 2, 3)) -> bool:
        return all(
            self.views[i].armed is False
            and self.views[i].landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
            and self.views[i].relative_alt_m is not None
            and self.views[i].relative_alt_m < 0.05
            for i in sysids
        )

    def wait_all_landed(self, timeout_s: float = 20.0, sysids=(1, 2, 3)) -> None:
        self.wait(lambda _v: self.all_landed_disarmed(sysids), timeout_s, "every vehicle landed and disarmed")


class Relay:
    """UDP relay station <-> vehicle: the station talks to ``port``; ``drop_down`` drops what the
    vehicle sends, ``drop_up`` what the station sends (a radio link going bad), ``drop_up_ids``
    the station's datagrams that start with a MAVLink 2 message of one of these ids."""

    def __init__(self, vehicle_port: int) -> None:
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", 0))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.port = self.a.getsockname()[1]
        self.station: tuple[str, int] | None = None
        self.drop_down = False
        self.drop_up = False
        self.drop_up_ids: frozenset[int] = frozenset()
        self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Relay:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.a.close()
        self.b.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.a, self.b], [], [], 0.1)
            for s in ready:
                data, addr = s.recvfrom(65536)
                if s is self.a:
                    self.station = addr
                    if self.drop_up or _msgid(data) in self.drop_up_ids:
                        self.dropped += 1
                    else:
                        self.b.sendto(data, self.vehicle)
                elif self.station is not None:
                    if self.drop_down:
                        self.dropped += 1
                    else:
                        self.a.sendto(data, self.station)


def _msgid(datagram: bytes) -> int | None:
    """The message id of a MAVLink 2 frame at the start of ``datagram`` (bytes 7-9, LE)."""
    if len(datagram) < 10 or datagram[0] != 0xFD:
        return None
    return int.from_bytes(datagram[7:10], "little")


def phase_end_errors(csv_path: Path, boundaries=(5.0, 15.0, 20.0)) -> list[tuple[float, np.ndarray]]:
    """(t, q_d - q) of the last logged tick before each phase boundary (angles wrapped)."""
    from gcs_formation.formation import wrap_angle
    from gcs_formation.logs import read_formation_csv

    log = read_formation_csv(csv_path)
    out = []
    for b in boundaries:
        k = int(np.flatnonzero(log.t < b)[-1])
        e = log.q_d[k] - log.q[k]
        e[6:9] = wrap_angle(e[6:9])
        out.append((float(log.t[k]), e))
    return out


def enu_of(history_row, origin=ORIGIN) -> np.ndarray:
    from gcs_formation.frames import LocalTangentPlane

    _, lat, lon, alt, _, _ = history_row
    return LocalTangentPlane(*origin).to_enu(lat, lon, alt)


def speed_xy(history_row) -> float:
    return math.hypot(history_row[4], history_row[5])


@dataclass
class Px4Launch:
    """One vehicle's launch as a .tlog records it, in file order (indices into the log): what
    the station sent (src 255, to ``system_id``) and what the vehicle said back."""

    first_setpoint: int | None = None  # first SET_POSITION_TARGET_LOCAL_NED to it
    setpoints_before_offboard: int = 0
    offboard_command: int | None = None  # DO_SET_MODE OFFBOARD (param2 6)
    offboard_ack: int | None = None  # its COMMAND_ACK ACCEPTED
    offboard_heartbeat: int | None = None  # first HEARTBEAT showing OFFBOARD
    arm_command: int | None = None  # COMPONENT_ARM_DISARM(1)
    climb_start: int | None = None  # first trajectory point (3072) after arming
    climb_points_ned_m: list[tuple[float, float, float]] = field(default_factory=list)  # 3072s
    # the position hold (3576) at the climb's end, if the station had not taken over by then
    hold_target_ned_m: tuple[float, float, float] | None = None
    at_altitude: int | None = None  # first GLOBAL_POSITION_INT >= 95 % of the take-off altitude
    nav_takeoff_sent: bool = False
    modes: set[str] = field(default_factory=set)  # every mode its HEARTBEATs showed
    climb_modes: set[str] = field(default_factory=set)  # HEARTBEAT modes from arming to at_altitude
    climb: list[tuple[float, float]] = field(default_factory=list)  # (relative alt m, vz up m/s)
    # from arming to the first formation setpoint (3079 after the climb) or the log's end


def px4_launch(tlog_path: Path, system_id: int, altitude_m: float = 2.0) -> Px4Launch:
    """Read one PX4 vehicle's launch from a .tlog (the order the station saw and sent it)."""
    from pymavlink import mavutil

    from gcs_formation.vehicles.flavours import PX4

    r = Px4Launch()
    log = mavutil.mavlink_connection(str(tlog_path))
    i = -1
    formation = False
    while (m := log.recv_match()) is not None:
        i += 1
        t, src = m.get_type(), m.get_srcSystem()
        if src == 255 and getattr(m, "target_system", None) == system_id:
            if t == "SET_POSITION_TARGET_LOCAL_NED":
                if r.first_setpoint is None:
                    r.first_setpoint = i
                if r.offboard_command is None:
                    r.setpoints_before_offboard += 1
                armed = r.arm_command is not None
                formation |= r.climb_start is not None and m.type_mask == 3079
                if armed and not formation and m.type_mask == 3072:
                    r.climb_start = i if r.climb_start is None else r.climb_start
                    r.climb_points_ned_m.append((m.x, m.y, m.z))
                if armed and not formation and m.type_mask == 3576 and r.hold_target_ned_m is None:
                    r.hold_target_ned_m = (m.x, m.y, m.z)
            elif t == "COMMAND_LONG":
                if (
                    m.command == mavlink2.MAV_CMD_DO_SET_MODE
                    and int(m.param2) == 6
                    and r.offboard_command is None
                ):
                    r.offboard_command = i
                elif (
                    m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
                    and m.param1 == 1
                    and r.arm_command is None
                ):
                    r.arm_command = i
                r.nav_takeoff_sent |= m.command == mavlink2.MAV_CMD_NAV_TAKEOFF
        elif src == system_id and m.get_srcComponent() == 1:
            if t == "HEARTBEAT":
                mode = PX4.mode_name(m.custom_mode)
                r.modes.add(mode)
                if mode == "OFFBOARD" and r.offboard_heartbeat is None:
                    r.offboard_heartbeat = i
                if r.arm_command is not None and r.at_altitude is None:
                    r.climb_modes.add(mode)
            elif t == "COMMAND_ACK" and m.command == mavlink2.MAV_CMD_DO_SET_MODE and r.offboard_ack is None:
                if r.offboard_command is not None and m.result == mavlink2.MAV_RESULT_ACCEPTED:
                    r.offboard_ack = i
            elif t == "GLOBAL_POSITION_INT" and r.arm_command is not None and not formation:
                h = m.relative_alt * 1e-3
                r.climb.append((h, -m.vz * 0.01))
                if h >= 0.95 * altitude_m and r.at_altitude is None:
                    r.at_altitude = i
    return r


def assert_px4_offboard_launch(r: Px4Launch, altitude_m: float = 2.0) -> None:
    """The classic offboard launch: setpoints streaming, then OFFBOARD (acknowledged and seen),
    then arm, then a climb in OFFBOARD (trajectory points, then a position hold at the altitude;
    never NAV_TAKEOFF / AUTO.TAKEOFF)."""
    assert r.first_setpoint is not None and r.offboard_command is not None, r
    assert r.first_setpoint < r.offboard_command and r.setpoints_before_offboard >= 3, r
    assert r.offboard_command < r.offboard_ack < r.offboard_heartbeat < r.arm_command, r
    assert r.arm_command < r.climb_start < r.at_altitude, r
    xy = {(round(x, 3), round(y, 3)) for x, y, _ in r.climb_points_ned_m}
    assert len(xy) == 1, xy  # straight up
    z = [p[2] for p in r.climb_points_ned_m]
    assert z == sorted(z, reverse=True) and z[-1] >= -altitude_m - 0.01, z  # only up, never past
    if r.hold_target_ned_m is not None:
        assert r.hold_target_ned_m[:2] == r.climb_points_ned_m[0][:2]
        assert abs(r.hold_target_ned_m[2] + altitude_m) < 0.05, r.hold_target_ned_m  # above home
    assert not r.nav_takeoff_sent
    assert "AUTO.TAKEOFF" not in r.modes, r.modes
    assert r.climb_modes == {"OFFBOARD"}, r.climb_modes


class FlyProcess:
    """`gcs-formation fly --vehicles VEHICLES --mission PAPER --log LOG_DIR [extra]` as a child
    process, its stderr read line by line in a thread; killed by its PID on exit if still running."""

    def __init__(self, vehicles: str, log_dir: Path, *extra: str) -> None:
        self.args = [
            sys.executable, "-m", "gcs_formation.cli", "fly", "--vehicles", vehicles,
            "--mission", str(PAPER), "--log", str(log_dir), *extra,
        ]  # fmt: skip
        self.proc: subprocess.Popen | None = None
        self.err_lines: list[str] = []
        self._lines: queue.Queue[str] = queue.Queue()
        self.stdout = ""

    def __enter__(self) -> FlyProcess:
        self.proc = subprocess.Popen(
            self.args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self._reader = threading.Thread(target=self._pump, daemon=True)
        self._reader.start()
        return self

    def _pump(self) -> None:
        for line in self.proc.stderr:
            self.err_lines.append(line)
            self._lines.put(line)

    def wait_for(self, text: str, timeout_s: float) -> None:
        """Until a stderr line contains ``text`` (queue.Empty after ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while text not in self._lines.get(timeout=max(0.01, deadline - time.monotonic())):
            pass

    def finish(self, timeout_s: float = 30.0) -> int:
        """Wait for the exit; the return code (stdout kept in ``stdout``)."""
        self.proc.wait(timeout=timeout_s)
        self._reader.join(5)
        self.stdout = self.proc.stdout.read()
        return self.proc.returncode

    @property
    def stderr(self) -> str:
        return "".join(self.err_lines)

    def __exit__(self, *exc: object) -> None:
        p = self.proc
        if p is not None and p.poll() is None:
            p.kill()  # the process this helper started, by its PID
            p.communicate()


@contextlib.contextmanager
def r2_behind_a_relay(speedup: float):
    """The paper's three bundled SITL vehicles at ``speedup``, a ``Watcher`` on their own telemetry
    and R2's link through a ``Relay`` (cut it with ``relay.drop_up = relay.drop_down = True``):
    (sitl, watcher, relay). The link-loss and regroup flights' rig."""
    q = free_out_base()
    with (
        SitlProcess(homes=paper_homes(), out_base=q, speedup=speedup) as sitl,
        Watcher(q) as watcher,
        Relay(sitl.ports[1]) as relay,
    ):
        yield sitl, watcher, relay


def r2_relayed_station(sitl: SitlProcess, relay: Relay, log_dir: Path, status=None, **config):
    """A ``Station`` flying paper.toml in ``ORIGIN``'s frame over udpout links, R2's through
    ``relay``; ``config``: ``FlightConfig`` fields; ``status``: the status line's stream."""
    eps = [
        parse_connection_string(s) for s in (sitl.udpout(0), f"udpout:127.0.0.1:{relay.port}", sitl.udpout(2))
    ]
    cfg = FlightConfig(origin=ORIGIN, **config)
    return Station(
        load_mission(PAPER),
        eps,
        log_dir,
        cfg,
        StatusLine(io.StringIO() if status is None else status, tty=False),
    )
