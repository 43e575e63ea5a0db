"""Run logs. The formation CSV: one row per control tick, the same file for simulated and flown runs.

Columns (exactly, in this order): `t` (s), robot positions `x1..z3` (world ENU, m), the measured
formation variables `xf..psi` (m, rad; SPEC §0 order) and their references with suffix `_d`.

A run of several formations (a ``[[formations]]`` file) writes one such file per formation,
``formation-<name>.csv`` (`formation_csv_name`), and ``separation.csv``: per tick the closest two
vehicles and the closest obstacle approach (`SeparationCsvWriter`, `read_separation_csv`). A
one-formation run writes ``formation.csv`` exactly as before.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs_formation.errors import UserError
from gcs_formation.logfile import LogFile, OnError
from gcs_formation.mission.errors import one_line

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


def _floats(v: Sequence[float]) -> list[float]:
    """v's values as Python floats, flattened (the tick hands arrays of 9)."""
    if isinstance(v, np.ndarray):
        return v.ravel().tolist() if v.ndim != 1 else v.tolist()
    return np.ravel(v).tolist()


def _format_row(t_s: float, x: Sequence[float], q: Sequence[float], q_d: Sequence[float]) -> str:
    values = [float(t_s), *_floats(x), *_floats(q), *_floats(q_d)]
    if len(values) != _N_COLUMNS:
        raise ValueError(f"formation CSV row needs 1 + 9 + 9 + 9 values, got {len(values)}")
    return ",".join(map(repr, values)) + "\n"  # repr: shortest text that round-trips exactly


class _CsvRowWriter:
    """A CSV streamed one row per tick to a `LogFile` (the header ``COLUMNS`` first), flushed at
    most every ``flush_every_s`` wall s; a failing disk is reported once and later rows dropped
    (never raised)."""

    COLUMNS: tuple[str, ...] = ()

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
        self._file.write(",".join(self.COLUMNS) + "\n")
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

    def _write_line(self, line: str) -> None:
        if not self._file.write(line):
            return
        self.rows += 1
        now = self._clock()
        if now - self._flushed_at >= self.flush_every_s:
            self._file.flush()
            self._flushed_at = now

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FormationCsvWriter(_CsvRowWriter):
    """Streams rows to a formation CSV (header first). Rows are flushed to the file at most every
    ``flush_every_s`` (wall s; 0: every row), so a crash loses at most that much. A flight uses
    1 s: each flush is a write() that ext4 can block for 10+ ms, a stalled control tick
    (docs/notes-station.md, tick stalls).

    Use as a context manager: ``with FormationCsvWriter(path) as w: w.write_row(t, x, q, q_d)``.

    A write that fails with OSError after opening (disk full, removed) gives the file up: the
    error is kept in ``error`` (and given to ``on_error``), later rows are counted in ``dropped``,
    and nothing raises, so a flight goes on without its log rather than stopping mid-air.
    """

    COLUMNS = FORMATION_CSV_COLUMNS

    def write_row(self, t_s: float, x: Sequence[float], q: Sequence[float], q_d: Sequence[float]) -> None:
        """One tick: mission time t_s (s), x (9,) world ENU m, measured q (9,) and reference q_d (9,)."""
        self._write_line(_format_row(t_s, x, q, q_d))

    def __enter__(self) -> FormationCsvWriter:
        return self


def write_formation_csv(
    path: Path | str, t: np.ndarray, x: np.ndarray, q: np.ndarray, q_d: np.ndarray
) -> None:
    """Write a whole run at once: t (N,) s, x, q, q_d (N, 9)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8", newline="") as f:
        f.write(",".join(FORMATION_CSV_COLUMNS) + "\n")
        f.writelines(_format_row(t[k], x[k], q[k], q_d[k]) for k in range(len(t)))


def _read_lines(path: Path, what: str) -> list[str]:
    """The lines of a CSV log (header first); a missing, unreadable or empty file is a UserError."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: {what} log not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read {what} log: {e}") from None
    lines = text.split("\n")
    if not lines[0].strip():
        raise UserError(f"{path}: empty file, expected a {what} CSV header")
    return lines


def _check_times(path: Path, t: np.ndarray) -> np.ndarray:
    """Column t of a log read back: at least one row, finite, non-decreasing (else UserError)."""
    if len(t) == 0:
        raise UserError(f"{path}: no data rows after the header")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise UserError(f"{path}:{bad[0] + 2}: column t: must be finite, got {t[bad[0]]!r}")
    back = np.flatnonzero(np.diff(t) < 0.0)
    if back.size:
        k = back[0] + 1
        raise UserError(f"{path}:{k + 2}: column t goes backwards: {t[k]!r} after {t[k - 1]!r}")
    return t


