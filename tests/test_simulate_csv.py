"""The formation CSV (logs.py): the same file from the simulator and the flight log, read back exactly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_formation.errors import UserError
from gcs_formation.logs import (
    FORMATION_CSV_COLUMNS,
    FormationCsvWriter,
    read_formation_csv,
    write_formation_csv,
)


def _rows(n: int, seed: int = 1) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 0.08, n))
    return t, rng.normal(size=(n, 9)), rng.normal(size=(n, 9)), rng.normal(size=(n, 9))


def test_columns_are_exactly_the_issues():
    expected = ["t"] + [f"{a}{i}" for i in (1, 2, 3) for a in "xyz"]
    q = ["xf", "yf", "zf", "d1", "d2", "beta", "phi", "theta", "psi"]
    assert list(FORMATION_CSV_COLUMNS) == expected + q + [n + "_d" for n in q]


def test_streaming_writer_and_batch_writer_write_the_same_bytes(tmp_path: Path):
    t, x, q, qd = _rows(50)
    write_formation_csv(tmp_path / "a.csv", t, x, q, qd)
    with FormationCsvWriter(tmp_path / "b.csv") as w:
        for k in range(len(t)):
            w.write_row(t[k], x[k], q[k], qd[k])
    assert w.rows == 50
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    log = read_formation_csv(tmp_path / "b.csv")
    for a, b in ((log.t, t), (log.x, x), (log.q, q), (log.q_d, qd)):
        np.testing.assert_array_equal(a, b)
    assert log.positions_enu.shape == (50, 3, 3)


def test_streaming_writer_rows_are_on_disk_before_close(tmp_path: Path):
    t, x, q, qd = _rows(3)
    w = FormationCsvWriter(tmp_path / "f.csv")
    w.write_row(t[0], x[0], q[0], qd[0])
    assert len(read_formation_csv(tmp_path / "f.csv").t) == 1  # a crashed flight keeps its rows
    w.close()


def test_streaming_writer_with_a_flush_interval_writes_rows_out_once_it_has_passed(tmp_path: Path):
    t, x, q, qd = _rows(4)
    now = [100.0]
    w = FormationCsvWriter(tmp_path / "f.csv", flush_every_s=1.0, clock=lambda: now[0])
    w.write_row(t[0], x[0], q[0], qd[0])  # the first row goes out at once
    now[0] += 0.5
    w.write_row(t[1], x[1], q[1], qd[1])
    assert len(read_formation_csv(tmp_path / "f.csv").t) == 1  # held back: within the interval
    now[0] += 0.5
    w.write_row(t[2], x[2], q[2], qd[2])
    assert len(read_formation_csv(tmp_path / "f.csv").t) == 3
    w.write_row(t[3], x[3], q[3], qd[3])
    w.close()
    assert len(read_formation_csv(tmp_path / "f.csv").t) == 4


def test_writer_rejects_a_row_of_the_wrong_size(tmp_path: Path):
    with FormationCsvWriter(tmp_path / "f.csv") as w, pytest.raises(ValueError):
        w.write_row(0.0, np.zeros(6), np.zeros(9), np.zeros(9))


def test_unterminated_partial_last_row_is_dropped_and_nan_values_are_kept(tmp_path: Path):
    t, x, q, qd = _rows(4)
    q[2, 6:9] = np.nan  # a tick without a valid frame
    p = tmp_path / "f.csv"
    write_formation_csv(p, t, x, q, qd)
    with p.open("a", encoding="utf-8") as f:
        f.write("0.5,1.0,2.")  # the station was killed mid-row
    log = read_formation_csv(p)
    assert len(log.t) == 4 and np.isnan(log.q[2, 6:9]).all()


def _line(k: int, new: str):
    """A mutation replacing line k (0 = header) of the file's text."""

    def mutate(text: str) -> str:
        lines = text.split("\n")
        lines[k] = new
        return "\n".join(lines)

    return mutate


@pytest.mark.parametrize(
    ("mutate", "fragment"),
    [
        (lambda s: "", "empty"),
        (lambda s: s.replace("xf_d", "xfd", 1), ":1: not a formation CSV header"),
        (lambda s: s.split("\n")[0] + "\n", "no data rows"),
        (_line(2, "1.0,2.0"), ":3: expected 28 values, got 2"),
        (_line(1, "abc" + ",0" * 27), ":2: column t: not a number: 'abc'"),
        (_line(1, "0" + ",zz" * 27), ":2: column x1: not a number"),
        (lambda s: s + "0" + ",0" * 27 + "\n", "column t goes backwards"),
        (lambda s: s + "inf" + ",0" * 27 + "\n", "column t: must be finite"),
    ],
    ids=["empty", "header", "no-rows", "short-row", "bad-t", "bad-value", "t-backwards", "t-inf"],
)
def test_garbled_csv_is_a_user_error_naming_the_file(tmp_path: Path, mutate, fragment: str):
    t, x, q, qd = _rows(5)
    p = tmp_path / "formation.csv"
    write_formation_csv(p, t + 1.0, x, q, qd)
    p.write_text(mutate(p.read_text(encoding="utf-8")), encoding="utf-8")
    with pytest.raises(UserError) as info:
        read_formation_csv(p)
    msg = str(info.value)
    assert msg.startswith(str(p)) and "\n" not in msg
    assert fragment in msg, msg


def test_missing_csv_is_a_user_error(tmp_path: Path):
    with pytest.raises(UserError, match=r"formation\.csv: formation log not found"):
        read_formation_csv(tmp_path / "formation.csv")
