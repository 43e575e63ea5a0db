"""asyncio byte transports for one connection string: UDP (listen or talk first) and a TCP client.

A transport moves bytes only; it calls ``on_bytes(data, stream, addr)`` for what arrives
(``stream`` False for a whole datagram, True for a piece of a TCP stream; ``addr`` the sender
of a datagram) and ``write(buf, addr=None)`` sends one packet (to ``addr`` if given, on UDP),
returning False when there is nobody to send to yet (udpin before the peer's first datagram)
or the connection is down.
"""

from __future__ import annotations

import asyncio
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


class _DatagramProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.owner._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable and the like: the peer is not there (yet); keep going.
        self.owner.tx_errors += 1
        log.debug("%s: %s", self.owner.endpoint, exc)


class UdpTransport(Transport):
    """udpin: bind HOST:PORT and answer the last sender. udpout: send to HOST:PORT from an ephemeral port."""

    def __init__(self, endpoint: Endpoint, on_bytes: OnBytes) -> None:
        self.endpoint = endpoint
        self._on_bytes = on_bytes
        self._transport: asyncio.DatagramTransport | None = None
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
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _DatagramProtocol(self), local_addr=local, family=socket.AF_INET
            )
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
        if t is None or peer is None or t.is_closing():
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
