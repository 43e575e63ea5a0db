"""The hand-written MAVLink 2 framing (mavlink/wire.py, mavlink/codec.py) against pymavlink itself:
the CRC, every message of the dialect decoded to the same object, setpoints packed to the same
bytes (signed too), and malformed input dropped and counted as pymavlink's parser does."""

from __future__ import annotations

import math
import os
import random
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_formation.mavlink import wire
from gcs_formation.mavlink.codec import Codec
from gcs_formation.mavlink.signing import SigningCounters, SigningState


class _Clock:
    """A signing clock that counts from a fixed timestamp (deterministic frames)."""

    def __init__(self, start: int = 300_000_000_000) -> None:
        self.t = start

    def next(self) -> int:
        self.t += 7
        return self.t


def _reference_decode(rx: mavlink2.MAVLink, data: bytes, stream: bool) -> tuple[list, int, int]:
    """The codec before the fast path: pymavlink's parser, bad / unknown counted, UDP tails dropped."""
    good, bad, unknown = [], 0, 0
    for m in rx.parse_buffer(data) or []:
        if m._type == "BAD_DATA":
            bad += 1
        elif m._type.startswith("UNKNOWN"):
            unknown += 1
        else:
            good.append(m)
    if not stream and rx.buf_len() > 0:
        bad += 1
        rx.buf, rx.buf_index, rx.expected_length = bytearray(), 0, mavlink2.HEADER_LEN_V1 + 2
    return good, bad, unknown


def _reference_rx() -> mavlink2.MAVLink:
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    return rx


def _norm(m) -> dict:
    """A message's attributes, comparable (NaN equals NaN, the header by its fields)."""
    out = {}
    for k, v in vars(m).items():
        if isinstance(v, mavlink2.MAVLink_header):
            out[k] = vars(v)
        elif isinstance(v, float) and math.isnan(v):
            out[k] = "nan"
        elif isinstance(v, list):
            out[k] = ["nan" if isinstance(x, float) and math.isnan(x) else x for x in v]
        else:
            out[k] = v
    return {"class": type(m).__name__, **out}


