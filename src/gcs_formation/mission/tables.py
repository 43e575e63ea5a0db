"""A checked view of one TOML table: every read names its key path, every leftover key is an error.

Generic on purpose (no mission knowledge) so the loader reads like the schema it enforces.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import date, datetime, time
from pathlib import Path

import numpy as np

from gcs_formation.mission.errors import MissionError, show_key, show_value

_MISSING = object()


def toml_type(value: object) -> str:
    """The TOML name of a parsed value's type, for messages."""
    if isinstance(value, bool):
        return "boolean"
    for py, name in (
        (str, "string"),
        (int, "integer"),
        (float, "float"),
        (list, "array"),
        (dict, "table"),
        (datetime, "datetime"),
        (date, "date"),
        (time, "time"),
    ):
        if isinstance(value, py):
            return name
    return type(value).__name__


def is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


@dataclass(frozen=True)
class Angle:
    """An angle read from `<stem>_deg` or `<stem>_rad`: value in rad, the key used and the raw value."""

    rad: float
    key: str
    raw: float


class Table:
    """One TOML table at `path` (e.g. ``phases[1].shape``) in `file`, restricted to `allowed` keys."""

    def __init__(self, file: Path, path: str, data: object, allowed: Iterable[str]) -> None:
        self.file = file
        self.path = path
        allowed = frozenset(allowed)
        if not isinstance(data, dict):
            raise MissionError(file, path, f"must be a table, got {show_value(data)} ({toml_type(data)})")
        self.data: dict = data
        for key in data:
            if key not in allowed:
                close = difflib.get_close_matches(key, sorted(allowed), n=1)
                hint = (
                    f"; did you mean {close[0]!r}?" if close else f"; allowed: {', '.join(sorted(allowed))}"
                )
                raise MissionError(
                    file, self.key(show_key(key)), f"unknown key (value {show_value(data[key])}){hint}"
                )

    # -- naming and failing -------------------------------------------------------------------------
    def key(self, key: str) -> str:
        """The full key path of `key` in this table."""
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, problem: str) -> MissionError:
        return MissionError(self.file, self.key(key), problem)

    def bad(self, key: str, expected: str, value: object) -> MissionError:
        return self.fail(key, f"{expected}, got {show_value(value)}")

    def wrong_type(self, key: str, expected: str, value: object) -> MissionError:
        return self.fail(key, f"{expected}, got {show_value(value)} ({toml_type(value)})")

    def has(self, key: str) -> bool:
        return key in self.data

    def _get(self, key: str, default: object) -> object:
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise self.fail(key, "missing (required)")
        return default

    # -- scalars ------------------------------------------------------------------------------------
    def number(
        self, key: str, default: object = _MISSING, *, positive: bool = False, nonnegative: bool = False
    ) -> float | None:
        """A finite number (integer or float, not boolean), optionally > 0 or >= 0; None only as default."""
        value = self._get(key, default)
        if value is None:  # TOML has no null: this is the caller's default
            return None
        return self.check_number(key, value, positive=positive, nonnegative=nonnegative)

    def check_number(
        self, key: str, value: object, *, positive: bool = False, nonnegative: bool = False
    ) -> float:
        if not is_number(value):
            raise self.wrong_type(key, "must be a number", value)
        try:
            x = float(value)  # type: ignore[arg-type]
        except OverflowError:  # a TOML integer of hundreds of digits
            raise self.bad(key, "must be a finite number", value) from None
        if not math.isfinite(x):
            raise self.bad(key, "must be a finite number", value)
        if positive and not x > 0.0:
            raise self.bad(key, "must be > 0", value)
        if nonnegative and not x >= 0.0:
            raise self.bad(key, "must be >= 0", value)
        return x

    def string(self, key: str, default: object = _MISSING, *, choices: Iterable[str] | None = None) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            raise self.wrong_type(key, "must be a string", value)
        if choices is not None and value not in set(choices):
            raise self.bad(key, f"must be one of {', '.join(repr(c) for c in choices)}", value)
        return value

    def boolean(self, key: str, default: object = _MISSING) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise self.wrong_type(key, "must be true or false", value)
        return value

    def angle(self, stem: str, default: object = _MISSING) -> Angle:
        """An angle given as `<stem>_deg` or `<stem>_rad` (exactly one of them), returned in rad."""
        kd, kr = f"{stem}_deg", f"{stem}_rad"
        if kd in self.data and kr in self.data:
            raise self.fail(
                stem,
                f"give {kd} or {kr}, not both (got {kd} = {show_value(self.data[kd])}, "
                f"{kr} = {show_value(self.data[kr])})",
            )
        if kd in self.data:
            deg = self.check_number(kd, self.data[kd])
            return Angle(math.radians(deg), self.key(kd), deg)
        if kr in self.data:
            rad = self.check_number(kr, self.data[kr])
            return Angle(rad, self.key(kr), rad)
        if default is _MISSING:
            raise self.fail(stem, f"missing (required): give {kd} or {kr}")
        return Angle(float(default), self.key(kr), float(default))  # type: ignore[arg-type]

    # -- vectors ------------------------------------------------------------------------------------
    def vector(self, key: str, n: int, *, positive: bool = False) -> np.ndarray:
        """An array of exactly n finite numbers."""
        value = self._get(key, _MISSING)
        if not isinstance(value, list) or len(value) != n:
            raise self.bad(key, f"must be an array of {n} numbers", value)
        return np.array([self.check_number(f"{key}[{i}]", v, positive=positive) for i, v in enumerate(value)])

    def scalar_or_vector(self, key: str, n: int, *, positive: bool = False) -> np.ndarray:
        """A number (used for all n entries) or an array of n numbers."""
        value = self._get(key, _MISSING)
        if isinstance(value, list):
            return self.vector(key, n, positive=positive)
        if not is_number(value):
            raise self.bad(key, f"must be a number or an array of {n} numbers", value)
        return np.full(n, self.check_number(key, value, positive=positive))

    # -- nested tables ------------------------------------------------------------------------------
    def table(self, key: str, allowed: Iterable[str], *, required: bool = True) -> Table | None:
        if key not in self.data:
            if required:
                raise self.fail(key, "missing (required table)")
            return None
        return Table(self.file, self.key(key), self.data[key], allowed)

    def tables(self, key: str, allowed: Iterable[str]) -> list[Table]:
        """A required, non-empty array of tables (``[[key]]``)."""
        value = self._get(key, _MISSING)
        if not isinstance(value, list) or not value:
            raise self.bad(key, f"must be a non-empty array of tables ([[{key}]])", value)
        return [Table(self.file, f"{self.key(key)}[{i}]", v, allowed) for i, v in enumerate(value)]
