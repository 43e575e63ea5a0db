"""``.tlog`` writer: each record is an 8-byte big-endian UNIX time in microseconds, then one raw
MAVLink packet. This is the format pymavlink's ``mavutil.mavlink_connection(path)`` and
``mavlogdump.py`` read (and what MAVProxy / Mission Planner write).
"""

from __future__ import annotations

import contextlib
import struct
import time
from pathlib import Path
from types import TracebackType

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append packets to a .tlog; one writer may be shared by every link of a flight.

    A failing disk (full, removed, read-only) must not take the flight down with it: the first
    OSError on write or flush is kept in ``error`` (and given to ``on_error``), the file is given
    up and later packets are counted in ``dropped``. The links and the flight carry on.
    """

    def __init__(self, path: str | Path, *, clock=time.time, on_error=None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # A large buffer: each write() to the file can block the event loop (ext4 stalls of 10+ ms
        # measured), so they happen at flush_if_due's pace, not every 8 KiB.
        self._f = open(self.path, "wb", buffering=1 << 20)  # noqa: SIM115 - closed by close()/__exit__
        self._clock = clock
        self.records = 0
        self.dropped = 0
        self.error: OSError | None = None
        self._on_error = on_error
        self._flushed_at = -float("inf")  # monotonic s

    def write(self, packet: bytes, t_s: float | None = None) -> None:
        """Record one packet stamped ``t_s`` (UNIX seconds; now when None)."""
        if self._f.closed:
            self.dropped += self.error is not None
            return
        t = self._clock() if t_s is None else t_s
        try:
            self._f.write(_STAMP.pack(int(t * 1e6)) + packet)
        except OSError as e:
            self._give_up(e)
            self.dropped += 1
            return
        self.records += 1

    def flush(self) -> None:
        if not self._f.closed:
            try:
                self._f.flush()
            except OSError as e:
                self._give_up(e)
            self._flushed_at = time.monotonic()

    def _give_up(self, e: OSError) -> None:
        self.error = e
        with contextlib.suppress(OSError):  # closed even when its last flush fails: buffer lost
            self._f.close()
        if self._on_error is not None:
            self._on_error(self.path, e)

    def flush_if_due(self, every_s: float = 1.0) -> bool:
        """Flush when the last flush is ``every_s`` wall seconds old or more; True if it did."""
        if time.monotonic() - self._flushed_at < every_s:
            return False
        self.flush()
        return True

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._f.close()
            except OSError as e:
                self._give_up(e)

    @property
    def closed(self) -> bool:
        return self._f.closed

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
