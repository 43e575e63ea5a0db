"""One control tick as data: measured positions + mission time -> three velocity setpoints.

    x (9,) world ENU m, t (s)  ->  mission q_d(t), q̇_d(t), q̈_d(t)  ->  eq. 21 (NullSpaceController,
    saturated at max_speed_m_s)  ->  per vehicle v_i = ẋ_d,i + lead · a_c  ->  speed clamp

with ``a_c = q̈_d[0:3]``, the mission's analytic centroid acceleration, sent as the
acceleration feed-forward of each vehicle (SET_POSITION_TARGET_LOCAL_NED type_mask 3079).
Why (../shared/MAVLINK.md): autopilots shape a velocity target with a first-order lag
(ArduCopter: WPNAV_ACCEL / PSC_JERK_XY = 0.5 s); an acceleration target equal to the
reference's derivative leaves that shaper nothing to correct, and ``lead`` (0.1 s) makes up
the remaining ~0.1 s the vehicles trail the target. In phases A and B the formation moves
rigidly with the centroid, so a_c is every robot's acceleration; in a positioning phase (and
while the centroid altitude is floored) the mission gives 0.

No I/O, no clock: the station calls ``compute`` and sends the result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs_formation.formation import ControlOutput, NullSpaceController, direct, wrap_angle
from gcs_formation.formation.braking import braking_scale
from gcs_formation.formation.priority import saturate
from gcs_formation.mission import Mission, Reference
from gcs_formation.station.safety import limit_speed


def _ro(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True, eq=False)
class Command:
    """What goes on the wire, world ENU: ``velocity_enu`` (3, 3) m/s rows R1..R3 and ``accel_enu``
    (3,) m/s² (None without feed-forward). ``reference`` and ``control`` are what it was computed
    from (the reference ``lookahead`` ahead, the controller's step on the predicted positions)."""

    reference: Reference
    control: ControlOutput
    velocity_enu: NDArray[np.float64]
    accel_enu: NDArray[np.float64] | None
    clamped: bool  # the per-vehicle speed clamp changed something (after the lead term)
    correction_scale: float = 1.0  # the braking curve's factor on the error terms (1: eq. 21's own)


@dataclass(frozen=True, slots=True, eq=False)
class TickOutput:
    """One tick: the command sent, and the formation *now* for the log (mission time ``t_s``,
    reference at ``t_s``, measured ``q`` and ``error`` = q_d - q with angles wrapped)."""

    t_s: float
    reference: Reference
    q: NDArray[np.float64]
    error: NDArray[np.float64]
    command: Command


class FormationTick:
    """The pure part of a tick for ``mission`` (references floored at its min_altitude_m)."""

    def __init__(
        self,
        mission: Mission,
        *,
        lead_s: float = 0.0,
        accel_feedforward: bool = True,
        max_speed_m_s: float | None = None,
        braking_accel_m_s2: float | None = None,
    ) -> None:
        """``lead_s`` (s): velocity sent as v + lead * a (MAVLINK.md's recipe; 0 when the station
        looks ahead instead). ``max_speed_m_s`` (m/s): the flight's speed limit, default the mission's.
        ``braking_accel_m_s2``: scale the error corrections onto the square-root braking curve
        (formation/braking.py) at this deceleration; None: eq. 21's linear corrections."""
        if not lead_s >= 0.0:
            raise ValueError(f"lead_s must be >= 0 s, got {lead_s!r}")
        if braking_accel_m_s2 is not None and not (
            math.isfinite(braking_accel_m_s2) and braking_accel_m_s2 > 0
        ):
            raise ValueError(f"braking_accel_m_s2 must be > 0 m/s^2 or None, got {braking_accel_m_s2!r}")
        self.braking_accel_m_s2 = braking_accel_m_s2
        self.mission = mission
        self.lead_s = float(lead_s)
        self.accel_feedforward = accel_feedforward
        self.max_speed_m_s = max_speed_m_s if max_speed_m_s is not None else mission.max_speed_m_s
        self.controller = NullSpaceController(
            lambda1=mission.lambda1,
            lambda2=mission.lambda2,
            max_speed_m_s=self.max_speed_m_s,
            orientation_error=mission.orientation_error,
        )
        # The same law without the speed limit: the braking curve scales its corrections first.
        self._free = NullSpaceController(
            lambda1=mission.lambda1, lambda2=mission.lambda2, orientation_error=mission.orientation_error
        )
        self._gain = float(max(mission.lambda1.max(), mission.lambda2.max()))
        self._floor = mission.min_altitude_m
        self._descent: tuple[float, float, float, float] | None = None  # t0, z0, rate, z_end
        self.max_accel_m_s2 = mission.flight_max_accel_m_s2

    @property
    def gain_1_s(self) -> float:
        """The mission's largest task gain, 1/s (the braking curve's slope near the reference)."""
        return self._gain

    def reference(self, t_s: float) -> Reference:
        """The flight's reference at mission time ``t_s``: the mission's, centroid z floored; during
        a controlled descent (``descend``) the centroid altitude ramps down instead."""
        end = self.mission.end_s
        ref = self.mission.reference(min(t_s, end), min_altitude_m=self._floor)
        if t_s > end:  # past the end the formation holds where the mission ended, not its last path
            z = np.zeros(9)
            ref = Reference(ref.t_s, ref.phase_index, ref.phase_name, ref.q_d, _ro(z), _ro(z.copy()))
        if self._descent is None:
            return ref
        t0, z0, rate, z_end = self._descent
        z = max(z_end, z0 - rate * (t_s - t0))
        q_d, qdot_d, qddot_d = ref.q_d.copy(), ref.qdot_d.copy(), ref.qddot_d.copy()
        q_d[2], qdot_d[2], qddot_d[2] = z, (-rate if z > z_end else 0.0), 0.0
        return Reference(ref.t_s, ref.phase_index, ref.phase_name, _ro(q_d), _ro(qdot_d), _ro(qddot_d))

    def descend(self, t_s: float, rate_m_s: float, lowest_z_m: float) -> float:
        """From mission time ``t_s`` the centroid altitude reference falls at ``rate_m_s`` from where
        it is until the lowest robot's would be at ``lowest_z_m`` (world ENU m; below the ground,
        so that the vehicles press onto it and their land detectors disarm them). Returns the
        seconds the reference takes to get there."""
        ref = self.reference(t_s)
        depth = self.mission.phases[ref.phase_index].depth_below_centroid_m
        z0, z_end = float(ref.q_d[2]), lowest_z_m + depth
        self._descent = (t_s, z0, float(rate_m_s), z_end)
        return (z0 - z_end) / rate_m_s

    def command(self, t_s: float, x_enu: NDArray[np.float64], lookahead_s: float = 0.0) -> Command:
        """Setpoints for the instant ``t_s + lookahead_s`` (mission s) from the positions ``x_enu``
        (9,) world ENU m predicted to that instant: eq. 21 saturated, + lead * a, speed clamp."""
        ref = self.reference(t_s + lookahead_s)
        if self.braking_accel_m_s2 is None:
            out, k = self.controller.step(x_enu, ref.q_d, ref.qdot_d), 1.0
        else:
            out, k = self._braked_step(x_enu, ref)
        v = out.xdot_d.reshape(3, 3).copy()
        a = None
        if self.accel_feedforward:
            # Scaled with the velocity: a saturated command follows the reference's path slower
            # than the reference, so the reference's own acceleration would overdrive it. Capped
            # at the mission's limit (its reference was checked against it at load).
            a = np.array(ref.qddot_d[0:3], dtype=float) * out.speed_scale
            norm = math.sqrt(float(a @ a))
            if norm > self.max_accel_m_s2:
                a *= self.max_accel_m_s2 / norm
            if self.lead_s:
                v += self.lead_s * a
        clamped = limit_speed(v, self.max_speed_m_s)
        return Command(ref, out, v, a, clamped, k)

    def _braked_step(self, x_enu: NDArray[np.float64], ref: Reference) -> tuple[ControlOutput, float]:
        """Eq. 21 with its error corrections scaled onto the braking curve, then saturated:
        xdot = ff + k * correction, ff = eq. 21 at zero error (the references' own rates)."""
        full = self._free.step(x_enu, ref.q_d, ref.qdot_d)
        ff = self._free.step(x_enu, full.q, ref.qdot_d).xdot_d  # q_d = q: the error terms vanish
        corr = full.xdot_d - ff
        k = braking_scale(corr.reshape(3, 3), self._gain, self.braking_accel_m_s2)
        free = ff + k * corr
        xdot, saturated = saturate(free, self.max_speed_m_s)
        scale = float(np.linalg.norm(xdot) / np.linalg.norm(free)) if saturated else 1.0
        return ControlOutput(xdot, full.q, full.error, full.degenerate, saturated, full.damped, scale), k

    def observe(self, t_s: float, x_enu: NDArray[np.float64], command: Command) -> TickOutput:
        """The formation at mission time ``t_s`` with positions ``x_enu`` (9,) world ENU m, for the
        log: q = f(x) (SPEC §1), the reference at ``t_s``, and q_d - q."""
        ref = self.reference(t_s)
        q = direct(x_enu)
        err = ref.q_d - q
        err[6:9] = wrap_angle(err[6:9])
        return TickOutput(t_s, ref, q, err, command)

    def compute(
        self,
        t_s: float,
        x_enu: NDArray[np.float64],
        x_control_enu: NDArray[np.float64] | None = None,
        lookahead_s: float = 0.0,
    ) -> TickOutput:
        """``command`` then ``observe``: the command for ``t_s + lookahead_s`` from ``x_control_enu``
        (default ``x_enu``), the log view at ``t_s`` from ``x_enu``."""
        xc = x_enu if x_control_enu is None else x_control_enu
        cmd = self.command(t_s, xc, lookahead_s)
        if lookahead_s == 0.0 and xc is x_enu:
            return TickOutput(t_s, cmd.reference, cmd.control.q, cmd.control.error, cmd)
        return self.observe(t_s, x_enu, cmd)

    def hold(self) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Setpoints that hold position: zero velocity (and zero acceleration)."""
        return np.zeros((3, 3)), (np.zeros(3) if self.accel_feedforward else None)
