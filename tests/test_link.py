"""The link: connection strings, real pymavlink peers both ways, demux, garbage, heartbeat, TCP."""

from __future__ import annotations

import asyncio
import socket
import sys

import pytest
from test_link_peer import PymavlinkPeer, async_test, mav2

from gcs_formation.errors import UserError
from gcs_formation.mavlink import Link, LinkError, parse_connection_list, parse_connection_string


# ---- connection strings --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("udpin:127.0.0.1:14550", "udpin", "127.0.0.1", 14550),
        ("udp:0.0.0.0:14560", "udpin", "0.0.0.0", 14560),
        ("udpin:127.0.0.1:0", "udpin", "127.0.0.1", 0),
        ("udpout:localhost:14550", "udpout", "localhost", 14550),
        ("UDPOUT:10.0.0.2:65535", "udpout", "10.0.0.2", 65535),
        ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
        ("  tcp:sitl-host.local:5762 ", "tcp", "sitl-host.local", 5762),
    ],
)
def test_good_connection_strings_parse(text, kind, host, port):
    ep = parse_connection_string(text)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)
    assert ep.text == text.strip()


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("udpin:1.2.3", "missing port"),
        ("foo:1:2", "unknown scheme 'foo'"),
        ("udpin:127.0.0.1:70000", "port 70000 out of range 0-65535"),
        ("udpout:127.0.0.1:0", "port 0 out of range 1-65535"),
        ("tcp:127.0.0.1:-1", "port '-1' is not a number"),
        ("udpin::14550", "missing host"),
        ("udpin:127.0.0.1:", "missing port"),
        ("udpin:", "missing host and port"),
        ("", "empty"),
        ("   ", "empty"),
        ("udpin:1.2.3:14550", "host '1.2.3' is not an IPv4 address"),
        ("udpin:300.1.1.1:14550", "host '300.1.1.1' is not an IPv4 address"),
        ("udpin:127.0.0.1:14550:1", "3 fields after the scheme"),
        ("udpout:bad host:14550", "host 'bad host' is not"),
        ("/dev/ttyACM0", "unknown scheme '/dev/ttyACM0'"),
        ("udpin:127.0.0.1:port", "port 'port' is not a number"),
        ("udpin:127.0.0.1:\uff11\uff15\uff10\uff10\uff10", "port '１５０００' is not a number"),  # full-width
    ],
)
def test_bad_connection_strings_name_the_string_and_the_problem(text, why):
    with pytest.raises(UserError) as e:
        parse_connection_string(text)
    msg = str(e.value)
    assert why in msg
    assert repr(text) in msg or (not text.strip() and "empty" in msg)


def test_vehicle_list_needs_the_count_and_distinct_strings():
    eps = parse_connection_list("udpin:127.0.0.1:14550,udpin:127.0.0.1:14560,udpin:127.0.0.1:14570", count=3)
    assert [e.port for e in eps] == [14550, 14560, 14570]
    with pytest.raises(LinkError, match="2 connection strings, need 3"):
        parse_connection_list("udpin:127.0.0.1:1,udpin:127.0.0.1:2", count=3)
    with pytest.raises(LinkError, match=r"item 2: connection string 'udpin:1\.2\.3': missing port"):
        parse_connection_list("udpin:127.0.0.1:1,udpin:1.2.3,udpin:127.0.0.1:3")
    with pytest.raises(LinkError, match="repeats"):
        parse_connection_list("udpin:127.0.0.1:1,udpin:127.0.0.1:1")


@async_test
async def test_opening_a_port_in_use_is_a_clear_error():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        text = f"udpin:127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(LinkError, match=rf"{text}.*cannot open UDP socket"):
            await Link(text).open()
    finally:
        s.close()


@async_test
async def test_tcp_connection_refused_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens there now
    with pytest.raises(LinkError, match=rf"tcp:127.0.0.1:{port}.*cannot connect"):
        await Link(f"tcp:127.0.0.1:{port}").open()


# ---- helpers -------------------------------------------------------------------------------
class Inbox:
    """Collect messages a link hands to a handler; await a count of them."""

    def __init__(self) -> None:
        self.msgs: list = []
        self._changed = asyncio.Event()

    def __call__(self, m) -> None:
        self.msgs.append(m)
        self._changed.set()

    async def wait(self, predicate, timeout: float = 5.0) -> list:
        async def _w():
            while not predicate(self.msgs):
                self._changed.clear()
                await self._changed.wait()
            return self.msgs

        return await asyncio.wait_for(_w(), timeout)

    def types(self) -> list[str]:
        return [m.get_type() for m in self.msgs]


def _count(msg_type: str, n: int, sysid: int | None = None):
    return lambda ms: (
        sum(m.get_type() == msg_type and (sysid is None or m.get_srcSystem() == sysid) for m in ms) >= n
    )


