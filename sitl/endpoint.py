"""One vehicle's UDP endpoint: sockets, links, per-link telemetry schedule, codec at the edge.

Two sockets per vehicle, as ArduPilot's SITL offers and ground stations expect:

* the **out** socket (ephemeral local port) sends to a fixed address, ``127.0.0.1:Q+10i`` or
  ``--gcs``: a ground station listening there (``udpin:``) gets telemetry without talking
  first, and its replies (sent to the telemetry's source address) land on this socket;
* the **listen** socket (``127.0.0.1:P+i``) for clients that talk first (MAVSDK
  ``udpout://``, MAVProxy ``udpout:``): it answers whoever talked to it last.

**PX4's layout** (``first_peer=True``, ``--ports px4``): one socket on the listen address
(18570+i), as PX4's GCS link has. It sends to ``out_addr`` (PX4: 127.0.0.1:14550) until a
datagram arrives, then to that first sender only for the rest of the run
(mavlink_receiver.cpp: the partner address is set once). A later sender's messages are still
handled, as PX4 parses every datagram on the port, but everything goes to the first peer: a
second peer gets nothing.

Each destination is a *link* with its own sequence number and its own stream intervals
(SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM act on the link they arrive on, as on a real
autopilot), so a MAVProxy attached to one port does not slow the ground station's streams.
Messages due in the same control period go out in one datagram (as ArduPilot's UDP driver
does), which every MAVLink parser handles.

Inbound: pymavlink's ``parse_buffer`` on each datagram with a fresh parser state, robust
parsing on. Malformed, truncated, bad-CRC and unknown-id data is counted and dropped; an
exception anywhere in handling is counted, never raised into the event loop.

**Signing** (sitl.signing, ArduPilot's rules): once the vehicle has a key, every frame it sends
is signed (link id 0 out, 1 listen, 2 out-reply; PX4's one link 0; one timestamp for the
vehicle), and every frame received is checked before it is handled: unsigned, wrongly signed,
replayed and stale frames are counted and dropped. pymavlink's parser runs with signing off (it parses signed
frames all the same) and the check is sitl.signing's, which records a stream's timestamp only
after the signature is good. Where a link sends does not depend on signing: any datagram on the
listen port still makes its sender the one answered (a client that has just been given the key
must hear the vehicle's newer timestamps to catch up with them, as it would on ArduPilot's links).
"""

from __future__ import annotations

import asyncio
import math
import sys

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import wire
from sitl.autopilot import Autopilot, LinkContext
from sitl.telemetry import DATA_STREAMS, build_message, build_payload, default_intervals_s, streamable
from sitl.telemetry_scalar import ScalarTelemetry

Address = tuple[str, int]

MAX_DATAGRAM_BYTES = 1200  # coalesce messages up to this size
MAX_SEND_BUFFER_BYTES = 256 * 1024  # drop telemetry rather than queue without bound
MIN_INTERVAL_S = 1.0 / 400.0  # fastest stream a client may ask for (ArduPilot's main loop rate)
_NO_BUILDERS: dict = {}


class TelemetrySchedule:
    """Which streams are due when: msg id -> interval (simulated s, inf = off) and next due time."""

    def __init__(self, defaults: dict[int, float], allowed: set[int]) -> None:
        self.defaults = dict(defaults)
        self.allowed = allowed
        self.intervals = dict(defaults)
        self.next_due = {mid: 0.0 for mid, iv in defaults.items() if math.isfinite(iv)}
        self.earliest = 0.0  # simulated s of the next stream due

    def set_interval(self, msg_id: int, interval_s: float | None, now_s: float) -> bool:
        """None = back to the default; inf = off. False if the message cannot be streamed."""
        if msg_id not in self.allowed:
            return False
        iv = self.defaults.get(msg_id, math.inf) if interval_s is None else interval_s
        self.intervals[msg_id] = iv
        if math.isfinite(iv):
            self.next_due[msg_id] = now_s  # first one now, then every interval
        else:
            self.next_due.pop(msg_id, None)
        self.earliest = min(self.next_due.values(), default=math.inf)
        return True

    def due(self, now_s: float) -> list[int]:
        """Streams due at ``now_s``; each then moves on by its interval (no catch-up bursts)."""
        lim = now_s + 1e-7
        if lim < self.earliest:
            return []
        out = []
        next_due, intervals = self.next_due, self.intervals
        earliest = math.inf
        for mid, t in next_due.items():  # values change, keys do not: iterating stays valid
            if t <= lim:
                out.append(mid)
                nt = t + intervals[mid]
                if not nt > lim:
                    nt = now_s + intervals[mid]
                next_due[mid] = t = nt
            if t < earliest:
                earliest = t
        self.earliest = earliest
        return out


