"""A real, independent MAVLink peer for the link and vehicle tests (helpers only, no tests here).

``PymavlinkPeer`` is pymavlink's own ``mavutil.mavlink_connection`` socket run in a thread,
playing an autopilot: it sends HEARTBEAT (and optionally GLOBAL_POSITION_INT etc.), answers
COMMAND_LONG through a script, answers PARAM_SET / PARAM_REQUEST_READ, and records every
message it receives with its own receive time (``time.monotonic()`` in its thread).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")  # before mavutil picks its dialect: speak MAVLink 2

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

# A command script: COMMAND_LONG -> (MAV_RESULT, statustext or None), or None to stay silent.
Script = Callable[["PymavlinkPeer", object], "tuple[int, str | None] | None"]


@dataclass
class Received:
    t_s: float  # peer's clock (time.monotonic in the peer thread)
    msg: object


@dataclass
class PeerState:
    armed: bool = False
    custom_mode: int = 0
    params: dict[str, tuple[float, int]] = field(default_factory=dict)
    lat_e7: int = 473977420
    lon_e7: int = 85455940
    alt_mm: int = 488000
    relative_alt_mm: int = 0


class PymavlinkPeer:
    """An autopilot impersonated by a pymavlink socket in a thread.

    ``device`` is a pymavlink connection string, e.g. ``udpout:127.0.0.1:PORT`` (talks first,
    like ArduCopter SITL) or ``udpin:127.0.0.1:0`` (listens; see ``port``).
    """

    def __init__(
        self,
        device: str,
        *,
        system_id: int = 1,
        component_id: int = 1,
        autopilot: int = mav2.MAV_AUTOPILOT_ARDUPILOTMEGA,
        heartbeat_hz: float = 20.0,
        position_hz: float = 0.0,
        script: Script | None = None,
        send_heartbeat: bool = True,
        clock_rate: float = 1.0,
    ) -> None:
        self.conn = mavutil.mavlink_connection(
            device, source_system=system_id, source_component=component_id, dialect="ardupilotmega"
        )
        self.system_id = system_id
        self.autopilot = autopilot
        self.heartbeat_hz = heartbeat_hz
        self.position_hz = position_hz
        self.script = script
        self.send_heartbeat = send_heartbeat
        self.clock_rate = clock_rate  # vehicle seconds per real second (an emulator's speed-up)
        self.state = PeerState()
        self.received: list[Received] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"peer {device}", daemon=True)
        self.boot_s = time.monotonic()

    @property
    def port(self) -> int:
        return self.conn.port.getsockname()[1]

    def __enter__(self) -> PymavlinkPeer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()

    # ---- sending (peer thread or test thread; pymavlink's send is not re-entrant, so lock) ----
    _send_lock = threading.Lock()
    _statustext_id = 0

    def send(self, msg: object) -> None:
        with self._send_lock:
            self.conn.mav.send(msg)

    def statustext(self, text: str, severity: int = mav2.MAV_SEVERITY_CRITICAL) -> None:
        """One STATUSTEXT, or, over 50 characters, MAVLink 2 chunks sharing a fresh ``id``."""
        raw = text.encode()
        if len(raw) <= 50:
            self.send(self.conn.mav.statustext_encode(severity, raw))
            return
        self._statustext_id += 1
        for seq, i in enumerate(range(0, len(raw), 50)):
            self.send(self.conn.mav.statustext_encode(severity, raw[i : i + 50], self._statustext_id, seq))

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self.boot_s) * 1000 * self.clock_rate)

    def _heartbeat(self) -> None:
        st = self.state
        base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav2.MAV_MODE_FLAG_SAFETY_ARMED if st.armed else 0)
        self.send(
            self.conn.mav.heartbeat_encode(
                mav2.MAV_TYPE_QUADROTOR, self.autopilot, base, st.custom_mode, mav2.MAV_STATE_STANDBY
            )
        )

    def _position(self) -> None:
        st = self.state
        self.send(
            self.conn.mav.global_position_int_encode(
                self.time_boot_ms(), st.lat_e7, st.lon_e7, st.alt_mm, st.relative_alt_mm, 10, -20, 30, 0
            )
        )

    # ---- receiving -------------------------------------------------------------------------
    def _run(self) -> None:
        next_hb = next_pos = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if self.send_heartbeat and self.heartbeat_hz > 0 and now >= next_hb:
                self._heartbeat()
                next_hb += 1.0 / self.heartbeat_hz
            if self.position_hz > 0 and now >= next_pos:
                self._position()
                next_pos += 1.0 / self.position_hz
            m = self.conn.recv_match(blocking=True, timeout=0.005)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            with self._cond:
                self.received.append(Received(time.monotonic(), m))
                self._cond.notify_all()
            self._answer(m)

    def _answer(self, m: object) -> None:
        t = m.get_type()
        mav = self.conn.mav
        if t == "COMMAND_LONG" and m.target_system == self.system_id:
            reply = self.script(self, m) if self.script is not None else default_script(self, m)
            if reply is None:
                return
            result, text = reply
            if text:
                self.statustext(text)
            self.send(
                mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
            )
        elif t == "PARAM_SET" and m.target_system == self.system_id:
            self.state.params[m.param_id] = (m.param_value, m.param_type)
            self._param_value(m.param_id)
        elif (
            t == "PARAM_REQUEST_READ"
            and m.target_system == self.system_id
            and m.param_id in self.state.params
        ):
            self._param_value(m.param_id)

    def _param_value(self, name: str) -> None:
        value, ptype = self.state.params[name]
        self.send(self.conn.mav.param_value_encode(name.encode(), value, ptype, len(self.state.params), 0))

    def wait(self, predicate: Callable[[list[Received]], bool], timeout: float = 5.0) -> list[Received]:
        """Block until ``predicate(received)`` holds (call via asyncio.to_thread); AssertionError
        after ``timeout`` s."""
        with self._cond:
            if not self._cond.wait_for(lambda: predicate(self.received), timeout):
                raise AssertionError(f"peer: condition not met within {timeout} s; got {self.types()}")
            return list(self.received)

    def of_type(self, msg_type: str, src_system: int | None = None) -> list[Received]:
        with self._cond:
            return [
                r
                for r in self.received
                if r.msg.get_type() == msg_type
                and (src_system is None or r.msg.get_srcSystem() == src_system)
            ]

    def types(self) -> list[str]:
        return sorted({r.msg.get_type() for r in self.received})


def default_script(peer: PymavlinkPeer, m: object) -> tuple[int, str | None]:
    """Accept everything; keep armed / custom mode in the peer's state for its HEARTBEAT."""
    if m.command == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
        peer.state.armed = m.param1 == 1
    elif m.command == mav2.MAV_CMD_DO_SET_MODE:
        peer.state.custom_mode = (
            int(m.param2)
            if peer.autopilot != mav2.MAV_AUTOPILOT_PX4
            else ((int(m.param2) << 16) | (int(m.param3) << 24))
        )
    return mav2.MAV_RESULT_ACCEPTED, None


def refusing(command: int, result: int, text: str | None, times: int | None = None) -> Script:
    """A script that refuses ``command`` with ``result`` and STATUSTEXT ``text`` (the first
    ``times`` times, or always), and otherwise behaves as ``default_script``."""
    left = {"n": times}

    def script(peer: PymavlinkPeer, m: object) -> tuple[int, str | None]:
        if m.command == command and (left["n"] is None or left["n"] > 0):
            if left["n"] is not None:
                left["n"] -= 1
            return result, text
        return default_script(peer, m)

    return script


def async_test(fn):
    """Run an ``async def`` test in a fresh event loop (the project has no pytest-asyncio)."""
    import asyncio
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        return asyncio.run(fn(*args, **kwargs))

    return wrapper
