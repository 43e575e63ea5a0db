"""MAVLink 2 signing on the station's side: keys, the shared clock, the check of every frame, and
the links (real UDP on 127.0.0.1, pymavlink peers that sign or not)."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import socket

import pytest
from test_link_peer import PymavlinkPeer, async_test, mav2

from gcs_formation.errors import UserError
from gcs_formation.mavlink import Link
from gcs_formation.mavlink import link as link_module
from gcs_formation.mavlink.signing import (
    KEY_ENV,
    SigningClock,
    SigningState,
    is_signed,
    key_from_text,
    load_key,
    passphrase_to_key,
)

KEY = hashlib.sha256(b"formation").digest()
OTHER = hashlib.sha256(b"intruder").digest()


def signed_frame(key: bytes, timestamp: int, *, system: int = 1, link_id: int = 0, seq: int = 0) -> bytes:
    mav = mav2.MAVLink(None, srcSystem=system, srcComponent=1)
    mav.seq = seq
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = key, True, link_id
    mav.signing.timestamp = timestamp
    return bytes(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav))


def unsigned_frame(system: int = 1) -> bytes:
    mav = mav2.MAVLink(None, srcSystem=system, srcComponent=1)
    return bytes(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav))


# ---- keys ----------------------------------------------------------------------------------
def test_a_key_is_hex_base64_or_a_passphrase_hashed_as_mavproxy_does():
    assert key_from_text(KEY.hex(), "t") == KEY
    assert key_from_text(KEY.hex().upper() + "\n", "t") == KEY
    assert key_from_text(base64.b64encode(KEY).decode(), "t") == KEY
    # MAVProxy's mavproxy_signing.passphrase_to_key: sha256 of the passphrase's ASCII bytes
    assert key_from_text("formation", "t") == KEY == passphrase_to_key("formation")
    assert (
        key_from_text("  correct horse battery staple \n", "t")
        == hashlib.sha256(b"correct horse battery staple").digest()
    )


@pytest.mark.parametrize(
    ("text", "what"),
    [("", "empty"), ("   \n", "empty"), ("clé secrète", "printable ASCII"), ("a\x00b", "printable ASCII")],
)
def test_a_bad_key_text_is_a_one_line_error_naming_its_source(text, what):
    with pytest.raises(UserError, match=what) as e:
        key_from_text(text, "$GCS_FORMATION_SIGNING_KEY")
    assert "$GCS_FORMATION_SIGNING_KEY" in str(e.value) and "\n" not in str(e.value)


def test_the_key_comes_from_the_file_else_the_environment_else_nowhere(tmp_path):
    f = tmp_path / "key"
    f.write_text(KEY.hex() + "\n")
    assert load_key(str(f), environ={KEY_ENV: "other"}) == KEY  # the file wins
    assert load_key(None, environ={KEY_ENV: "formation"}) == KEY
    assert load_key(None, environ={}) is None


def test_a_missing_unreadable_or_odd_key_file_is_a_one_line_error(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        load_key(str(tmp_path / "nope"), environ={})
    with pytest.raises(UserError, match="not a file"):
        load_key(str(tmp_path), environ={})
    binary = tmp_path / "bin"
    binary.write_bytes(b"\xff\xfe" * 10)
    with pytest.raises(UserError, match="not ASCII"):
        load_key(str(binary), environ={})
    big = tmp_path / "big"
    big.write_text("x" * 5000)
    with pytest.raises(UserError, match="over 4 KiB"):
        load_key(str(big), environ={})
    empty = tmp_path / "empty"
    empty.write_text("")
    with pytest.raises(UserError, match=f"--signing-key-file {empty}: empty"):
        load_key(str(empty), environ={})


# ---- the clock and the check ---------------------------------------------------------------
def test_the_clock_only_moves_forward_and_follows_a_newer_peer():
    c = SigningClock()
    a, b = c.next(), c.next()
    assert b > a
    c.saw(b + 10_000_000)
    assert c.next() == b + 10_000_001


def test_check_accepts_genuine_frames_and_names_every_rejection():
    st = SigningState(KEY)
    t0 = st.clock.last
    assert st.check(signed_frame(KEY, t0 + 1), 1, 1) is None
    assert st.check(signed_frame(KEY, t0 + 1), 1, 1) == "replayed"  # the same frame again
    assert st.check(signed_frame(KEY, t0 + 5, seq=1), 1, 1) is None
    assert st.check(signed_frame(KEY, t0 + 3, seq=2), 1, 1) == "replayed"  # older than the stream's last
    assert st.check(signed_frame(OTHER, t0 + 9), 1, 1) == "bad signature"
    assert st.check(unsigned_frame(), 1, 1) == "unsigned"
    # a new stream (another link id) over a minute behind our clock: a captured old frame
    assert st.check(signed_frame(KEY, t0 - 7_000_000, link_id=5), 1, 1) == "stale"
    tampered = bytearray(signed_frame(KEY, t0 + 20, seq=3))
    tampered[12] ^= 0x01  # a payload byte (the CRC would catch it too; the signature must)
    assert st.check(bytes(tampered), 1, 1) == "bad signature"
    c = st.counters
    assert (c.signed_ok, c.replayed, c.bad_signature, c.unsigned, c.stale) == (2, 2, 2, 1, 1)
    assert c.rejected == 6


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_stream():
    # pymavlink's check_signature records the timestamp before it checks the signature
    st = SigningState(KEY)
    t0 = st.clock.last
    assert st.check(signed_frame(KEY, t0 + 1), 1, 1) is None
    assert st.check(signed_frame(OTHER, t0 + 10**12), 1, 1) == "bad signature"
    assert st.check(signed_frame(KEY, t0 + 2, seq=1), 1, 1) is None


# ---- links ---------------------------------------------------------------------------------
async def _first(link: Link, msg_type: str, timeout: float = 5.0):
    got: asyncio.Queue = asyncio.Queue()
    remove = link.add_handler(lambda m: got.put_nowait(m) if m.get_type() == msg_type else None)
    try:
        return await asyncio.wait_for(got.get(), timeout)
    finally:
        remove()


class SignedPeer(PymavlinkPeer):
    """A pymavlink autopilot that signs everything it sends with ``key``."""

    def __init__(self, device: str, key: bytes, **kw) -> None:
        super().__init__(device, **kw)
        s = self.conn.mav.signing
        s.secret_key, s.sign_outgoing, s.timestamp = key, True, SigningClock().next()


@async_test
async def test_a_signed_link_takes_signed_frames_and_signs_what_it_sends():
    st = SigningState(KEY)
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=20, signing=st, link_id=7) as link:
        port = link.local_address[1]
        with SignedPeer(f"udpout:127.0.0.1:{port}", KEY, system_id=3) as peer:
            m = await _first(link, "HEARTBEAT")
            assert m.get_srcSystem() == 3 and 3 in link.signed_systems
            # What the station sends is signed: the peer's pymavlink (key set) checks it.
            got = await asyncio.to_thread(
                peer.wait, lambda rs: any(r.msg.get_type() == "HEARTBEAT" for r in rs)
            )
            hb = next(r.msg for r in got if r.msg.get_type() == "HEARTBEAT")
            frame = bytes(hb.get_msgbuf())
            assert is_signed(frame) and frame[-13] == 7  # our link id
            assert peer.conn.mav.signing.goodsig_count > 0 and peer.conn.mav.signing.badsig_count == 0
        assert st.counters.signed_ok > 0 and st.counters.rejected == 0


@async_test
async def test_unsigned_and_wrong_key_frames_are_dropped_and_counted_once_signing_is_required():
    st = SigningState(KEY)
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0, signing=st) as link:
        port = link.local_address[1]
        link.require_signed = True
        seen: list[int] = []
        link.add_handler(lambda m: seen.append(m.get_srcSystem()))
        with (
            PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=4, heartbeat_hz=50),
            SignedPeer(f"udpout:127.0.0.1:{port}", OTHER, system_id=5, heartbeat_hz=50),
            SignedPeer(f"udpout:127.0.0.1:{port}", KEY, system_id=6, heartbeat_hz=50),
        ):
            await asyncio.sleep(0.5)  # 25 heartbeats from each: a duration, not a synchronisation
        assert set(seen) == {6}
        assert st.counters.unsigned >= 10 and st.counters.bad_signature >= 10
        assert link.counters.unsigned_accepted == 0


@async_test
async def test_before_a_vehicle_signs_its_unsigned_frames_pass_and_after_they_do_not():
    st = SigningState(KEY)
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0, signing=st) as link:
        port = link.local_address[1]
        with PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=2) as peer:
            await _first(link, "HEARTBEAT")  # the SETUP_SIGNING bootstrap: unsigned taken
            assert link.counters.unsigned_accepted > 0
            s = peer.conn.mav.signing
            s.secret_key, s.sign_outgoing, s.timestamp = KEY, True, SigningClock().next()
            await _first(link, "HEARTBEAT")
            assert 2 in link.signed_systems
            s.sign_outgoing = False  # now an unsigned frame with its id is not it
            before = st.counters.unsigned
            with pytest.raises(TimeoutError):
                await _first(link, "HEARTBEAT", timeout=0.5)
            assert st.counters.unsigned > before


@async_test
async def test_a_system_id_from_a_second_address_is_refused_while_the_first_still_speaks(monkeypatch):
    monkeypatch.setattr(link_module, "ADDRESS_HOLD_S", 0.3)
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        port = link.local_address[1]
        froms: list[tuple[str, int]] = []
        link.add_handler(lambda m: froms.append(link._addr_by_system[m.get_srcSystem()]))
        with PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=1, heartbeat_hz=50) as real:
            await _first(link, "HEARTBEAT")
            home = link._addr_by_system[1]
            with PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=1, heartbeat_hz=50):
                await asyncio.sleep(0.5)  # both speak: a duration, not a synchronisation
            assert link.counters.address_conflicts >= 10
            assert set(froms) == {home}
            del real
        # The first one silent for longer than the hold: a restarted vehicle may move.
        with PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=1, heartbeat_hz=50):
            await asyncio.sleep(0.2)
            await _first(link, "HEARTBEAT")
            assert link._addr_by_system[1] != home


@async_test
async def test_udpout_drops_datagrams_from_anyone_but_its_peer():
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))
    try:
        async with Link(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", heartbeat_hz=20) as link:
            station = await asyncio.to_thread(lambda: vehicle.recvfrom(1024)[1])  # its heartbeat
            assert station[0] == "127.0.0.1"  # bound to loopback, not every interface
            for _ in range(5):
                intruder.sendto(unsigned_frame(9), station)
            vehicle.sendto(unsigned_frame(1), station)
            m = await _first(link, "HEARTBEAT")
            assert m.get_srcSystem() == 1 and link.counters.foreign == 5
    finally:
        vehicle.close()
        intruder.close()


def test_fly_with_a_bad_key_file_exits_2_with_one_line_before_any_socket(tmp_path):
    import subprocess
    import sys

    from test_fly_helpers import PAPER, ROOT

    bad = tmp_path / "key"
    bad.write_bytes(b"\xff\xfe")
    for path, what in ((tmp_path / "missing", "no such file"), (bad, "not ASCII")):
        r = subprocess.run(
            [sys.executable, "-m", "gcs_formation.cli", "fly", "--vehicles",
             "udpin:127.0.0.1:0,udpin:127.0.0.1:0,udpin:127.0.0.1:0", "--mission", str(PAPER),
             "--signing-key-file", str(path), "--log", str(tmp_path / "log")],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and what in lines[0] and str(path) in lines[0], r.stderr
        assert not (tmp_path / "log").exists()  # refused before the flight began
