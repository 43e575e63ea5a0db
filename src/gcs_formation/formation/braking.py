"""Error corrections a vehicle can brake from: the square-root curve (flight only, not eq. 21's law).

Eq. 21 asks each vehicle for a correction velocity lambda * D, with D the distance still to go;
as D shrinks the command decelerates at lambda * v, which at lambda = 2.5 1/s and 3 m/s is
7.5 m/s^2, three times what an autopilot's position controller allows (ArduCopter
WPNAV_ACCEL 2.5 m/s^2). The vehicle falls behind its command and overshoots: at gain 2.5 the
paper mission's phase-A shape error overshoots through zero to 0.6 (docs/notes-transients.md).

The square-root curve (ArduPilot's own ``sqrt_controller``, AC_PosControl) keeps the gain near
the reference and caps the approach speed where braking at ``accel`` could not stop in time:

    s(D) = lambda D                                   for D <= accel / lambda^2
    s(D) = sqrt(2 accel (D - accel / (2 lambda^2)))   beyond (continuous, same slope at the join)

so the commanded deceleration never exceeds ``accel``. One factor for all vehicles, the most
constrained one's, multiplies every error term, so the tasks' priority and direction are kept:
``xdot = ff + k * correction``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def sqrt_curve(distance_m: float, gain_1_s: float, accel_m_s2: float) -> float:
    """Approach speed, m/s, for ``distance_m`` to go: linear with slope ``gain_1_s`` (1/s) near
    zero, braking at ``accel_m_s2`` beyond ``accel / gain^2`` (ArduPilot sqrt_controller)."""
    d = abs(distance_m)
    linear_m = accel_m_s2 / (gain_1_s * gain_1_s)
    if d <= linear_m:
        return gain_1_s * d
    return math.sqrt(2.0 * accel_m_s2 * (d - 0.5 * linear_m))


def braking_scale(correction_m_s: ArrayLike, gain_1_s: float, accel_m_s2: float) -> float:
    """Factor in (0, 1] for the correction velocities ``correction_m_s`` (n, 3), m/s, that eq. 21
    asks with gain ``gain_1_s`` (each vehicle's distance to go is |c_i| / gain): the smallest
    s(D_i) / (gain D_i) over the vehicles, so that none is asked to approach faster than it
    can brake at ``accel_m_s2``. 1.0 near the reference (D <= accel / gain^2)."""
    if not (gain_1_s > 0 and accel_m_s2 > 0):
        raise ValueError(f"gain ({gain_1_s!r} 1/s) and accel ({accel_m_s2!r} m/s^2) must be > 0")
    c = np.asarray(correction_m_s, dtype=float).reshape(-1, 3)
    fastest = float(np.sqrt((c * c).sum(axis=1)).max()) if len(c) else 0.0
    if not math.isfinite(fastest) or fastest == 0.0:
        return 1.0
    d = fastest / gain_1_s
    return min(1.0, sqrt_curve(d, gain_1_s, accel_m_s2) / fastest)