# ---- traffic -------------------------------------------------------------------------------
@async_test
async def test_udpin_link_hears_a_pymavlink_vehicle_and_answers_the_sender():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=20) as link:
        inbox = Inbox()
        link.add_handler(inbox)
        port = link.local_address[1]
        with PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=7, heartbeat_hz=20) as peer:
            await inbox.wait(_count("HEARTBEAT", 2, sysid=7))
            hb = next(m for m in inbox.msgs if m.get_type() == "HEARTBEAT")
            assert hb.autopilot == mav2.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.get_srcComponent() == 1
            # Our messages reach the peer at the address it sent from.
            link.send(
                link.mav.command_long_encode(7, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)
            )
            got = await asyncio.to_thread(
                peer.wait, lambda rs: any(r.msg.get_type() == "COMMAND_LONG" for r in rs)
            )
            cmd = next(r.msg for r in got if r.msg.get_type() == "COMMAND_LONG")
            assert (cmd.get_srcSystem(), cmd.get_srcComponent(), cmd.param1) == (255, 190, 242.0)
            # Our heartbeat reaches it too, once the vehicle has spoken.
            await asyncio.to_thread(
                peer.wait,
                lambda rs: any(r.msg.get_srcSystem() == 255 and r.msg.get_type() == "HEARTBEAT" for r in rs),
            )
            hbs = peer.of_type("HEARTBEAT", src_system=255)
            assert hbs[0].msg.type == mav2.MAV_TYPE_GCS and hbs[0].msg.autopilot == mav2.MAV_AUTOPILOT_INVALID
        assert link.peer_address is not None
        assert link.counters.rx >= 2 and link.counters.tx >= 2 and link.counters.bad == 0


@async_test
async def test_udpin_link_answers_a_vehicle_at_its_latest_address():
    # The vehicle restarts on another source port (a new SITL instance, a radio re-association):
    # replies must follow it, not go to where it first spoke from.
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        inbox = Inbox()
        link.add_handler(inbox)
        port = link.local_address[1]
        with PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=4, heartbeat_hz=20):  # closed after
            await inbox.wait(_count("HEARTBEAT", 1, sysid=4))
        inbox.msgs.clear()
        with PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=4, heartbeat_hz=20) as new:
            await inbox.wait(_count("HEARTBEAT", 1, sysid=4))
            msg = link.mav.command_long_encode(4, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
            link.send(msg, system_id=4)  # to system 4's address, as a Vehicle sends
            got = await asyncio.to_thread(
                new.wait, lambda rs: any(r.msg.get_type() == "COMMAND_LONG" for r in rs)
            )
            assert any(r.msg.get_type() == "COMMAND_LONG" and r.msg.param1 == 148.0 for r in got)


@async_test
async def test_udpout_link_talks_first_to_a_listening_pymavlink_vehicle():
    with PymavlinkPeer("udpin:127.0.0.1:0", system_id=3, heartbeat_hz=20) as peer:
        async with Link(f"udpout:127.0.0.1:{peer.port}", heartbeat_hz=20) as link:
            inbox = Inbox()
            link.add_handler(inbox, system_id=3)
            # The listening peer only knows us from our heartbeat; its replies come back.
            await inbox.wait(_count("HEARTBEAT", 2))
            await asyncio.to_thread(peer.wait, lambda rs: len(rs) >= 1)
            assert peer.of_type("HEARTBEAT", src_system=255)
            assert all(m.get_srcSystem() == 3 for m in inbox.msgs)


@async_test
async def test_traffic_is_demultiplexed_by_system_id():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        one, two, every = Inbox(), Inbox(), Inbox()
        link.add_handler(one, system_id=1)
        link.add_handler(two, system_id=2)
        link.add_handler(every)
        port = link.local_address[1]
        with (
            PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=1),
            PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=2, position_hz=20),
        ):
            await two.wait(_count("GLOBAL_POSITION_INT", 2))
            await one.wait(_count("HEARTBEAT", 3))
        assert {m.get_srcSystem() for m in one.msgs} == {1}
        assert {m.get_srcSystem() for m in two.msgs} == {2}
        assert "GLOBAL_POSITION_INT" not in one.types()
        assert {m.get_srcSystem() for m in every.msgs} == {1, 2}


@async_test
async def test_garbage_is_counted_and_dropped_while_good_traffic_continues():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        inbox = Inbox()
        link.add_handler(inbox)
        port = link.local_address[1]
        sender = mav2.MAVLink(None, srcSystem=1, srcComponent=1)

        def good(seq_text: bytes) -> bytes:
            b = sender.statustext_encode(6, seq_text).pack(sender)
            sender.seq = (sender.seq + 1) % 256
            return b

        bad_crc = bytearray(good(b"corrupt me"))
        bad_crc[-1] ^= 0xFF
        truncated = good(b"cut short")[:12]
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for datagram in (
                b"\x00\x01garbage that is not mavlink",
                bytes(bad_crc),
                truncated,
                b"\xfd",  # a lone start marker
                good(b"still here") + b"\xfe\xfe",  # good message, then a junk tail in the same datagram
                good(b"after the junk"),
            ):
                raw.sendto(datagram, ("127.0.0.1", port))
            await inbox.wait(lambda ms: len(ms) >= 2)
        finally:
            raw.close()
        assert [m.text for m in inbox.msgs] == ["still here", "after the junk"]
        assert link.counters.bad >= 5, link.counters
        assert link.counters.rx == 2


