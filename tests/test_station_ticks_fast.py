"""The tick's lean path (station/ticks.py ``_lean_tick``: one formation without obstacles, on plain
floats up to the last setpoint) sends what the general path sends and logs what it logs: three
vehicles on real UDP sockets on 127.0.0.1 stream telemetry to a station's links; for random
positions and velocities the same tick is run on both paths and the setpoints the vehicles
receive, the command and the log view are compared bit for bit. And the tick's accounting: the
critical path (to the last setpoint) and what came after it, both recorded."""

from __future__ import annotations

import asyncio
import io
import math
import random
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_link_peer import async_test

from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station
from gcs_formation.station.status import StatusLine

ROOT = Path(__file__).resolve().parents[1]
LAT, LON, ALT = -35.363261, 149.165230, 584.0
START = ((0.0, 0.0, 2.0), (3.0, 0.0, 2.0), (0.0, 3.0, 2.0))
SETPOINT = mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED


class Vehicles:
    """Three scripted vehicles (system ids 1-3), each a UDP socket talking to one station link."""

    def __init__(self, ports: list[int]) -> None:
        self.plane = LocalTangentPlane(LAT, LON, ALT)
        self.socks, self.mavs, self.parsers = [], [], []
        for sid in (1, 2, 3):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            self.socks.append(s)
            self.mavs.append(mavlink2.MAVLink(None, srcSystem=sid, srcComponent=1))
            p = mavlink2.MAVLink(None)
            p.robust_parsing = True
            self.parsers.append(p)
        self.addrs = [("127.0.0.1", p) for p in ports]
        self.t_ms = 0

    def send(self, i: int, *msgs) -> None:
        m = self.mavs[i]
        buf = b""
        for msg in msgs:
            buf += msg.pack(m)
            m.seq = (m.seq + 1) & 0xFF
        self.socks[i].sendto(buf, self.addrs[i])

    def heartbeat(self, i: int, armed: bool):
        return self.mavs[i].heartbeat_encode(2, 3, 129 if armed else 1, 4, 4)  # ArduCopter GUIDED

    def position(self, i: int, enu, vel_enu):
        lat, lon, alt = (float(c) for c in self.plane.to_geodetic(enu))
        ve, vn, vu = vel_enu
        return self.mavs[i].global_position_int_encode(
            self.t_ms, round(lat * 1e7), round(lon * 1e7), int(alt * 1000), int(enu[2] * 1000),
            round(vn * 100), round(ve * 100), round(-vu * 100), 0,
        )  # fmt: skip

    async def setpoints(self) -> list:
        """The next SET_POSITION_TARGET_LOCAL_NED each vehicle receives (nothing else arrives
        between: the station's heartbeats are off)."""
        loop = asyncio.get_running_loop()
        out = []
        for s, p in zip(self.socks, self.parsers, strict=True):
            while True:
                data = await asyncio.wait_for(loop.sock_recv(s, 4096), 5.0)
                msgs = [m for m in p.parse_buffer(data) or [] if m.get_msgId() == SETPOINT]
                if msgs:
                    out.append(msgs[-1])
                    break
        return out

    def close(self) -> None:
        for s in self.socks:
            s.close()


