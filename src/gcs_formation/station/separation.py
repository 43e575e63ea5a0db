"""The separation rule of a plan with the avoidance task: the closest approach so far
(report.separation) and when the flight must hold all and land (exit 3).

``SeparationRule(context)``: ``check(t, sep, cmd)`` each tick (raises ``Abort``), ``describe(sep)``
for a message, ``closest`` and ``now`` for the report and the status line.
"""

from __future__ import annotations

import math

from gcs_formation.formation.avoidance import SeparationStatus
from gcs_formation.station.context import Abort, FlightContext
from gcs_formation.station.plan_tick import PlanCommand, PlanParts


class SeparationRule:
    """A pair closer than the mission's minimum or a vehicle inside an obstacle's margin, now, or
    a command that has not met the avoidance level (conflicting pairs, saturation) for
    ``separation_grace_s`` mission seconds: ``Abort``."""

    def __init__(self, context: FlightContext) -> None:
        self._ctx = context
        self._obstacle_names = context.plan.obstacle_names  # `MissionPlan.obstacle_names`, once
        self.closest: dict | None = None  # the closest approach so far (report.separation)
        self.now: SeparationStatus | None = None  # the latest tick's closest pair and obstacle
        self._unsatisfied_since: float | None = None  # mission s: the avoidance level not met since
        # Steps whose active set stopped at the solver's bound (`AvoidanceController.max_solves`):
        # a safe command (the avoidance level met), the formations' own tasks short of their
        # optimum for that tick. Counted for the report: many mean a crowded or degenerate plan.
        self.steps_cut = 0

    def check(self, t: float, sep: SeparationStatus, cmd: PlanCommand | PlanParts | None) -> None:
        """The closest approach so far, then the hold-and-land rule (``cmd`` None: distances only;
        of ``cmd`` only its ``avoidance``, the solver's output, is read)."""
        plan, names = self._ctx.plan, self._ctx.names
        self.now = sep
        c = self.closest
        if c is None:
            c = self.closest = {
                "min_separation_m": math.inf, "pair": None, "t_s": None,
                "required_m": plan.min_separation_m, "min_clearance_m": math.inf, "obstacle": None,
            }  # fmt: skip
        if sep.closest_pair is not None and sep.min_separation_m < c["min_separation_m"]:
            i, j = sep.closest_pair
            c |= {"min_separation_m": sep.min_separation_m, "pair": [names[i], names[j]], "t_s": t}
        if sep.closest_obstacle is not None and sep.min_clearance_m < c["min_clearance_m"]:
            c |= {
                "min_clearance_m": sep.min_clearance_m,
                "obstacle": self.obstacle_name(sep.closest_obstacle[1]),
            }
        if sep.breached:
            raise Abort(f"separation lost at t = {t:.2f} s: {self.describe(sep)}")
        if cmd is None or cmd.avoidance is None:
            return
        if not cmd.avoidance.complete:
            self.steps_cut += 1
        if cmd.avoidance.status.satisfied:
            self._unsatisfied_since = None
            return
        if self._unsatisfied_since is None:
            self._unsatisfied_since = t
        if t - self._unsatisfied_since >= self._ctx.config.separation_grace_s:
            st = cmd.avoidance.status
            raise Abort(
                f"the avoidance task cannot keep the separation (conflicting pairs or the speed limit) "
                f"since t = {self._unsatisfied_since:.2f} s: distances close {-st.worst_margin_m_s:.2f} m/s "
                f"faster than it allows; closest {st.min_separation_m:.2f} m"
            )

    def obstacle_name(self, index: int) -> str:
        return self._obstacle_names[index]

    def describe(self, sep: SeparationStatus) -> str:
        """One line: which pair or obstacle is too close, against the mission's limits."""
        plan, who = self._ctx.plan, self._ctx.who
        parts = []
        if sep.closest_pair is not None and sep.min_separation_m < plan.min_separation_m:
            i, j = sep.closest_pair
            parts.append(
                f"{who(i)} and {who(j)} are {sep.min_separation_m:.2f} m apart "
                f"(the mission's min_separation_m is {plan.min_separation_m:g} m)"
            )
        if sep.closest_obstacle is not None:
            v, k = sep.closest_obstacle
            margin = plan.obstacles[k].margin_m
            if sep.min_clearance_m < margin:
                parts.append(
                    f"{who(v)} is {sep.min_clearance_m:.2f} m from "
                    f"{self.obstacle_name(k)}'s surface (margin {margin:g} m)"
                )
        return "; ".join(parts) or "separation breached"

    def summary(self) -> dict | None:
        """The closest approach, rounded for summary.json (None: never checked)."""
        c = self.closest
        if c is None:
            return None
        c = {**c, "avoidance_steps_cut": self.steps_cut}
        return {k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v) for k, v in c.items()}
