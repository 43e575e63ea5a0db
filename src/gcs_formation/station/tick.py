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

Speed (docs/notes-station.md, "Speed"): a tick's numbers are a few dozen floats, where numpy's
per-call overhead costs more than the arithmetic. So the mission reference is evaluated with plain
floats (``_PhaseTable``, the same operations as ``Mission.reference``), the braking curve's
feed-forward (eq. 21 at zero error) is the centroid rate itself whenever the shape and orientation
references are constant (as in every mission) instead of a second eq. 21, and the log view's
direct map is ``_direct_floats``; each gives the numbers of the numpy code it stands for
(tests/test_station_tick_fast.py).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs_formation.formation import ControlOutput, NullSpaceController, direct, wrap_angle
from gcs_formation.formation.braking import sqrt_curve
from gcs_formation.formation.geometry import frame_is_defined, wrap_scalar
from gcs_formation.mission import Mission, Reference
from gcs_formation.station.safety import limit_speed

_ZEROS9 = (0.0,) * 9
_ZERO_RATES = np.zeros(9)
_ZERO_RATES.flags.writeable = False  # shared by every reference whose rates are all zero


def _ro(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a.flags.writeable = False
    return a


class _PhaseTable:
    """``Mission.reference(t, min_altitude_m=floor)`` with plain floats: the same sums and products
    in the same order (``SinusoidTerm``, ``AxisSignal``), the same floor; -> (phase index, q_d,
    qdot_d, qddot_d) as lists of 9 floats."""

    def __init__(self, mission: Mission, floor_m: float | None) -> None:
        self._mission = mission
        self._starts = [p.start_s for p in mission.phases]
        self._phases = []
        for p in mission.phases:
            axes = tuple(
                (float(a.constant_m), tuple((t.amplitude_m, t.omega_rad_s, t.phase_rad, t.kind == "sin")
                                            for t in a.terms))
                for a in (p.centroid.x, p.centroid.y, p.centroid.z)
            )  # fmt: skip
            floor = None if floor_m is None else floor_m + p.depth_below_centroid_m
            self._phases.append((axes, p.q1_d.tolist(), p.centroid_feedforward, floor))

    def evaluate(self, t_s: float) -> tuple[int, list[float], list[float], list[float]]:
        if not math.isfinite(t_s) or t_s < 0.0:
            self._mission.phase_index(t_s)  # its ValueError
        i = bisect.bisect_right(self._starts, t_s) - 1
        axes, q1, feedforward, floor = self._phases[i]
        p, v, a = [], [], []
        for const, terms in axes:
            x, dx, ddx = const, 0.0, 0.0
            for amp, w, ph, is_sin in terms:
                arg = w * t_s + ph
                s, c = math.sin(arg), math.cos(arg)
                if is_sin:
                    x, dx, ddx = x + amp * s, dx + amp * w * c, ddx + -amp * w * w * s
                else:
                    x, dx, ddx = x + amp * c, dx + -amp * w * s, ddx + -amp * w * w * c
            p.append(x)
            v.append(dx)
            a.append(ddx)
        if not feedforward:
            v, a = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        if floor is not None and p[2] < floor:
            p[2], v[2], a[2] = floor, 0.0, 0.0
        return i, p + q1, v + [0.0] * 6, a + [0.0] * 6


def _direct_floats(x: list[float]) -> list[float] | None:
    """``formation.direct`` of x (9 floats) with plain floats, the same operations in the same order
    (measure_frame, direct_with_frame: numpy's 3-vector dot products are sequential sums); None
    where the frame is not defined (``direct`` then takes the identity frame)."""
    x1, y1, z1, x2, y2, z2, x3, y3, z3 = x
    pfx, pfy, pfz = (x1 + x2 + x3) / 3.0, (y1 + y2 + y3) / 3.0, (z1 + z2 + z3) / 3.0
    ax, ay, az = x2 - x1, y2 - y1, z2 - z1
    bx, by, bz = x3 - x1, y3 - y1, z3 - z1
    d1 = math.sqrt(ax * ax + ay * ay + az * az)
    d2 = math.sqrt(bx * bx + by * by + bz * bz)
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    nu = math.sqrt(nx * nx + ny * ny + nz * nz)
    ux, uy, uz = x1 - pfx, y1 - pfy, z1 - pfz
    s3 = math.sqrt(ux * ux + uy * uy + uz * uz)
    if not frame_is_defined(d1, d2, nu, s3):
        return None
    Xx, Xy, Xz = ux / s3, uy / s3, uz / s3
    Zx, Zy, Zz = nx / nu, ny / nu, nz / nu
    Yz = Zx * Xy - Zy * Xx
    beta = math.atan2(nu, ax * bx + ay * by + az * bz)
    phi, theta, psi = math.atan2(Yz, Zz), math.atan2(-Xz, math.hypot(Xx, Xy)), math.atan2(Xy, Xx)
    return [pfx, pfy, pfz, d1, d2, beta, phi, theta, psi]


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


ReferenceFloats = tuple[float, int, list[float], list[float], list[float]]
"""A flight reference on plain floats: (t mission s, phase index, q_d, qdot_d, qddot_d) in q order
(SPEC §1: m, rad and their rates); `make_reference` makes the `Reference` of it."""


class _Unsaturated:
    """The braking curve's output within the speed limit, before its `ControlOutput` is made:
    ``full`` the unscaled eq. 21 step (its q, error, flags), ``xdot`` the 9 floats sent."""

    __slots__ = ("full", "xdot")
    speed_scale = 1.0

    def __init__(self, full: ControlOutput, xdot: list[float]) -> None:
        self.full, self.xdot = full, xdot


@dataclass(frozen=True, slots=True, eq=False)
class FloatCommand:
    """`Command`'s numbers on plain floats (``FormationTick.command_floats``): ``reference`` as
    (t, phase index, q_d, qdot_d, qddot_d), ``velocity`` 9 floats (rows R1..R3, world ENU m/s),
    ``accel`` 3 floats m/s² or None; the tick sends from these, and makes the `Command` after."""

    reference: ReferenceFloats
    control: ControlOutput | _Unsaturated  # the latter made a ControlOutput by make_command
    velocity: list[float]
    accel: list[float] | None
    clamped: bool
    correction_scale: float


def make_reference(mission: Mission, parts: ReferenceFloats) -> Reference:
    """The `Reference` (read-only arrays, the phase's name) of ``parts``."""
    t, i, q_d, qdot_d, qddot_d = parts
    return Reference(
        t, i, mission.phases[i].name, _ro(np.array(q_d)),
        _ro(np.array(qdot_d)) if any(qdot_d) else _ZERO_RATES,
        _ro(np.array(qddot_d)) if any(qddot_d) else _ZERO_RATES,
    )  # fmt: skip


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
        self._table = _PhaseTable(mission, self._floor)
        self._descent: tuple[float, float, float, float] | None = None  # t0, z0, rate, z_end
        self.max_accel_m_s2 = mission.flight_max_accel_m_s2

    @property
    def gain_1_s(self) -> float:
        """The mission's largest task gain, 1/s (the braking curve's slope near the reference)."""
        return self._gain

    def reference(self, t_s: float) -> Reference:
        """The flight's reference at mission time ``t_s``: the mission's, centroid z floored; during
        a controlled descent (``descend``) the centroid altitude ramps down instead."""
        return self._reference(t_s)[0]

    def _reference(self, t_s: float) -> tuple[Reference, list[float], list[float], list[float]]:
        """``reference(t_s)`` and its q_d, qdot_d, qddot_d as lists of floats."""
        parts = self._reference_floats(t_s)
        return (make_reference(self.mission, parts), *parts[2:])

    def _reference_floats(self, t_s: float) -> ReferenceFloats:
        """The flight's reference at ``t_s`` as floats: (t, phase index, q_d, qdot_d, qddot_d);
        ``make_reference`` makes the `Reference` of it."""
        end = self.mission.end_s
        t = min(t_s, end)
        i, q_d, qdot_d, qddot_d = self._table.evaluate(t)
        if t_s > end:  # past the end the formation holds where the mission ended, not its last path
            qdot_d, qddot_d = list(_ZEROS9), list(_ZEROS9)
        if self._descent is not None:
            t0, z0, rate, z_end = self._descent
            z = max(z_end, z0 - rate * (t_s - t0))
            q_d[2], qdot_d[2], qddot_d[2] = z, (-rate if z > z_end else 0.0), 0.0
        return float(t), i, q_d, qdot_d, qddot_d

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
        x = x_enu.tolist() if isinstance(x_enu, np.ndarray) else x_enu
        return self.make_command(self.command_floats(t_s, x, lookahead_s))

    def command_floats(self, t_s: float, x: list[float], lookahead_s: float = 0.0) -> FloatCommand:
        """``command`` on plain floats, without its arrays: x (9 floats) -> `FloatCommand` (the
        velocities and acceleration to send, and what ``make_command`` makes the `Command` of,
        after the setpoints went out)."""
        parts = self._reference_floats(t_s + lookahead_s)
        _, _, q_d, qdot_d, qddot_d = parts
        if self.braking_accel_m_s2 is None:
            out, k = self.controller.step(x, q_d, qdot_d), 1.0
            v = out.xdot_d.tolist()
        else:
            out, k, v = self._braked_step(x, q_d, qdot_d)
        a = None
        if self.accel_feedforward:
            # Scaled with the velocity: a saturated command follows the reference's path slower
            # than the reference, so the reference's own acceleration would overdrive it. Capped
            # at the mission's limit (its reference was checked against it at load).
            s = out.speed_scale
            ax, ay, az = qddot_d[0] * s, qddot_d[1] * s, qddot_d[2] * s
            norm = math.sqrt(ax * ax + ay * ay + az * az)
            if norm > self.max_accel_m_s2:
                c = self.max_accel_m_s2 / norm
                ax, ay, az = ax * c, ay * c, az * c
            a = [ax, ay, az]
            lead = self.lead_s
            if lead:
                la = (lead * ax, lead * ay, lead * az)
                v = [c + la[j % 3] for j, c in enumerate(v)]
        # station.safety.limit_speed, which leaves rows within the limit alone: asked only when
        # its own test says it will change something.
        clamped = False
        if not _within(v, self.max_speed_m_s):
            vel = np.array(v).reshape(3, 3)
            clamped = limit_speed(vel, self.max_speed_m_s)
            v = vel.reshape(9).tolist()
        return FloatCommand(parts, out, v, a, clamped, k)

    def make_command(self, c: FloatCommand) -> Command:
        """The `Command` (with its arrays) of ``command_floats``'s result: the same numbers."""
        a = None if c.accel is None else np.array(c.accel)
        ref = make_reference(self.mission, c.reference)
        out = c.control
        if type(out) is _Unsaturated:
            f = out.full
            out = ControlOutput(np.array(out.xdot), f.q, f.error, f.degenerate, False, f.damped, 1.0)
        return Command(ref, out, np.array(c.velocity).reshape(3, 3), a, c.clamped, c.correction_scale)

    def _braked_step(
        self, x: list[float], q_d: list[float], qdot_d: list[float]
    ) -> tuple[ControlOutput | _Unsaturated, float, list[float]]:
        """Eq. 21 with its error corrections scaled onto the braking curve, then saturated:
        xdot = ff + k * correction, ff = eq. 21 at zero error (the references' own rates).
        -> (output, k, xdot as 9 floats)."""
        full = self._free.step(x, q_d, qdot_d)
        if full.degenerate or any(qdot_d[3:9]):
            ff = self._free.step(x, full.q, qdot_d).xdot_d.tolist()  # q_d = q: no error terms
        else:
            # Constant shape and orientation references: eq. 21 at zero error is J2^+ qdot_2d, the
            # centroid's rate for every vehicle (J1 J2^T = 0, SPEC §4); the fast path's own numbers.
            ff = qdot_d[0:3] * 3
        corr = [c - f for c, f in zip(full.xdot_d.tolist(), ff, strict=True)]
        k = self._braking_scale(corr)
        free = [f + k * c for f, c in zip(ff, corr, strict=True)]
        vmax = self.max_speed_m_s
        if vmax is not None:  # formation.priority.saturate, on floats
            fastest = math.sqrt(max(_norm2(free, 0), _norm2(free, 3), _norm2(free, 6)))
            if not fastest <= vmax:
                unscaled = np.array(free)
                xdot = unscaled * (vmax / fastest)
                scale = float(np.linalg.norm(xdot) / np.linalg.norm(unscaled))
                out = ControlOutput(xdot, full.q, full.error, full.degenerate, True, full.damped, scale)
                return out, k, xdot.tolist()
        # Not saturated: the output's arrays are made after the setpoints went out (make_command).
        return _Unsaturated(full, free), k, free

    def _braking_scale(self, corr: list[float]) -> float:
        """``formation.braking.braking_scale`` of the corrections (9 floats, 3 vehicles), on floats."""
        n0, n1, n2 = _norm2(corr, 0), _norm2(corr, 3), _norm2(corr, 6)
        if not math.isfinite(n0 + n1 + n2):
            return 1.0  # numpy's max of a NaN is NaN, and not finite: 1.0
        fastest = math.sqrt(max(n0, n1, n2))
        if fastest == 0.0:
            return 1.0
        gain = self._gain
        return min(1.0, sqrt_curve(fastest / gain, gain, self.braking_accel_m_s2) / fastest)

    def observe(self, t_s: float, x_enu: NDArray[np.float64], command: Command) -> TickOutput:
        """The formation at mission time ``t_s`` with positions ``x_enu`` (9,) world ENU m, for the
        log: q = f(x) (SPEC §1), the reference at ``t_s``, and q_d - q."""
        ref, q_d, _, _ = self._reference(t_s)
        x = x_enu.tolist() if isinstance(x_enu, np.ndarray) else [float(c) for c in x_enu]
        qf = _direct_floats(x)
        if qf is None:  # no frame: the identity's orientation, as ``direct`` gives it
            q = direct(x_enu)
            err = ref.q_d - q
            err[6:9] = wrap_angle(err[6:9])
            return TickOutput(t_s, ref, q, err, command)
        e = [d - c for d, c in zip(q_d, qf, strict=True)]
        e[6], e[7], e[8] = wrap_scalar(e[6]), wrap_scalar(e[7]), wrap_scalar(e[8])
        return TickOutput(t_s, ref, np.array(qf), np.array(e), command)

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


def _norm2(v: list[float], i: int) -> float:
    """|v[i:i+3]|^2 summed in order (as ``sum(c * c for c in v[i:i+3])``)."""
    a, b, c = v[i], v[i + 1], v[i + 2]
    return a * a + b * b + c * c


def _within(v: list[float], max_speed_m_s: float | None) -> bool:
    """Every vehicle's velocity (rows of 3 of ``v``) finite and at most ``max_speed_m_s``: the test of
    ``safety.limit_speed``, the same arithmetic."""
    for i in (0, 3, 6):
        s = math.sqrt(v[i] ** 2 + v[i + 1] ** 2 + v[i + 2] ** 2)
        if not math.isfinite(s) or (max_speed_m_s is not None and s > max_speed_m_s):
            return False
    return True
