"""Mission time from the vehicles' own clocks, so a sped-up simulator flies the mission at its speed.

Every timed telemetry message carries the vehicle's ``time_boot_ms`` (simulated time when a
SITL runs sped up). For each vehicle this module fits its clock against this process's
``time.monotonic()``:

* **speed-up** ``b_i`` (simulated s per wall s): least squares over coarse samples, one every
  ``window_wall_s / 20`` of wall time, over the last ``window_wall_s``;
* **current time**: the sample that arrived with the least delay wins. A delayed datagram
  makes its sample look *older*, never newer, so the estimate is the highest line
  ``s_k + (b_i - leak) (now - m_k)`` over the samples seen; the small ``leak`` (a fraction of
  ``b_i``) lets fresh samples take over again when the slope is slightly off.

``MissionClock`` anchors every vehicle's estimate at the mission start and reads the median
over vehicles of the elapsed simulated time (a silent or rebooted vehicle cannot move it), never
going backwards. It can be paused (the station freezes the reference while it holds for a lost
link) and resumed. All methods take the wall time ``mono_s`` as an argument: pure, testable.
"""

from __future__ import annotations

import math
import statistics
from collections import deque


class VehicleClock:
    """One vehicle's simulated clock (s) as a function of this process's monotonic time (s)."""

    def __init__(
        self, *, window_wall_s: float = 5.0, min_span_wall_s: float = 0.5, leak: float = 0.002
    ) -> None:
        self.window_wall_s = window_wall_s
        self.min_span_wall_s = min_span_wall_s
        self.leak = leak
        self._coarse: deque[tuple[float, float]] = deque()
        self._coarse_every = window_wall_s / 20.0
        self.speedup: float | None = None
        self._best: tuple[float, float] | None = None  # (mono, sim) of the least-delayed sample
        self.last_sim_s: float | None = None
        self.last_mono_s: float | None = None
        self.samples = 0
        self.resets = 0

    def observe(self, sim_s: float, mono_s: float) -> None:
        """One telemetry timestamp ``sim_s`` (vehicle clock, s) received at ``mono_s`` (wall, s)."""
        if self.last_sim_s is not None and sim_s < self.last_sim_s - 1.0:
            self._reset()  # the vehicle rebooted (its clock went back): start over
        self.samples += 1
        self.last_sim_s, self.last_mono_s = sim_s, mono_s
        c = self._coarse
        if not c or mono_s - c[-1][0] >= self._coarse_every:
            c.append((mono_s, sim_s))
            while len(c) > 3 and mono_s - c[0][0] > self.window_wall_s:
                c.popleft()
            self._fit()
        if self._best is None or self.speedup is None:
            self._best = (mono_s, sim_s)
            return
        m0, s0 = self._best
        if sim_s >= s0 + self._slope() * (mono_s - m0):
            self._best = (mono_s, sim_s)

    def _reset(self) -> None:
        self._coarse.clear()
        self._best = None
        self.speedup = None
        self.resets += 1

    def _fit(self) -> None:
        c = self._coarse
        if len(c) < 3 or c[-1][0] - c[0][0] < self.min_span_wall_s:
            return
        n = len(c)
        mm = sum(m for m, _ in c) / n
        ms = sum(s for _, s in c) / n
        sxx = sum((m - mm) ** 2 for m, _ in c)
        sxy = sum((m - mm) * (s - ms) for m, s in c)
        if sxx > 0:
            b = sxy / sxx
            if b > 0 and math.isfinite(b):
                self.speedup = b

    def _slope(self) -> float:
        b = self.speedup or 0.0
        return b * (1.0 - self.leak)

    def now(self, mono_s: float) -> float | None:
        """Estimated vehicle clock at wall time ``mono_s``, s; None before any sample."""
        if self._best is None:
            return None
        m0, s0 = self._best
        return s0 + self._slope() * (mono_s - m0)


