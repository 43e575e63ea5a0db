"""The live status line: phase, mission time, error norms, link health, on one line of stderr.

On a terminal the line is rewritten in place (carriage return + erase to end of line) at most
``tty_hz`` times per wall second; otherwise (a log file, CI) one full line every
``plain_every_s`` wall seconds, so a captured log stays readable.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TextIO

import numpy as np


@dataclass(frozen=True)
class LinkHealth:
    """One vehicle's link as the status line shows it: name, silence (simulated s), state word."""

    name: str
    silence_s: float
    state: str = "ok"  # "ok", "LOST", "landing", ...


def error_norms(error: Sequence[float]) -> tuple[float, float, float]:
    """(shape, orientation, centroid) norms of q_d - q (SPEC §0 order, angles wrapped):
    |[d1, d2, beta]| (m and rad mixed, as the paper's Fig. 4a), |[phi, theta, psi]| rad, |[x, y, z]| m."""
    e = np.asarray(error, dtype=float)
    return (
        math.sqrt(float(e[3] ** 2 + e[4] ** 2 + e[5] ** 2)),
        math.sqrt(float(e[6] ** 2 + e[7] ** 2 + e[8] ** 2)),
        math.sqrt(float(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)),
    )


def format_status(
    stage: str,
    phase: str | None,
    t_s: float | None,
    end_s: float,
    error: Sequence[float] | None,
    links: Sequence[LinkHealth],
    note: str = "",
) -> str:
    """One status line, e.g. ``fly  phase B  t  7.35/20 s  shape 0.012  orient 0.004 rad  centroid
    0.031 m  R1 ok  R2 ok  R3 LOST 1.4 s``."""
    parts = [stage]
    if phase is not None:
        parts.append(f"phase {phase}")
    if t_s is not None:
        parts.append(f"t {t_s:6.2f}/{end_s:g} s")
    if error is not None:
        s, o, c = error_norms(error)
        parts.append(f"shape {s:.3f}  orient {o:.3f} rad  centroid {c:.3f} m")
    for h in links:
        if h.state == "ok":
            parts.append(f"{h.name} ok")
        else:
            silence = f" {h.silence_s:.1f} s" if math.isfinite(h.silence_s) else ""
            parts.append(f"{h.name} {h.state}{silence}")
    if note:
        parts.append(note)
    return "  ".join(parts)


class StatusLine:
    """Writes status lines to ``stream`` (stderr by default), in place on a terminal."""

    def __init__(
        self,
        stream: TextIO | None = None,
        *,
        tty: bool | None = None,
        tty_hz: float = 10.0,
        plain_every_s: float = 1.0,
        clock=time.monotonic,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.min_interval_s = 1.0 / tty_hz if self.tty else plain_every_s
        self._clock = clock
        self._last = -math.inf
        self._open = False  # a line is on screen without its newline (tty)
        self.lines_written = 0

    def due(self) -> bool:
        """True when a call to ``show`` would write (lets the caller skip formatting)."""
        return self._clock() - self._last >= self.min_interval_s

    def show(self, line: str, *, force: bool = False) -> None:
        """Show ``line`` if the interval has passed (or ``force``)."""
        now = self._clock()
        if not force and now - self._last < self.min_interval_s:
            return
        self._last = now
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
            self._open = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
        self.lines_written += 1

    def message(self, text: str) -> None:
        """A permanent line (an event: "R2 lost", "landing"), kept above the live line."""
        self.end()
        self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        """Terminate the in-place line so later output starts on a fresh line."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
