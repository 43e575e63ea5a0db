"""The mission file's one error type: a line naming the file, the key path and the bad value."""

from __future__ import annotations

import re
from pathlib import Path

from gcs_formation.errors import UserError

_MAX_VALUE_CHARS = 60
_MAX_ITEMS = 8  # of an array or table shown in a value
_MAX_LEVELS = 3  # of nested arrays/tables shown in a value (deeper: [...] / {...})
_MAX_INT_DIGITS = 40  # longer integers are shown as their first digits and their length
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_NOT_ONE_LINE = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")  # controls and every line break
_ESCAPES = {"\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r", '"': '\\"', "\\": "\\\\"}


def _escape(match: re.Match) -> str:
    c = match.group()
    return _ESCAPES.get(c) or f"\\u{ord(c):04X}"


def one_line(text: str) -> str:
    """`text` with control characters and line breaks (``\\n``, ``\\r``, U+2028, ...) escaped."""
    return _NOT_ONE_LINE.sub(_escape, text)


def show_key(key: str) -> str:
    """A TOML key as the file could spell it: bare if it can be, else a quoted, escaped, shortened
    basic string (a key from a hostile file may hold anything, of any length)."""
    if _BARE_KEY.fullmatch(key) and len(key) <= _MAX_VALUE_CHARS:
        return key
    if len(key) > _MAX_VALUE_CHARS:
        key = key[: _MAX_VALUE_CHARS - 3] + "..."
    return '"' + one_line(re.sub(r'["\\]', _escape, key)) + '"'


def _digits(n: int) -> int:
    """The number of decimal digits of n >= 0, without converting it to a string (Python refuses
    to for more than 4300 digits; `repr` of such a TOML integer raises ValueError)."""
    d = max(1, int(n.bit_length() * 0.30102999566398120))
    while n >= 10**d:
        d += 1
    while d > 1 and n < 10 ** (d - 1):
        d -= 1
    return d


def _show(value: object, level: int) -> str:
    if isinstance(value, bool):
        return repr(value)
    if isinstance(value, int):
        d = _digits(abs(value))
        if d <= _MAX_INT_DIGITS:
            return repr(value)
        head = abs(value) // 10 ** (d - 20)
        return f"{'-' if value < 0 else ''}{head}... ({d} digits)"
    if isinstance(value, str):
        text = repr(value[: _MAX_VALUE_CHARS + 1])  # never the whole of a megabyte string
        return text if len(value) <= _MAX_VALUE_CHARS + 1 else text[:-1] + "..." + text[-1]
    if isinstance(value, list | dict):
        open_, close = ("[", "]") if isinstance(value, list) else ("{", "}")
        if level >= _MAX_LEVELS and value:
            return f"{open_}...{close}"
        if isinstance(value, list):
            parts = [_show(v, level + 1) for v in value[:_MAX_ITEMS]]
        else:
            parts = []
            for k, v in value.items():
                if len(parts) == _MAX_ITEMS:
                    break
                parts.append(f"{_show(k, level + 1)}: {_show(v, level + 1)}")
        if len(value) > _MAX_ITEMS:
            parts.append("...")
        return open_ + ", ".join(parts) + close
    return repr(value)


def show_value(value: object) -> str:
    """A short one-line rendering of a TOML value for an error message.

    Bounded work whatever the value: the first items of an array or table, the first levels of
    nesting, the first characters of a string, the first digits of an integer of any length.
    """
    text = _show(value, 0)
    if len(text) > _MAX_VALUE_CHARS:
        text = text[: _MAX_VALUE_CHARS - 3] + "..."
    return one_line(text)


class MissionError(UserError):
    """A mission file that cannot be flown as written; the message is one line: file, key path, value.

    `file` and `key` are kept as attributes so tests and callers need not parse the message.
    Control characters and line breaks anywhere in it (a key, the file's name) are escaped.
    """

    def __init__(self, file: Path | str, key: str | None, problem: str) -> None:
        self.file = str(file)
        self.key = key
        self.problem = problem
        where = f"{self.file}: {key}: " if key else f"{self.file}: "
        super().__init__(one_line(where + problem))
