"""asyncio byte transports for one connection string: UDP (listen or talk first) and a TCP client.

A transport moves bytes only; it calls ``on_bytes(data, stream, addr)`` for what arrives
(``stream`` False for a whole datagram, True for a piece of a TCP stream; ``addr`` the sender
of a datagram) and ``write(buf, addr=None)`` sends one packet (to ``addr`` if given, on UDP),
returning False when there is nobody to send to yet (udpin before the peer's first datagram)
or the connection is down.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import socket
from collections.abc import Callable

from gcs_formation.mavlink.endpoints import Endpoint
from gcs_formation.mavlink.errors import LinkError

log = logging.getLogger(__name__)

Address = tuple[str, int]
OnBytes = Callable[[bytes, bool, "Address | None"], None]


class Transport:
    """Interface shared by the UDP and TCP transports."""

    endpoint: Endpoint
    tx_errors: int = 0

    async def open(self) -> None:
        raise NotImplementedError

    def write(self, buf: bytes, addr: Address | None = None) -> bool:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    @property
    def local_address(self) -> Address | None:
        raise NotImplementedError

    @property
    def peer_address(self) -> Address | None:
        raise NotImplementedError


RECV_BYTES = 65536  # larger than any UDP datagram (65507 bytes of payload)
DRAIN_MAX = 4
"""Datagrams read per wake-up of a socket at most; the rest waits for the next turn of the event
loop, so that a backlog (the process was descheduled, a flood) is read interleaved with the timers
(the ticks, the heartbeat, the keep-alive) as asyncio's one datagram per turn is, not before them."""


