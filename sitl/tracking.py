"""Onboard tracking controller: SPEC §5 steps 1-6 (paper eqs. 42-52 as corrected), with limits.

Frame and units as :mod:`sitl.quadrotor` (ENU z up; m, m/s, rad, rad/s). One call
is one sample of period ``To = TrackingGains.period_s``. Each level of the
cascade has the form of eqs. (48)-(50)::

    ref_out(n+1) = ( x_d(n+1) - k (x_d(n) - x(n)) - x(n) ) / To
                 = ( x_d(n+1) - x_d(n) ) / To  +  (1 - k) ( x_d(n) - x(n) ) / To

i.e. a feed-forward of the reference increment plus a proportional term whose
per-sample contraction is ``k``. Position -> velocity (k_pos), velocity ->
acceleration (k_vel), attitude -> rate (k_att, k_yaw), rate -> angular
acceleration (k_rate, k_yawrate). Then (45)/(46) corrected give the attitude
references and (51)/(52) ``u = m a.b / To``, ``tau~ = dr / To``.

Two entry points:

* :meth:`TrackingController.step_reference` is the paper's controller: the
  caller gives ``p_d(n)``, ``p_d(n+1)``, ``psi_d(n)``, ``psi_d(n+1)``. With
  ``limits=False`` it is exactly SPEC §5 (checked against ``vectors/quadrotor.json``).
* :meth:`TrackingController.update` follows a :class:`Setpoint` (what an
  autopilot receives over MAVLink) and is what the emulator flies.

Limits (``limits=True``; values in :class:`sitl.quadrotor.QuadrotorParams`). The
literal controller is dead-beat (SPEC §5 "Behaviour"), so the flying one:

* builds C1 references from setpoints: a position reference moves with the
  setpoint's velocity (and acceleration) feed-forward, and ``p_d(n)`` is taken
  one sample back along it, so a position jump is a new target, not a
  ``dp/To`` velocity spike; a newly accepted setpoint re-bases the velocity
  memory ``v_d(n)`` (the new reference evaluated one sample back) so that a
  jump in the commanded velocity is not fed forward as a ``dv/To``
  acceleration spike, while the reference's own acceleration still is;
* acceleration feed-forward: the setpoint's ``acc_enu``, clamped to the
  acceleration limits, or (``TrackingGains.estimate_acc_ff``) estimated from
  successive velocity setpoints, so a 20 Hz velocity stream is followed
  without the lag of the velocity loop;
* shapes the position feedback with a square-root braking curve (constant
  deceleration far from the target, the linear law of eq. 48 near it) and
  clamps the velocity reference to the speed limits;
* clamps the acceleration demand (vertical first, then horizontal by the
  acceleration, tilt and thrust limits), the thrust, the angle-rate references
  and the angular accelerations;
* anti-windup: every memory (``v_d``, ``phi_ref``, ``theta_ref``, the rate
  references) stores the *limited* value that was actually pursued, so the
  ``k (x_d(n) - x(n))`` terms describe an error the vehicle can remove; no
  level has an integrator, and velocity-only setpoints have no position
  reference at all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

from sitl.frames import wrap_pi
from sitl.quadrotor import QuadrotorParams

Vec3 = tuple[float, float, float]

_PI = math.pi
_sin, _cos, _atan2, _sqrt = math.sin, math.cos, math.atan2, math.sqrt
_copysign = math.copysign

SETPOINT_BOUND = 1.0e7
"""Largest magnitude accepted in any setpoint field (m, m/s, m/s^2, rad, rad/s): beyond any
plausible command, and small enough that no product in the controller overflows."""


@dataclass(frozen=True)
class TrackingGains:
    """Per-sample contraction factors in (0, 1) and the sampling period ``To`` in s (SPEC §5).

    Continuous time constants are ``~ To / (1 - k)``: position 0.33 s, velocity
    0.1 s, attitude 0.05 s, rate 0.025 s, yaw 0.2 s, yaw rate 0.05 s.
    ``ff_horizon_s`` bounds how long a setpoint's velocity/acceleration
    feed-forward is extrapolated when no new setpoint arrives.
    ``brake_fraction`` is the share of the acceleration limits used by the
    square-root braking curve of the position loop (the rest is margin for the
    attitude lag).
    ``estimate_acc_ff``: when a setpoint gives a velocity but no acceleration
    and follows a previous velocity setpoint by at most ``estimate_max_gap_s``,
    the acceleration feed-forward is estimated as the difference of the two
    velocities over the gap (clamped to the acceleration limits) and
    extrapolated for at most that gap. This reconstructs a streamed smooth
    velocity command (e.g. 20 Hz) without the ~0.1 s lag of the velocity loop.
    """

    period_s: float = 0.01
    k_pos: float = 0.97
    k_vel: float = 0.90
    k_att: float = 0.80
    k_rate: float = 0.60
    k_yaw: float = 0.95
    k_yawrate: float = 0.80
    ff_horizon_s: float = 1.0
    brake_fraction: float = 0.6
    estimate_acc_ff: bool = True
    estimate_max_gap_s: float = 0.25

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "estimate_acc_ff":
                ok = isinstance(v, bool)
            elif not isinstance(v, (int, float)) or isinstance(v, bool):
                ok = False
            elif f.name.startswith("k_"):
                ok = 0.0 < v < 1.0
            elif f.name == "brake_fraction":
                ok = 0.0 < v <= 1.0
            else:
                ok = 0.0 < v < math.inf
            if not ok:
                raise ValueError(f"TrackingGains.{f.name}: out of range, got {v!r}")


def _vec3(v: Sequence[float] | None, name: str) -> Vec3 | None:
    if v is None or (type(v) is tuple and len(v) == 3):
        return v  # type: ignore[return-value]
    if len(v) != 3:
        raise ValueError(f"Setpoint.{name}: expected 3 values (east, north, up), got {len(v)}")
    return (float(v[0]), float(v[1]), float(v[2]))


def _sane3(v: Vec3 | None) -> bool:
    b = SETPOINT_BOUND
    return v is None or (abs(v[0]) <= b and abs(v[1]) <= b and abs(v[2]) <= b)  # False for NaN


@dataclass(frozen=True)
class Setpoint:
    """What the vehicle is asked to follow, in the vehicle's local ENU frame (origin at home).

    * ``pos_enu`` (m): hold/track this position. With ``vel_enu`` (m/s) and
      optionally ``acc_enu`` (m/s^2) the position reference moves on
      ``p + v t + a t^2 / 2`` from the moment the setpoint is accepted (for at
      most ``ff_horizon_s``), and ``v``/``a`` are fed forward.
    * ``vel_enu`` without ``pos_enu``: track the velocity (plus ``acc_enu``
      feed-forward, integrated into the velocity reference for at most
      ``ff_horizon_s``); no position reference, nothing to wind up.
    * neither: hold position at the stopping point of the current motion.
      ``acc_enu`` alone is rejected.
    * ``yaw_rad``: heading psi (ENU: from east, counter-clockwise; the paper's
      psi), with ``yaw_rate_rad_s`` as feed-forward if both are given.
      ``yaw_rate_rad_s`` alone: track that yaw rate (counter-clockwise > 0).
      Neither: keep the current yaw reference.

    Values are not checked here; :meth:`TrackingController.set_setpoint`
    rejects a setpoint with any non-finite value (or one beyond ``SETPOINT_BOUND``).
    """

    pos_enu: Vec3 | None = None
    vel_enu: Vec3 | None = None
    acc_enu: Vec3 | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("pos_enu", "vel_enu", "acc_enu"):
            v = getattr(self, name)
            c = _vec3(v, name)
            if c is not v:
                object.__setattr__(self, name, c)
        for name in ("yaw_rad", "yaw_rate_rad_s"):
            v = getattr(self, name)
            if v is not None and type(v) is not float:
                object.__setattr__(self, name, float(v))

    @classmethod
    def of(
        cls,
        pos_enu: Vec3 | None,
        vel_enu: Vec3 | None,
        acc_enu: Vec3 | None,
        yaw_rad: float | None,
        yaw_rate_rad_s: float | None,
    ) -> Setpoint:
        """The same Setpoint as the constructor, without its conversions: for callers that already
        pass 3-tuples of floats (or None) and floats (or None), e.g. the autopilot's shaper output."""
        sp = object.__new__(cls)
        d = sp.__dict__
        d["pos_enu"], d["vel_enu"], d["acc_enu"] = pos_enu, vel_enu, acc_enu
        d["yaw_rad"], d["yaw_rate_rad_s"] = yaw_rad, yaw_rate_rad_s
        return sp

    def is_sane(self) -> bool:
        """True when every given value is finite and at most ``SETPOINT_BOUND`` in magnitude."""
        b = SETPOINT_BOUND
        y, r = self.yaw_rad, self.yaw_rate_rad_s
        # _sane3 of each vector, inlined (every setpoint of every vehicle, 25 Hz).
        # (-b <= x <= b is abs(x) <= b for every float, False for NaN, without the calls.)
        nb = -b
        v = self.pos_enu
        if v is not None and not (nb <= v[0] <= b and nb <= v[1] <= b and nb <= v[2] <= b):
            return False
        v = self.vel_enu
        if v is not None and not (nb <= v[0] <= b and nb <= v[1] <= b and nb <= v[2] <= b):
            return False
        v = self.acc_enu
        if v is not None and not (nb <= v[0] <= b and nb <= v[1] <= b and nb <= v[2] <= b):
            return False
        return (y is None or nb <= y <= b) and (r is None or nb <= r <= b)


