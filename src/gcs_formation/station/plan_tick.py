"""One control tick of a plan (k formations) as data: positions + mission time -> 3k setpoints.

    x (3k, 3) world ENU m, t (s)  ->  each formation's q_d(t), q̇_d(t), q̈_d(t) (its FormationTick:
    floor, controlled descent)  ->  formation.avoidance.AvoidanceController (the separation task
    above every formation's shape + orientation, above its centroid; eq. 21 per formation, bit for
    bit, while no distance task is engaged)  ->  per formation + lead · a_c  ->  speed clamp

One formation and no obstacle: exactly `FormationTick.command` (today's flights, braking curve
included). Otherwise there is no braking curve: the avoidance solver's own saturation, one factor
per group of formations that are near each other, is what keeps every distance inequality when
the command is scaled down (formation/avoidance.py). A formation with an active distance row gets
no acceleration feed-forward: the reference's acceleration is that of the path it is not on.

No I/O, no clock: the station calls ``command`` and sends the result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs_formation.formation.avoidance import (
    AvoidanceController,
    AvoidanceOutput,
    AvoidanceParams,
    SeparationStatus,
)
from gcs_formation.mission import MissionPlan, Reference
from gcs_formation.simulate_plan import avoidance_obstacles
from gcs_formation.station.safety import limit_speed
from gcs_formation.station.tick import (
    Command,
    FloatCommand,
    FormationTick,
    ReferenceFloats,
    TickOutput,
    make_reference,
)

SEPARATION_BUFFER_M = 0.25
"""m added to the plan's minimum separation (and to each obstacle margin) for the avoidance task
in flight: vehicles trail their setpoints (~0.1 s) and brake at a few m/s^2, so a task that aimed
at the minimum itself would let them dip below it (0.07 m below the buffered distance at 10x with
a third of the ticks late, measured on the emulator); the hold-and-land rule judges the minimum
itself. More costs detours: with 0.5 m, "south" of configs/showcase.toml strays 10.7 m from its
reference while it passes "west" (0.25 m: 6.3 m; the kinematic simulation, /tmp/pt4.py)."""
ACTIVATION_SPAN_M = 1.5
"""m: in flight a distance task is a candidate within this of its (buffered) safe distance (the
kinematic simulation's span; 2.0 left "south" of configs/showcase.toml 0.8 m short of its end)."""


@dataclass(frozen=True, slots=True, eq=False)
class PlanCommand:
    """What goes on the wire, world ENU: ``velocity_enu`` (3k, 3) m/s, vehicle v = 3 f + r in row
    v, and ``accel_enu`` (3k, 3) m/s² (None without feed-forward). ``formations`` holds each
    formation's own `Command` (its reference and eq. 21 output) for the log; ``avoidance`` the
    solver's output (None for one formation without obstacles)."""

    velocity_enu: NDArray[np.float64]
    accel_enu: NDArray[np.float64] | None
    formations: tuple[Command, ...]
    avoidance: AvoidanceOutput | None
    clamped: bool

    @property
    def saturated(self) -> bool:
        return any(c.control.saturated for c in self.formations)


@dataclass(frozen=True, slots=True, eq=False)
class PlanParts:
    """`PlanCommand`'s numbers before its per-formation `Command`s (``PlanTick.command_parts``):
    ``velocity_enu`` (3k, 3) m/s, ``accel_enu`` (3k, 3) m/s² or None, ``references`` each
    formation's (t, phase index, q_d, qdot_d, qddot_d) floats, ``avoidance`` the solver's output."""

    velocity_enu: NDArray[np.float64]
    accel_enu: NDArray[np.float64] | None
    references: list[ReferenceFloats]
    avoidance: AvoidanceOutput
    clamped: bool


class PlanTick:
    """The pure part of a tick for ``plan``; ``ticks[f]`` is formation f's `FormationTick` (its
    references, descent, hold and log view)."""

    def __init__(
        self,
        plan: MissionPlan,
        *,
        lead_s: float = 0.0,
        accel_feedforward: bool = True,
        max_speed_m_s: float | None = None,
        braking_accel_m_s2: float | None = None,
        separation_buffer_m: float = SEPARATION_BUFFER_M,
    ) -> None:
        self.plan = plan
        self.ticks = [
            FormationTick(
                m,
                lead_s=lead_s,
                accel_feedforward=accel_feedforward,
                max_speed_m_s=max_speed_m_s,
                braking_accel_m_s2=braking_accel_m_s2,
            )
            for m in plan.formations
        ]
        first = self.ticks[0]
        self.k = len(self.ticks)
        self.n_vehicles = 3 * self.k
        self.max_speed_m_s = first.max_speed_m_s
        self.lead_s = first.lead_s
        self.accel_feedforward = accel_feedforward
        self.avoiding = self.k > 1 or bool(plan.obstacles)
        # The minimum itself, for the log and the hold-and-land rule.
        self.obstacles = avoidance_obstacles(plan)
        self._pairs = np.triu_indices(self.n_vehicles, 1)
        self.avoidance: AvoidanceController | None = None
        if self.avoiding:
            m = plan.formations[0]
            buffered = [_with_margin(o, o.margin_m + separation_buffer_m) for o in self.obstacles]
            safe = plan.min_separation_m + separation_buffer_m
            params = AvoidanceParams(safe_distance_m=safe, activation_distance_m=safe + ACTIVATION_SPAN_M)
            self.avoidance = AvoidanceController(
                m.lambda1, m.lambda2, self.k, buffered, params, self.max_speed_m_s,
                orientation_error=m.orientation_error,
            )  # fmt: skip

    @property
    def names(self) -> tuple[str, ...]:
        """Vehicle v's name (`MissionPlan.vehicle_names`)."""
        return self.plan.vehicle_names

    @property
    def gain_1_s(self) -> float:
        return self.ticks[0].gain_1_s

    def references(self, t_s: float) -> list[Reference]:
        """Every formation's flight reference at mission time ``t_s``."""
        return [tk.reference(t_s) for tk in self.ticks]

    def reference_positions(self, t_s: float) -> NDArray[np.float64]:
        """(3k, 3) world ENU m: where each vehicle's reference puts it at ``t_s``."""
        from gcs_formation.formation import inverse

        return np.concatenate([inverse(r.q_d).reshape(3, 3) for r in self.references(t_s)])

    def command(self, t_s: float, x_enu: NDArray[np.float64], lookahead_s: float = 0.0) -> PlanCommand:
        """Setpoints for the instant ``t_s + lookahead_s`` (mission s) from the positions ``x_enu``
        (3k, 3) world ENU m predicted to that instant."""
        x = np.asarray(x_enu, dtype=float).reshape(self.n_vehicles, 3)
        if self.avoidance is None:
            return self.make_command(self.command_floats(t_s, x.reshape(9).tolist(), lookahead_s))
        return self.make_plan_command(self.command_parts(t_s, x, lookahead_s))

    def command_parts(self, t_s: float, x_enu: NDArray[np.float64], lookahead_s: float = 0.0) -> PlanParts:
        """With avoidance (``avoidance`` not None): ``command``'s velocities, accelerations and the
        solver's output, without each formation's `Command` and `Reference` arrays (the tick sends
        first; ``make_plan_command`` makes the `PlanCommand` of it, the same numbers)."""
        x = np.asarray(x_enu, dtype=float).reshape(self.n_vehicles, 3)
        refs = [tk._reference_floats(t_s + lookahead_s) for tk in self.ticks]  # (t, i, q_d, qdot_d, qddot_d)
        out = self.avoidance.step(x, np.array([r[2] for r in refs]), np.array([r[3] for r in refs]))
        v = out.xdot_d.reshape(self.n_vehicles, 3).copy()
        acc = np.zeros((self.n_vehicles, 3)) if self.accel_feedforward else None
        deflected = {vh // 3 for row in out.active for vh in row.vehicles}
        scales = out.speed_scale.tolist()
        lead = self.lead_s
        for f, (tk, (_, _, _, _, qddot)) in enumerate(zip(self.ticks, refs, strict=True)):
            if acc is None or f in deflected:
                continue
            s = scales[f]
            ax, ay, az = qddot[0] * s, qddot[1] * s, qddot[2] * s
            norm = math.sqrt(ax * ax + ay * ay + az * az)
            if norm > tk.max_accel_m_s2:
                c = tk.max_accel_m_s2 / norm
                ax, ay, az = ax * c, ay * c, az * c
            acc[3 * f : 3 * f + 3] = (ax, ay, az)
            if lead:
                v[3 * f : 3 * f + 3] += (lead * ax, lead * ay, lead * az)
        clamped = limit_speed(v, self.max_speed_m_s)
        return PlanParts(v, acc, refs, out, clamped)

    def make_plan_command(self, p: PlanParts) -> PlanCommand:
        """The `PlanCommand` of ``command_parts``'s result: each formation's `Command`."""
        v, acc, clamped = p.velocity_enu, p.accel_enu, p.clamped
        formations = tuple(
            Command(
                make_reference(tk.mission, ref),
                ctl,
                v[3 * f : 3 * f + 3],
                None if acc is None else acc[3 * f],
                clamped,
            )
            for f, (tk, ref, ctl) in enumerate(
                zip(self.ticks, p.references, p.avoidance.formations, strict=True)
            )
        )
        return PlanCommand(v, acc, formations, p.avoidance, clamped)

    def command_floats(self, t_s: float, x: list[float], lookahead_s: float = 0.0) -> FloatCommand:
        """One formation without obstacles (``avoidance`` None): ``command`` on plain floats, x the
        9 floats of the predicted positions (`FormationTick.command_floats`); ``make_command``
        makes the `PlanCommand` of it."""
        return self.ticks[0].command_floats(t_s, x, lookahead_s)

    def make_command(self, c: FloatCommand) -> PlanCommand:
        """The `PlanCommand` of ``command_floats``'s result (one formation, no obstacles)."""
        cmd = self.ticks[0].make_command(c)
        a = cmd.accel_enu
        acc = None if a is None else np.array((a, a, a))  # every vehicle's, (3, 3)
        return PlanCommand(cmd.velocity_enu, acc, (cmd,), None, cmd.clamped)

    def observe(self, t_s: float, x_enu: NDArray[np.float64], command: PlanCommand) -> list[TickOutput]:
        """Each formation at mission time ``t_s`` with positions ``x_enu`` (3k, 3), for the log."""
        x = np.asarray(x_enu, dtype=float).reshape(self.k, 9)
        return [
            tk.observe(t_s, x[f], c)
            for f, (tk, c) in enumerate(zip(self.ticks, command.formations, strict=True))
        ]

    def separation(self, x_enu: NDArray[np.float64]) -> SeparationStatus:
        """The closest pair and obstacle at positions ``x_enu`` (3k, 3) world ENU m, ``breached``
        against the plan's own minimum and margins (not the buffered ones); no rates are judged
        (``satisfied`` True). Distances only: no candidate rows are built."""
        x = np.asarray(x_enu, dtype=float).reshape(self.n_vehicles, 3)
        iu, ju = self._pairs
        d = x[ju] - x[iu]
        du = np.sqrt((d * d).sum(axis=1))
        m = int(np.argmin(du))
        sep, pair = float(du[m]), (int(iu[m]), int(ju[m]))
        breached = sep < self.plan.min_separation_m
        clr, closest = math.inf, None
        for k, obs in enumerate(self.obstacles):
            c, _ = obs.clearance(x)
            v = int(np.argmin(c))
            if c[v] < clr:
                clr, closest = float(c[v]), (v, k)
            breached |= bool(c[v] < obs.margin_m)
        return SeparationStatus(sep, pair, clr, closest, breached, math.inf, True)

    def hold(self) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Zero velocity (and zero acceleration) for every vehicle, (3k, 3)."""
        z = np.zeros((self.n_vehicles, 3))
        return z, (z.copy() if self.accel_feedforward else None)


def _with_margin(obstacle, margin_m: float):
    """The avoidance obstacle with its clearance raised to ``margin_m`` (activation kept above)."""
    from dataclasses import replace

    return replace(
        obstacle, margin_m=margin_m, activation_m=max(obstacle.activation_m, margin_m + ACTIVATION_SPAN_M)
    )
