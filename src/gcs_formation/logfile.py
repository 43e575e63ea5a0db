"""A buffered log file that a failing disk cannot turn into a failing flight.

The first OSError on write, flush or close (disk full, file system gone, read-only) is kept in
``error`` and given to ``on_error(path, error)`` once; the file is given up (what was still
buffered is lost with it) and later writes are counted in ``dropped``. Nothing raises after
the file was opened: the caller (a flight) carries on without its log.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import IO, AnyStr, Generic

OnError = Callable[[Path, OSError], None]

BUFFER_BYTES = 1 << 20
"""Each write() to the file can block the event loop (ext4 stalls of 10+ ms measured), so the
writes happen at the owner's flush pace, not every 8 KiB."""


class LogFile(Generic[AnyStr]):
    """``path`` opened with ``mode`` ("w" text, UTF-8, or "wb"); parent folders are made.
    Opening itself raises OSError as usual (the caller decides what a missing log means)."""

    def __init__(self, path: Path | str, mode: str, *, on_error: OnError | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = {} if "b" in mode else {"encoding": "utf-8", "newline": ""}
        self._f: IO[AnyStr] = self.path.open(mode, buffering=BUFFER_BYTES, **text)
        self.error: OSError | None = None
        self.dropped = 0
        self._on_error = on_error

    @property
    def closed(self) -> bool:
        return self._f.closed

    def write(self, data: AnyStr) -> bool:
        """Buffer ``data``; False (and counted in ``dropped``) once the file is given up or closed."""
        if self._f.closed:
            self.dropped += 1
            return False
        try:
            self._f.write(data)
        except OSError as e:
            self._give_up(e)
            self.dropped += 1
            return False
        return True

    def flush(self) -> None:
        if not self._f.closed:
            try:
                self._f.flush()
            except OSError as e:
                self._give_up(e)

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._f.close()
            except OSError as e:
                self._give_up(e)

    def _give_up(self, e: OSError) -> None:
        self.error = e
        with contextlib.suppress(OSError):  # closed even when its last flush fails: buffer lost
            self._f.close()
        if self._on_error is not None:
            self._on_error(self.path, e)