@async_test
async def test_a_handler_that_raises_does_not_stop_the_link():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        inbox = Inbox()

        def broken(m):
            raise RuntimeError("handler bug")

        link.add_handler(broken)
        link.add_handler(inbox)
        with PymavlinkPeer(f"udpout:127.0.0.1:{link.local_address[1]}", system_id=1):
            await inbox.wait(_count("HEARTBEAT", 3))


@async_test
async def test_station_heartbeat_is_1_hz_on_the_peers_clock():
    with PymavlinkPeer("udpin:127.0.0.1:0", system_id=1, heartbeat_hz=0) as peer:
        async with Link(f"udpout:127.0.0.1:{peer.port}") as link:
            assert link.heartbeat_hz == 1.0
            rs = await asyncio.to_thread(
                peer.wait, lambda rs: sum(r.msg.get_type() == "HEARTBEAT" for r in rs) >= 4, 6.0
            )
    times = [r.t_s for r in rs if r.msg.get_type() == "HEARTBEAT"]
    span = times[3] - times[0]
    assert 2.7 < span < 3.3, f"3 heartbeat periods took {span:.3f} s on the peer's clock"
    hb = next(r.msg for r in rs if r.msg.get_type() == "HEARTBEAT")
    assert (hb.get_srcSystem(), hb.type, hb.autopilot) == (255, mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID)


# socket.IP_RECVERR is Python >= 3.12; the value is Linux's <linux/in.h>.
IP_RECVERR = getattr(socket, "IP_RECVERR", 11 if sys.platform.startswith("linux") else None)


@pytest.mark.skipif(IP_RECVERR is None, reason="needs Linux IP_RECVERR")
@async_test
async def test_icmp_port_unreachable_is_counted_and_the_link_reaches_a_vehicle_that_comes_later():
    """Nobody listens yet at a udpout target. With IP_RECVERR the ICMP "port unreachable" errors
    reach the socket (as they always do on Windows); they are counted, and once a vehicle
    listens there it hears the station."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    async with Link(f"udpout:127.0.0.1:{port}", heartbeat_hz=50) as link:
        link._transport._transport.get_extra_info("socket").setsockopt(socket.IPPROTO_IP, IP_RECVERR, 1)

        async def errors_counted() -> None:
            while link.counters.tx_errors < 3:
                await asyncio.sleep(0.02)

        await asyncio.wait_for(errors_counted(), 5.0)
        assert link.is_open
        with PymavlinkPeer(f"udpin:127.0.0.1:{port}", system_id=1, heartbeat_hz=0) as peer:
            await asyncio.to_thread(peer.wait, lambda rs: len(rs) >= 2)
            assert peer.of_type("HEARTBEAT", src_system=255)


@async_test
async def test_udpin_link_drops_sends_until_the_vehicle_has_spoken():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        assert link.send_heartbeat() is False
        assert link.counters.tx_no_peer == 1 and link.counters.tx == 0


# ---- TCP -----------------------------------------------------------------------------------
@async_test
async def test_tcp_link_talks_to_a_pymavlink_tcpin_vehicle():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with PymavlinkPeer(f"tcpin:127.0.0.1:{port}", system_id=4, heartbeat_hz=20) as peer:
        async with Link(f"tcp:127.0.0.1:{port}", heartbeat_hz=20) as link:
            inbox = Inbox()
            link.add_handler(inbox, system_id=4)
            await inbox.wait(_count("HEARTBEAT", 3))
            await asyncio.to_thread(peer.wait, lambda rs: any(r.msg.get_srcSystem() == 255 for r in rs))
            assert link.counters.bad == 0


@async_test
async def test_vehicles_sharing_one_listening_port_each_get_their_own_messages():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=20) as link:
        inbox = Inbox()
        link.add_handler(inbox)
        port = link.local_address[1]
        with (
            PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=1) as one,
            PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=2) as two,
        ):
            await inbox.wait(lambda ms: _count("HEARTBEAT", 1, 1)(ms) and _count("HEARTBEAT", 1, 2)(ms))
            for sid in (1, 2):
                msg = link.mav.command_long_encode(
                    sid, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, sid, 0, 0, 0, 0, 0, 0
                )
                assert link.send(msg, sid)

            def got_cmd(rs):
                return any(r.msg.get_type() == "COMMAND_LONG" for r in rs)

            def got_heartbeats(rs):
                return sum(r.msg.get_type() == "HEARTBEAT" for r in rs) >= 2

            for peer in (one, two):
                await asyncio.to_thread(peer.wait, got_cmd)
                await asyncio.to_thread(peer.wait, got_heartbeats)  # the heartbeat goes to both
            assert [r.msg.target_system for r in one.of_type("COMMAND_LONG")] == [1]
            assert [r.msg.target_system for r in two.of_type("COMMAND_LONG")] == [2]
