"""MAVLink 2 frames without pymavlink's message objects: the same bytes at a fraction of the cost.

pymavlink packs a message through a message object, a header object and a CRC object (~3-5 us
a message). Telemetry is most of what the emulator sends, so it is framed here instead, from
the message's constructor arguments: payload ``struct`` in wire order, trailing zeros cut (at
least one byte kept), the v2 header, CRC-16/MCRF4XX over header and payload plus the message's
CRC extra, exactly as ``MAVLink_message._pack`` does for an unsigned frame
(``tests/test_sitl_wire.py`` compares the bytes for every message the emulator streams). Signed
frames still go through pymavlink (sitl.endpoint).

``Kind`` also gives the numpy dtype of a payload in wire order, so a batch of vehicles' payloads
of one kind can be filled column by column and cut from one buffer (sitl.telemetry_batch).
"""

from __future__ import annotations

import inspect
import operator
import struct

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

try:  # what pymavlink uses when it is installed (it is a dependency of pymavlink 2.4.50)
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - pymavlink's own pure-Python CRC
    _mcrf4xx = None

_HEADER_AFTER_MAGIC = struct.Struct("<BBBBBBHB")  # len, incompat, compat, seq, sysid, compid, msgid
_CRC = struct.Struct("<H")
_NUMPY_CODES = {"B": "u1", "b": "i1", "H": "u2", "h": "i2", "I": "u4", "i": "i4", "Q": "u8", "q": "i8",
                "f": "f4", "d": "f8"}  # fmt: skip


def crc16(data: bytes) -> int:
    """CRC-16/MCRF4XX of ``data`` from 0xFFFF (MAVLink's checksum)."""
    if _mcrf4xx is not None:
        return _mcrf4xx(data, 0xFFFF)
    return mavlink.x25crc(data).crc  # pragma: no cover


class Kind:
    """One message type: its id, CRC extra, payload packer and wire dtype."""

    def __init__(self, cls) -> None:
        self.cls = cls
        self.msg_id = cls.id
        self.id_low, self.id_high = cls.id & 0xFFFF, cls.id >> 16  # the header's 24-bit msgid
        self.name = cls.msgname
        self.extra = bytes((cls.crc_extra,))
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
        if [p.name for p in params] != list(cls.fieldnames):
            raise ValueError(f"{self.name}: constructor and field names differ")
        self.n_args = len(params)
        self.defaults = tuple(p.default for p in params)
        index = {n: i for i, n in enumerate(cls.fieldnames)}
        fmt = cls.unpacker.format
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        self.size = cls.unpacker.size
        self._pack = cls.unpacker.pack
        wire = [index[n] for n in cls.ordered_fieldnames]
        lengths = list(cls.array_lengths)
        codes = [c for c in cls.native_format.decode()[1:]]
        if "c" in [c for c, n in zip(codes, lengths, strict=True) if n]:
            raise ValueError(f"{self.name}: character arrays are not framed here")
        self._arrays = [(j, n) for j, n in zip(wire, lengths, strict=True)]
        self._getter = operator.itemgetter(*wire) if not any(lengths) and len(wire) > 1 else None
        self.wire_names = list(cls.ordered_fieldnames)
        self.dtype = (
            np.dtype([(n, "<" + _NUMPY_CODES[c]) for n, c in zip(self.wire_names, codes, strict=True)])
            if not any(lengths)
            else None
        )
        if self.dtype is not None and self.dtype.itemsize != self.size:
            raise ValueError(f"{self.name}: dtype {self.dtype} does not match {fmt}")

    def full_args(self, args: tuple) -> tuple:
        """Constructor arguments with the defaults of the omitted trailing ones."""
        if len(args) < self.n_args:
            return args + self.defaults[len(args) :]
        return args

    def payload(self, args: tuple) -> bytes:
        """The untruncated payload for constructor arguments ``args`` (as ``cls(*args)`` packs)."""
        if len(args) < self.n_args:
            args = args + self.defaults[len(args) :]
        if self._getter is not None:
            return self._pack(*self._getter(args))
        vals = []
        for j, n in self._arrays:
            if n:
                vals.extend(args[j][:n])
            else:
                vals.append(args[j])
        return self._pack(*vals)

    def payloads(self, columns: dict, k: int) -> list[bytes]:
        """``k`` payloads from wire-order columns (field name -> array of k or one value)."""
        rec = np.empty(k, dtype=self.dtype)
        for name in self.wire_names:
            rec[name] = columns[name]
        buf = rec.tobytes()
        n = self.size
        return [buf[i : i + n] for i in range(0, k * n, n)]

    def message(self, args: tuple):
        """The pymavlink message object for ``args``."""
        return self.cls(*args)


_pack_header, _pack_crc = _HEADER_AFTER_MAGIC.pack, _CRC.pack
_crc = _mcrf4xx if _mcrf4xx is not None else (lambda data, _init: crc16(data))


def frames(payloads: list[tuple[int, bytes]], seq: int, sysid: int, compid: int) -> list[bytes]:
    """Unsigned MAVLink 2 frames of (message id, payload) pairs with the sequence numbers seq,
    seq + 1, ... (mod 256): byte for byte what pymavlink's ``pack`` makes of each message.
    (One call frames a link's whole period: this runs for every message the emulator streams.)"""
    out = []
    kinds = KINDS
    for msg_id, payload in payloads:
        k = kinds.get(msg_id)
        if k is None:
            k = kind(msg_id)
        p = payload.rstrip(b"\0") or payload[:1]
        # The header after the magic byte, which is what the CRC covers (with the payload and extra).
        body = _pack_header(len(p), 0, 0, seq, sysid, compid, k.id_low, k.id_high) + p
        out.append(b"\xfd" + body + _pack_crc(_crc(body + k.extra, 0xFFFF)))
        seq = (seq + 1) & 0xFF
    return out


def frame(kind: Kind, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """An unsigned MAVLink 2 frame, byte for byte what pymavlink's ``pack`` makes."""
    return frames([(kind.msg_id, payload)], seq, sysid, compid)[0]


KINDS: dict[int, Kind] = {}


def kind(msg_id: int) -> Kind:
    """The Kind of a message id (built once)."""
    k = KINDS.get(msg_id)
    if k is None:
        k = KINDS[msg_id] = Kind(mavlink.mavlink_map[msg_id])
    return k
