"""A sweep's table: OUT/results.csv, one row per run, and OUT/sweep.json, what made it.

Columns: ``run`` (the index), each parameter's value (its ``name``; a number as a number, anything
else as compact JSON), each relative multi-number draw's ``<name>.offset_norm``, ``error`` (empty
for a run that ran; the one-line reason otherwise) and the figures (`run.figure_columns`), then
``wall_s``. Numbers are written with ``repr`` (they read back exactly); a figure a run has no value
for is empty.

Rows are appended as runs finish (in any order), flushed after every chunk, so an interrupted sweep
keeps what it did; a torn last line (the process killed mid-write) is dropped when the file is read
again. When the sweep is complete the file is rewritten sorted by run, one row per run.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
from collections.abc import Iterable
from pathlib import Path

from gcs_formation.errors import UserError

RESULTS_CSV = "results.csv"
MANIFEST_JSON = "sweep.json"


def format_cell(v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    if isinstance(v, int | str):
        return str(v)
    return json.dumps(v, separators=(",", ":"), default=str)


class ResultsWriter:
    """Appends rows to results.csv (writes the header when the file is new or empty)."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = path
        self.columns = columns
        new = not path.exists() or path.stat().st_size == 0
        self._f = path.open("a", encoding="utf-8", newline="")
        self._w = csv.writer(self._f, lineterminator="\n")
        if new:
            self._w.writerow(columns)
            self._f.flush()

    def write(self, rows: Iterable[dict]) -> None:
        for row in rows:
            self._w.writerow([format_cell(row.get(c)) for c in self.columns])
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> ResultsWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_results(path: Path, columns: list[str]) -> dict[int, dict[str, str]]:
    """The rows of an existing results.csv by run index (the last row of an index wins), as
    strings. UserError if its header is not ``columns`` (another sweep's table). A row with the
    wrong number of fields (a torn last line) or a bad index is dropped."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read it: {e}") from None
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # a torn last line
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        return {}
    if header != columns:
        raise UserError(
            f"{path}: its columns are not this sweep's (another spec or version made it); "
            "use --restart to discard it, or another --out"
        )
    rows: dict[int, dict[str, str]] = {}
    try:
        for cells in reader:
            if len(cells) != len(columns):
                continue
            try:
                index = int(cells[0])
            except ValueError:
                continue
            rows[index] = dict(zip(columns, cells, strict=True))
    except csv.Error:  # a torn quoted field
        pass
    return rows


def rewrite_sorted(path: Path, columns: list[str], rows: dict[int, dict[str, str]]) -> None:
    """results.csv anew from ``rows`` (strings, as `read_results` gives), sorted by run; atomic."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(columns)
        for index in sorted(rows):
            w.writerow([rows[index].get(c, "") for c in columns])
    os.replace(tmp, path)


def read_manifest(out_dir: Path) -> dict | None:
    try:
        return json.loads((out_dir / MANIFEST_JSON).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise UserError(f"{out_dir / MANIFEST_JSON}: cannot read it: {e}; use --restart") from None


def write_manifest(out_dir: Path, manifest: dict) -> Path:
    path = out_dir / MANIFEST_JSON
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def discard(out_dir: Path, names: Iterable[str]) -> None:
    for name in names:
        with contextlib.suppress(FileNotFoundError):
            (out_dir / name).unlink()
