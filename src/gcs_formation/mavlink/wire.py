"""MAVLink 2 frames by hand for the hot path, byte for byte what pymavlink 2.4.50 makes and reads.

pymavlink without its optional ``fastcrc`` computes the X.25 CRC (CRC-16/MCRF4XX) in a Python loop
over every byte, and builds every message through two constructors; at 50 Hz of telemetry per
vehicle and 20 Hz of setpoints that was most of the station's CPU (docs/notes-station.md, "Speed").
Here:

* ``x25crc``: the reflected CRC from ``binascii.crc_hqx`` (the non-reflected CCITT CRC, in C) on
  the bit-reversed bytes, its result bit-reversed back (reflection commutes with the CRC's
  linear algebra);
* ``frame``: header + payload (trailing zeros stripped, as MAVLink 2 allows) + CRC, and the
  13-byte signature (link id, timestamp, sha256[:6] with hashlib) when the sender signs;
* ``FrameReader``: every whole MAVLink 2 frame at the start of a datagram, checked (length,
  incompat flags, CRC) and turned into the same ``MAVLink_message`` object pymavlink's parser
  returns (same class, same attributes), without pymavlink's per-byte parser. Messages with
  arrays or text fields, and ids the dialect does not know, go through pymavlink's own
  ``MAVLink.decode`` of that one frame; anything that is not a whole MAVLink 2 frame (a garbage
  prefix, MAVLink 1, a cut-off tail) stops the reader, and the caller hands the rest to
  pymavlink's parser, so malformed input is treated (and counted) exactly as before.

tests/test_codec_fast.py checks every message of the dialect, signing, and malformed input
against pymavlink itself.
"""

from __future__ import annotations

import binascii
import hashlib
import struct
from operator import itemgetter

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

MAGIC_V2 = 0xFD
HEADER_LEN = 10
IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGN_STAMP = struct.Struct("<BQ")
_header_new = mavlink2.MAVLink_header.__new__
_Header = mavlink2.MAVLink_header