class Link(LinkContext):
    """One destination: socket + address + its own codec sequence and stream schedule."""

    def __init__(self, name: str, endpoint: VehicleEndpoint, addr: Address | None, link_id: int = 0) -> None:
        self.name = name
        self.endpoint = endpoint
        self.addr = addr
        self.transport: asyncio.DatagramTransport | None = None
        ap = endpoint.autopilot
        self.mav = mavlink.MAVLink(None, ap.sysid, ap.compid)
        self.mav.signing.link_id = link_id  # signing: ArduPilot's link id is the channel number
        self.schedule = TelemetrySchedule(default_intervals_s(ap), streamable(ap))
        self._pending: list[bytes] = []
        self._pending_len = 0

    # LinkContext ---------------------------------------------------------------------------
    def set_message_interval(self, msg_id: int, interval_s: float | None) -> bool:
        if interval_s is not None:
            interval_s = max(interval_s, MIN_INTERVAL_S)
        self.endpoint._next_due = 0.0
        return self.schedule.set_interval(msg_id, interval_s, self.endpoint.autopilot.t_s)

    def message_interval(self, msg_id: int) -> float | None:
        if msg_id not in self.schedule.allowed:
            return None
        return self.schedule.intervals.get(msg_id, math.inf)

    def request_data_stream(self, stream_id: int, rate_hz: float, start: bool) -> None:
        ids = DATA_STREAMS.get(stream_id, ())
        for mid in ids:
            if mid not in self.schedule.allowed:
                continue
            iv = 1.0 / rate_hz if start and rate_hz > 0 and math.isfinite(rate_hz) else math.inf
            self.set_message_interval(mid, iv)

    # sending -------------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        return self.addr is not None and self.transport is not None

    def queue(self, msg) -> None:
        """Pack ``msg`` with this link's sequence number and add it to the pending datagram."""
        mav = self.mav
        sg = self.endpoint.autopilot.signing
        if sg.key is not None:  # signed with the vehicle's one clock (pack() moves it up by one)
            s = mav.signing
            s.secret_key, s.sign_outgoing, s.timestamp = sg.key, True, sg.timestamp
            b = msg.pack(mav)
            sg.timestamp = s.timestamp
        else:
            mav.signing.sign_outgoing = False
            b = msg.pack(mav)  # pack() does not advance seq (mav.send would, with more overhead)
        mav.seq = (mav.seq + 1) & 0xFF
        self._add(b)

    def queue_payloads(self, payloads: list[tuple[int, bytes]]) -> None:
        """Frame (message id, payload) pairs (unsigned: the vehicle has no key) with this link's
        next sequence numbers and add them to the pending datagram; the same bytes as ``queue``."""
        mav = self.mav
        seq = mav.seq
        bs = wire.frames(payloads, seq, mav.srcSystem, mav.srcComponent)
        mav.seq = (seq + len(bs)) & 0xFF
        pending = self._pending
        size = self._pending_len
        for b in bs:  # _add, with the size kept in a local
            n = len(b)
            if size + n > MAX_DATAGRAM_BYTES:
                self._pending_len = size
                self.flush()
                size = 0
            pending.append(b)
            size += n
        self._pending_len = size

    def _add(self, b: bytes) -> None:
        if self._pending_len + len(b) > MAX_DATAGRAM_BYTES:
            self.flush()
        self._pending.append(b)
        self._pending_len += len(b)

    def flush(self) -> None:
        if not self._pending:
            return
        data = b"".join(self._pending)
        n = len(self._pending)
        self._pending.clear()
        self._pending_len = 0
        c = self.endpoint.autopilot.counters
        t = self.transport
        if t is None or self.addr is None:
            return
        if t.get_write_buffer_size() > MAX_SEND_BUFFER_BYTES:
            c.tx_errors += 1
            return
        try:
            t.sendto(data, self.addr)
        except OSError:
            c.tx_errors += 1
            return
        c.tx_datagrams += 1
        c.tx_messages += n


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, endpoint: VehicleEndpoint, kind: str) -> None:
        self.endpoint = endpoint
        self.kind = kind

    def datagram_received(self, data: bytes, addr) -> None:
        self.endpoint.datagram_received(self.kind, data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable when nobody listens at the target: normal, count and go on.
        self.endpoint.autopilot.counters.tx_errors += 1


def _new_parser(sysid: int):
    p = mavlink.MAVLink(None, sysid, 1)
    p.robust_parsing = True
    return p


class VehicleEndpoint:
    """Sockets and links of one vehicle; the simulation loop calls ``after_step`` each period."""

    def __init__(
        self,
        autopilot: Autopilot,
        listen_addr: Address | None,
        out_addr: Address | None,
        out_bind_host: str = "127.0.0.1",
        first_peer: bool = False,
    ) -> None:
        """``first_peer``: PX4's layout (module docstring); ``out_addr`` is then the address sent
        to before the first peer talks (None: nowhere), and ``listen_addr`` the only socket."""
        self.autopilot = autopilot
        self.first_peer = first_peer
        self.peer: Address | None = None  # first_peer: the locked partner, once one talked
        self.listen_addr_requested = listen_addr
        self.out_addr = out_addr
        self.out_bind_host = out_bind_host
        self.listen_addr: Address | None = None  # actual, after start
        self.out_local_addr: Address | None = None
        self.out_link = Link("out", self, out_addr, 0) if out_addr is not None and not first_peer else None
        self.out_reply_link = Link("out-reply", self, None, 2)
        self.listen_link = Link("listen", self, out_addr if first_peer else None, 0 if first_peer else 1)
        links = (self.listen_link,) if first_peer else (self.out_link, self.listen_link, self.out_reply_link)
        self._links = tuple(link for link in links if link is not None)
        self._parsers = {"listen": _new_parser(autopilot.sysid), "out": _new_parser(autopilot.sysid)}
        self._next_due = 0.0  # earliest stream due on any active link, simulated s
        # While the clock runs periods back to back (sockets not served in between), each link's
        # telemetry collects in one datagram (up to MAX_DATAGRAM_BYTES), sent by ``flush``.
        self.hold = False
        self._error_reported = False
        self._utc_set = False  # signing: the timestamp raised to UTC once the GPS has a fix
        self._scalar = ScalarTelemetry(autopilot)  # the hot kinds, once through the readiness stages

    @property
    def links(self) -> tuple[Link, ...]:
        """Every link of this vehicle, the sending one (if any) first; fixed at construction."""
        return self._links

    async def start(self) -> None:
        """Bind the sockets (port 0 = ephemeral; the actual ports are then in listen_addr etc.)."""
        loop = asyncio.get_running_loop()
        if self.listen_addr_requested is not None:
            t, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self, "listen"), local_addr=self.listen_addr_requested
            )
            self.listen_link.transport = t
            self.listen_addr = t.get_extra_info("sockname")[:2]
            if self.first_peer:
                self.out_local_addr = self.listen_addr  # PX4 sends from its one port
        if self.out_link is not None:
            t, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self, "out"), local_addr=(self.out_bind_host, 0)
            )
            self.out_link.transport = t
            self.out_reply_link.transport = t
            self.out_local_addr = t.get_extra_info("sockname")[:2]

    def close(self) -> None:
        for link in self.links:
            link.flush()
        self.autopilot.signing.save()  # the timestamp, on exit too
        for link in (self.listen_link, self.out_link):
            if link is not None and link.transport is not None:
                link.transport.close()

    # inbound -------------------------------------------------------------------------------
    def _link_for(self, kind: str, addr: Address) -> Link:
        """The link a datagram from ``addr`` on socket ``kind`` belongs to."""
        if self.first_peer or kind == "listen":
            return self.listen_link
        if self.out_link is not None and addr == self.out_addr:
            return self.out_link
        return self.out_reply_link

    def _claim(self, link: Link, addr: Address) -> None:
        """``addr`` talked on ``link``: it becomes where the link sends (PX4: the first peer only)."""
        if self.first_peer:
            if self.peer is None:  # PX4: the first sender becomes the partner for good
                self.peer = addr
                link.addr = addr
                self._next_due = 0.0
            return
        if link is self.out_link:
            return  # the fixed address
        if link.addr is None:
            self._next_due = 0.0  # a link just became active: its streams start now
        link.addr = addr  # answer whoever talked last

    def datagram_received(self, kind: str, data: bytes, addr) -> None:
        ap = self.autopilot
        c = ap.counters
        c.rx_datagrams += 1
        addr = (addr[0], addr[1])
        link = self._link_for(kind, addr)
        self._claim(link, addr)
        p = self._parsers[kind]
        # Fresh parser state per datagram: a truncated message must not eat the next datagram.
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
        try:
            msgs = p.parse_buffer(data) or []
        except Exception:
            c.rx_bad += 1
            return
        if p.buf_len() > 0:
            c.rx_truncated += 1
        for m in msgs:
            mid = m.get_msgId()
            if mid == mavlink.MAVLINK_MSG_ID_BAD_DATA:
                c.rx_bad += 1
                continue
            if mid == mavlink.MAVLINK_MSG_ID_UNKNOWN:
                c.rx_unknown += 1
                continue
            why = ap.signing.check(m.get_msgbuf(), mid, m.get_srcSystem(), m.get_srcComponent())
            if why is not None:
                setattr(c, why, getattr(c, why) + 1)
                continue
            c.rx_messages += 1
            try:
                replies = ap.handle(m, link)
            except Exception as e:  # a handler bug must not take the vehicle down
                c.rx_bad += 1
                if not self._error_reported:
                    self._error_reported = True
                    print(f"sitl: vehicle {ap.sysid}: error handling {m.get_type()}: {e!r}", file=sys.stderr)
                continue
            for r in replies:
                link.queue(r)
        self._drain_outbox()
        link.flush()

    # outbound ------------------------------------------------------------------------------
    def _drain_outbox(self) -> None:
        ap = self.autopilot
        if not ap.outbox:
            return
        msgs, ap.outbox = ap.outbox, []
        # A message id stands for that message as it is now (HOME_POSITION when home is set).
        msgs = [build_message(m, ap, requested=True) if isinstance(m, int) else m for m in msgs]
        msgs = [m for m in msgs if m is not None]
        for link in self.links:
            if link.active:
                for m in msgs:
                    link.queue(m)
                link.flush()

    def after_step(self) -> None:
        """Send what is due at the autopilot's current simulated time on every active link."""
        if self.housekeeping():
            self.send_due(self.due_jobs(), None)

    def housekeeping(self) -> bool:
        """Signing clock and STATUSTEXTs; True when streams are due now (``due_jobs``)."""
        ap = self.autopilot
        sg = ap.signing
        if not self._utc_set and ap.gps_fixed:  # AP_RTC set from GPS: update_signing_timestamp
            self._utc_set = True
            sg.utc_update(ap.boot_unix_s + ap.t_s)
        if sg.key is not None:
            sg.tick(ap.t_s)
        if ap.outbox:
            self._drain_outbox()
        return ap.t_s + 1e-7 >= self._next_due

    def due_jobs(self) -> list[tuple[Link, list[int]]]:
        """(link, message ids due on it now) for every active link; each schedule moves on."""
        t = self.autopilot.t_s
        jobs = []
        next_due = math.inf
        for link in self._links:
            if link.addr is None or link.transport is None:  # not link.active
                continue
            sched = link.schedule
            due = sched.due(t)
            if due:
                jobs.append((link, due))
            if sched.earliest < next_due:
                next_due = sched.earliest
        self._next_due = next_due
        return jobs

    @property
    def signed(self) -> bool:
        """Frames go out signed (the vehicle has a key): pymavlink packs them."""
        return self.autopilot.signing.key is not None

    def send_due(self, jobs: list[tuple[Link, list[int]]], payloads: dict[int, bytes | None] | None) -> None:
        """Send each link's due messages in one datagram (or more, up to MAX_DATAGRAM_BYTES each).

        A message is built once for all links (``payloads``: id -> payload already built for this
        vehicle this period, e.g. by sitl.telemetry_batch; the rest are built here)."""
        ap = self.autopilot
        if self.signed:  # pymavlink signs: message objects, built once for all links
            msgs: dict = {}
            for link, due in jobs:
                for mid in due:
                    m = msgs.get(mid, msgs)
                    if m is msgs:
                        m = msgs[mid] = build_message(mid, ap)
                    if m is not None:
                        link.queue(m)
                if not self.hold:
                    link.flush()
            return
        built = {} if payloads is None else payloads
        # The hot kinds from sitl.telemetry_scalar (the same bytes) once through the readiness
        # stages, the others (and those not given in ``payloads``) from the reference builders.
        fast = self._scalar.builders if payloads is None and ap.t_s >= self._scalar.up_s else _NO_BUILDERS
        for link, due in jobs:
            out = []
            for mid in due:
                m = built.get(mid, built)
                if m is built:
                    b = fast.get(mid)
                    m = built[mid] = b() if b is not None else build_payload(mid, ap)
                if m is not None:
                    out.append((mid, m))
            link.queue_payloads(out)
            if not self.hold:
                link.flush()

    def flush(self) -> None:
        """Send what every link holds (the clock calls it after a run of periods, ``hold``)."""
        for link in self._links:
            if link._pending:
                link.flush()
