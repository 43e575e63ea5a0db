"""``.tlog`` writer: each record is an 8-byte big-endian UNIX time in microseconds, then one raw
MAVLink packet. This is the format pymavlink's ``mavutil.mavlink_connection(path)`` and
``mavlogdump.py`` read (and what MAVProxy / Mission Planner write).
"""

from __future__ import annotations

import struct
import time
from pathlib import Path
from types import TracebackType

from gcs_formation.logfile import LogFile, OnError

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append packets to a .tlog; one writer may be shared by every link of a flight.

    A failing disk (full, removed, read-only) must not take the flight down with it: the first
    OSError is kept in ``error`` (and given to ``on_error``), the file is given up and later
    packets are counted in ``dropped`` (``logfile.LogFile``). The links and the flight carry on.
    """

    def __init__(self, path: str | Path, *, clock=time.time, on_error: OnError | None = None) -> None:
        self._file: LogFile[bytes] = LogFile(path, "wb", on_error=on_error)
        self.path = self._file.path
        self._clock = clock
        self.records = 0  # packets buffered; a flush that fails loses those not yet on disk
        self._flushed_at = -float("inf")  # monotonic s

    @property
    def error(self) -> OSError | None:
        return self._file.error

    @property
    def dropped(self) -> int:
        return self._file.dropped

    def write(self, packet: bytes, t_s: float | None = None) -> None:
        """Record one packet stamped ``t_s`` (UNIX seconds; now when None)."""
        t = self._clock() if t_s is None else t_s
        self.records += self._file.write(_STAMP.pack(int(t * 1e6)) + packet)

    def flush(self) -> None:
        self._file.flush()
        self._flushed_at = time.monotonic()

    def flush_if_due(self, every_s: float = 1.0) -> bool:
        """Flush when the last flush is ``every_s`` wall seconds old or more; True if it did."""
        if time.monotonic() - self._flushed_at < every_s:
            return False
        self.flush()
        return True

    def close(self) -> None:
        self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
