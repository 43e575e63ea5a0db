"""Is the formation settled on its final reference? Asked before LAND goes out.

ArduCopter's LAND (and the emulator's) brakes from the velocity a vehicle has when LAND starts
and descends at that stopping point, so a formation still moving at ``end_s`` lands out of shape
(0.46 m off, measured on ArduCopter SITL). The station therefore keeps the formation under
control past ``end_s``, on the final reference, until every vehicle is within
``position_m`` of its final position and slower than ``speed_m_s``, continuously for
``hold_s`` (mission seconds), or ``timeout_s`` has passed; then LAND.

Pure: positions and velocities in, a decision out (world ENU, m, m/s, mission s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class SettleTolerance:
    """When the formation counts as settled before LAND (world ENU, m, m/s, mission s)."""

    position_m: float = 0.02  # each vehicle's 3D distance from its final reference position
    speed_m_s: float = 0.05  # each vehicle's measured speed
    hold_s: float = 0.5  # both, without a break, for this long
    timeout_s: float = 10.0  # after end_s: land anyway (said in the summary)


@dataclass(frozen=True)
class SettleStatus:
    settled: bool  # held for hold_s: land now
    timed_out: bool  # timeout_s passed without settling: land anyway
    worst_position_m: float
    worst_speed_m_s: float


class SettleWatch:
    """Feed ``update`` each tick after ``end_s``; it says when to land."""

    def __init__(self, tolerance: SettleTolerance, start_s: float) -> None:
        self.tol = tolerance
        self.start_s = start_s
        self._inside_since: float | None = None

    def update(self, t_s: float, x_enu: ArrayLike, x_ref_enu: ArrayLike, v_enu: ArrayLike) -> SettleStatus:
        """``x_enu``, ``x_ref_enu``, ``v_enu``: (3, 3) rows R1..R3 (m, m, m/s) at mission time ``t_s``."""
        d = np.linalg.norm(
            np.asarray(x_enu, float).reshape(3, 3) - np.asarray(x_ref_enu, float).reshape(3, 3), axis=1
        )
        s = np.linalg.norm(np.asarray(v_enu, float).reshape(3, 3), axis=1)
        pos, spd = float(d.max()), float(s.max())
        tol = self.tol
        inside = pos <= tol.position_m and spd <= tol.speed_m_s and math.isfinite(pos + spd)
        if not inside:
            self._inside_since = None
        elif self._inside_since is None:
            self._inside_since = t_s
        settled = self._inside_since is not None and t_s - self._inside_since >= tol.hold_s - 1e-9
        timed_out = not settled and t_s - self.start_s >= tol.timeout_s
        return SettleStatus(settled, timed_out, pos, spd)
