"""The mission file's one error type: a line naming the file, the key path and the bad value."""

from __future__ import annotations

from pathlib import Path

from gcs_formation.errors import UserError

_MAX_VALUE_CHARS = 60


def show_value(value: object) -> str:
    """A short one-line rendering of a TOML value for an error message."""
    text = repr(value)
    if len(text) > _MAX_VALUE_CHARS:
        text = text[: _MAX_VALUE_CHARS - 3] + "..."
    return text


class MissionError(UserError):
    """A mission file that cannot be flown as written; the message is one line: file, key path, value.

    `file` and `key` are kept as attributes so tests and callers need not parse the message.
    """

    def __init__(self, file: Path | str, key: str | None, problem: str) -> None:
        self.file = str(file)
        self.key = key
        self.problem = problem
        where = f"{self.file}: {key}: " if key else f"{self.file}: "
        super().__init__((where + problem).replace("\n", " "))