def read_formation_csv(path: Path | str) -> FormationLog:
    """Read a formation CSV. Missing or garbled files raise UserError naming the file (and line).

    An unterminated short last line (a flight stopped in the middle of a write) is dropped;
    values may be `nan` (a tick without a valid measurement), but `t` must be finite and non-decreasing.
    """
    path = Path(path)
    lines = _read_lines(path, "formation")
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
    t = _check_times(path, rows[:, 0])
    return FormationLog(path=path, t=t, x=rows[:, 1:10], q=rows[:, 10:19], q_d=rows[:, 19:28])


def formation_csv_path(run_dir: Path | str) -> Path:
    """DIR/formation.csv."""
    return Path(run_dir) / FORMATION_CSV_NAME


def formation_csv_name(formation: str | None) -> str:
    """The formation CSV's file name: "formation.csv" for a one-formation run (None), else
    "formation-<name>.csv" (formation names are 1-32 of [A-Za-z0-9_-], `load_plan`)."""
    return FORMATION_CSV_NAME if formation is None else f"formation-{formation}.csv"


# -- several formations: the closest approaches, one row per tick --------------------------------------
SEPARATION_CSV_NAME = "separation.csv"
SEPARATION_CSV_COLUMNS: tuple[str, ...] = (
    "t", "min_separation_m", "pair_a", "pair_b", "min_clearance_m", "obstacle", "engaged",
)  # fmt: skip
RUN_SUMMARY_NAME = "summary.json"
"""DIR/summary.json, written by `simulate` for a plan and by a flight; its "plan" entry
(`simulate_plan.plan_summary`) names the formations and obstacles."""

_SEP_N = len(SEPARATION_CSV_COLUMNS)
_NEEDS_QUOTES = frozenset(',"')


@dataclass(frozen=True, eq=False)
class SeparationLog:
    """separation.csv read back, row k at t[k] (s): the smallest vehicle-vehicle distance
    ``min_separation_m`` (m; inf where no pair) between ``pair_a[k]`` and ``pair_b[k]`` (vehicle
    names, None where no pair), the smallest obstacle clearance ``min_clearance_m`` (m; inf where
    no obstacle) at ``obstacle[k]`` (None where none), and ``engaged`` (bool) when the avoidance
    level acted."""

    path: Path
    t: np.ndarray
    min_separation_m: np.ndarray
    min_clearance_m: np.ndarray
    engaged: np.ndarray
    pair_a: list[str | None]
    pair_b: list[str | None]
    obstacle: list[str | None]


@functools.lru_cache(maxsize=1024)  # the same few names every tick
def _text_field(name: str | None) -> str:
    """A name as one CSV field on one line: control characters escaped, quoted if it must be."""
    if name is None:
        return ""
    text = one_line(name)
    if _NEEDS_QUOTES.intersection(text) or text != text.strip():
        return '"' + text.replace('"', '""') + '"'
    return text


def _distance_field(d_m: float) -> str:
    return "" if math.isinf(d_m) and d_m > 0 else repr(float(d_m))


class SeparationCsvWriter(_CsvRowWriter):
    """Streams separation.csv, one row per tick: the closest pair of vehicles, the closest obstacle
    approach and whether the avoidance level acted. Same flushing and failure semantics as
    `FormationCsvWriter` (a disk error goes once to ``on_error``, later rows are dropped, nothing
    raises). Names are written on one line (control characters escaped) and quoted where they hold
    a comma or a quote. With ``pair`` None (a single vehicle) its three fields are empty; so are
    an infinite clearance and an ``obstacle`` of None (no obstacles)."""

    COLUMNS = SEPARATION_CSV_COLUMNS

    def write_row(
        self,
        t_s: float,
        min_separation_m: float,
        pair: tuple[str, str] | None,
        min_clearance_m: float,
        obstacle: str | None,
        engaged: bool,
    ) -> None:
        """One tick: mission time t_s (s), the closest pair (names) and its distance (m), the
        closest obstacle (name) and its clearance (m), whether avoidance acted."""
        a, b = (None, None) if pair is None else pair
        fields = (
            repr(float(t_s)), _distance_field(math.inf if pair is None else min_separation_m),
            _text_field(a), _text_field(b), _distance_field(min_clearance_m), _text_field(obstacle),
            "1" if engaged else "0",
        )  # fmt: skip
        self._write_line(",".join(fields) + "\n")

    def __enter__(self) -> SeparationCsvWriter:
        return self


