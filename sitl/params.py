"""The vehicle's parameter table and its wire encoding (MAVLink parameter protocol).

``PARAM_VALUE.param_value`` is a float. How an integer parameter travels in it depends on the
autopilot: ArduPilot casts (``float(7)``, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST), PX4
copies the integer's bytes into the float (PARAM_ENCODE_BYTEWISE). Clients choose by the
heartbeat's autopilot type, so each flavour must encode the way its real autopilot does.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass

# MAV_PARAM_TYPE
PARAM_UINT8 = 1
PARAM_INT8 = 2
PARAM_UINT16 = 3
PARAM_INT16 = 4
PARAM_UINT32 = 5
PARAM_INT32 = 6
PARAM_REAL32 = 9

_INT_RANGES = {
    PARAM_UINT8: (0, 255),
    PARAM_INT8: (-128, 127),
    PARAM_UINT16: (0, 65535),
    PARAM_INT16: (-32768, 32767),
    PARAM_UINT32: (0, 2**32 - 1),
    PARAM_INT32: (-(2**31), 2**31 - 1),
}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), default, allowed range, MAV_PARAM_TYPE, units/meaning."""

    name: str
    default: float
    lo: float
    hi: float
    ptype: int = PARAM_REAL32
    doc: str = ""
    read_only: bool = False

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16:
            raise ValueError(f"parameter name {self.name!r}: 1-16 characters")
        if not self.lo <= self.default <= self.hi:
            raise ValueError(f"parameter {self.name}: default {self.default} not in [{self.lo}, {self.hi}]")


class ParamTable:
    """Ordered parameters with values; ``set`` validates, clamps and reports the change."""

    def __init__(self, specs: Iterable[ParamSpec], bytewise: bool) -> None:
        self.specs: list[ParamSpec] = list(specs)
        names = [s.name for s in self.specs]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate parameter names in {names}")
        self.index = {s.name: i for i, s in enumerate(self.specs)}
        self.values: dict[str, float] = {s.name: float(s.default) for s in self.specs}
        self.bytewise = bytewise
        self.on_change: Callable[[str, float], None] | None = None

    def __len__(self) -> int:
        return len(self.specs)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def spec(self, name: str) -> ParamSpec | None:
        """The spec of ``name``, or None if there is no such parameter."""
        i = self.index.get(name)
        return None if i is None else self.specs[i]

    def set(self, name: str, value: float) -> float:
        """Set ``name`` to ``value`` clamped to its range (integers rounded); returns the stored value.

        Raises KeyError for an unknown name, ValueError for a non-finite value. A read-only
        parameter keeps its value (and that value is returned, as an autopilot answers).
        """
        spec = self.spec(name)
        if spec is None:
            raise KeyError(name)
        if not math.isfinite(value):
            raise ValueError(f"parameter {name}: value {value!r} is not finite")
        if spec.read_only:
            return self.values[name]
        v = min(max(float(value), spec.lo), spec.hi)
        if spec.ptype != PARAM_REAL32:
            v = float(round(v))
        if v != self.values[name]:
            if self.on_change is not None:
                self.on_change(name, v)  # may raise ValueError: then nothing changes
            self.values[name] = v
        return v

    def encode(self, name: str) -> float:
        """The float that carries ``name``'s value in PARAM_VALUE (C cast or bytewise)."""
        spec = self.specs[self.index[name]]
        v = self.values[name]
        if spec.ptype == PARAM_REAL32 or not self.bytewise:
            return v
        fmt = "<I" if spec.ptype in (PARAM_UINT8, PARAM_UINT16, PARAM_UINT32) else "<i"
        return struct.unpack("<f", struct.pack(fmt, int(v)))[0]

    def decode(self, name: str, wire_value: float, wire_type: int) -> float:
        """The number a PARAM_SET means, given the table's encoding and the sender's param_type."""
        del name  # the sender's param_type says how the float carries the number
        if not self.bytewise or wire_type == PARAM_REAL32 or wire_type not in _INT_RANGES:
            return float(wire_value)
        raw = struct.pack("<f", wire_value)
        if wire_type in (PARAM_UINT8, PARAM_UINT16, PARAM_UINT32):
            n = struct.unpack("<I", raw)[0]
        else:
            n = struct.unpack("<i", raw)[0]
        return float(n)
