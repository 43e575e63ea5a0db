"""One remote vehicle over a ``Link``: awaited state, acknowledged commands, cheap setpoints.

    v = Vehicle(link, name="R1")                    # system id learnt from the first autopilot HEARTBEAT
    await v.wait_heartbeat(timeout=10)               # -> Heartbeat (mode, armed, flavour)
    v.set_frame(LocalTangentPlane(lat0, lon0, alt0)) # the formation's common ENU frame
    await v.wait_position(timeout=10)
    await v.start_offboard()                         # ArduPilot GUIDED / PX4 setpoints, then OFFBOARD
    await v.arm(readiness_timeout_s=60)              # retries while pre-arm checks refuse
    await v.takeoff(2.0)                             # returns at altitude, following setpoints
    v.send_velocity_ned(1.0, 0.0, 0.0)               # fire-and-forget, no await
    snap = v.snapshot()                              # position ENU + vehicle time, no await
    await v.land(); await v.wait_disarmed(timeout=60)

Commands return when COMMAND_ACK says ACCEPTED or the vehicle's state shows them done (an ack
lost on a bad link), or raise ``CommandDenied`` (result name and the vehicle's STATUSTEXT
reason) or ``CommandTimeout`` (resent every ``command_retry_s`` for ``command_budget_s``, both
vehicle seconds). Every error names the vehicle, its system id and the connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_formation.frames import LocalTangentPlane, ned_origin_in_enu, swap_enu_ned
from gcs_formation.mavlink.codec import MAVLinkMessage, mavlink2
from gcs_formation.mavlink.endpoints import Endpoint
from gcs_formation.mavlink.errors import CommandDenied, CommandTimeout, NotReady, VehicleError, VehicleTimeout
from gcs_formation.mavlink.link import Link
from gcs_formation.mavlink.tlog import TlogWriter
from gcs_formation.vehicles.flavours import GENERIC, Flavour, flavour_for
from gcs_formation.vehicles.readiness import ReadinessFacts, is_prearm_text, missing
from gcs_formation.vehicles.setpoints import (
    IGNORE_YAW,
    MASK_POSITION,
    MASK_POSITION_VELOCITY,
    MASK_VELOCITY,
    MASK_VELOCITY_ACCEL,
    ZERO_VELOCITY,
    Setpoint,
)
from gcs_formation.vehicles.state import (
    GlobalPosition,
    Heartbeat,
    Home,
    Latest,
    LocalPosition,
    Snapshot,
    StatusText,
)
from gcs_formation.vehicles.statustext import StatusTextJoiner

__all__ = [
    "MASK_POSITION",
    "MASK_POSITION_VELOCITY",
    "MASK_VELOCITY",
    "MASK_VELOCITY_ACCEL",
    "CommandDenied",
    "CommandTimeout",
    "NotReady",
    "Vehicle",
    "VehicleError",
    "VehicleTimeout",
    "close_vehicles",
    "open_vehicles",
    "positions_enu",
]


_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
_FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED
_CUSTOM = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_FORCE_ARM_MAGIC = 21196
_DONE = object()  # command_long: the vehicle's state showed the command done
# Refusals that pre-arm checks give and that may clear with time (GPS, EKF settling).
_RETRYABLE_ARM = frozenset({"FAILED", "DENIED", "TEMPORARILY_REJECTED"})


def _enum_name(enum: str, value: int, prefix: str) -> str:
    entry = mavlink2.enums.get(enum, {}).get(value)
    return entry.name.removeprefix(prefix) if entry is not None else f"{value}"


def command_name(command: int) -> str:
    """MAV_CMD number -> short name, e.g. 22 -> "NAV_TAKEOFF"."""
    return _enum_name("MAV_CMD", command, "MAV_CMD_")


def result_name(result: int) -> str:
    """MAV_RESULT number -> short name, e.g. 4 -> "FAILED"."""
    return _enum_name("MAV_RESULT", result, "MAV_RESULT_")


def landed_state_name(state: int) -> str:
    """MAV_LANDED_STATE number -> "UNDEFINED", "ON_GROUND", "IN_AIR", "TAKEOFF" or "LANDING"."""
    return _enum_name("MAV_LANDED_STATE", state, "MAV_LANDED_STATE_")


class Vehicle:
    """Proxy of one autopilot (component ``component_id`` of system ``system_id``) on ``link``."""

    def __init__(
        self,
        link: Link,
        system_id: int | None = None,
        *,
        component_id: int = 1,
        name: str | None = None,
        frame: LocalTangentPlane | None = None,
        command_budget_s: float = 10.0,
        command_retry_s: float = 0.5,
        command_state_grace_s: float = 3.0,
        command_progress_timeout_s: float = 10.0,
        setpoint_keepalive_hz: float = 10.0,
        autopilots: frozenset[int] | None = None,
    ) -> None:
        self.link = link
        # Discovery binds only a HEARTBEAT of one of these MAV_AUTOPILOT types (None: any).
        self.autopilots = autopilots
        self._passed_over: tuple[int, int] | None = None  # (system id, autopilot) not bound
        self.system_id = system_id
        self.component_id = component_id
        self.name = name
        self.frame = frame
        self.flavour: Flavour = GENERIC
        # Vehicle seconds: a command is resent every command_retry_s for up to command_budget_s
        # (at 30 % loss each way an exchange fails half the time: 20 sends fail 1 in 10^6), and a
        # refused retry waits command_state_grace_s for the state to show the first send's effect.
        self.command_budget_s = command_budget_s
        self.command_retry_s = command_retry_s
        self.command_state_grace_s = command_state_grace_s
        self.command_progress_timeout_s = command_progress_timeout_s
        self.setpoint_keepalive_hz = setpoint_keepalive_hz

        self.heartbeat: Latest[Heartbeat] = Latest("HEARTBEAT")
        self.landed_state: Latest[str] = Latest("EXTENDED_SYS_STATE")
        self.global_position: Latest[GlobalPosition] = Latest("GLOBAL_POSITION_INT")
        self.local_position: Latest[LocalPosition] = Latest("LOCAL_POSITION_NED")
        self.home: Latest[Home] = Latest("HOME_POSITION")
        self.statustext: Latest[StatusText] = Latest("STATUSTEXT")
        self.statustexts: deque[StatusText] = deque(maxlen=64)
        # Readiness reports (vehicles/readiness.py): the latest of each, as plain numbers.
        self.gps_fix_type: Latest[int] = Latest("GPS_RAW_INT")
        self.ekf_flags: Latest[int] = Latest("EKF_STATUS_REPORT")
        self.sensors: Latest[tuple[int, int]] = Latest("SYS_STATUS")  # (present, health) bits
        self.prearm_text: StatusText | None = None  # the latest "PreArm: ..." in its own words
        self._statustext_joiner = StatusTextJoiner()  # long texts come in 50-character chunks
        self.params: dict[str, float] = {}
        self.time_boot_ms: int | None = None  # vehicle clock of the latest timed telemetry
        # Vehicle seconds per monotonic second (an emulator's speed-up), measured from
        # GLOBAL_POSITION_INT over windows of >= 0.5 s; 1.0 until measured.
        self.sim_rate = 1.0
        self._vehicle_time_last_s = -math.inf  # vehicle_time_s never returns less (but for reboots)
        self._rate_anchor: tuple[int, float] | None = None

        self._snap: Snapshot | None = None
        # The latest GLOBAL_POSITION_INT not yet turned into ``_snap`` (done when first read: the
        # tick reads 20 times a second, positions come 50 times).
        self._snap_pending: GlobalPosition | None = None
        self.disarmed_snapshot: Snapshot | None = None  # the position when it last disarmed
        self._param_types: dict[str, int] = {}
        self._param_waiters: dict[str, list[asyncio.Future[float]]] = {}
        # Command id -> queue of its COMMAND_ACKs (a queue: IN_PROGRESS and the final ack may
        # arrive in one loop iteration, before the waiter runs).
        self._acks: dict[int, asyncio.Queue[MAVLinkMessage]] = {}
        self._cmd_lock = asyncio.Lock()
        self._state_changed = asyncio.Event()
        self._t0 = time.monotonic()
        self._last_setpoint_s = -math.inf
        self._keepalive_task: asyncio.Task[None] | None = None
        # What the keep-alive sends instead of zero velocity, as a function of the vehicle's
        # time (s): set by ``stream_setpoints``, cleared by any setpoint the caller sends.
        self._keepalive_stream: Callable[[float], Setpoint] | None = None
        self._dispatch = {
            "HEARTBEAT": self._on_heartbeat,
            "GLOBAL_POSITION_INT": self._on_global_position,
            "LOCAL_POSITION_NED": self._on_local_position,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "HOME_POSITION": self._on_home,
            "STATUSTEXT": self._on_statustext,
            "GPS_RAW_INT": self._on_gps_raw,
            "EKF_STATUS_REPORT": self._on_ekf_status,
            "SYS_STATUS": self._on_sys_status,
            "COMMAND_ACK": self._on_command_ack,
            "PARAM_VALUE": self._on_param_value,
        }
        if system_id is None:
            self._unsubscribe = link.add_handler(self._discover)
        else:
            self._unsubscribe = link.add_handler(self._on_message, system_id)

    def __str__(self) -> str:
        label = f"vehicle {self.name}" if self.name else "vehicle"
        sid = "?" if self.system_id is None else self.system_id
        return f"{label} (system id {sid}, {self.link.endpoint.text})"

    __repr__ = __str__

    # ---- receiving -------------------------------------------------------------------------
    def _discover(self, m: MAVLinkMessage) -> None:
        h = m._header
        if m._type != "HEARTBEAT" or h.srcComponent != self.component_id or not _is_autopilot(m):
            return
        if self.autopilots is not None and m.autopilot not in self.autopilots:
            # Not one we fly (and on a listening port anybody may send a HEARTBEAT): noted for
            # the timeout's message, not bound.
            self._passed_over = (h.srcSystem, m.autopilot)
            return
        self._unsubscribe()
        self.system_id = h.srcSystem
        self._unsubscribe = self.link.add_handler(self._on_message, self.system_id)
        self._on_message(m)

    def _on_message(self, m: MAVLinkMessage) -> None:
        if m._header.srcComponent != self.component_id:
            return
        f = self._dispatch.get(m._type)
        if f is not None:
            f(m)
            self._state_changed.set()  # a command waiting on the state looks again

    def _on_heartbeat(self, m: MAVLinkMessage) -> None:
        if not _is_autopilot(m):
            return
        fl = self.flavour
        if fl.autopilot != m.autopilot:
            fl = self.flavour = flavour_for(m.autopilot)
        base = m.base_mode
        mode = fl.mode_name(m.custom_mode) if base & _CUSTOM else f"BASE({base})"
        was, armed = self.heartbeat.value, bool(base & _ARMED)
        if was is not None and was.armed != armed:
            # Where it was when it disarmed (landed): on the ground it no longer moves, while its
            # position estimate may go on wandering (PX4 SIH: decimetres).
            self.disarmed_snapshot = None if armed else self._snapshot
        self.heartbeat.set(
            Heartbeat(
                received_s=time.monotonic(),
                autopilot=m.autopilot,
                flavour=fl.name,
                vehicle_type=m.type,
                base_mode=base,
                custom_mode=m.custom_mode,
                mode=mode,
                armed=bool(base & _ARMED),
                system_status=m.system_status,
            )
        )

    def _on_global_position(self, m: MAVLinkMessage) -> None:
        now = time.monotonic()
        self.time_boot_ms = m.time_boot_ms
        g = GlobalPosition(
            time_boot_ms=m.time_boot_ms,
            received_s=now,
            lat_deg=m.lat * 1e-7,
            lon_deg=m.lon * 1e-7,
            alt_amsl_m=m.alt * 1e-3,
            relative_alt_m=m.relative_alt * 1e-3,
            velocity_ned_mps=(m.vx * 0.01, m.vy * 0.01, m.vz * 0.01),
        )
        self.global_position.set(g)
        a = self._rate_anchor
        if a is None or g.time_boot_ms < a[0]:  # first sample, or the vehicle rebooted
            self._rate_anchor = (g.time_boot_ms, now)
        elif now - a[1] >= 0.5:
            self.sim_rate = (g.time_boot_ms - a[0]) * 1e-3 / (now - a[1])
            self._rate_anchor = (g.time_boot_ms, now)
        if self.frame is not None:
            self._snap_pending = g

    def _update_snapshot(self, g: GlobalPosition) -> None:
        self._snap_pending = None
        self._snap = Snapshot(
            system_id=self.system_id or 0,
            position_enu_m=self.frame.point_to_enu(g.lat_deg, g.lon_deg, g.alt_amsl_m),
            velocity_enu_mps=swap_enu_ned(*g.velocity_ned_mps),
            time_boot_s=g.time_boot_ms * 1e-3,
            received_s=g.received_s,
        )

    @property
    def _snapshot(self) -> Snapshot | None:
        """The latest position in the common frame (``snapshot()``), made from the latest
        GLOBAL_POSITION_INT when first read after it arrived."""
        g = self._snap_pending
        if g is not None:
            self._update_snapshot(g)
        return self._snap

    def _on_local_position(self, m: MAVLinkMessage) -> None:
        self.time_boot_ms = m.time_boot_ms
        self.local_position.set(
            LocalPosition(
                time_boot_ms=m.time_boot_ms,
                received_s=time.monotonic(),
                position_ned_m=(m.x, m.y, m.z),
                velocity_ned_mps=(m.vx, m.vy, m.vz),
            )
        )

    def _on_extended_sys_state(self, m: MAVLinkMessage) -> None:
        self.landed_state.set(landed_state_name(m.landed_state))

    def _on_home(self, m: MAVLinkMessage) -> None:
        self.home.set(
            Home(
                received_s=time.monotonic(),
                lat_deg=m.latitude * 1e-7,
                lon_deg=m.longitude * 1e-7,
                alt_amsl_m=m.altitude * 1e-3,
                position_ned_m=(m.x, m.y, m.z),
            )
        )

    def _on_statustext(self, m: MAVLinkMessage) -> None:
        now = time.monotonic()
        for severity, text, first_s in self._statustext_joiner.add(
            m.severity, m.text, m.id, m.chunk_seq, now
        ):
            s = StatusText(received_s=first_s, severity=severity, text=text)
            self.statustexts.append(s)
            self.statustext.set(s)
            if is_prearm_text(text):
                self.prearm_text = s

    def _on_gps_raw(self, m: MAVLinkMessage) -> None:
        self.gps_fix_type.set(m.fix_type)

    def _on_ekf_status(self, m: MAVLinkMessage) -> None:
        self.ekf_flags.set(m.flags)

    def _on_sys_status(self, m: MAVLinkMessage) -> None:
        self.sensors.set((m.onboard_control_sensors_present, m.onboard_control_sensors_health))

    def _on_command_ack(self, m: MAVLinkMessage) -> None:
        if m.target_system not in (0, self.link.mav.srcSystem):
            return  # an ack meant for another ground station on the same vehicle
        q = self._acks.get(m.command)
        if q is not None:
            q.put_nowait(m)

    def _on_param_value(self, m: MAVLinkMessage) -> None:
        name = m.param_id
        value = self.flavour.decode_param(m.param_value, m.param_type)
        self.params[name] = value
        self._param_types[name] = m.param_type
        for f in self._param_waiters.pop(name, ()):
            if not f.done():
                f.set_result(value)

    # ---- state accessors -------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        hb = self.heartbeat.value
        return hb is not None and hb.armed

    @property
    def mode(self) -> str | None:
        hb = self.heartbeat.value
        return None if hb is None else hb.mode

    def readiness_facts(self) -> ReadinessFacts:
        """The latest readiness reports (GPS fix, position, home, EKF, pre-arm), no awaiting."""
        g, sensors, text = self.global_position.value, self.sensors.value, self.prearm_text
        home = self.home.value
        height = speed = None
        if g is not None and home is not None:
            height = g.alt_amsl_m - home.alt_amsl_m
            speed = math.sqrt(sum(c * c for c in g.velocity_ned_mps))
        return ReadinessFacts(
            gps_fix_type=self.gps_fix_type.value,
            lat_deg=None if g is None else g.lat_deg,
            lon_deg=None if g is None else g.lon_deg,
            home=home is not None,
            ekf_flags=self.ekf_flags.value,
            sensors_present=None if sensors is None else sensors[0],
            sensors_health=None if sensors is None else sensors[1],
            prearm_text=None if text is None else text.text,
            height_above_home_m=height,
            speed_m_s=speed,
        )

    def readiness_missing(self) -> list[str]:
        """What this vehicle still lacks to fly, from its reports ([] when ready; readiness.missing)."""
        return missing(self.readiness_facts(), self.flavour.name)

    def seconds_since_heartbeat(self) -> float:
        """Monotonic seconds since the last autopilot HEARTBEAT (inf if none yet)."""
        hb = self.heartbeat.value
        return math.inf if hb is None else time.monotonic() - hb.received_s

    def vehicle_time_s(self) -> float | None:
        """The vehicle's clock now, s: the latest position's time_boot plus the time since, scaled
        by ``sim_rate`` (so it follows simulated time when the vehicle runs sped up).

        Never runs backwards: when ``sim_rate`` was estimated a little high, the next position
        would pull the extrapolation back, and a profile sampled on it (the PX4 climb) would step
        down. A fall of more than a second is taken as a reboot of the vehicle's clock, and followed.
        """
        s = self.global_position.value
        if s is None:
            return None
        t = s.time_boot_ms * 1e-3 + (time.monotonic() - s.received_s) * self.sim_rate
        last = self._vehicle_time_last_s
        if last - 1.0 < t < last:
            t = last
        self._vehicle_time_last_s = t
        return t

    def set_frame(self, frame: LocalTangentPlane) -> None:
        """Use ``frame`` (shared by every vehicle of the formation) for ``snapshot()``."""
        self.frame = frame
        g = self.global_position.value
        if g is not None:
            self._update_snapshot(g)

    def snapshot(self) -> Snapshot | None:
        """Latest position/velocity in the common ENU frame and the vehicle time; None before the
        first GLOBAL_POSITION_INT after ``set_frame``. Synchronous and allocation-free."""
        return self._snapshot

    def local_origin_enu(self) -> NDArray[np.float64]:
        """Where this vehicle's LOCAL_NED origin sits in the common ENU frame, m (global - local).

        Uses the latest GLOBAL_POSITION_INT and LOCAL_POSITION_NED, moving the local one along
        its velocity to the global one's timestamp. Needed only to send position targets.
        """
        g, loc = self._snapshot, self.local_position.value
        if g is None or loc is None:
            raise VehicleError(f"{self}: no GLOBAL_POSITION_INT and LOCAL_POSITION_NED yet (or no frame set)")
        dt = g.time_boot_s - loc.time_boot_ms * 1e-3
        local_now = np.add(loc.position_ned_m, np.multiply(loc.velocity_ned_mps, dt))
        return ned_origin_in_enu(g.position_enu_m, local_now)

    # ---- waiting ---------------------------------------------------------------------------
    async def _wait(self, cell: Latest, what: str, timeout: float | None, predicate=None):
        try:
            return await cell.wait_for(predicate, timeout)
        except TimeoutError:
            raise VehicleTimeout(f"{self}: {what} not seen within {timeout:g} s{self._hint()}") from None

    def _hint(self) -> str:
        if self.heartbeat.value is not None:
            return ""
        signing = self.link.signing
        if signing is not None and signing.counters.rejected:
            c = signing.counters
            return (
                f" (signing on: {c.bad_signature} frames signed with another key, {c.unsigned} unsigned, "
                f"{c.replayed + c.stale} replayed or stale were dropped: does it have the same key?)"
            )
        ep, local = self.link.endpoint, self.link.local_address
        if self._passed_over is not None:
            sid, ap = self._passed_over
            return f" (heard only system {sid}, autopilot type {ap}: neither ArduPilot (3) nor PX4 (12))"
        if ep.listens:
            where = f"listening on {local[0]}:{local[1]}" if local else "not listening"
            return f" (no HEARTBEAT at all: is the vehicle running and sending to us? {where})"
        return f" (no HEARTBEAT at all: is the vehicle running at {ep.host}:{ep.port}?)"

    async def wait_heartbeat(self, timeout: float | None = 10.0) -> Heartbeat:
        """The first (or current) autopilot HEARTBEAT; binds the system id and the flavour."""
        return await self._wait(self.heartbeat, "HEARTBEAT", timeout)

    async def wait_position(self, timeout: float | None = 10.0) -> GlobalPosition:
        """The first (or current) GLOBAL_POSITION_INT."""
        return await self._wait(self.global_position, "GLOBAL_POSITION_INT", timeout)

    async def wait_local_position(self, timeout: float | None = 10.0) -> LocalPosition:
        return await self._wait(self.local_position, "LOCAL_POSITION_NED", timeout)

    async def wait_home(self, timeout: float | None = 5.0, *, request: bool = True) -> Home:
        """HOME_POSITION; asks for it once (REQUEST_MESSAGE) when none has arrived yet."""
        if self.home.value is None and request:
            with contextlib.suppress(CommandDenied, CommandTimeout):
                await self.request_message(mavlink2.MAVLINK_MSG_ID_HOME_POSITION)
        return await self._wait(self.home, "HOME_POSITION", timeout)

    async def wait_armed(self, armed: bool = True, timeout: float | None = 5.0) -> Heartbeat:
        what = "HEARTBEAT armed" if armed else "HEARTBEAT disarmed"
        return await self._wait(self.heartbeat, what, timeout, lambda h: h.armed == armed)

    async def wait_disarmed(self, timeout: float | None = 60.0) -> Heartbeat:
        return await self.wait_armed(False, timeout)

    async def wait_mode(self, mode: str, timeout: float | None = 5.0) -> Heartbeat:
        return await self._wait(self.heartbeat, f"mode {mode}", timeout, lambda h: h.mode == mode)

    async def wait_landed_state(self, state: str, timeout: float | None = 60.0) -> str:
        """Wait for EXTENDED_SYS_STATE landed state ``state`` ("ON_GROUND", "IN_AIR", ...)."""
        return await self._wait(self.landed_state, f"landed state {state}", timeout, lambda s: s == state)

    # ---- commands --------------------------------------------------------------------------
    def _require_bound(self, what: str) -> int:
        if self.system_id is None or self.heartbeat.value is None:
            raise VehicleError(f"{self}: cannot send {what} before the vehicle's first HEARTBEAT")
        return self.system_id

    def _wall_s(self, vehicle_s: float) -> float:
        """Vehicle seconds as monotonic seconds at the vehicle's measured ``sim_rate``."""
        return vehicle_s / max(self.sim_rate, 1e-3)

    async def command_long(
        self,
        command: int,
        *params: float,
        tries: int | None = None,
        retry_s: float | None = None,
        done: Callable[[], bool] | None = None,
    ) -> MAVLinkMessage | None:
        """Send COMMAND_LONG ``command`` with up to 7 params; return its ACCEPTED COMMAND_ACK, or
        None when ``done`` (the vehicle's own state: mode, armed bit, landed state) shows that
        it did what was asked although no ack came back (lost on the way).

        Resends (confirmation 1, 2, ...) every ``retry_s`` vehicle seconds within a budget of
        ``command_budget_s`` vehicle seconds (at most ``tries`` sends when given: probes); an
        IN_PROGRESS ack extends the wait by ``command_progress_timeout_s`` without resending. A
        retry the vehicle refuses because the first send, whose ack was lost, already did it
        ("Takeoff: already flying") counts as done once ``done`` says so. Raises
        ``CommandTimeout`` or ``CommandDenied`` (a refusal that the state does not contradict).
        """
        name = command_name(command)
        sid = self._require_bound(name)
        if len(params) > 7:
            raise ValueError(f"{name}: {len(params)} params, COMMAND_LONG has 7")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        retry_s = self.command_retry_s if retry_s is None else retry_s
        max_tries = math.inf if tries is None else tries
        async with self._cmd_lock:
            t0 = time.monotonic()
            deadline = t0 + self._wall_s(self.command_budget_s)
            acks: asyncio.Queue[MAVLinkMessage] = asyncio.Queue()
            self._acks[command] = acks
            try:
                ack, attempt = None, 0
                while ack is None:
                    if attempt >= max_tries or (attempt > 0 and time.monotonic() >= deadline):
                        raise CommandTimeout(
                            f"{name} to {self}: no COMMAND_ACK after {attempt} tries "
                            f"{retry_s:g} s apart{self._hint()}"
                        )
                    self.link.send(
                        self.link.mav.command_long_encode(sid, self.component_id, command, attempt, *p), sid
                    )
                    attempt += 1
                    ack = await self._ack_or_done(acks, done, self._wall_s(retry_s))
                    if ack is _DONE:
                        return None
                while ack.result == mavlink2.MAV_RESULT_IN_PROGRESS:
                    try:
                        ack = await asyncio.wait_for(acks.get(), self.command_progress_timeout_s)
                    except TimeoutError:
                        raise CommandTimeout(
                            f"{name} to {self}: IN_PROGRESS, then no final COMMAND_ACK within "
                            f"{self.command_progress_timeout_s:g} s"
                        ) from None
                if ack.result != mavlink2.MAV_RESULT_ACCEPTED and attempt > 1 and done is not None:
                    # A refused retry: did the first send do it? The state may show it a
                    # telemetry period or two after the refusal.
                    grace = self._wall_s(self.command_state_grace_s)
                    if await self._ack_or_done(asyncio.Queue(), done, grace) is _DONE:
                        return None
            finally:
                self._acks.pop(command, None)
        if ack.result != mavlink2.MAV_RESULT_ACCEPTED:
            result = result_name(ack.result)
            reason = await self._reason_since(t0)
            why = f": {reason}" if reason else " (no STATUSTEXT reason)"
            raise CommandDenied(
                f"{name} refused by {self}: {result}{why}", command=name, result=result, reason=reason
            )
        return ack

    async def _ack_or_done(
        self, acks: asyncio.Queue[MAVLinkMessage], done: Callable[[], bool] | None, timeout_s: float
    ) -> MAVLinkMessage | object | None:
        """The next ack within ``timeout_s`` (monotonic s), ``_DONE`` as soon as ``done()``
        holds (checked on each message from the vehicle), else None."""
        if done is None:
            with contextlib.suppress(TimeoutError):
                return await asyncio.wait_for(acks.get(), timeout_s)
            return None
        end = time.monotonic() + timeout_s
        while True:
            if done():
                return _DONE
            left = end - time.monotonic()
            if left <= 0:
                return None
            if not acks.empty():
                return acks.get_nowait()
            self._state_changed.clear()
            get = asyncio.ensure_future(acks.get())
            changed = asyncio.ensure_future(self._state_changed.wait())
            try:
                await asyncio.wait((get, changed), timeout=left, return_when=asyncio.FIRST_COMPLETED)
            finally:
                changed.cancel()
                if not get.done():
                    get.cancel()
            if get.done() and not get.cancelled():
                return get.result()

    async def _reason_since(self, t0: float, grace_s: float = 0.3) -> str:
        """STATUSTEXTs received since ``t0`` joined; waits ``grace_s`` for one if none came yet
        (an autopilot may send its reason just after the ack)."""
        texts = [s.text for s in self.statustexts if s.received_s >= t0]
        if not texts:
            with contextlib.suppress(TimeoutError):
                texts = [(await asyncio.wait_for(self.statustext.next(), grace_s)).text]
        return "; ".join(texts)

    async def set_mode(self, mode: str) -> None:
        """DO_SET_MODE to the flavour's ``mode`` name ("GUIDED", "BRAKE", "OFFBOARD", "AUTO.LOITER")."""
        self._require_bound(f"DO_SET_MODE {mode}")
        await self.command_long(
            mavlink2.MAV_CMD_DO_SET_MODE, *self.flavour.mode_params(mode), done=lambda: self.mode == mode
        )

    async def arm(
        self, *, readiness_timeout_s: float = 60.0, retry_s: float = 1.0, force: bool = False
    ) -> None:
        """Arm, retrying every ``retry_s`` while pre-arm checks refuse (e.g. ArduCopter's "PreArm:
        Need Position Estimate" for seconds after boot); ``NotReady`` with the last reason after
        ``readiness_timeout_s``. Returns once the HEARTBEAT shows armed."""
        deadline = time.monotonic() + readiness_timeout_s
        tries = 0
        while True:
            tries += 1
            try:
                await self.command_long(
                    mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                    1,
                    _FORCE_ARM_MAGIC if force else 0,
                    done=lambda: self.armed,
                )
                break
            except CommandDenied as e:
                if e.result not in _RETRYABLE_ARM:
                    raise
                if time.monotonic() + retry_s > deadline:
                    raise NotReady(
                        f"{self}: not ready to arm after {readiness_timeout_s:g} s ({tries} tries): "
                        f"{e.result}: {e.reason or 'no STATUSTEXT reason'}",
                        command=e.command,
                        result=e.result,
                        reason=e.reason,
                    ) from None
            await asyncio.sleep(retry_s)
        await self.wait_armed(True, timeout=self._wall_s(self.command_budget_s))

    async def disarm(self, *, force: bool = False) -> None:
        await self.command_long(
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
            0,
            _FORCE_ARM_MAGIC if force else 0,
            done=lambda: not self.armed,
        )

    async def start_offboard(self, *, timeout_s: float = 5.0) -> None:
        """Before arming, make the vehicle follow setpoints: ArduPilot GUIDED; PX4 zero-velocity
        setpoints streamed first, then OFFBOARD, and the keep-alive left running (PX4 leaves
        OFFBOARD when the stream stops). Returns once the mode change is acknowledged and the
        HEARTBEAT shows it (within ``timeout_s``); ``CommandDenied`` names the vehicle and why."""
        await self.flavour.start_offboard(self)
        await self.wait_mode(self.flavour.offboard_mode, timeout=timeout_s)

    async def takeoff(
        self,
        altitude_m: float,
        *,
        timeout_s: float | None = None,
        fraction: float = 0.85,
        settle_speed_mps: float = 0.15,
    ) -> GlobalPosition:
        """Climb to ``altitude_m`` above home; return once the vehicle is near it and settling
        (relative altitude >= ``fraction`` x target and vertical speed <= ``settle_speed_mps``,
        or within 5 cm of the target), still in the offboard mode, with the keep-alive on.
        ``start_offboard`` and ``arm`` first. Raises ``VehicleError`` at once if the vehicle
        leaves the offboard mode or disarms during the climb.

        ArduPilot: NAV_TAKEOFF and no setpoints during the climb (ArduCopter's GUIDED take-off
        gives way to any velocity target: the keep-alive is paused until it ends). PX4: no
        command; trajectory points straight up, then a position hold at the altitude
        (``setpoints.OffboardClimb``), streamed by the keep-alive until the caller sends its own
        setpoints. Waiting for the climb to settle keeps the first velocity
        setpoints from overshooting the altitude. Real ArduCopter may settle a little low (1.8 m
        for 2 m, MAVLINK.md), hence ``fraction``.
        """
        self._require_bound("take-off")
        mode = self.flavour.offboard_mode
        await self.flavour.takeoff(self, altitude_m)
        left: Heartbeat | None = None

        def arrived(g: GlobalPosition) -> bool:
            nonlocal left
            hb = self.heartbeat.value
            if hb is not None and (hb.mode != mode or not hb.armed):
                left = hb
                return True
            h = g.relative_alt_m
            return h >= altitude_m - 0.05 or (
                h >= fraction * altitude_m and abs(g.velocity_ned_mps[2]) <= settle_speed_mps
            )

        g = await self._wait(
            self.global_position,
            f"take-off to {altitude_m:g} m",
            timeout_s if timeout_s is not None else 20 + 5 * altitude_m,
            arrived,
        )
        if left is not None:
            what = f"left {mode} (now {left.mode})" if left.mode != mode else "disarmed"
            raise VehicleError(
                f"{self}: {what} during the take-off climb, at {g.relative_alt_m:.2f} m of {altitude_m:g} m"
            )
        self.start_setpoint_keepalive()
        return g

    async def here_ned(self, *, timeout_s: float = 5.0) -> tuple[tuple[float, float, float], float]:
        """Where the vehicle is: the latest LOCAL_POSITION_NED position (own LOCAL_NED, m; asked
        for once if none has arrived) and the latest GLOBAL_POSITION_INT height above home, m."""
        if self.local_position.value is None:
            with contextlib.suppress(CommandDenied, CommandTimeout):
                await self.request_message(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
        loc = await self.wait_local_position(timeout=timeout_s)
        g = await self.wait_position(timeout=timeout_s)
        return loc.position_ned_m, g.relative_alt_m

    async def hold(self) -> None:
        """Stop and hold position: ArduPilot BRAKE, PX4 AUTO.LOITER. Stops the keep-alive."""
        self.stop_setpoint_keepalive()
        await self.flavour.hold(self)

    async def land(self) -> None:
        """Land here (NAV_LAND; ArduPilot falls back to mode LAND). Stops the keep-alive."""
        self.stop_setpoint_keepalive()
        await self.flavour.land(self)

    async def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: stream ``message_id`` at ``rate_hz`` (<= 0 stops it)."""
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        await self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, interval_us)

    async def request_message(self, message_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE: ask for one ``message_id`` (e.g. HOME_POSITION 242)."""
        await self.command_long(mavlink2.MAV_CMD_REQUEST_MESSAGE, message_id)

    # ---- parameters ------------------------------------------------------------------------
    async def _param_exchange(
        self, name: str, send, accept, what: str, tries: int | None = None, retry_s: float | None = None
    ) -> float:
        """Send until a PARAM_VALUE for ``name`` that ``accept`` takes, every ``retry_s`` vehicle
        seconds within ``command_budget_s`` (at most ``tries`` sends when given: probes)."""
        loop = asyncio.get_running_loop()
        retry_s = self.command_retry_s if retry_s is None else retry_s
        max_tries = math.inf if tries is None else tries
        deadline = time.monotonic() + self._wall_s(self.command_budget_s)
        last, sent = None, 0
        while sent < max_tries and (sent == 0 or time.monotonic() < deadline):
            fut: asyncio.Future[float] = loop.create_future()
            self._param_waiters.setdefault(name, []).append(fut)
            send()
            sent += 1
            try:
                last = await asyncio.wait_for(fut, self._wall_s(retry_s))
            except TimeoutError:
                continue
            if accept(last):
                return last
        if last is None:
            raise CommandTimeout(f"{what} to {self}: no PARAM_VALUE after {sent} tries {retry_s:g} s apart")
        raise CommandDenied(
            f"{what} refused by {self}: it kept {name} = {last:g}",
            command=what,
            result="PARAM_VALUE_MISMATCH",
            reason="",
        )

    async def get_param(self, name: str, *, tries: int | None = None, retry_s: float | None = None) -> float:
        """PARAM_REQUEST_READ -> the parameter's value (integers decoded per flavour); an
        autopilot without the parameter does not answer: CommandTimeout after ``tries``."""
        sid = self._require_bound(f"PARAM_REQUEST_READ {name}")
        enc = name.encode("ascii")

        def send() -> None:
            self.link.send(self.link.mav.param_request_read_encode(sid, self.component_id, enc, -1), sid)

        return await self._param_exchange(
            name, send, lambda v: True, f"PARAM_REQUEST_READ {name}", tries, retry_s
        )

    async def set_param(self, name: str, value: float, *, param_type: int | None = None) -> float:
        """PARAM_SET ``name`` = ``value``; returns once PARAM_VALUE echoes it (float32 compare).

        The MAV_PARAM_TYPE is the one the vehicle last reported for ``name`` (read first on PX4,
        which packs integers bitwise), else REAL32.
        """
        sid = self._require_bound(f"PARAM_SET {name}")
        if param_type is None:
            param_type = self._param_types.get(name)
        if param_type is None and self.flavour.name == "px4":
            await self.get_param(name)
            param_type = self._param_types.get(name)
        if param_type is None:
            param_type = mavlink2.MAV_PARAM_TYPE_REAL32
        wire = self.flavour.encode_param(value, param_type)
        enc = name.encode("ascii")
        want = float(np.float32(value))

        def send() -> None:
            self.link.send(self.link.mav.param_set_encode(sid, self.component_id, enc, wire, param_type), sid)

        def accept(v: float) -> bool:
            return float(np.float32(v)) == want

        return await self._param_exchange(name, send, accept, f"PARAM_SET {name}={value:g}")

    # ---- setpoints (fire-and-forget, no await) ---------------------------------------------
    def send_setpoint_ned(
        self,
        type_mask: int,
        position_ned_m: Sequence[float] = (0.0, 0.0, 0.0),
        velocity_ned_mps: Sequence[float] = (0.0, 0.0, 0.0),
        accel_ned_mps2: Sequence[float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        yaw_rate_rad_s: float = 0.0,
    ) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with an explicit ``type_mask``.

        Positions are in the vehicle's own LOCAL_NED (see ``local_origin_enu``); yaw from north,
        clockwise. Returns False if dropped (no peer yet). Raises before the first HEARTBEAT.
        The caller's setpoint ends any ``stream_setpoints``: the keep-alive sends zero velocity.
        """
        self._keepalive_stream = None
        return self._send_setpoint(
            type_mask, position_ned_m, velocity_ned_mps, accel_ned_mps2, yaw_rad, yaw_rate_rad_s
        )

    def _send_setpoint(
        self,
        type_mask: int,
        position_ned_m: Sequence[float],
        velocity_ned_mps: Sequence[float],
        accel_ned_mps2: Sequence[float],
        yaw_rad: float,
        yaw_rate_rad_s: float,
    ) -> bool:
        sid = self.system_id
        if sid is None:
            raise VehicleError(f"{self}: cannot send setpoints before the vehicle's first HEARTBEAT")
        now = time.monotonic()
        self._last_setpoint_s = now
        link = self.link
        x, y, z = position_ned_m
        vx, vy, vz = velocity_ned_mps
        ax, ay, az = accel_ned_mps2
        # Packed by hand: the bytes of link.send(mav.set_position_target_local_ned_encode(...)).
        frame = link.codec.encode_set_position_target_local_ned(
            int((now - self._t0) * 1000.0) & 0xFFFFFFFF,
            sid,
            self.component_id,
            _FRAME_LOCAL_NED,
            type_mask,
            x, y, z, vx, vy, vz, ax, ay, az,
            yaw_rad,
            yaw_rate_rad_s,
        )  # fmt: skip
        return link.send_raw(frame, sid)

    def send_velocity_ned(self, vn: float, ve: float, vd: float, yaw: float | None = None) -> bool:
        """Velocity setpoint, m/s NED (type_mask 3527; 2503 with ``yaw``, rad from north)."""
        mask = MASK_VELOCITY if yaw is None else MASK_VELOCITY & ~IGNORE_YAW
        return self.send_setpoint_ned(mask, velocity_ned_mps=(vn, ve, vd), yaw_rad=yaw or 0.0)

    def send_velocity_accel_ned(
        self, velocity_ned_mps: Sequence[float], accel_ned_mps2: Sequence[float], yaw: float | None = None
    ) -> bool:
        """Velocity (m/s) + acceleration feed-forward (m/s^2) setpoint, NED (type_mask 3079).

        With ArduCopter the acceleration target leaves its GUIDED shaper nothing to correct,
        which removed the ~0.6 s velocity lag (MAVLINK.md)."""
        mask = MASK_VELOCITY_ACCEL if yaw is None else MASK_VELOCITY_ACCEL & ~IGNORE_YAW
        return self.send_setpoint_ned(
            mask, velocity_ned_mps=velocity_ned_mps, accel_ned_mps2=accel_ned_mps2, yaw_rad=yaw or 0.0
        )

    def send_velocity_enu(self, velocity_enu_mps: ArrayLike, accel_enu_mps2: ArrayLike | None = None) -> bool:
        """Common-frame ENU velocity (and optional acceleration) -> the vehicle's NED setpoint.

        Velocities do not depend on the frame origin, so no per-vehicle offset is needed."""
        ve, vn, vu = velocity_enu_mps
        self._keepalive_stream = None
        if accel_enu_mps2 is None:
            mask, accel_ned = MASK_VELOCITY, (0.0, 0.0, 0.0)
        else:
            ae, an, au = accel_enu_mps2
            mask, accel_ned = MASK_VELOCITY_ACCEL, (float(an), float(ae), -float(au))
        return self._send_setpoint(
            mask, (0.0, 0.0, 0.0), (float(vn), float(ve), -float(vu)), accel_ned, 0.0, 0.0
        )

    def _keepalive_period_s(self) -> float:
        # The autopilot's timeouts run on its own clock: at speed-up S send S times as often.
        return 1.0 / (self.setpoint_keepalive_hz * max(self.sim_rate, 1.0))

    async def prime_setpoints(self, count: int = 5) -> None:
        """Send ``count`` zero-velocity setpoints at the keep-alive rate (PX4 wants a live
        stream before it accepts OFFBOARD), then keep the stream alive."""
        period = self._keepalive_period_s()
        for i in range(count):
            self.send_velocity_ned(0.0, 0.0, 0.0)
            if i < count - 1:
                await asyncio.sleep(period)
        self.start_setpoint_keepalive()

    def start_setpoint_keepalive(self) -> None:
        """While running, send a zero-velocity setpoint (or the ``stream_setpoints`` one)
        whenever no setpoint went out for one keep-alive period (``setpoint_keepalive_hz`` in
        vehicle time, i.e. x ``sim_rate``): PX4 leaves OFFBOARD and ArduCopter drops its target
        when the stream stops, and a silent station should mean "stop", not "carry on"."""
        if self._keepalive_task is None or self._keepalive_task.done():
            self._keepalive_task = asyncio.get_running_loop().create_task(
                self._keepalive(), name=f"setpoint keep-alive {self}"
            )

    def stream_setpoints(self, setpoint: Callable[[float], Setpoint]) -> bool:
        """Send ``setpoint(t)`` now and have the keep-alive send it (t: the vehicle's clock, s,
        ``vehicle_time_s``) instead of zero velocity, until a setpoint goes out through any of
        the ``send_*`` methods (e.g. PX4's offboard climb, ``setpoints.OffboardClimb``, held at
        its end while the other vehicles climb)."""
        self._keepalive_stream = setpoint
        sent = self._send_keepalive()
        self.start_setpoint_keepalive()
        return sent

    def stop_setpoint_keepalive(self) -> None:
        """Stop the keep-alive (and forget any ``stream_setpoints``)."""
        self._keepalive_stream = None
        if self._keepalive_task is not None:
            self._keepalive_task.cancel()
            self._keepalive_task = None

    def _send_keepalive(self) -> bool:
        stream, t = self._keepalive_stream, self.vehicle_time_s()
        sp = stream(t) if stream is not None and t is not None else ZERO_VELOCITY
        return self._send_setpoint(
            sp.type_mask, sp.position_ned_m, sp.velocity_ned_mps, sp.accel_ned_mps2, 0.0, 0.0
        )

    async def _keepalive(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            period = self._keepalive_period_s()
            await asyncio.sleep(keepalive_wake_delay_s(loop.time(), period))
            if time.monotonic() - self._last_setpoint_s >= period:
                self._send_keepalive()

    def close(self) -> None:
        """Stop the keep-alive and stop listening (the link stays open)."""
        self.stop_setpoint_keepalive()
        self._unsubscribe()
        self._unsubscribe = _noop


def _noop() -> None:
    pass


def keepalive_wake_delay_s(now_s: float, period_s: float) -> float:
    """Seconds from ``now_s`` (the event loop's clock) to a keep-alive's next check: the next
    multiple of the largest power-of-two fraction of a second not above ``period_s``.

    Every vehicle's keep-alive wakes on that one grid, whatever its own period (each follows its
    own measured clock rate, so 10 Hz of vehicle time is 99.9 ms for one and 100.1 ms for
    another): one wake-up of the event loop per grid step for the whole fleet instead of one per
    vehicle (30 vehicles at 10 Hz: 16 a second, not 300). A check finds the last setpoint at least
    ``period_s`` old at most one grid step late, so setpoints are never more than two periods
    apart, as with a plain sleep of one period."""
    step = 2.0 ** math.floor(math.log2(period_s))
    return (math.floor(now_s / step) + 1) * step - now_s


def _is_autopilot(m: MAVLinkMessage) -> bool:
    """A HEARTBEAT from a flight controller, not from a ground station or an onboard peripheral."""
    return m.type != mavlink2.MAV_TYPE_GCS and m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID


def positions_enu(vehicles: Iterable[Vehicle]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Stack every vehicle's snapshot: positions (N, 3) ENU m, vehicle times (N,) s. No awaiting.

    Raises ``VehicleError`` naming the first vehicle with no position in the common frame yet.
    """
    snaps = []
    for v in vehicles:
        s = v._snapshot
        if s is None:
            raise VehicleError(f"{v}: no position in the common frame yet")
        snaps.append(s)
    return np.array([s.position_enu_m for s in snaps]), np.array([s.time_boot_s for s in snaps])


async def open_vehicles(
    connections: Sequence[str | Endpoint],
    *,
    tlog: TlogWriter | None = None,
    names: Sequence[str] | None = None,
    heartbeat_timeout_s: float = 10.0,
    heartbeat_hz: float = 1.0,
    **vehicle_kw,
) -> list[Vehicle]:
    """Open one link per connection string and wait (concurrently) for every vehicle's first
    HEARTBEAT. On any failure every link opened so far is closed and the first error raised
    (``LinkError`` for a bad or unusable string, ``VehicleTimeout`` for a silent vehicle).

    ``tlog`` is shared by all links; ``vehicle_kw`` goes to ``Vehicle`` (e.g. ``frame``,
    ``command_retry_s``, ``setpoint_keepalive_hz``). Close with ``close_vehicles``.
    """
    links: list[Link] = []
    try:
        for c in connections:
            links.append(await Link(c, heartbeat_hz=heartbeat_hz, tlog=tlog).open())
        labels = list(names) if names is not None else [f"R{i + 1}" for i in range(len(links))]
        vehicles = [Vehicle(link, name=n, **vehicle_kw) for link, n in zip(links, labels, strict=True)]
        await asyncio.gather(*(v.wait_heartbeat(heartbeat_timeout_s) for v in vehicles))
    except BaseException:
        for link in links:
            await link.close()
        raise
    return vehicles


async def close_vehicles(vehicles: Iterable[Vehicle]) -> None:
    """Stop each vehicle's keep-alive and close its link (idempotent)."""
    for v in vehicles:
        v.close()
        await v.link.close()
