"""Integral action per vehicle, for autopilots whose velocity loop carries a slowly varying bias.

PX4 (SIH) tracks its *estimated* velocity, and that estimate is 0.2-0.45 m/s off the vehicle's
motion for seconds at a time (docs/notes-px4.md, against SIH's ground truth); the positions the
station flies on then drift against every command, and eq. 21's proportional correction leaves
a steady error of bias / lambda (0.1-0.2 m, a shape error of 0.2 and 0.15 rad measured). An
integral of each vehicle's position error against the reference formation, x_ref = f^-1(q_d),
removes it:

    v_i += I_i,   dI_i/dt = gain * (x_ref_i - x_i)   while |x_ref_i - x_i| <= window_m

and only once every vehicle has been within ``gate_m`` of its reference for ``settle_s`` without
a break: a transient's error is the braking curve's to remove, and integrated it winds up into
an overshoot (the emulator's phase-A orientation error 0.013 -> 0.05 rad when it did). Frozen,
not reset, otherwise (the bias belongs to the vehicle, not to the reference); each I_i clamped
to ``limit_m_s``. With gain lambda^2 / 4 the loop s^2 + lambda s + gain is critically damped.

Pure: arrays in, arrays out; the caller owns the clock (mission s).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


class VehicleIntegral:
    """I (3, 3) m/s rows R1..R3, world ENU, updated with ``update``."""

    def __init__(
        self,
        gain_1_s2: float,
        window_m: float = 0.3,
        limit_m_s: float = 0.5,
        gate_m: float = 0.5,
        settle_s: float = 1.0,
    ) -> None:
        if not (gain_1_s2 > 0 and window_m > 0 and limit_m_s > 0 and gate_m > 0 and settle_s >= 0):
            raise ValueError(
                f"gain {gain_1_s2!r}, window {window_m!r} m, limit {limit_m_s!r} m/s, gate {gate_m!r} m "
                f"must be > 0 (settle {settle_s!r} s >= 0)"
            )
        self.gain = float(gain_1_s2)
        self.gate_m = float(gate_m)
        self.settle_s = float(settle_s)
        self._inside_s = 0.0  # how long every vehicle has been within gate_m
        self.window_m = float(window_m)
        self.limit_m_s = float(limit_m_s)
        self.value = np.zeros((3, 3))

    def update(self, x_enu: ArrayLike, x_ref_enu: ArrayLike, dt_s: float) -> NDArray[np.float64]:
        """Integrate over ``dt_s`` (mission s) the errors x_ref - x ((3, 3) m) of the vehicles within
        the window; returns the (3, 3) m/s to add to their commands."""
        e = np.asarray(x_ref_enu, float).reshape(3, 3) - np.asarray(x_enu, float).reshape(3, 3)
        if not np.all(np.isfinite(e)) or not dt_s > 0:  # dt 0: frozen, the value still applies
            return self.value
        dist = np.linalg.norm(e, axis=1)
        if dist.max() > self.gate_m:
            self._inside_s = 0.0
            return self.value
        self._inside_s += dt_s
        if self._inside_s < self.settle_s:
            return self.value
        near = dist <= self.window_m
        self.value[near] += self.gain * dt_s * e[near]
        norms = np.linalg.norm(self.value, axis=1)
        over = norms > self.limit_m_s
        self.value[over] *= (self.limit_m_s / norms[over])[:, None]
        return self.value
