"""Is the formation settled on its final reference? Asked before LAND goes out.

ArduCopter's LAND (and the emulator's) brakes from the velocity a vehicle has when LAND starts
and descends at that stopping point, so a formation still moving at ``end_s`` lands out of shape
(0.46 m off, measured on ArduCopter SITL); and it does not stop a slow drift either, it carries
it down (a formation drifting at 3-4 cm/s when LAND went out landed 7-10 cm off, measured). The
station therefore keeps the formation under control past ``end_s``, on the final reference,
until for ``hold_s`` (mission seconds) without a break every vehicle is within ``position_m`` of
its final position and slower than ``speed_m_s``, and its drift over that window (the change of
its position, divided by the window) is under ``drift_m_s``; or until ``timeout_s`` has passed.
Then LAND. The drift is taken from positions, not from the reported velocities: ArduCopter
SITL's GLOBAL_POSITION_INT velocities in a steady hover carry offsets of 3-4 cm/s (1 cm/s steps)
while its position stays within 1 cm.

Pure: positions and velocities in, a decision out (world ENU, m, m/s, mission s).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class SettleTolerance:
    """When the formation counts as settled before LAND (world ENU, m, m/s, mission s)."""

    position_m: float = 0.02  # each vehicle's 3D distance from its final reference position
    speed_m_s: float = 0.1  # each vehicle's reported speed, every sample (a gross check)
    drift_m_s: float = 0.01  # each vehicle's position change over the hold window / hold_s
    hold_s: float = 1.0  # all of it, without a break, for this long
    timeout_s: float = 10.0  # after end_s: land anyway (said in the summary)


@dataclass(frozen=True)
class SettleStatus:
    settled: bool  # held for hold_s: land now
    timed_out: bool  # timeout_s passed without settling: land anyway
    worst_position_m: float
    worst_speed_m_s: float
    worst_drift_m_s: float  # the largest position change / time over the window (inf: no window yet)


class SettleWatch:
    """Feed ``update`` each tick after ``end_s``; it says when to land."""

    def __init__(self, tolerance: SettleTolerance, start_s: float) -> None:
        self.tol = tolerance
        self.start_s = start_s
        self._window: deque[tuple[float, np.ndarray]] = deque()  # (t, x (3, 3)) since inside

    def update(self, t_s: float, x_enu: ArrayLike, x_ref_enu: ArrayLike, v_enu: ArrayLike) -> SettleStatus:
        """``x_enu``, ``x_ref_enu``, ``v_enu``: (N, 3), a row per vehicle (m, m, m/s) at mission
        time ``t_s``."""
        x = np.asarray(x_enu, float).reshape(-1, 3)
        v = np.asarray(v_enu, float).reshape(-1, 3)
        pos = float(np.linalg.norm(x - np.asarray(x_ref_enu, float).reshape(-1, 3), axis=1).max())
        spd = float(np.linalg.norm(v, axis=1).max())
        tol, w = self.tol, self._window
        if pos <= tol.position_m and spd <= tol.speed_m_s and math.isfinite(pos + spd):
            w.append((t_s, x))
        else:
            w.clear()
        drift = math.inf
        held = bool(w) and t_s - w[0][0] >= tol.hold_s - 1e-9
        if held:
            t0, x0 = w[0]
            drift = float(np.linalg.norm(x - x0, axis=1).max()) / max(t_s - t0, 1e-9)
        settled = held and drift <= tol.drift_m_s
        # Keep the window hold_s long: an old sample of a drift that has stopped must not count.
        while w and t_s - w[0][0] > tol.hold_s + 1e-9:
            w.popleft()
        timed_out = not settled and t_s - self.start_s >= tol.timeout_s
        return SettleStatus(settled, timed_out, pos, spd, drift)
