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
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType

from gcs_formation.mavlink.codec import Codec, MAVLinkMessage, mavlink2
from gcs_formation.mavlink.endpoints import Endpoint, parse_connection_string
from gcs_formation.mavlink.signing import SigningState, is_signed
from gcs_formation.mavlink.tlog import TlogWriter
from gcs_formation.mavlink.transport import Address, Transport, make_transport

log = logging.getLogger(__name__)

ADDRESS_HOLD_S = 2.0  # monotonic s a system's address must be silent before another takes over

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
    foreign: int = 0  # udpout: datagrams from an address other than the one we send to (dropped)
    # A system id heard from a new address while its old one still speaks (dropped; signing off,
    # this is all that tells a vehicle from an impostor using its system id).
    address_conflicts: int = 0
    unsigned_accepted: int = 0  # signing on: unsigned frames before the vehicle signs (bootstrap)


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
        signing: SigningState | None = None,
        link_id: int = 0,
    ) -> None:
        self.endpoint = (
            connection if isinstance(connection, Endpoint) else parse_connection_string(connection)
        )
        self.signing = signing
        self.codec = Codec(system_id, component_id, signing=signing, link_id=link_id)
        # Signing on: systems that have sent a genuine signed frame (from then on nothing
        # unsigned is taken from them); ``require_signed`` drops every unsigned frame.
        self.signed_systems: set[int] = set()
        self.require_signed = False
        self._addr_by_source: dict[tuple[int, int], Address] = {}  # (system, component) -> address
        self._heard: dict[tuple[tuple[int, int], Address], float] = {}  # -> last heard, monotonic s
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

    def send_raw(self, frame: bytes, system_id: int | None = None) -> bool:
        """Send an already packed frame as it is (a forwarded station's, mavlink/forward.py: its
        own system id, sequence and signature), to ``system_id``'s address as ``send`` does."""
        addr = self._addr_by_system.get(system_id) if system_id is not None else None
        return self._write(frame, addr)

    def _send_to(self, msg: MAVLinkMessage, addr: Address | None) -> bool:
        return self._write(self.codec.encode(msg), addr)

    def _write(self, buf: bytes, addr: Address | None) -> bool:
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
        # The known systems' addresses (not the transport's last sender, who may be anybody);
        # None: the transport's own peer, before any system spoke.
        for addr in addrs or (None,):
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
        if addr is not None and not self.endpoint.listens and addr != self._transport.peer_address:
            c.foreign += 1  # udpout: only the address we talk to speaks for the vehicle
            return
        codec = self.codec
        msgs = codec.decode(data, stream=stream)
        c.bad, c.unknown = codec.bad, codec.unknown
        if not msgs:
            return
        mono = time.monotonic()
        tlog = self.tlog
        now = time.time() if tlog is not None else 0.0
        by_system = self._addr_by_system if addr is not None and self.endpoint.listens else None
        signing = self.signing
        for m in msgs:
            sid = m._header.srcSystem
            src = (sid, m._header.srcComponent)
            if by_system is not None and not self._address_ok(src, addr, mono):
                c.address_conflicts += 1
                continue
            if signing is not None and not self._signature_ok(m, sid):
                continue
            c.rx += 1
            self.last_rx_monotonic_s = mono
            if by_system is not None:
                by_system[sid] = addr
                self._addr_by_source[src] = addr
                heard = self._heard
                heard[(src, addr)] = mono
                if len(heard) > 4096:  # many senders (a flood): forget the long silent ones
                    self._heard = {k: t for k, t in heard.items() if mono - t <= ADDRESS_HOLD_S}
            if tlog is not None:
                tlog.write(m.get_msgbuf(), now)
            for h in self._by_system.get(m._header.srcSystem, ()):
                self._call(h, m)
            for h in self._any:
                self._call(h, m)

    def _address_ok(self, src: tuple[int, int], addr: Address, mono: float) -> bool:
        """udpin: the (system, component) ``src`` may move to ``addr`` only once its old address
        has been silent for ``ADDRESS_HOLD_S`` (a vehicle restarted on a new port), never while
        both speak."""
        old = self._addr_by_source.get(src)
        if old is None or old == addr:
            return True
        return mono - self._heard.get((src, old), -math.inf) > ADDRESS_HOLD_S

    def _signature_ok(self, m: MAVLinkMessage, sid: int) -> bool:
        """Signing on: genuine signed frames pass; unsigned ones only from a system that has not
        signed yet, before ``require_signed`` (the SETUP_SIGNING bootstrap). Rejections are
        counted in ``signing.counters``."""
        frame = bytes(m.get_msgbuf())
        if is_signed(frame):
            if self.signing.check(frame, sid, m._header.srcComponent) is not None:
                return False
            self.signed_systems.add(sid)
            return True
        if self.require_signed or sid in self.signed_systems:
            self.signing.counters.unsigned += 1
            return False
        self.counters.unsigned_accepted += 1
        return True

    def _call(self, h: Handler, m: MAVLinkMessage) -> None:
        try:
            h(m)
        except Exception:  # a handler bug must not take the link (and the flight) down
            log.exception("%s: handler %r failed on %s", self.endpoint, h, m.get_type())