def _frame(msg_id: int, payload: bytes, *, seq=1, sysid=7, compid=1, signed=False, rng=None) -> bytes:
    """A MAVLink 2 frame of ``payload`` made the way pymavlink's _pack makes it."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    if signed:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.link_id = 3
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = 123456789
    cls = mavlink2.mavlink_map[msg_id]
    m = mavlink2.MAVLink_message(msg_id, cls.msgname)
    return m._pack(mav, cls.crc_extra, payload)


def _payload(cls, rng: random.Random) -> bytes:
    """Random payload bytes, often with zeros at the end (MAVLink 2 strips them), sometimes short."""
    size = cls.unpacker.size
    b = bytearray(rng.getrandbits(8) for _ in range(size))
    if rng.random() < 0.5:
        cut = rng.randrange(size + 1)
        b[cut:] = bytes(size - cut)
    return bytes(b)


def test_crc_is_pymavlinks():
    rng = random.Random(1)
    for n in [*range(40), 255, 280]:
        data = bytes(rng.getrandbits(8) for _ in range(n))
        assert wire.x25crc(data) == mavlink2.x25crc(data).crc
        head = mavlink2.x25crc(data[: n // 2]).crc
        assert wire.x25crc(data[n // 2 :], head) == mavlink2.x25crc(data).crc


@pytest.mark.parametrize("signed", [False, True])
def test_every_message_of_the_dialect_decodes_to_pymavlinks_object(signed):
    rng = random.Random(2 + signed)
    for msg_id, cls in sorted(mavlink2.mavlink_map.items()):
        for _ in range(4):  # the first of a kind may teach the reader its template: then by hand
            data = _frame(msg_id, _payload(cls, rng), seq=rng.randrange(256), sysid=rng.randrange(1, 256),
                          compid=rng.randrange(256), signed=signed)  # fmt: skip
            want, wbad, wunk = _reference_decode(_reference_rx(), data, stream=False)
            c = Codec()
            got = c.decode(data)
            assert (c.bad, c.unknown) == (wbad, wunk), cls.msgname
            assert [_norm(m) for m in got] == [_norm(m) for m in want], cls.msgname


def _mixed_stream(rng: random.Random, n: int) -> bytes:
    """Good frames of hot and cold messages, signed and not, with the odd corrupted one."""
    ids = [33, 32, 30, 24, 1, 0, 245, 193, 242, 147, 253, 22, 77, 84, 2]
    out = bytearray()
    for k in range(n):
        msg_id = rng.choice(ids)
        f = bytearray(_frame(msg_id, _payload(mavlink2.mavlink_map[msg_id], rng), seq=k % 256,
                             signed=rng.random() < 0.2))  # fmt: skip
        r = rng.random()
        if r < 0.05:
            f[rng.randrange(10, len(f))] ^= 0x40  # bad CRC (or a bad signature: not the codec's job)
        elif r < 0.08:
            f[2] |= 0x04  # an unknown incompat flag
        elif r < 0.10:
            f[7] = 0xF1  # an unknown message id (if the dialect has none there)
            f[8] = 0xFF
        elif r < 0.12:
            f = bytearray(b"\x00\x13garbage") + f  # a bad prefix
        elif r < 0.14:
            f = bytearray(b"\xfe\x09\x00\x01\x01\x00") + bytes(9) + b"\x00\x00"  # MAVLink 1, bad CRC
        elif r < 0.2:
            f[3] = rng.randrange(1, 256)  # compat flags (ignored by a receiver), the CRC made anew
            end = 10 + f[1]
            crc = mavlink2.x25crc(bytes(f[1:end]) + bytes([mavlink2.mavlink_map[msg_id].crc_extra])).crc
            f[end : end + 2] = struct.pack("<H", crc)
        out += f
    return bytes(out)


def test_malformed_and_mixed_datagrams_are_counted_as_before():
    rng = random.Random(4)
    for trial in range(300):
        data = _mixed_stream(rng, rng.randrange(1, 6))
        if trial % 3 == 0:
            data = data[: rng.randrange(len(data) + 1)]  # a truncated datagram
        want, wbad, wunk = _reference_decode(_reference_rx(), data, stream=False)
        c = Codec()
        got = c.decode(data)
        assert (c.bad, c.unknown) == (wbad, wunk), data.hex()
        assert [_norm(m) for m in got] == [_norm(m) for m in want], data.hex()


def test_random_bytes_are_counted_as_before():
    rng = random.Random(5)
    for _ in range(300):
        data = bytes(rng.choice((0xFD, 0xFE, 0x00, rng.getrandbits(8))) for _ in range(rng.randrange(60)))
        want, wbad, wunk = _reference_decode(_reference_rx(), data, stream=False)
        c = Codec()
        got = c.decode(data)
        assert (c.bad, c.unknown, len(got)) == (wbad, wunk, len(want))


def test_a_stream_cut_anywhere_decodes_as_before():
    rng = random.Random(6)
    data = _mixed_stream(rng, 40)
    ref_rx = _reference_rx()
    want, wbad, wunk = _reference_decode(ref_rx, data, stream=True)
    for cuts in ([], [1], [11], [len(data) // 2], sorted(rng.sample(range(1, len(data)), 25))):
        c = Codec()
        got = []
        for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
            got += c.decode(data[a:b], stream=True)
        assert (c.bad, c.unknown) == (wbad, wunk), cuts
        assert [_norm(m) for m in got] == [_norm(m) for m in want], cuts


def _setpoint_args(rng: random.Random) -> tuple:
    def f() -> float:
        return rng.choice((0.0, -0.0, rng.uniform(-5, 5), 1e-40, float("nan")))

    return (
        rng.getrandbits(32), rng.randrange(256), rng.randrange(256), rng.randrange(256), rng.getrandbits(16),
        *(f() for _ in range(11)),
    )  # fmt: skip


@pytest.mark.parametrize("signed", [False, True])
def test_setpoints_pack_to_pymavlinks_bytes(signed):
    rng = random.Random(7 + signed)
    key = os.urandom(32)

    def codec() -> Codec:
        if not signed:
            return Codec(255, 190)
        return Codec(
            255, 190, signing=SigningState(key, clock=_Clock(), counters=SigningCounters()), link_id=5
        )

    fast, slow = codec(), codec()
    for _ in range(600):  # past a sequence-number wrap
        args = _setpoint_args(rng)
        a = fast.encode_set_position_target_local_ned(*args)
        b = slow.encode(slow.mav.set_position_target_local_ned_encode(*args))
        assert a == b
        assert fast.mav.seq == slow.mav.seq
        assert fast.mav.signing.timestamp == slow.mav.signing.timestamp
    # ... and they read back as what was sent
    m = Codec().decode(a)[0]
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.get_msgbuf() == a


def test_frames_of_other_messages_are_pymavlinks():
    rng = random.Random(8)
    for msg_id in (0, 33, 32, 30, 1, 24, 245, 193, 76, 11, 4):
        cls = mavlink2.mavlink_map[msg_id]
        for signed in (False, True):
            m = Codec().decode(_frame(msg_id, _payload(cls, rng), signed=signed))[0]
            values = [getattr(m, f) for f in cls.ordered_fieldnames]
            payload = cls.unpacker.pack(*values)
            mav_a, mav_b = (mavlink2.MAVLink(None, srcSystem=9, srcComponent=3) for _ in range(2))
            for mav in (mav_a, mav_b):
                mav.seq = 200
                if signed:
                    mav.signing.secret_key, mav.signing.link_id = bytes(32), 1
                    mav.signing.sign_outgoing, mav.signing.timestamp = True, 5
            assert wire.frame(mav_a, msg_id, cls.crc_extra, payload) == m.pack(mav_b)
            assert mav_a.signing.timestamp == mav_b.signing.timestamp


def test_the_template_is_what_pymavlink_sets():
    """The first message of a kind goes through pymavlink (its template); later ones are built by
    hand and must carry exactly the same attributes."""
    c = Codec()
    for k in range(3):
        data = _frame(33, struct.pack("<IiiiihhhH", k, 1, 2, 3, 4, 5, 6, 7, 8))
        (m,) = c.decode(data)
        (ref,) = _reference_decode(_reference_rx(), data, stream=False)[0]
        assert _norm(m) == _norm(ref)
        assert m.get_msgbuf() == data and m.get_srcSystem() == 7 and m.lat == 1


def test_hot_messages_are_read_by_hand():
    """GLOBAL_POSITION_INT and the other plain messages do not go through pymavlink's decode once
    their kind is known (what the speed is for)."""
    c = Codec()
    data = _frame(33, struct.pack("<IiiiihhhH", 1, 1, 2, 3, 4, 5, 6, 7, 8))
    c.decode(data)
    calls = []
    orig = c._rx.decode
    c._rx.decode = lambda buf: calls.append(buf) or orig(buf)
    c._rx.parse_buffer = None  # not used either
    for _ in range(3):
        assert c.decode(data)[0].lat == 1
    assert calls == []
