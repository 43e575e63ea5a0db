"""One MAVLink link (one connection string) on asyncio: codec, transport, heartbeat, tlog, demux.

    async with Link("udpin:127.0.0.1:14550", tlog=writer) as link:
        link.add_handler(on_msg, system_id=1)   # demultiplexed by source system id
        link.send(link.mav.command_long_encode(...))

The link sends the station's own HEARTBEAT (type GCS, autopilot INVALID) at ``heartbeat_hz``
from (``system_id``, ``component_id``), default (255, 190). Malformed input is counted in
``counters.bad`` and dropped; a handler that raises is logged and does not stop the link.

On a listening (udpin) link several vehicles may share the port (e.g. an emulator's ``--gcs``
or a router): the link remembers each system's address, ``send(msg, system_id)`` goes to that
system's address, and the heartbeat goes to every known address. Otherwise replies go to the
last sender, as in pymavlink.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType

from gcs_formation.mavlink.codec import Codec, MAVLinkMessage, mavlink2
from gcs_formation.mavlink.endpoints import Endpoint, parse_connection_string
from gcs_formation.mavlink.tlog import TlogWriter
from gcs_formation.mavlink.transport import Address, Transport, make_transport

log = logging.getLogger(__name__)

Handler = Callable[[MAVLinkMessage], None]


@dataclass
class LinkCounters:
    """Traffic counters of one link (messages unless named bytes)."""

    rx: int = 0  # good messages received
    tx: int = 0  # messages sent
    bad: int = 0  # malformed input dropped: bad CRC, bad prefix, truncated frames
    unknown: int = 0  # well-formed messages of an id the dialect does not know (dropped)
    rx_bytes: int = 0
    tx_bytes: int = 0
    tx_no_peer: int = 0  # sends dropped because there was nobody to send to yet
    tx_errors: int = 0  # socket errors reported by the OS (e.g. ICMP port unreachable)
    heartbeats_sent: int = 0


class Link:
    """One connection to one vehicle (or a router carrying several), demultiplexed by system id."""

    def __init__(
        self,
        connection: str | Endpoint,
        *,
        system_id: int = 255,
        component_id: int = mavlink2.MAV_COMP_ID_MISSIONPLANNER,
        heartbeat_hz: float = 1.0,
        tlog: TlogWriter | None = None,
    ) -> None:
        self.endpoint = (
            connection if isinstance(connection, Endpoint) else parse_connection_string(connection)
        )
        self.codec = Codec(system_id, component_id)
        self.mav = self.codec.mav  # message constructors: link.mav.heartbeat_encode(...), etc.
        self.counters = LinkCounters()
        self.tlog = tlog
        self.heartbeat_hz = heartbeat_hz
        self._transport: Transport = make_transport(self.endpoint, self._on_bytes)
        self._by_system: dict[int, list[Handler]] = {}
        self._any: list[Handler] = []
        self._heartbeat_task: asyncio.Task[None] | None = None
        self._heartbeat_wake = asyncio.Event()
        self._open = False
        self._addr_by_system: dict[int, Address] = {}
        self.last_rx_monotonic_s: float | None = None

    # ---- lifecycle -------------------------------------------------------------------------
    async def open(self) -> Link:
        """Bind / connect and start the heartbeat; raises ``LinkError`` naming the string."""
        if self._open:
            return self
        await self._transport.open()
        self._open = True
        self._heartbeat_task = asyncio.create_task(self._heartbeat_loop(), name=f"heartbeat {self.endpoint}")
        return self

    async def close(self) -> None:
        """Stop the heartbeat, close the socket and flush the tlog (the tlog stays open: it may be shared)."""
        if not self._open:
            return
        self._open = False
        if self._heartbeat_task is not None:
            self._heartbeat_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._heartbeat_task
        await self._transport.close()
        if self.tlog is not None:
            self.tlog.flush()

    async def __aenter__(self) -> Link:
        return await self.open()

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def local_address(self) -> Address | None:
        """(host, port) this side is bound to; the port a udpin:HOST:0 link actually got."""
        return self._transport.local_address

    @property
    def peer_address(self) -> Address | None:
        """(host, port) packets go to: the fixed address (udpout/tcp) or the last sender (udpin)."""
        return self._transport.peer_address

    def __repr__(self) -> str:
        return f"Link({self.endpoint.text!r})"

    # ---- sending ---------------------------------------------------------------------------
    def send(self, msg: MAVLinkMessage, system_id: int | None = None) -> bool:
        """Pack and send one message now (no await); False if dropped for want of a peer.

        ``system_id``: the vehicle it is for; on a udpin link it picks that vehicle's address.
        """
        addr = self._addr_by_system.get(system_id) if system_id is not None else None
        return self._send_to(msg, addr)

    def _send_to(self, msg: MAVLinkMessage, addr: Address | None) -> bool:
        buf = self.codec.encode(msg)
        c = self.counters
        t = self._transport
        if not t.write(buf, addr):
            c.tx_no_peer += 1
            return False
        c.tx_errors = t.tx_errors
        c.tx += 1
        c.tx_bytes += len(buf)
        if self.tlog is not None:
            self.tlog.write(buf)
        return True

    def send_heartbeat(self) -> bool:
        """The station's HEARTBEAT (type GCS, autopilot INVALID, state ACTIVE), to every peer."""
        addrs = set(self._addr_by_system.values())
        ok = False
        for addr in addrs if len(addrs) > 1 else (None,):  # None: the transport's own peer
            msg = self.mav.heartbeat_encode(
                mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
            )
            if self._send_to(msg, addr):
                ok = True
                self.counters.heartbeats_sent += 1
        return ok

    def set_heartbeat_rate(self, hz: float) -> None:
        """Change the heartbeat rate, Hz (e.g. x speed-up for an emulator on simulated time); 0 stops it."""
        self.heartbeat_hz = hz
        self._heartbeat_wake.set()

    async def _heartbeat_loop(self) -> None:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            hz = self.heartbeat_hz
            if hz > 0:
                self.send_heartbeat()
                if self.tlog is not None:
                    self.tlog.flush_if_due(1.0)  # a crash loses at most ~1 wall s of log
                # Fixed schedule, so the rate does not drift with the loop's latency.
                next_t = max(next_t + 1.0 / hz, loop.time())
                timeout = next_t - loop.time()
            else:
                timeout = None
            self._heartbeat_wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._heartbeat_wake.wait(), timeout)
            if self._heartbeat_wake.is_set():
                next_t = loop.time()

    # ---- receiving -------------------------------------------------------------------------
    def add_handler(self, handler: Handler, system_id: int | None = None) -> Callable[[], None]:
        """Call ``handler(msg)`` for each good message from ``system_id`` (every system when None).

        Returns a function that removes the handler. Handlers run in the event loop's callback,
        so they must be quick and must not await.
        """
        bucket = self._any if system_id is None else self._by_system.setdefault(system_id, [])
        bucket.append(handler)

        def remove() -> None:
            with contextlib.suppress(ValueError):
                bucket.remove(handler)

        return remove

    def _on_bytes(self, data: bytes, stream: bool, addr: Address | None = None) -> None:
        c = self.counters
        c.rx_bytes += len(data)
        codec = self.codec
        msgs = codec.decode(data, stream=stream)
        c.bad, c.unknown = codec.bad, codec.unknown
        if not msgs:
            return
        self.last_rx_monotonic_s = time.monotonic()
        tlog = self.tlog
        now = time.time() if tlog is not None else 0.0
        by_system = self._addr_by_system if addr is not None and self.endpoint.listens else None
        for m in msgs:
            c.rx += 1
            if by_system is not None:
                by_system[m._header.srcSystem] = addr
            if tlog is not None:
                tlog.write(m.get_msgbuf(), now)
            for h in self._by_system.get(m._header.srcSystem, ()):
                self._call(h, m)
            for h in self._any:
                self._call(h, m)

    def _call(self, h: Handler, m: MAVLinkMessage) -> None:
        try:
            h(m)
        except Exception:  # a handler bug must not take the link (and the flight) down
            log.exception("%s: handler %r failed on %s", self.endpoint, h, m.get_type())