def x25crc(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX of ``data`` continuing from ``crc`` (MAVLink's checksum, pymavlink's x25crc)."""
    rev = _REV8
    r = binascii.crc_hqx(data.translate(rev), (rev[crc & 0xFF] << 8) | rev[crc >> 8])
    return (rev[r & 0xFF] << 8) | rev[r >> 8]


def frame(mav: mavlink2.MAVLink, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
    """One MAVLink 2 frame from ``mav`` (its system, component, ``seq`` and signing: as
    ``MAVLink_message._pack``, including the signing timestamp's +1 afterwards); ``seq`` is not
    advanced (pymavlink's ``pack`` does not either)."""
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    signing = mav.signing
    signed = signing.sign_outgoing
    head = _HEADER.pack(
        MAGIC_V2, plen, IFLAG_SIGNED if signed else 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
        msg_id & 0xFFFF, msg_id >> 16,
    )  # fmt: skip
    body = head + payload[:plen]
    rev = _REV8
    r = binascii.crc_hqx(body[1:].translate(rev) + rev[crc_extra : crc_extra + 1], 0xFFFF)  # one call
    buf = body + _CRC.pack((rev[r & 0xFF] << 8) | rev[r >> 8])
    if signed:
        buf += _SIGN_STAMP.pack(signing.link_id, signing.timestamp)[:7]
        buf += hashlib.sha256(signing.secret_key + buf).digest()[:6]
        signing.timestamp += 1
    return buf


class _Kind:
    """How to read one message type: its class, payload struct and CRC extra; ``plain`` (False:
    pymavlink decodes it) when its payload is numbers only, then ``order`` picks the unpacked
    values in ``fieldnames`` order (None: the wire order is that order); ``template`` the
    attributes pymavlink's constructor sets besides the fields."""

    __slots__ = (
        "cls", "crc_extra", "names", "order", "plain", "rev_extra", "size", "template", "unpack_from",
    )  # fmt: skip

    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.crc_extra = cls.crc_extra
        self.rev_extra = _REV8[cls.crc_extra : cls.crc_extra + 1]
        self.size = cls.unpacker.size
        self.unpack_from = cls.unpacker.unpack_from
        self.names = tuple(cls.fieldnames)
        self.plain = sum(cls.lengths) == len(cls.lengths) and "s" not in cls.unpacker.format
        identity = list(cls.orders) == list(range(len(cls.orders)))
        self.order = None if identity else itemgetter(*cls.orders) if len(cls.orders) > 1 else None
        self.plain = self.plain and (identity or len(cls.orders) > 1)
        self.template: dict | None = None  # filled from the first one pymavlink decodes


_KINDS: dict[int, _Kind | None] = {}
_UNSEEN = object()


class FrameReader:
    """Reads whole MAVLink 2 frames into pymavlink messages (module docstring). ``rx``: the
    pymavlink ``MAVLink`` (signing off) that decodes the message types read here by hand."""

    def __init__(self, rx: mavlink2.MAVLink) -> None:
        self._rx = rx
        self._kinds = _KINDS  # shared: what a kind is does not depend on the link
        self._map = mavlink2.mavlink_map

    def read(self, data: bytes) -> tuple[list, int, int, int]:
        """(messages, bad, unknown, offset): the messages of the whole MAVLink 2 frames from the
        start of ``data``, how many whole frames were bad (CRC, incompat flags, a payload pymavlink
        refuses) and of an id the dialect does not know (pymavlink's ``MAVLink_unknown``, dropped),
        and where reading stopped (len(data): all read; else the rest is for pymavlink's parser)."""
        out: list = []
        bad = unknown = 0
        pos, n = 0, len(data)
        kinds, rev, crc_hqx, head = self._kinds, _REV8, binascii.crc_hqx, _HEADER.unpack_from
        while n - pos >= HEADER_LEN + 2 and data[pos] == MAGIC_V2:
            _, mlen, iflags, cflags, seq, sysid, compid, id_lo, id_hi = head(data, pos)
            crc_at = pos + HEADER_LEN + mlen
            end = crc_at + (2 + SIGNATURE_LEN if iflags & IFLAG_SIGNED else 2)
            if end > n:
                break
            if iflags & ~IFLAG_SIGNED:
                bad += 1  # pymavlink: "invalid incompat_flags", the frame dropped
                pos = end
                continue
            msg_id = id_lo | (id_hi << 16)
            kind = kinds.get(msg_id, _UNSEEN)
            if kind is _UNSEEN:
                cls = self._map.get(msg_id)
                kind = kinds[msg_id] = _Kind(cls) if cls is not None else None
            if kind is None or kind.template is None:
                m = self._slow(data[pos:end], kind)
                if m is None:
                    bad += 1
                elif kind is None:
                    unknown += 1
                else:
                    out.append(m)
                pos = end
                continue
            r = crc_hqx(data[pos + 1 : crc_at].translate(rev) + kind.rev_extra, 0xFFFF)
            crc = data[crc_at] | (data[crc_at + 1] << 8)
            if crc != (rev[r & 0xFF] << 8) | rev[r >> 8]:
                bad += 1  # pymavlink: "invalid MAVLink CRC"
                pos = end
                continue
            size = kind.size
            if mlen >= size:
                values = kind.unpack_from(data, pos + HEADER_LEN)
            else:  # MAVLink 2 drops the payload's trailing zeros
                values = kind.unpack_from(data[pos + HEADER_LEN : crc_at] + bytes(size - mlen))
            if kind.order is not None:
                values = kind.order(values)
            msgbuf = bytearray(data[pos:end])
            d = dict(kind.template)
            d.update(zip(kind.names, values, strict=True))
            d["_msgbuf"] = msgbuf
            d["_payload"] = msgbuf[6 : HEADER_LEN + mlen]  # sic: pymavlink's offset
            d["_crc"] = crc
            h = _header_new(_Header)
            h.__dict__ = {
                "mlen": mlen, "seq": seq, "srcSystem": sysid, "srcComponent": compid, "msgId": msg_id,
                "incompat_flags": iflags, "compat_flags": cflags,
            }  # fmt: skip
            d["_header"] = h
            m = kind.cls.__new__(kind.cls)
            m.__dict__ = d
            out.append(m)
            pos = end
        return out, bad, unknown, pos

    def _slow(self, buf: bytes, kind: _Kind | None):
        """pymavlink's decode of one whole frame (None where it refuses it); the first message of
        a plain kind gives that kind's template."""
        try:
            m = self._rx.decode(bytearray(buf))
        except mavlink2.MAVError:
            return None
        if kind is not None and kind.plain and kind.template is None:
            skip = {*kind.names, "_header", "_msgbuf", "_payload", "_crc", "_signed", "_link_id"}
            t = {k: v for k, v in m.__dict__.items() if k not in skip}
            t["_signed"], t["_link_id"] = False, None  # the receiving side never checks signatures
            kind.template = t
        return m