class _DatagramSocket:
    """A non-blocking UDP socket on the event loop, read by one reader callback that drains every
    pending datagram (up to ``DRAIN_MAX``) per wake-up, instead of asyncio's DatagramProtocol
    (one callback per datagram, each through the transport's and the protocol's layers). Sends go
    straight to ``sendto``; one that would block is queued and sent when the socket can write, as
    asyncio's datagram transport does. OS errors (ICMP port unreachable reported on the socket)
    are counted in the owner's ``tx_errors``, as asyncio's ``error_received`` counted them.
    ``get_extra_info`` answers "socket" and "sockname" like an asyncio transport."""

    def __init__(self, loop: asyncio.AbstractEventLoop, sock: socket.socket, owner: UdpTransport) -> None:
        self._loop = loop
        self._sock = sock
        self._owner = owner
        self._fd = sock.fileno()
        self._closing = False
        self._queue: collections.deque[tuple[bytes, Address]] = collections.deque()
        loop.add_reader(self._fd, self._read_ready)

    def _read_ready(self) -> None:
        recvfrom, owner = self._sock.recvfrom, self._owner
        for _ in range(DRAIN_MAX):
            try:
                data, addr = recvfrom(RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # an ICMP error reported on the socket: the peer is not there (yet)
                owner.tx_errors += 1
                log.debug("%s: %s", owner.endpoint, e)
                continue
            owner._received(data, addr)  # looked up each time: a benchmark may wrap it
            if self._closing:
                return

    def sendto(self, data: bytes, addr: Address) -> None:
        if self._queue:
            self._queue.append((data, addr))
            return
        try:
            self._sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self._queue.append((data, addr))
            self._loop.add_writer(self._fd, self._write_ready)
        except OSError as e:
            self._owner.tx_errors += 1
            log.debug("%s: %s", self._owner.endpoint, e)

    def _write_ready(self) -> None:
        q = self._queue
        while q:
            data, addr = q[0]
            try:
                self._sock.sendto(data, addr)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                self._owner.tx_errors += 1
                log.debug("%s: %s", self._owner.endpoint, e)
            q.popleft()
        self._loop.remove_writer(self._fd)

    def is_closing(self) -> bool:
        return self._closing

    def get_extra_info(self, name: str, default=None):
        if name == "socket":
            return self._sock
        if name == "sockname":
            return self._sock.getsockname()
        return default

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        self._loop.remove_reader(self._fd)
        if self._queue:
            self._queue.clear()
            self._loop.remove_writer(self._fd)
        self._sock.close()


class UdpTransport(Transport):
    """udpin: bind HOST:PORT and answer the last sender. udpout: send to HOST:PORT from an ephemeral port."""

    def __init__(self, endpoint: Endpoint, on_bytes: OnBytes) -> None:
        self.endpoint = endpoint
        self._on_bytes = on_bytes
        self._transport: _DatagramSocket | None = None
        self._peer: Address | None = None
        self.tx_errors = 0

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        try:
            if ep.listens:
                local = (ep.host, ep.port)
            else:
                self._peer = await _resolve(ep)
                # A vehicle on this machine: listen on loopback only, not on every interface.
                local = ("127.0.0.1" if self._peer[0].startswith("127.") else "0.0.0.0", 0)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setblocking(False)
                sock.bind(local)
            except BaseException:
                sock.close()
                raise
            self._transport = _DatagramSocket(loop, sock, self)
        except OSError as e:
            raise LinkError(
                f"connection string {ep.text!r}: cannot open UDP socket: {e.strerror or e}"
            ) from e

    def _received(self, data: bytes, addr: Address) -> None:
        if self.endpoint.listens:
            self._peer = addr  # replies go to the last sender, as pymavlink's udpin does
        self._on_bytes(data, False, addr)

    def write(self, buf: bytes, addr: Address | None = None) -> bool:
        t = self._transport
        peer = addr if addr is not None else self._peer
        if t is None or peer is None or t._closing:
            return False
        t.sendto(buf, peer)
        return True

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def local_address(self) -> Address | None:
        if self._transport is None:
            return None
        return self._transport.get_extra_info("sockname")[:2]

    @property
    def peer_address(self) -> Address | None:
        return self._peer


class TcpTransport(Transport):
    """tcp:HOST:PORT client; reconnects every ``retry_s`` after the server goes away."""

    def __init__(self, endpoint: Endpoint, on_bytes: OnBytes, *, retry_s: float = 1.0) -> None:
        self.endpoint = endpoint
        self._on_bytes = on_bytes
        self._retry_s = retry_s
        self._writer: asyncio.StreamWriter | None = None
        self._reader_task: asyncio.Task[None] | None = None
        self._closing = False
        self.tx_errors = 0
        self.reconnects = 0

    async def _connect(self) -> asyncio.StreamReader:
        ep = self.endpoint
        reader, writer = await asyncio.open_connection(ep.host, ep.port)
        sock = writer.get_extra_info("socket")
        if sock is not None:
            # Setpoints are small and latency matters more than packing them together.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._writer = writer
        return reader

    async def open(self) -> None:
        try:
            reader = await self._connect()
        except OSError as e:
            raise LinkError(
                f"connection string {self.endpoint.text!r}: cannot connect: {e.strerror or e}"
            ) from e
        self._reader_task = asyncio.create_task(self._read_loop(reader), name=f"tcp-read {self.endpoint}")

    async def _read_loop(self, reader: asyncio.StreamReader) -> None:
        while not self._closing:
            try:
                data = await reader.read(65536)
            except OSError:
                data = b""
            if data:
                self._on_bytes(data, True, None)
                continue
            self._drop_writer()
            while not self._closing:
                await asyncio.sleep(self._retry_s)
                try:
                    reader = await self._connect()
                    self.reconnects += 1
                    break
                except OSError:
                    continue

    def _drop_writer(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def write(self, buf: bytes, addr: Address | None = None) -> bool:
        w = self._writer
        if w is None or w.is_closing():
            return False
        w.write(buf)
        return True

    async def close(self) -> None:
        self._closing = True
        if self._reader_task is not None:
            self._reader_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader_task
        self._drop_writer()

    @property
    def local_address(self) -> Address | None:
        return None if self._writer is None else self._writer.get_extra_info("sockname")[:2]

    @property
    def peer_address(self) -> Address | None:
        return None if self._writer is None else self._writer.get_extra_info("peername")[:2]


async def _resolve(ep: Endpoint) -> Address:
    loop = asyncio.get_running_loop()
    try:
        infos = await loop.getaddrinfo(ep.host, ep.port, family=socket.AF_INET, type=socket.SOCK_DGRAM)
    except OSError as e:
        raise LinkError(f"connection string {ep.text!r}: cannot resolve host {ep.host!r}: {e}") from e
    return infos[0][4][:2]


def make_transport(endpoint: Endpoint, on_bytes: OnBytes) -> Transport:
    """The transport for ``endpoint.kind``."""
    if endpoint.kind == "tcp":
        return TcpTransport(endpoint, on_bytes)
    return UdpTransport(endpoint, on_bytes)
