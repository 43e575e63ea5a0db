"""A pymavlink (mavutil) ground-station client for the SITL tests; no tests in this module.

It talks first (``udpout:`` to a vehicle's listen port), remembers the latest message of each
type, collects every STATUSTEXT, and tracks the vehicle's simulated time from the
``time_boot_ms`` of its telemetry so tests can assert on simulated durations, never on wall
time. Waits are bounded by wall-clock timeouts (scaled by the speed-up by the caller).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")  # mavutil picks the MAVLink 2 dialect when this is set

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

M = mavlink


class Client:
    """A mavutil ``udpout`` connection to one vehicle (system id ``target``)."""

    def __init__(
        self, port: int, target: int = 1, host: str = "127.0.0.1", device: str | None = None
    ) -> None:
        """``device``: a mavutil connection string instead of ``udpout:host:port``."""
        self.conn = mavutil.mavlink_connection(
            device or f"udpout:{host}:{port}",
            source_system=255,
            source_component=190,
            dialect="ardupilotmega",
        )
        self.mav = self.conn.mav
        self.target = target
        self.last: dict[str, object] = {}
        self.texts: list[str] = []
        self.t_sim_s = 0.0
        if device is None:  # udpout talks first; a udpin client waits to be talked to
            self.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # receiving ---------------------------------------------------------------------------
    def _note(self, m) -> None:
        t = m.get_type()
        if m.get_srcSystem() != self.target and t != "BAD_DATA":
            return
        self.last[t] = m
        if t == "STATUSTEXT":
            self.texts.append(m.text)
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None:
            self.t_sim_s = tb / 1000.0

    def wait(self, pred: Callable[[object], bool], timeout_s: float = 5.0, what: str = "a message"):
        """Receive until a message from the target satisfies ``pred``; AssertionError on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            self._note(m)
            if m.get_srcSystem() == self.target and pred(m):
                return m
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what} from system {self.target}")

    def wait_type(self, mtype: str, cond: Callable[[object], bool] | None = None, timeout_s: float = 5.0):
        return self.wait(lambda m: m.get_type() == mtype and (cond is None or cond(m)), timeout_s, mtype)

    def wait_sim(self, sim_s: float, timeout_s: float = 30.0) -> None:
        """Let ``sim_s`` simulated seconds pass (measured on the vehicle's time_boot_ms)."""
        t_end = self.t_sim_s + sim_s
        self.wait(lambda m: self.t_sim_s >= t_end, timeout_s, f"simulated time {t_end:.2f} s")

    # sending -----------------------------------------------------------------------------
    def command(self, cmd: int, *params: float, timeout_s: float = 5.0, component: int = 1):
        """COMMAND_LONG; returns its COMMAND_ACK."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.target, component, cmd, 0, *p)
        return self.wait_type("COMMAND_ACK", lambda a: a.command == cmd, timeout_s)

    def command_int(
        self, cmd: int, frame: int, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0, timeout_s=5.0
    ):
        self.mav.command_int_send(self.target, 1, frame, cmd, 0, 0, p1, p2, p3, p4, x, y, z)
        return self.wait_type("COMMAND_ACK", lambda a: a.command == cmd, timeout_s)

    def set_mode(self, custom_mode_or_main: int, sub: int = 0):
        return self.command(M.MAV_CMD_DO_SET_MODE, 129, custom_mode_or_main, sub)

    def velocity_ned(
        self, vn: float, ve: float, vd: float, frame: int = 1, type_mask: int = 3527, yaw: float = 0.0
    ):
        self.mav.set_position_target_local_ned_send(
            0, self.target, 1, frame, type_mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, yaw, 0
        )

    def target_local(
        self,
        type_mask: int,
        frame: int = 1,
        pos=(0.0, 0.0, 0.0),
        vel=(0.0, 0.0, 0.0),
        acc=(0.0, 0.0, 0.0),
        yaw=0.0,
        yaw_rate=0.0,
    ):
        self.mav.set_position_target_local_ned_send(
            0, self.target, 1, frame, type_mask, *pos, *vel, *acc, yaw, yaw_rate
        )

    def set_message_interval(self, msg_id: int, interval_us: float):
        return self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    # composite steps ---------------------------------------------------------------------
    def wait_armable(self, timeout_s: float = 10.0) -> None:
        """Until SYS_STATUS reports the pre-arm checks healthy."""
        self.wait_type("SYS_STATUS", lambda s: s.onboard_control_sensors_health & 0x10000000, timeout_s)

    def alt_m(self) -> float:
        """Altitude above home from the latest LOCAL_POSITION_NED (m, up)."""
        return -self.last["LOCAL_POSITION_NED"].z

    def wait_alt(self, alt_m: float, tol_m: float = 0.1, timeout_s: float = 10.0):
        return self.wait_type("LOCAL_POSITION_NED", lambda p: abs(-p.z - alt_m) < tol_m, timeout_s)

    def takeoff_ardupilot(self, alt_m: float = 2.0, speedup: float = 1.0) -> None:
        """GUIDED, arm (once ready), NAV_TAKEOFF, and wait until within 5 cm of ``alt_m``."""
        assert self.set_mode(4).result == M.MAV_RESULT_ACCEPTED
        self.wait_armable(10.0)
        assert self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        assert (
            self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt_m).result
            == M.MAV_RESULT_ACCEPTED
        )
        self.wait_alt(alt_m, 0.05, timeout_s=20.0 / speedup + 5.0)
