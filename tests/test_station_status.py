"""The live status line: its content, in place on a terminal, rate-limited in a log."""

from __future__ import annotations

import io
import math

import pytest

from gcs_formation.station.status import LinkHealth, StatusLine, error_norms, format_status

ERR = [0.03, 0.04, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.2]


def test_the_line_shows_phase_time_error_norms_and_every_link():
    line = format_status(
        "fly",
        "B",
        7.346,
        20.0,
        ERR,
        [LinkHealth("R1", 0.02), LinkHealth("R2", 1.37, "LOST"), LinkHealth("R3", math.inf, "LOST")],
        "saturated",
    )
    assert line.startswith("fly  phase B  t   7.35/20 s")
    assert "shape 0.100  orient 0.200 rad  centroid 0.050 m" in line
    assert "R1 ok  R2 LOST 1.4 s  R3 LOST  saturated" in line
    assert "\n" not in line
    assert error_norms(ERR) == pytest.approx((0.1, 0.2, 0.05))


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_on_a_terminal_the_line_is_rewritten_in_place():
    out, clock = io.StringIO(), Clock()
    s = StatusLine(out, tty=True, tty_hz=10, clock=clock)
    s.show("one")
    clock.t = 0.05
    s.show("skipped")  # faster than 10 Hz
    clock.t = 0.2
    s.show("two")
    s.message("event")
    s.show("three", force=True)
    s.end()
    assert out.getvalue() == "\rone\x1b[K\rtwo\x1b[K\nevent\n\rthree\x1b[K\n"


def test_in_a_log_one_full_line_per_second():
    out, clock = io.StringIO(), Clock()
    s = StatusLine(out, tty=False, plain_every_s=1.0, clock=clock)
    for k in range(31):
        clock.t = k * 0.1
        if s.due():
            s.show(f"t={clock.t:.1f}")
    assert out.getvalue().splitlines() == ["t=0.0", "t=1.0", "t=2.0", "t=3.0"]
    assert "\r" not in out.getvalue()
