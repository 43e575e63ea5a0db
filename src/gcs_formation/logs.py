"""Run logs. The formation CSV: one row per control tick, the same file for simulated and flown runs.

Columns (exactly, in this order): `t` (s), robot positions `x1..z3` (world ENU, m), the measured
formation variables `xf..psi` (m, rad; SPEC §0 order) and their references with suffix `_d`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs_formation.errors import UserError
from gcs_formation.logfile import LogFile, OnError

Q_NAMES: tuple[str, ...] = ("xf", "yf", "zf", "d1", "d2", "beta", "phi", "theta", "psi")
"""Formation variables q in SPEC §0 order (m for the first five, rad for the last four)."""
POSITION_NAMES: tuple[str, ...] = tuple(f"{axis}{i}" for i in (1, 2, 3) for axis in "xyz")
FORMATION_CSV_COLUMNS: tuple[str, ...] = ("t", *POSITION_NAMES, *Q_NAMES, *(f"{n}_d" for n in Q_NAMES))
FORMATION_CSV_NAME = "formation.csv"

_N_COLUMNS = len(FORMATION_CSV_COLUMNS)


@dataclass(frozen=True, eq=False)
class FormationLog:
    """A formation CSV read back: t (N,) s; x, q, q_d (N, 9) in world ENU m / SPEC q order (m, rad)."""

    path: Path
    t: np.ndarray
    x: np.ndarray
    q: np.ndarray
    q_d: np.ndarray

    @property
    def positions_enu(self) -> np.ndarray:
        """(N, 3, 3): [row, robot, axis], world ENU m."""
        return self.x.reshape(-1, 3, 3)


def _format_row(t_s: float, x: Sequence[float], q: Sequence[float], q_d: Sequence[float]) -> str:
    values = [float(t_s), *np.ravel(x).tolist(), *np.ravel(q).tolist(), *np.ravel(q_d).tolist()]
    if len(values) != _N_COLUMNS:
        raise ValueError(f"formation CSV row needs 1 + 9 + 9 + 9 values, got {len(values)}")
    return ",".join(repr(v) for v in values) + "\n"  # repr: shortest text that round-trips exactly


class FormationCsvWriter:
    """Streams rows to a formation CSV (header first). Rows are flushed to the file at most every
    ``flush_every_s`` (wall s; 0: every row), so a crash loses at most that much. A flight uses
    1 s: each flush is a write() that ext4 can block for 10+ ms, a stalled control tick
    (docs/notes-station.md, tick stalls).

    Use as a context manager: ``with FormationCsvWriter(path) as w: w.write_row(t, x, q, q_d)``.

    A write that fails with OSError after opening (disk full, removed) gives the file up: the
    error is kept in ``error`` (and given to ``on_error``), later rows are counted in ``dropped``,
    and nothing raises, so a flight goes on without its log rather than stopping mid-air.
    """

    def __init__(
        self,
        path: Path | str,
        *,
        flush_every_s: float = 0.0,
        clock=time.monotonic,
        on_error: OnError | None = None,
    ) -> None:
        self._file: LogFile[str] = LogFile(path, "w", on_error=on_error)
        self.path = self._file.path
        self._file.write(",".join(FORMATION_CSV_COLUMNS) + "\n")
        self.rows = 0  # rows buffered; a flush that fails loses those not yet on disk
        self.flush_every_s = flush_every_s
        self._clock = clock
        self._flushed_at = -math.inf

    @property
    def error(self) -> OSError | None:
        return self._file.error

    @property
    def dropped(self) -> int:
        return self._file.dropped

    def write_row(self, t_s: float, x: Sequence[float], q: Sequence[float], q_d: Sequence[float]) -> None:
        """One tick: mission time t_s (s), x (9,) world ENU m, measured q (9,) and reference q_d (9,)."""
        if not self._file.write(_format_row(t_s, x, q, q_d)):
            return
        self.rows += 1
        now = self._clock()
        if now - self._flushed_at >= self.flush_every_s:
            self._file.flush()
            self._flushed_at = now

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> FormationCsvWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_formation_csv(
    path: Path | str, t: np.ndarray, x: np.ndarray, q: np.ndarray, q_d: np.ndarray
) -> None:
    """Write a whole run at once: t (N,) s, x, q, q_d (N, 9)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8", newline="") as f:
        f.write(",".join(FORMATION_CSV_COLUMNS) + "\n")
        f.writelines(_format_row(t[k], x[k], q[k], q_d[k]) for k in range(len(t)))


def read_formation_csv(path: Path | str) -> FormationLog:
    """Read a formation CSV. Missing or garbled files raise UserError naming the file (and line).

    An unterminated short last line (a flight stopped in the middle of a write) is dropped;
    values may be `nan` (a tick without a valid measurement), but `t` must be finite and non-decreasing.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: formation log not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read formation log: {e}") from None
    lines = text.split("\n")
    if not lines[0].strip():
        raise UserError(f"{path}: empty file, expected a formation CSV header")
    header = [c.strip() for c in lines[0].rstrip("\r").split(",")]
    if header != list(FORMATION_CSV_COLUMNS):
        raise UserError(
            f"{path}:1: not a formation CSV header: expected {','.join(FORMATION_CSV_COLUMNS[:4])},...,psi_d "
            f"({_N_COLUMNS} columns), got {','.join(header[:4])}{',...' if len(header) > 4 else ''} "
            f"({len(header)} columns)"
        )
    body = lines[1:]
    if body and body[-1] == "":
        body.pop()  # the final newline
    elif body and len(body[-1].split(",")) < _N_COLUMNS:
        body.pop()  # unterminated partial row
    rows = np.empty((len(body), _N_COLUMNS))
    for k, line in enumerate(body):
        lineno = k + 2
        fields = line.rstrip("\r").split(",")
        if len(fields) != _N_COLUMNS:
            raise UserError(f"{path}:{lineno}: expected {_N_COLUMNS} values, got {len(fields)}")
        for j, field in enumerate(fields):
            try:
                rows[k, j] = float(field)
            except ValueError:
                raise UserError(
                    f"{path}:{lineno}: column {FORMATION_CSV_COLUMNS[j]}: not a number: {field[:30]!r}"
                ) from None
    if len(rows) == 0:
        raise UserError(f"{path}: no data rows after the header")
    t = rows[:, 0]
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise UserError(f"{path}:{bad[0] + 2}: column t: must be finite, got {t[bad[0]]!r}")
    back = np.flatnonzero(np.diff(t) < 0.0)
    if back.size:
        k = back[0] + 1
        raise UserError(f"{path}:{k + 2}: column t goes backwards: {t[k]!r} after {t[k - 1]!r}")
    return FormationLog(path=path, t=t, x=rows[:, 1:10], q=rows[:, 10:19], q_d=rows[:, 19:28])


def formation_csv_path(run_dir: Path | str) -> Path:
    """DIR/formation.csv."""
    return Path(run_dir) / FORMATION_CSV_NAME


__all__ = [
    "FORMATION_CSV_COLUMNS",
    "FORMATION_CSV_NAME",
    "POSITION_NAMES",
    "Q_NAMES",
    "FormationCsvWriter",
    "FormationLog",
    "formation_csv_path",
    "read_formation_csv",
    "write_formation_csv",
]