async def _until(cond, what: str, timeout_s: float = 5.0) -> None:
    """Wait for ``cond()`` (polled each turn of the loop), failing after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.002)


async def _station(tmp_path: Path, cfg: FlightConfig) -> tuple[Station, Vehicles]:
    mission = load_mission(ROOT / "configs" / "paper.toml")
    eps = [parse_connection_string("udpin:127.0.0.1:0") for _ in range(3)]
    st = Station(mission, eps, tmp_path, cfg, StatusLine(io.StringIO(), tty=False))
    connecting = asyncio.ensure_future(st.connect())
    await _until(lambda: len(st.links) == 3 and all(lk.local_address for lk in st.links), "the links")
    vs = Vehicles([lk.local_address[1] for lk in st.links])
    while not connecting.done():
        for i in range(3):
            vs.send(i, vs.heartbeat(i, armed=False))
        await asyncio.wait({connecting}, timeout=0.05)
    await connecting
    for link in st.links:
        link.set_heartbeat_rate(0)  # only setpoints go to the vehicles
    for v in st.vehicles:
        v.set_frame(vs.plane)
    return st, vs


async def _state(st: Station, vs: Vehicles, rng: random.Random) -> None:
    """Every vehicle armed in GUIDED at a random position and velocity near its start, heard."""
    vs.t_ms += 20
    for i in range(3):
        e, n, u = START[i]
        pos = (e + rng.uniform(-1.5, 1.5), n + rng.uniform(-1.5, 1.5), u + rng.uniform(-0.5, 1.5))
        vel = tuple(rng.uniform(-2.0, 2.0) for _ in range(3))
        vs.send(i, vs.heartbeat(i, armed=True), vs.position(i, pos, vel))
    t_ms = vs.t_ms
    await _until(
        lambda: all(
            v.armed and (g := v.global_position.value) is not None and g.time_boot_ms == t_ms
            for v in st.vehicles
        ),
        "the vehicles' state",
    )


def _fields(m) -> tuple:
    return (m.type_mask, m.coordinate_frame, m.target_system, m.target_component,
            m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate)  # fmt: skip


def _same_array(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


CONFIGS = {
    "default": {},
    "no braking curve": {"braking_accel_m_s2": None},
    "no feed-forward": {"accel_feedforward": False},
    "lead, slow": {"lead_s": 0.1, "lookahead_s": 0.05, "max_speed_m_s": 0.5},
}


@pytest.mark.parametrize("name", list(CONFIGS))
@async_test
async def test_the_lean_tick_sends_and_logs_what_the_general_tick_does(tmp_path, name):
    st, vs = await _station(tmp_path, FlightConfig(**CONFIGS[name]))
    rng = random.Random(name)
    try:
        ticks = st.ticks
        ticks._start()
        st.clock.start(time.monotonic())
        ticks.drag = [0.0, 0.3, 1.1] if name == "default" else [0.0, 0.0, 0.0]
        end = st.mission.end_s
        lean_calls = []
        lean_tick = ticks._lean_tick
        ticks._lean_tick = lambda *a: lean_calls.append(a) or lean_tick(*a)
        clamped = 0
        for k in range(12):
            await _state(st, vs, rng)
            now = time.monotonic()
            t = (end + 2.0) * k / 11  # through every phase, and past the end
            outs, sent, logged = [], [], []
            for lean in (True, False):
                ticks.lean = lean
                ticks._logged_t = -math.inf
                out = ticks.fly_tick(t, now)
                sent.append([_fields(m) for m in await vs.setpoints()])
                outs.append(out)
                logged.append(ticks._x_now.copy())
            assert sent[0] == sent[1], (name, k, t)
            a, b = outs
            assert a.t_s == b.t_s and a.reference.phase_index == b.reference.phase_index
            for f in ("q_d", "qdot_d", "qddot_d"):
                assert _same_array(getattr(a.reference, f), getattr(b.reference, f)), f
            assert _same_array(a.q, b.q) and _same_array(a.error, b.error)
            ca, cb = a.command, b.command
            assert _same_array(ca.velocity_enu, cb.velocity_enu) and _same_array(ca.accel_enu, cb.accel_enu)
            assert ca.clamped == cb.clamped and ca.correction_scale == cb.correction_scale
            for f in ("xdot_d", "q", "error"):
                assert _same_array(getattr(ca.control, f), getattr(cb.control, f)), f
            assert (ca.control.saturated, ca.control.speed_scale, ca.control.degenerate) == (
                cb.control.saturated, cb.control.speed_scale, cb.control.degenerate,
            )  # fmt: skip
            assert _same_array(logged[0], logged[1])
            clamped += ca.clamped or ca.control.saturated
        assert len(lean_calls) == 12  # the lean path flew every first tick, and only those
        if name == "lead, slow":
            assert clamped  # the speed limit acted on some
    finally:
        vs.close()
        await st._close()


@async_test
async def test_a_tick_records_its_critical_path_and_what_came_after(tmp_path):
    """``sent_at`` is taken after the last setpoint, on both paths; the loop's figures (the
    critical path, the rest) come from it (summary.json's tick_cpu_us_mean, tick_log_cpu_us_mean)."""
    st, vs = await _station(tmp_path, FlightConfig())
    try:
        ticks = st.ticks
        ticks._start()
        st.clock.start(time.monotonic())
        for lean in (True, False):
            await _state(st, vs, random.Random(1))
            ticks.lean = lean
            before = time.thread_time()
            ticks.fly_tick(1.0 + lean, time.monotonic())
            after = time.thread_time()
            await vs.setpoints()
            wall, cpu = ticks.sent_at
            assert before <= cpu <= after
            assert wall <= time.perf_counter()
    finally:
        vs.close()
        await st._close()


def test_every_vehicles_silence_at_once_is_each_ones():
    from gcs_formation.station.clock import MissionClock

    clock = MissionClock(5)
    for i, (sim, mono) in enumerate([(1.0, 10.0), (2.0, 10.2), (3.5, 10.4), (0.5, 10.1)]):
        for k in range(6):
            clock.observe(i, sim + 0.25 * k * (i + 1), mono + 0.05 * k)
    for now in (10.3, 11.0, 17.25):
        assert clock.silences_s(now) == [clock.silence_s(i, now) for i in range(5)]
    assert clock.silences_s(11.0)[4] == math.inf
