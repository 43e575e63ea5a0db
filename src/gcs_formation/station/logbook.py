"""A flight's files in its log directory: flight.tlog (opened in preflight), the formation log(s)
and separation.csv (opened when the mission's ticks start). A file that fails mid-flight (disk
full, removed) is reported once and the flight goes on without it.

``Logbook(log_dir, status, report)``: ``open_tlog``, ``open_tick_logs``, ``close_tick_logs``,
``close``, ``files``; the writers as ``tlog``, ``csvs`` (one per formation), ``separation_csv``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path

from gcs_formation.logs import (
    SEPARATION_CSV_NAME,
    FormationCsvWriter,
    SeparationCsvWriter,
    formation_csv_name,
)
from gcs_formation.mavlink import TlogWriter
from gcs_formation.station.report import FlightReport
from gcs_formation.station.status import StatusLine

TLOG_NAME = "flight.tlog"


class Logbook:
    def __init__(self, log_dir: Path, status: StatusLine, report: FlightReport) -> None:
        self.log_dir = Path(log_dir)
        self._status = status
        self._report = report
        self.tlog: TlogWriter | None = None
        self.csvs: list[FormationCsvWriter] = []  # one per formation
        self.separation_csv: SeparationCsvWriter | None = None

    def failed(self, path: Path, e: OSError) -> None:
        """A log file was given up (disk full, removed): say so once and fly on without it."""
        text = f"{path}: {e.strerror or e}"
        self._report.log_errors.append(text)
        with contextlib.suppress(Exception):  # the terminal may be gone too; the flight is not
            self._status.message(f"fly: warning: logging stopped: {text}; the flight goes on")

    def open_tlog(self) -> None:
        """The log directory and DIR/flight.tlog; OSError when either cannot be made."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.tlog = TlogWriter(self.log_dir / TLOG_NAME, on_error=self.failed)

    def open_tick_logs(self, formation_names: Sequence[str | None], separation: bool) -> None:
        """formation.csv (``formation_names`` (None,): one formation) or formation-<name>.csv each,
        and separation.csv when ``separation``; a file that cannot be opened is reported and the
        flight goes on."""
        for name in formation_names:
            path = self.log_dir / formation_csv_name(name)
            try:
                self.csvs.append(FormationCsvWriter(path, flush_every_s=1.0, on_error=self.failed))
            except OSError as e:
                self.failed(path, e)  # fly on without it
        if separation:
            path = self.log_dir / SEPARATION_CSV_NAME
            try:
                self.separation_csv = SeparationCsvWriter(path, flush_every_s=1.0, on_error=self.failed)
            except OSError as e:
                self.failed(path, e)

    def close_tick_logs(self) -> None:
        for w in (*self.csvs, self.separation_csv):
            if w is not None:
                with contextlib.suppress(Exception):  # a failing disk is reported by failed()
                    w.close()

    def close(self) -> None:
        """Every file (each on its own: one failure cannot skip the others)."""
        self.close_tick_logs()
        for writer in (self.tlog,):
            if writer is not None:
                with contextlib.suppress(Exception):  # a failing disk is reported by failed()
                    writer.close()

    def files(self) -> list[str]:
        """The flight's log files that exist (for report.files)."""
        return [
            str(p)
            for p in (
                self.log_dir / TLOG_NAME,
                *(Path(w.path) for w in self.csvs),
                *((Path(self.separation_csv.path),) if self.separation_csv is not None else ()),
            )
            if p.exists()
        ]
