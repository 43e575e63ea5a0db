"""After a link loss: back to the formation that was held before mission time runs again.

While a vehicle is lost the others hold and mission time stops (station/safety.py). The lost
one may have flown on meanwhile: its autopilot keeps the last velocity target until its setpoint
timeout (ArduCopter GUID_TIMEOUT, 3 s by default; the station sets 0.5 s for the flight), and in
issue 9 the triangle came back mirrored, which phase C did not undo. So when every link is back
the station first brings each vehicle to its place in the formation held at that mission time
(``Station._regroup_tick``), and only when all are within ``tolerance_m`` of their places for
``hold_s`` does mission time run on; after ``timeout_s`` without that, all land (exit 3).
All times are vehicle (simulated) seconds.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RegroupRule:
    """Back in formation: every vehicle within ``tolerance_m`` (m) of its place for ``hold_s``
    (s); give up after ``timeout_s`` (s)."""

    tolerance_m: float = 0.15
    hold_s: float = 0.5
    timeout_s: float = 20.0

    def __post_init__(self) -> None:
        for name in ("tolerance_m", "hold_s", "timeout_s"):
            x = getattr(self, name)
            if not x > 0:
                raise ValueError(f"RegroupRule.{name} must be > 0, got {x!r}")


class Regroup:
    """One regroup, from elapsed time ``started_s`` (s), to the formation of mission time
    ``t_held_s`` (s). Feed it ``update`` each tick."""

    def __init__(self, t_held_s: float, started_s: float, rule: RegroupRule) -> None:
        self.t_held_s = t_held_s
        self.started_s = started_s
        self.rule = rule
        self.worst_m = float("inf")
        self._within_since: float | None = None

    def update(self, elapsed_s: float, worst_m: float) -> bool | None:
        """``worst_m``: the worst vehicle's distance to its place (m) at elapsed time ``elapsed_s``.
        True: back (mission time may run); False: not yet; None: timed out."""
        self.worst_m = worst_m
        if worst_m <= self.rule.tolerance_m:
            if self._within_since is None:
                self._within_since = elapsed_s
            if elapsed_s - self._within_since >= self.rule.hold_s:
                return True
        else:
            self._within_since = None
        if elapsed_s - self.started_s >= self.rule.timeout_s:
            return None
        return False
