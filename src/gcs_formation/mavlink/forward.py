"""Forwarding to another ground station (``fly --forward URL``), as mavlink-router and MAVProxy's
``--out`` do: every frame the vehicle links accept goes to that station unchanged (system ids,
sequence numbers and signatures intact), and every frame that station sends goes back to the
vehicle it is for.

    fwd = Forwarder(parse_connection_string("udpout:127.0.0.1:14650"), signing=state)
    fwd.attach(link)        # each vehicle link: its accepted frames go up, replies come back
    await fwd.open()

Routing back: a frame with a target system goes to the link that system was last heard on; one
without (HEARTBEAT, broadcasts: target 0) to every attached link. A frame for a system not heard
yet is counted and dropped. The forwarded station has its own port; the station keeps the
vehicles'. With signing on, a frame from the forwarded station reaches a vehicle only when it is
signed with the flight's key (checked as the links check the vehicles', `SigningState.check`);
unsigned and forged ones are counted and dropped. Malformed datagrams are counted and dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

from gcs_formation.mavlink.codec import Codec, MAVLinkMessage
from gcs_formation.mavlink.endpoints import Endpoint
from gcs_formation.mavlink.signing import SigningState
from gcs_formation.mavlink.transport import Address, Transport, make_transport

_NO_TARGET = 0  # MAVLink: target_system 0 is a broadcast


@dataclass
class ForwardCounters:
    """What one forward did (frames unless named bytes)."""

    up: int = 0  # vehicle frames sent to the forwarded station
    up_dropped: int = 0  # ... not sent: the station had not spoken yet (udpin) or the socket failed
    down: int = 0  # the forwarded station's frames delivered to a vehicle link (one per link)
    down_no_route: int = 0  # for a system id not heard on any link
    down_unsigned: int = 0  # signing on: unsigned or wrongly signed frames from it (dropped)
    bad: int = 0  # malformed input from it (bad CRC, truncated, unknown id)
    foreign: int = 0  # udpout: datagrams from another address than the station's (dropped)


class Forwarder:
    """One forwarded ground station: ``attach`` vehicle links, then ``open``; ``close`` at the end."""

    def __init__(self, endpoint: Endpoint, *, signing: SigningState | None = None) -> None:
        self.endpoint = endpoint
        self.signing = signing
        self.counters = ForwardCounters()
        self._codec = Codec()  # decoding only: what is forwarded is never re-encoded
        self._transport: Transport = make_transport(endpoint, self._on_bytes)
        self._links: list = []
        self._route: dict[int, object] = {}  # system id -> the link it was last heard on
        self._removers: list = []

    def attach(self, link) -> None:
        """Forward ``link``'s accepted frames up and route replies for its systems to it."""
        self._links.append(link)
        self._removers.append(link.add_handler(lambda m, link=link: self._up(link, m)))

    async def open(self) -> Forwarder:
        """Bind / connect (``LinkError`` naming the connection string on failure)."""
        await self._transport.open()
        return self

    async def close(self) -> None:
        for remove in self._removers:
            remove()
        self._removers.clear()
        await self._transport.close()

    @property
    def local_address(self) -> Address | None:
        return self._transport.local_address

    def _up(self, link, m: MAVLinkMessage) -> None:
        self._route[m._header.srcSystem] = link
        c = self.counters
        if self._transport.write(bytes(m.get_msgbuf())):
            c.up += 1
        else:
            c.up_dropped += 1

    def _on_bytes(self, data: bytes, stream: bool, addr: Address | None = None) -> None:
        c = self.counters
        if addr is not None and not self.endpoint.listens and addr != self._transport.peer_address:
            c.foreign += 1  # udpout: only the station we forward to speaks for it
            return
        codec = self._codec
        msgs = codec.decode(data, stream=stream)
        c.bad = codec.bad + codec.unknown
        for m in msgs:
            frame = bytes(m.get_msgbuf())
            if self.signing is not None and (
                self.signing.check(frame, m._header.srcSystem, m._header.srcComponent) is not None
            ):
                c.down_unsigned += 1
                continue
            target = getattr(m, "target_system", _NO_TARGET)
            if target == _NO_TARGET:
                links = self._links
            elif target in self._route:
                links = [self._route[target]]
            else:
                c.down_no_route += 1
                continue
            for link in links:
                if link.send_raw(frame, None if target == _NO_TARGET else target):
                    c.down += 1