class MissionClock:
    """Mission time (simulated s since the start, minus pauses) from N vehicle clocks."""

    def __init__(self, count: int, **vehicle_clock_options: float) -> None:
        self.vehicles = [VehicleClock(**vehicle_clock_options) for _ in range(count)]
        self._anchor: list[float | None] | None = None
        self._start_mono: float | None = None
        self._elapsed = 0.0
        self._paused_at: float | None = None  # elapsed (simulated s) when the pause began
        self._paused_total = 0.0

    def observe(self, i: int, sim_s: float, mono_s: float) -> None:
        """Vehicle ``i`` reported its clock ``sim_s`` (s), received at wall time ``mono_s``."""
        vc = self.vehicles[i]
        resets = vc.resets
        vc.observe(sim_s, mono_s)
        if vc.resets != resets and self._anchor is not None:
            # Re-anchor a rebooted vehicle so that it reads the mission's elapsed time now.
            self._anchor[i] = sim_s - self._elapsed

    @property
    def speedup(self) -> float | None:
        """Median of the vehicles' measured speed-ups (simulated s per wall s), None before any."""
        bs = [v.speedup for v in self.vehicles if v.speedup is not None]
        return statistics.median(bs) if bs else None

    def wall_s(self, sim_s: float) -> float:
        """Wall seconds that ``sim_s`` simulated seconds take at the measured speed-up (1 before)."""
        return sim_s / (self.speedup or 1.0)

    @property
    def started(self) -> bool:
        return self._anchor is not None

    def start(self, mono_s: float) -> None:
        """Mission time 0 is now (``mono_s``); every vehicle with a clock is anchored here."""
        self._anchor = [v.now(mono_s) for v in self.vehicles]
        self._start_mono = mono_s
        self._elapsed = 0.0
        self._paused_at = None
        self._paused_total = 0.0

    def elapsed(self, mono_s: float) -> float:
        """Simulated seconds since ``start`` (pauses included); non-decreasing."""
        if self._anchor is None:
            raise RuntimeError("MissionClock.elapsed before start")
        vals = []
        for i, v in enumerate(self.vehicles):
            now = v.now(mono_s)
            if now is None:
                continue
            if self._anchor[i] is None:
                # First sample after the start: anchor it at the elapsed time so far.
                self._anchor[i] = now - self._elapsed
            vals.append(now - self._anchor[i])
        # Without any vehicle clock: wall time (the speed-up is unknown as well).
        e = statistics.median(vals) if vals else mono_s - (self._start_mono or mono_s)
        if e > self._elapsed:
            self._elapsed = e
        return self._elapsed

    def mission_time(self, mono_s: float) -> float:
        """Mission time, s: elapsed simulated time without the paused stretches."""
        e = self.elapsed(mono_s)
        if self._paused_at is not None:
            e = self._paused_at
        return e - self._paused_total

    @property
    def paused(self) -> bool:
        return self._paused_at is not None

    def pause(self, mono_s: float) -> None:
        """Freeze mission time (the reference stops) until ``resume``."""
        if self._paused_at is None:
            self._paused_at = self.elapsed(mono_s)

    def resume(self, mono_s: float) -> None:
        """Mission time runs again from where it was frozen."""
        if self._paused_at is not None:
            self._paused_total += self.elapsed(mono_s) - self._paused_at
            self._paused_at = None

    def silence_s(self, i: int, mono_s: float) -> float:
        """Simulated seconds since vehicle ``i``'s last sample arrived (inf before any)."""
        v = self.vehicles[i]
        if v.last_mono_s is None:
            return math.inf
        return (mono_s - v.last_mono_s) * (self.speedup or 1.0)

    def silences_s(self, mono_s: float) -> list[float]:
        """``silence_s`` of every vehicle, the speed-up (a median over the vehicles) taken once."""
        rate = self.speedup or 1.0
        inf = math.inf
        return [inf if v.last_mono_s is None else (mono_s - v.last_mono_s) * rate for v in self.vehicles]
