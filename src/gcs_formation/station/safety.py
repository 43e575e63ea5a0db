"""Flight safety rules as pure functions and small state machines: no I/O, no clocks, no asyncio.

The station feeds them numbers (positions in the common world ENU frame, m; silences in
mission/simulated seconds) and acts on what they return:

* ``limit_speed``: the last clamp on what is sent, per vehicle (the controller already scales
  the whole 9-vector to ``max_speed_m_s``; the lead term ``v + lead * a`` can add a little).
* ``geofence_breaches``: any vehicle outside ``max_horizontal_m`` (from the world origin, in
  x-y) or above ``max_altitude_m`` -> the station stops and lands all.
* ``LinkLossPolicy``: a vehicle silent for over ``lost_after_s`` -> the others hold position;
  still silent ``land_after_s`` later -> all land; back within that window -> resume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import ArrayLike, NDArray


def limit_speed(velocities_enu: NDArray[np.float64], max_speed_m_s: float | None) -> bool:
    """Scale each row (one vehicle's velocity, m/s) in place down to at most ``max_speed_m_s``.

    Rows that are not finite become zero (a command that cannot be trusted means "stop").
    Returns True if any row was changed.
    """
    changed = False
    for row in velocities_enu:
        s = math.sqrt(float(row[0]) ** 2 + float(row[1]) ** 2 + float(row[2]) ** 2)
        if not math.isfinite(s):
            row[:] = 0.0
            changed = True
        elif max_speed_m_s is not None and s > max_speed_m_s:
            row *= max_speed_m_s / s
            changed = True
    return changed


@dataclass(frozen=True)
class Breach:
    """One vehicle outside the geofence: ``what`` is "horizontal" or "altitude"; values in m."""

    vehicle: int  # index 0..N-1
    what: str
    value_m: float
    limit_m: float

    def describe(self, name: str) -> str:
        if self.what == "horizontal":
            return f"{name} is {self.value_m:.2f} m from the world origin (geofence {self.limit_m:g} m)"
        return f"{name} is at {self.value_m:.2f} m altitude (geofence ceiling {self.limit_m:g} m)"


def geofence_breaches(
    positions_enu: ArrayLike,
    max_horizontal_m: float | None,
    max_altitude_m: float | None,
    *,
    skip: frozenset[int] | set[int] = frozenset(),
) -> list[Breach]:
    """Every vehicle (row of ``positions_enu``, (N, 3) world ENU m) outside the fence.

    The horizontal limit is the x-y distance from the world origin; the ceiling is z (up).
    Rows in ``skip`` (vehicles whose position is stale) are not judged; a non-finite row is a
    breach (a position that cannot be placed cannot be shown to be inside).
    """
    if isinstance(positions_enu, list) and all(type(r) is tuple and len(r) == 3 for r in positions_enu):
        rows = positions_enu  # rows of floats already (the lean tick's): no round trip through numpy
    else:
        rows = np.asarray(positions_enu, dtype=float).reshape(-1, 3).tolist()
    out: list[Breach] = []
    for i, (x, y, z) in enumerate(rows):
        if i in skip:
            continue
        h = math.hypot(x, y)
        if max_horizontal_m is not None and not h <= max_horizontal_m:
            out.append(Breach(i, "horizontal", h, max_horizontal_m))
        if max_altitude_m is not None and not z <= max_altitude_m:
            out.append(Breach(i, "altitude", z, max_altitude_m))
    return out


def too_close(positions_enu: ArrayLike, min_separation_m: float) -> tuple[int, int, float] | None:
    """The first pair (i, j, distance m) of vehicles closer than ``min_separation_m``, else None.

    Preflight: two connection strings that reach the same vehicle show up as two vehicles at
    one place, and a formation cannot start from coincident robots.
    """
    p = np.asarray(positions_enu, dtype=float).reshape(-1, 3)
    for i in range(len(p)):
        for j in range(i + 1, len(p)):
            d = float(np.linalg.norm(p[i] - p[j]))
            if not d >= min_separation_m:
                return i, j, d
    return None


class LinkAction(Enum):
    """What the station does this tick because of the links."""

    FLY = "fly"  # every vehicle heard from recently: fly the formation
    HOLD = "hold"  # someone is lost: the others hold position, mission time stops
    LAND = "land"  # someone stayed lost: land all, abort


@dataclass(frozen=True)
class LinkDecision:
    action: LinkAction
    lost: tuple[int, ...]  # vehicle indices silent for over lost_after_s
    held_s: float  # how long the current hold has lasted (mission/simulated s), 0 when flying
    resumed: bool = False  # this decision ends a hold (every lost vehicle came back)


class LinkLossPolicy:
    """Link-loss state machine on simulated time (s).

    ``update(now_s, silences_s)`` with ``now_s`` a monotonic simulated clock (it keeps running
    while the mission clock is paused) and each vehicle's silence (simulated s since its last
    position). A vehicle is lost once silent for more than ``lost_after_s``; while any is lost
    the action is HOLD; once a hold has lasted ``land_after_s`` the action is LAND, and stays
    LAND. When every lost vehicle is heard again within the window, the action is FLY again
    (``resumed`` True once).
    """

    def __init__(self, lost_after_s: float = 1.0, land_after_s: float = 3.0) -> None:
        if not (lost_after_s > 0 and land_after_s > 0):
            raise ValueError("lost_after_s and land_after_s must be positive seconds")
        self.lost_after_s = lost_after_s
        self.land_after_s = land_after_s
        self._hold_since: float | None = None
        self._landing = False

    @property
    def holding(self) -> bool:
        return self._hold_since is not None and not self._landing

    def update(self, now_s: float, silences_s: ArrayLike) -> LinkDecision:
        lost = tuple(
            i
            for i, s in enumerate(np.asarray(silences_s, dtype=float).tolist())
            if not s <= self.lost_after_s
        )
        if self._landing:
            return LinkDecision(LinkAction.LAND, lost, now_s - (self._hold_since or now_s))
        if not lost:
            resumed = self._hold_since is not None
            self._hold_since = None
            return LinkDecision(LinkAction.FLY, lost, 0.0, resumed)
        if self._hold_since is None:
            self._hold_since = now_s
        held = now_s - self._hold_since
        if held >= self.land_after_s:
            self._landing = True
            return LinkDecision(LinkAction.LAND, lost, held)
        return LinkDecision(LinkAction.HOLD, lost, held)