def _holds(sp: Setpoint | None) -> bool:
    """A setpoint that asks to hold position (no position, no velocity)."""
    return sp is None or (sp.pos_enu is None and sp.vel_enu is None)


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _clamp_xy_z(x: float, y: float, z: float, xy_max: float, z_lo: float, z_hi: float) -> Vec3:
    """(x, y) scaled down to a horizontal norm of at most ``xy_max`` (direction kept), z clamped."""
    h = math.hypot(x, y)
    if h > xy_max:
        sc = xy_max / h
        x *= sc
        y *= sc
    return (x, y, _clamp(z, z_lo, z_hi))


class TrackingController:
    """The SPEC §5 cascade for one vehicle; see the module docstring.

    ``params`` supplies mass, g and the limits; ``limits=False`` runs the exact
    formulas (no clamping, no braking curve). Memories are initialised from the
    measured state at the first sample after construction or :meth:`reset`.
    ``params`` and ``gains`` may be replaced at any time (e.g. a parameter set).

    Use: :meth:`set_setpoint` whenever a setpoint arrives (any rate), then every
    ``To``: ``w = ctrl.update(quad.state)``; ``quad.step(w, To)``.
    """

    def __init__(
        self,
        params: QuadrotorParams | None = None,
        gains: TrackingGains | None = None,
        limits: bool = True,
    ) -> None:
        self.params = params if params is not None else QuadrotorParams()
        self.gains = gains if gains is not None else TrackingGains()
        self.limits = bool(limits)
        self._setpoint: Setpoint | None = None
        self._fresh = False  # a setpoint was accepted since the last sample
        self._age_s = 0.0  # time since the setpoint was accepted, at the current sample
        self._hold: Vec3 | None = None  # latched hold position (hold mode)
        self._acc: Vec3 | None = None  # acceleration feed-forward of the setpoint (given or estimated)
        self._acc_est: tuple[Vec3, float] | None = None  # last estimate and its gap (s)
        self._horizon_s = self.gains.ff_horizon_s
        self._const_for: tuple[object, object] = (None, None)
        self._const: tuple[float, ...] = ()
        self._fast: tuple = (None, None)  # _fast_constants() of (params, gains)
        self.reset()

    # --- setpoints -----------------------------------------------------------------------------
    def set_setpoint(self, sp: Setpoint | None) -> bool:
        """Accept a new setpoint (None = hold position). Returns False, keeping the previous
        setpoint, if any value is non-finite (or beyond ``SETPOINT_BOUND``) or only
        ``acc_enu`` is given."""
        if sp is not None:
            if not sp.is_sane():
                return False
            if sp.pos_enu is None and sp.vel_enu is None:
                if sp.acc_enu is not None:
                    return False
                if sp.yaw_rad is None and sp.yaw_rate_rad_s is None:
                    sp = None
        g = self.gains
        acc: Vec3 | None = sp.acc_enu if sp is not None else None
        if acc is not None and self.limits:  # _clamp_acc_ff(acc), inlined
            p = self.params
            x, y, z = acc
            h = math.hypot(x, y)
            xy_max = p.max_accel_xy_m_s2
            if h > xy_max:
                sc = xy_max / h
                x *= sc
                y *= sc
            lo, hi = -p.max_accel_down_m_s2, p.max_accel_up_m_s2
            acc = (x, y, lo if z < lo else hi if z > hi else z)
        horizon = g.ff_horizon_s
        if acc is None and sp is not None and sp.vel_enu is not None and g.estimate_acc_ff:
            acc, horizon = self._estimate_acc(sp.vel_enu, horizon)
        else:
            self._acc_est = None
        prev = self._setpoint
        if not (
            (sp is None or (sp.pos_enu is None and sp.vel_enu is None))
            and (prev is None or (prev.pos_enu is None and prev.vel_enu is None))
        ):  # not (_holds(sp) and _holds(prev))
            self._hold = None  # re-sending a hold keeps the latched hold point
        self._setpoint = sp
        self._acc = acc
        self._horizon_s = horizon
        self._fresh = True
        self._age_s = 0.0
        return True

    def _clamp_acc_ff(self, a: Vec3) -> Vec3:
        """An acceleration feed-forward (m/s^2, ENU) within the acceleration limits."""
        p = self.params
        return _clamp_xy_z(a[0], a[1], a[2], p.max_accel_xy_m_s2, -p.max_accel_down_m_s2, p.max_accel_up_m_s2)

    def _estimate_acc(self, vel: Vec3, horizon: float) -> tuple[Vec3 | None, float]:
        """Acceleration feed-forward from two successive velocity setpoints (m/s^2, ENU), and
        how long to extrapolate it (s); (None, horizon) when there is no recent predecessor."""
        prev = self._setpoint
        gap = self._age_s
        g = self.gains
        if prev is None or prev.vel_enu is None or gap > g.estimate_max_gap_s:
            self._acc_est = None
            return None, horizon
        if gap >= 0.5 * g.period_s:
            pv = prev.vel_enu
            a = ((vel[0] - pv[0]) / gap, (vel[1] - pv[1]) / gap, (vel[2] - pv[2]) / gap)
            self._acc_est = (self._clamp_acc_ff(a), gap)
        elif self._acc_est is None:  # a burst within one sample: keep the last estimate
            return None, horizon
        acc, gap = self._acc_est
        return acc, min(horizon, gap)

    @property
    def setpoint(self) -> Setpoint | None:
        """The setpoint being followed (None: holding position)."""
        return self._setpoint

    def reset(self, state: Sequence[float] | None = None) -> None:
        """Forget the memories (e.g. at arming): re-initialised from ``state`` now if given,
        else from the measured state at the next sample. The setpoint is kept."""
        self._init = False
        self._prev_pos: Vec3 | None = None  # measured position at the previous update (m, ENU)
        self._vdx = self._vdy = self._vdz = 0.0
        self._phr = self._thr = 0.0
        self._rdp = self._rdt = self._rdy = 0.0
        self._psi_d = 0.0
        self._hold = None
        self.phi_ref_rad = 0.0
        self.theta_ref_rad = 0.0
        if state is not None:
            self._initialise(state)

    def _initialise(self, s: Sequence[float]) -> None:
        self._vdx, self._vdy, self._vdz = s[1], s[3], s[5]
        self._phr, self._thr = s[6], s[8]
        self._rdp, self._rdt, self._rdy = s[7], s[9], s[11]
        self._psi_d = s[10]
        self._init = True

    # --- the paper's controller -------------------------------------------------------------------
    def step_reference(
        self,
        state: Sequence[float],
        pd_now: Sequence[float],
        pd_next: Sequence[float],
        psid_now: float,
        psid_next: float,
    ) -> tuple[float, float, float, float]:
        """One sample of SPEC §5 with caller-given references; returns ``w = (u N, tau~ rad/s^2 x3)``.

        ``pd_now``/``pd_next`` = ``p_d(n)``/``p_d(n+1)`` (m, ENU), ``psid_*`` the yaw
        references (rad). Steps 1 (eqs. 48-49) and the yaw level
        ``(wrap(psid_next - psi) - k_yaw wrap(psid_now - psi)) / To`` are evaluated
        here; the rest is shared with :meth:`update`.
        """
        if not self._init:
            self._initialise(state)
        g = self.gains
        to, k = g.period_s, g.k_pos
        x, y, z, psi = state[0], state[2], state[4], state[10]
        vdx = (pd_next[0] - x - k * (pd_now[0] - x)) / to
        vdy = (pd_next[1] - y - k * (pd_now[1] - y)) / to
        vdz = (pd_next[2] - z - k * (pd_now[2] - z)) / to
        if self.limits:
            vdx, vdy, vdz = self._clamp_speed(vdx, vdy, vdz)
        ryd = (wrap_pi(psid_next - psi) - g.k_yaw * wrap_pi(psid_now - psi)) / to
        return self._cascade(state, vdx, vdy, vdz, self._vdx, self._vdy, self._vdz, ryd)

    # --- the flying controller --------------------------------------------------------------------
    def update(self, state: Sequence[float]) -> tuple[float, float, float, float]:
        """One sample following the current setpoint; returns ``w = (u N, tau~ rad/s^2 x3)``.

        ``state`` is the measured 12-value state (ENU, paper's angles). The
        output is always finite for a finite state.

        With limits on (what the emulator flies, every vehicle every To) this is
        ``_update_reference`` with its levels inlined: the same operations in the same order
        on the same values, bit for bit (tests/test_sitl_scalar_fast.py).
        """
        if not (self._init and self.limits):
            return self._update_reference(state)
        k = self._fast
        if k[0] is not self.params or k[1] is not self.gains:
            k = self._fast_constants()
        (_, _, to, kp, lin_xy, two_a_xy, half_lin_xy, lin_dn, two_a_dn, half_lin_dn, lin_up, two_a_up,
         half_lin_up, vmax_xy, vlo, vhi, hv, cap, kyaw, kv, ka, kr, kyr, gto, m_to, umin, umax, rmax, nrmax,
         yrmax, nyrmax, tmax, ntmax, ytmax, nytmax, b3lo, b3hi, bmax, tant, bxy, pi, npi) = k  # fmt: skip
        sp = self._setpoint
        if sp is not None:
            vel = sp.vel_enu
            pos = sp.pos_enu
        else:
            vel = pos = None
        acc = self._acc
        if pos is None and vel is None:
            pos, acc = self._hold_point(state), None
        age = self._age_s
        x, y, z = state[0], state[2], state[4]
        # _vel_ref(pos, vel, acc, age + to, x, y, z), inlined.
        t = age + to
        ha = self._horizon_s
        ta = t if t < ha else ha
        if acc is not None:
            ax, ay, az = acc
        else:
            ax = ay = az = 0.0
        if vel is not None:
            vx, vy, vz = vel[0] + ax * ta, vel[1] + ay * ta, vel[2] + az * ta
        else:
            vx = vy = vz = 0.0
        if pos is not None:
            if vel is not None:
                tv = t if t < hv else hv
                c = 0.5 * ta * ta + ta * (tv - ta)
                px = pos[0] + vel[0] * tv + ax * c
                py = pos[1] + vel[1] * tv + ay * c
                pz = pos[2] + vel[2] * tv + az * c
                if t > hv:
                    vx = vy = vz = 0.0
            else:
                px, py, pz = pos
            ex, ey, ez = px - vx * to - x, py - vy * to - y, pz - vz * to - z
            # _position_feedback(ex, ey, ez), inlined.
            exy = math.hypot(ex, ey)
            vxy = kp * exy if exy <= lin_xy else _sqrt(two_a_xy * (exy - half_lin_xy))
            sc = vxy / exy if exy > 0.0 else 0.0
            aez = abs(ez)
            if ez > 0.0:
                fz = kp * ez if aez <= lin_dn else _copysign(_sqrt(two_a_dn * (aez - half_lin_dn)), ez)
            else:
                fz = kp * ez if aez <= lin_up else _copysign(_sqrt(two_a_up * (aez - half_lin_up)), ez)
            vx += ex * sc
            vy += ey * sc
            vz += fz
        h = math.hypot(vx, vy)
        if h > vmax_xy:
            sc = vmax_xy / h
            vx *= sc
            vy *= sc
        vdz = vlo if vz < vlo else vhi if vz > vhi else vz
        if self._fresh:
            prev = self._prev_pos
            if prev is None:
                prev = (x - state[1] * to, y - state[3] * to, z - state[5] * to)
            self._vdx, self._vdy, self._vdz = self._vel_ref(pos, vel, acc, age, *prev)
            self._fresh = False
        self._prev_pos = (x, y, z)
        # _yaw_rate_ref(state, sp), inlined.
        psi = state[10]
        if sp is not None:
            yaw = sp.yaw_rad
            rate = sp.yaw_rate_rad_s
        else:
            yaw = rate = None
        if yaw is None and rate is not None:
            self._psi_d = psi  # rate mode: no yaw angle reference to wind up
            ryd = rate
        else:
            if yaw is not None:
                t1 = t
                ff = rate if rate is not None and t1 <= hv else 0.0
                if hv < t1:
                    t1 = hv
                psi1 = yaw + (rate * t1 if rate is not None else 0.0)
                self._psi_d = psi1 if npi < psi1 <= pi else wrap_pi(psi1)
            else:
                psi1 = self._psi_d
                ff = 0.0
            psi0 = psi1 - ff * to
            d1, d0 = psi1 - psi, psi0 - psi
            if not npi < d1 <= pi:
                d1 = wrap_pi(d1)
            if not npi < d0 <= pi:
                d0 = wrap_pi(d0)
            ryd = (d1 - kyaw * d0) / to
        self._age_s = cap if cap < t else t
        # _cascade(state, vx, vy, vdz, self._vdx, self._vdy, self._vdz, ryd), inlined.
        _, xd, _, yd, _, zd, ph, phd, th, thd, _, psd = state
        b1 = vx - xd - kv * (self._vdx - xd)
        b2 = vy - yd - kv * (self._vdy - yd)
        b3 = vdz - zd - kv * (self._vdz - zd) + gto
        b3 = b3lo if b3 < b3lo else b3hi if b3 > b3hi else b3
        bh_max = b3 * tant
        if bxy < bh_max:
            bh_max = bxy
        rem = bmax * bmax - b3 * b3
        if rem < bh_max * bh_max:
            bh_max = _sqrt(rem) if rem > 0.0 else 0.0
        bh = _sqrt(b1 * b1 + b2 * b2)
        if bh > bh_max:
            sc = bh_max / bh
            b1 *= sc
            b2 *= sc
        phr = _atan2(b2, b3)
        thr = _atan2(-b1, _sqrt(b2 * b2 + b3 * b3))
        ct_ = _cos(th)
        u = m_to * (-_sin(th) * b1 + ct_ * (_sin(ph) * b2 + _cos(ph) * b3))
        rdp = (phr - ph - ka * (self._phr - ph)) / to
        rdt = (thr - th - ka * (self._thr - th)) / to
        u = umin if u < umin else umax if u > umax else u
        rdp = nrmax if rdp < nrmax else rmax if rdp > rmax else rdp
        rdt = nrmax if rdt < nrmax else rmax if rdt > rmax else rdt
        ryd = nyrmax if ryd < nyrmax else yrmax if ryd > yrmax else ryd
        tp = (rdp - phd - kr * (self._rdp - phd)) / to
        tt = (rdt - thd - kr * (self._rdt - thd)) / to
        ts = (ryd - psd - kyr * (self._rdy - psd)) / to
        tp = ntmax if tp < ntmax else tmax if tp > tmax else tp
        tt = ntmax if tt < ntmax else tmax if tt > tmax else tt
        ts = nytmax if ts < nytmax else ytmax if ts > ytmax else ts
        self._vdx, self._vdy, self._vdz = vx, vy, vdz
        self._phr, self._thr = phr, thr
        self._rdp, self._rdt, self._rdy = rdp, rdt, ryd
        self.phi_ref_rad, self.theta_ref_rad = phr, thr
        return (u, tp, tt, ts)

    def _fast_constants(self) -> tuple:
        """What ``update`` needs besides ``_constants``, each value computed by the expression
        its level (``_position_feedback``, ``_vel_ref``, ``_yaw_rate_ref``) uses."""
        p, g = self.params, self.gains
        to = g.period_s
        kp = (1.0 - g.k_pos) / g.period_s
        f = g.brake_fraction
        kk = kp * kp
        out = [p, g, to, kp]
        for accel in (f * p.max_accel_xy_m_s2, f * p.max_accel_down_m_s2, f * p.max_accel_up_m_s2):
            lin = accel / kk
            out += [lin, 2.0 * accel, lin / 2.0]
        cap = g.estimate_max_gap_s if g.estimate_max_gap_s > g.ff_horizon_s else g.ff_horizon_s
        cap += to
        out += [p.max_speed_xy_m_s, -p.max_descent_m_s, p.max_climb_m_s, g.ff_horizon_s, cap, g.k_yaw]
        (_, kv, ka, kr, kyr, gto, m_to, umin, umax, rmax, yrmax, tmax, ytmax, b3lo, b3hi, bmax, tant,
         bxy) = self._constants()  # fmt: skip
        out += [kv, ka, kr, kyr, gto, m_to, umin, umax, rmax, -rmax, yrmax, -yrmax]
        out += [tmax, -tmax, ytmax, -ytmax]
        out += [b3lo, b3hi, bmax, tant, bxy, _PI, -_PI]
        self._fast = k = tuple(out)
        return k

    def _update_reference(self, state: Sequence[float]) -> tuple[float, float, float, float]:
        """``update`` level by level (the helpers below); ``update`` inlines it with limits on."""
        if not self._init:
            self._initialise(state)
        g = self.gains
        to = g.period_s
        sp = self._setpoint
        vel = sp.vel_enu if sp is not None else None
        pos = sp.pos_enu if sp is not None else None
        acc = self._acc
        if pos is None and vel is None:
            pos, acc = self._hold_point(state), None
        age = self._age_s
        x, y, z = state[0], state[2], state[4]
        vdx, vdy, vdz = self._vel_ref(pos, vel, acc, age + to, x, y, z)
        if self._fresh:
            # Re-base v_d(n): the new reference evaluated one sample back, on the position
            # measured then. A jump of the setpoint is then a new target for the P term,
            # not a step fed forward as dv/To; the reference's own increment (acceleration,
            # motion of the position feedback) still is, and re-sending the same position
            # or velocity setpoint changes nothing.
            prev = self._prev_pos
            if prev is None:
                prev = (x - state[1] * to, y - state[3] * to, z - state[5] * to)
            self._vdx, self._vdy, self._vdz = self._vel_ref(pos, vel, acc, age, *prev)
            self._fresh = False
        self._prev_pos = (x, y, z)
        ryd = self._yaw_rate_ref(state, sp)
        cap = g.estimate_max_gap_s if g.estimate_max_gap_s > g.ff_horizon_s else g.ff_horizon_s
        cap += to  # min(age + to, max(ff_horizon, estimate_max_gap) + to), as the builtins pick
        age += to
        self._age_s = cap if cap < age else age
        return self._cascade(state, vdx, vdy, vdz, self._vdx, self._vdy, self._vdz, ryd)

    def _vel_ref(
        self, pos: Vec3 | None, vel: Vec3 | None, acc: Vec3 | None, t: float, x: float, y: float, z: float
    ) -> Vec3:
        """Velocity reference v_d (m/s, ENU) due at time ``t`` (s) after the setpoint was accepted,
        from the position (x, y, z) (m) measured one sample before it (p(n) for v_d(n+1)):
        eqs. (48)+(49) on the setpoint's trajectory, with p_d one sample back along it (C1
        reference), then the speed limits."""
        to = self.gains.period_s
        ha = self._horizon_s  # the acceleration acts this long (<= ff_horizon_s) ...
        hv = self.gains.ff_horizon_s  # ... and a position reference moves this long
        ta = t if t < ha else ha
        ax = ay = az = 0.0
        if acc is not None:
            ax, ay, az = acc
        if vel is not None:
            vx, vy, vz = vel[0] + ax * ta, vel[1] + ay * ta, vel[2] + az * ta
        else:
            vx = vy = vz = 0.0
        if pos is not None:
            if vel is not None:
                tv = t if t < hv else hv
                c = 0.5 * ta * ta + ta * (tv - ta)
                px = pos[0] + vel[0] * tv + ax * c
                py = pos[1] + vel[1] * tv + ay * c
                pz = pos[2] + vel[2] * tv + az * c
                if t > hv:  # the reference has stopped
                    vx = vy = vz = 0.0
            else:
                px, py, pz = pos
            fx, fy, fz = self._position_feedback(px - vx * to - x, py - vy * to - y, pz - vz * to - z)
            vx += fx
            vy += fy
            vz += fz
        if self.limits:  # _clamp_speed, inlined (every vehicle, every To, twice on a new setpoint)
            p = self.params
            h = math.hypot(vx, vy)
            xy_max = p.max_speed_xy_m_s
            if h > xy_max:
                sc = xy_max / h
                vx *= sc
                vy *= sc
            lo, hi = -p.max_descent_m_s, p.max_climb_m_s
            return (vx, vy, lo if vz < lo else hi if vz > hi else vz)
        return (vx, vy, vz)

    def _hold_point(self, s: Sequence[float]) -> Vec3:
        """Latched hold position: the stopping point of the current motion (m, ENU)."""
        if self._hold is None:
            p, f = self.params, self.gains.brake_fraction
            vx, vy, vz = s[1], s[3], s[5]
            sxy = math.hypot(vx, vy) / (2.0 * f * p.max_accel_xy_m_s2) if self.limits else 0.0
            az = p.max_accel_up_m_s2 if vz < 0.0 else p.max_accel_down_m_s2
            sz = abs(vz) / (2.0 * f * az) if self.limits else 0.0
            self._hold = (s[0] + vx * sxy, s[2] + vy * sxy, max(0.0, s[4] + vz * sz))
        return self._hold

    def _position_feedback(self, ex: float, ey: float, ez: float) -> Vec3:
        """``(1 - k_pos) e / To`` (eq. 48), shaped by a square-root braking curve when limited."""
        g = self.gains
        kp = (1.0 - g.k_pos) / g.period_s
        if not self.limits:
            return (kp * ex, kp * ey, kp * ez)
        p = self.params
        f = g.brake_fraction
        exy = math.hypot(ex, ey)
        # sqrt_controller(exy, kp, f a_xy) and (ez, kp, f a_z), inlined (every vehicle, every To).
        accel = f * p.max_accel_xy_m_s2
        kk = kp * kp
        lin = accel / kk
        vxy = kp * exy if exy <= lin else math.sqrt(2.0 * accel * (exy - lin / 2.0))  # exy >= 0
        sc = vxy / exy if exy > 0.0 else 0.0
        accel = f * (p.max_accel_down_m_s2 if ez > 0.0 else p.max_accel_up_m_s2)
        lin = accel / kk
        aez = abs(ez)
        vz = kp * ez if aez <= lin else math.copysign(math.sqrt(2.0 * accel * (aez - lin / 2.0)), ez)
        return (ex * sc, ey * sc, vz)

    def _clamp_speed(self, vx: float, vy: float, vz: float) -> Vec3:
        """A velocity (m/s, ENU) within the horizontal speed, climb and descent limits."""
        p = self.params
        return _clamp_xy_z(vx, vy, vz, p.max_speed_xy_m_s, -p.max_descent_m_s, p.max_climb_m_s)

    def _yaw_rate_ref(self, s: Sequence[float], sp: Setpoint | None) -> float:
        """Yaw level: the rate reference psidot_d(n+1) in rad/s (SPEC §5 step 4 with k_yaw)."""
        g = self.gains
        to = g.period_s
        psi = s[10]
        yaw = sp.yaw_rad if sp is not None else None
        rate = sp.yaw_rate_rad_s if sp is not None else None
        if yaw is None and rate is not None:
            self._psi_d = psi  # rate mode: no yaw angle reference to wind up
            return rate
        if yaw is not None:
            t1, hz = self._age_s + to, g.ff_horizon_s
            ff = rate if rate is not None and t1 <= hz else 0.0
            if hz < t1:  # min(t1, hz), as the builtin picks
                t1 = hz
            psi1 = yaw + (rate * t1 if rate is not None else 0.0)
            self._psi_d = psi1 if -_PI < psi1 <= _PI else wrap_pi(psi1)
        else:
            psi1 = self._psi_d
            ff = 0.0
        psi0 = psi1 - ff * to
        d1, d0 = psi1 - psi, psi0 - psi
        if not -_PI < d1 <= _PI:  # wrap_pi's own test, inlined: most errors need no wrapping
            d1 = wrap_pi(d1)
        if not -_PI < d0 <= _PI:
            d0 = wrap_pi(d0)
        return (d1 - g.k_yaw * d0) / to

    # --- shared levels: velocity (50), attitude refs (45)/(46), attitude (48)-(50), (51)/(52) ----------
    def _constants(self) -> tuple[float, ...]:
        """Per-sample constants of the cascade, recomputed when params or gains are replaced."""
        p, g = self.params, self.gains
        if p is self._const_for[0] and g is self._const_for[1]:
            return self._const
        to = g.period_s
        fmax = p.max_thrust_n / p.mass_kg  # specific thrust, m/s^2
        self._const = (
            to,
            g.k_vel,
            g.k_att,
            g.k_rate,
            g.k_yawrate,
            p.g_m_s2 * to,
            p.mass_kg / to,
            p.min_thrust_n,
            p.max_thrust_n,
            p.max_rate_rad_s,
            p.max_yaw_rate_rad_s,
            p.max_ang_acc_rad_s2,
            p.max_yaw_acc_rad_s2,
            (p.g_m_s2 - p.max_accel_down_m_s2) * to,  # b3 range
            min(p.g_m_s2 + p.max_accel_up_m_s2, fmax) * to,
            fmax * to,
            math.tan(p.max_tilt_rad),
            p.max_accel_xy_m_s2 * to,
        )
        self._const_for = (p, g)
        return self._const

    def _cascade(
        self,
        s: Sequence[float],
        vdx: float,
        vdy: float,
        vdz: float,
        vpx: float,
        vpy: float,
        vpz: float,
        ryd: float,
    ) -> tuple[float, float, float, float]:
        _, xd, _, yd, _, zd, ph, phd, th, thd, _, psd = s
        to, kv, ka, kr, kyr, gto, m_to, umin, umax, rmax, yrmax, tmax, ytmax, b3lo, b3hi, bmax, tant, bxy = (
            self._constants()
        )
        # Step 2, eq. (50); b = (a + g e_z) To is the demanded specific force times To.
        b1 = vdx - xd - kv * (vpx - xd)
        b2 = vdy - yd - kv * (vpy - yd)
        b3 = vdz - zd - kv * (vpz - zd) + gto
        lim = self.limits
        if lim:
            # Vertical first, then horizontal by the acceleration, tilt and thrust limits
            # (the tilt of b is the commanded tilt).
            b3 = b3lo if b3 < b3lo else b3hi if b3 > b3hi else b3
            bh_max = b3 * tant
            if bxy < bh_max:
                bh_max = bxy
            rem = bmax * bmax - b3 * b3
            if rem < bh_max * bh_max:
                bh_max = math.sqrt(rem) if rem > 0.0 else 0.0
            bh = math.sqrt(b1 * b1 + b2 * b2)
            if bh > bh_max:
                sc = bh_max / bh
                b1 *= sc
                b2 *= sc
        # Step 3, eqs. (45) and (46) corrected (E22).
        phr = math.atan2(b2, b3)
        thr = math.atan2(-b1, math.sqrt(b2 * b2 + b3 * b3))
        # Step 6, eqs. (51)/(52): u = m a.b / To with a the current thrust axis.
        ct_ = math.cos(th)
        u = m_to * (-math.sin(th) * b1 + ct_ * (math.sin(ph) * b2 + math.cos(ph) * b3))
        # Step 4, eqs. (48)+(49) on phi, theta.
        rdp = (phr - ph - ka * (self._phr - ph)) / to
        rdt = (thr - th - ka * (self._thr - th)) / to
        if lim:
            u = umin if u < umin else umax if u > umax else u
            rdp = -rmax if rdp < -rmax else rmax if rdp > rmax else rdp
            rdt = -rmax if rdt < -rmax else rmax if rdt > rmax else rdt
            ryd = -yrmax if ryd < -yrmax else yrmax if ryd > yrmax else ryd
        # Step 5, eq. (50) on the rates, then tau~ = dr / To.
        tp = (rdp - phd - kr * (self._rdp - phd)) / to
        tt = (rdt - thd - kr * (self._rdt - thd)) / to
        ts = (ryd - psd - kyr * (self._rdy - psd)) / to
        if lim:
            tp = -tmax if tp < -tmax else tmax if tp > tmax else tp
            tt = -tmax if tt < -tmax else tmax if tt > tmax else tt
            ts = -ytmax if ts < -ytmax else ytmax if ts > ytmax else ts
        self._vdx, self._vdy, self._vdz = vdx, vdy, vdz
        self._phr, self._thr = phr, thr
        self._rdp, self._rdt, self._rdy = rdp, rdt, ryd
        self.phi_ref_rad, self.theta_ref_rad = phr, thr
        return (u, tp, tt, ts)