def read_separation_csv(path: Path | str) -> SeparationLog:
    """Read separation.csv. Missing or garbled files raise UserError naming the file (and line).

    An unterminated last row that does not parse (a flight stopped mid-write) is dropped; empty
    distance fields read as inf, empty names as None; distances may be `nan`; `t` must be finite
    and non-decreasing; `engaged` is 0 or 1.
    """
    path = Path(path)
    lines = _read_lines(path, "separation")
    if lines[0].rstrip("\r") != ",".join(SEPARATION_CSV_COLUMNS):
        raise UserError(
            f"{path}:1: not a separation CSV header: expected {','.join(SEPARATION_CSV_COLUMNS)}, "
            f"got {one_line(lines[0][:80])}"
        )
    body = lines[1:]
    partial = bool(body) and body[-1] != ""
    if body and not partial:
        body.pop()  # the final newline
    n = len(body)
    t, sep, clr = np.empty(n), np.empty(n), np.empty(n)
    engaged = np.empty(n, dtype=bool)
    pair_a: list[str | None] = []
    pair_b: list[str | None] = []
    obstacle: list[str | None] = []
    for k, line in enumerate(body):
        try:
            row = _parse_separation_row(line.rstrip("\r"))
        except ValueError as e:
            if partial and k == n - 1:
                n -= 1  # unterminated partial row
                break
            raise UserError(f"{path}:{k + 2}: {e}") from None
        t[k], sep[k], clr[k], engaged[k] = row[0], row[1], row[4], row[6]
        pair_a.append(row[2])
        pair_b.append(row[3])
        obstacle.append(row[5])
    return SeparationLog(
        path, _check_times(path, t[:n]), sep[:n], clr[:n], engaged[:n], pair_a, pair_b, obstacle
    )


def _parse_separation_row(line: str) -> tuple:
    """(t, separation, a, b, clearance, obstacle, engaged) of one row, or ValueError saying why."""
    fields = next(csv.reader([line], strict=True), [])
    if len(fields) != _SEP_N:
        raise ValueError(f"expected {_SEP_N} values, got {len(fields)}")
    out: list = []
    for name, field in zip(SEPARATION_CSV_COLUMNS, fields, strict=True):
        if name == "engaged":
            if field not in ("0", "1"):
                raise ValueError(f"column engaged: must be 0 or 1, got {field[:30]!r}")
            out.append(field == "1")
        elif name in ("pair_a", "pair_b", "obstacle"):
            out.append(field or None)
        else:
            try:
                out.append(math.inf if field == "" and name != "t" else float(field))
            except ValueError:
                raise ValueError(f"column {name}: not a number: {field[:30]!r}") from None
    return tuple(out)


def read_run_plan(run_dir: Path | str) -> dict | None:
    """DIR/summary.json's "plan" entry (`simulate_plan.plan_summary`), or None when there is no
    summary, it is not JSON (a flight killed mid-write) or it has no plan."""
    try:
        summary = json.loads((Path(run_dir) / RUN_SUMMARY_NAME).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    plan = summary.get("plan") if isinstance(summary, dict) else None
    return plan if isinstance(plan, dict) else None


def formation_csv_paths(run_dir: Path | str) -> list[tuple[str | None, Path]]:
    """The formation CSVs of a run directory as (formation name or None, path).

    A one-formation run: ``[(None, DIR/formation.csv)]`` (also when nothing is there yet, so a
    reader names the missing file). A run of several: each DIR/formation-<name>.csv, in the order
    of summary.json's plan.formations where it names them (others after, sorted), else sorted.
    A directory holding both kinds (an --out used twice) is read as the run that wrote last.
    """
    run_dir = Path(run_dir)
    single = run_dir / FORMATION_CSV_NAME
    found = {p.name[len("formation-") : -len(".csv")]: p for p in run_dir.glob("formation-*.csv")}
    if not found or (single.exists() and _mtime(single) > max(_mtime(p) for p in found.values())):
        return [(None, single)]
    plan = read_run_plan(run_dir) or {}
    named = [n for n in plan.get("formations", ()) if isinstance(n, str) and n in found]
    order = named + sorted(set(found) - set(named))
    return [(name, found[name]) for name in order]


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return -math.inf


__all__ = [
    "FORMATION_CSV_COLUMNS",
    "FORMATION_CSV_NAME",
    "POSITION_NAMES",
    "Q_NAMES",
    "RUN_SUMMARY_NAME",
    "SEPARATION_CSV_COLUMNS",
    "SEPARATION_CSV_NAME",
    "FormationCsvWriter",
    "FormationLog",
    "SeparationCsvWriter",
    "SeparationLog",
    "formation_csv_name",
    "formation_csv_path",
    "formation_csv_paths",
    "read_formation_csv",
    "read_run_plan",
    "read_separation_csv",
    "write_formation_csv",
]
