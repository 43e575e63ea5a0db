"""N airframes stepped at once: eq. 40 physics and the SPEC §5 tracking controller on numpy arrays.

``sitl.quadrotor.Quadrotor`` and ``sitl.tracking.TrackingController`` are the reference, one
vehicle each, in scalar ``math``. ``VectorFleet`` runs the same arithmetic, in the same order,
on arrays of shape (k, N) with one column per vehicle: ``tests/test_sitl_vectorised.py`` flies
random multi-vehicle scenarios both ways, bit for bit the same when both use numpy's ``hypot``
(CPython's rounds correctly, libm's may be 1 ulp off), within 1e-10 of the state as they run.
What differs:

* branches become masks (``np.where``), and what is rare (a vehicle touching the ground, a
  controller (re)initialised, a hold point latched, a vehicle with its motors off) is done for
  the few vehicles concerned, in scalar code;
* setpoints are accepted by each vehicle's own ``TrackingController.set_setpoint`` (validation,
  acceleration estimate, hold latch: scalar, a few times a second), and the fleet copies what
  it decided into its arrays;
* the state lives in the fleet's arrays while the fleet runs; after every step each vehicle's
  ``Quadrotor`` gets its state row (a list of floats) and its ``landed`` flag back, so
  everything that reads a vehicle (telemetry, the autopilot's logic) reads it as before. The
  rest (contact flags, last input, the controller memories) goes back with ``sync_back``
  (``detach`` does it, and the vehicles can then step on their own again).

Why both: numpy costs ~1 us per array operation whatever the size, and one step is ~250 of
them, so the fleet pays off from ~20 vehicles (``VECTOR_MIN_VEHICLES``); below that the scalar
classes are faster (docs/notes-sitl.md, "Speed").

Frames, units and state order are sitl.quadrotor's (ENU z up; the paper's angles).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import chain

import numpy as np

from sitl.tracking import Setpoint

VECTOR_MIN_VEHICLES = 20  # from this many vehicles the fleet is faster (measured: equal at ~20, 1.5x at 30)

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_ZERO3 = (0.0, 0.0, 0.0)


def wrap_pi_array(a: np.ndarray) -> np.ndarray:
    """sitl.frames.wrap_pi element-wise: angles in (-pi, pi] unchanged, others ``pi - mod(pi - a, 2 pi)``."""
    out = (a <= -_PI) | (a > _PI)
    if not out.any():
        return a
    return np.where(out, _PI - np.mod(_PI - a, _TWO_PI), a)


def sqrt_controller_array(error: np.ndarray, kp: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """sitl.shaper.sqrt_controller element-wise (kp > 0)."""
    linear_dist = accel / (kp * kp)
    ae = np.abs(error)
    far = ae > linear_dist
    out = kp * error
    if far.any():
        with np.errstate(invalid="ignore"):
            f = np.copysign(np.sqrt(2.0 * accel * (ae - linear_dist / 2.0)), error)
        out = np.where(far, f, out)
    return out


class VectorFleet:
    """Steps N ``sitl.vehicle_model.VehicleModel`` at once (see the module docstring).

    ``step(setpoints, fresh, dt_s)`` is N calls of ``VehicleModel.step`` in one: ``setpoints[i]``
    None = motors off. ``setpoints=None`` means every vehicle keeps what it had, none fresh (the
    periods between navigation ticks).
    """

    def __init__(self, models: Sequence) -> None:
        self.models = list(models)
        self.n = n = len(self.models)
        if n == 0:
            raise ValueError("VectorFleet: no vehicles")
        for m in self.models:
            if m._fleet is not None:
                raise ValueError("VectorFleet: a vehicle already belongs to a fleet")
            if not m.controller.limits:
                raise ValueError("VectorFleet: only the limited (flying) controller is vectorised")
        self.quads = [m.quad for m in self.models]
        self.ctrls = [m.controller for m in self.models]
        q = self.quads
        self.S = np.array([qq._s for qq in q], dtype=float).T.copy()  # (12, N)
        self.trig = np.array([(qq._sp, qq._cp, qq._st, qq._ct) for qq in q], dtype=float).T.copy()
        self.on_ground = np.array([qq._on_ground for qq in q], dtype=bool)
        self.contact = np.array([qq._contact for qq in q], dtype=bool)
        self.landed = np.array([qq._landed for qq in q], dtype=bool)
        self.touchdown_speed = np.array([qq.last_touchdown_speed_m_s for qq in q], dtype=float)
        self.last_w = np.array([qq.last_w for qq in q], dtype=float).T.copy()
        self.last_accel = np.array([qq.last_accel_enu for qq in q], dtype=float).T.copy()
        # Controller memories, from each controller (an uninitialised one keeps init False).
        c = self.ctrls
        self.init = np.array([cc._init for cc in c], dtype=bool)
        self.VM = np.array([(cc._vdx, cc._vdy, cc._vdz) for cc in c], dtype=float).T.copy()
        self.AR = np.array([(cc._phr, cc._thr) for cc in c], dtype=float).T.copy()
        self.RM = np.array([(cc._rdp, cc._rdt, cc._rdy) for cc in c], dtype=float).T.copy()
        self.psi_d = np.array([cc._psi_d for cc in c], dtype=float)
        self.has_prev = np.array([cc._prev_pos is not None for cc in c], dtype=bool)
        self._uninit = not self.init.all()  # some controller still to initialise from its state
        self._no_prev = not self.has_prev.all()  # some controller without a previous position
        self.prev = np.array([cc._prev_pos or _ZERO3 for cc in c], dtype=float).T.copy()
        self.age = np.array([cc._age_s for cc in c], dtype=float)
        self.fresh = np.array([cc._fresh for cc in c], dtype=bool)
        self.engaged = np.array([m._engaged for m in self.models], dtype=bool)
        # Setpoint side (per slot, Python lists; arrays rebuilt when one changes).
        self._sp_rows: list[tuple] = [()] * n
        self._need_hold: set[int] = set()
        for i in range(n):
            self._read_setpoint(i)
        self._pack_setpoints()
        self._load_params()
        self.rows: list[list[float]] = self.S.T.tolist()  # each Quadrotor's _s, as last published
        self._stale = False  # S moved on since rows were published
        self._landed_published = self.landed.tolist()
        for i, m in enumerate(self.models):
            m._fleet, m._slot = self, i

    # --- parameters -------------------------------------------------------------------------------
    def _load_params(self) -> None:
        """Per-vehicle constants as arrays (again after a parameter set)."""
        ps = [qq.params for qq in self.quads]
        dts = {p.physics_dt_s for p in ps}
        if len(dts) != 1:
            raise ValueError("VectorFleet: every airframe must have the same physics_dt_s")
        self.physics_dt_s = dts.pop()
        col = lambda vals: np.array(vals, dtype=float)  # noqa: E731
        inf = math.inf
        unl = [p.is_unlimited for p in ps]
        self.mass = col([p.mass_kg for p in ps])
        self.g = col([p.g_m_s2 for p in ps])
        self.weight = col([p.mass_kg * p.g_m_s2 for p in ps])
        self.rest_g = col([p.rest_thrust_ratio * p.g_m_s2 for p in ps])
        self.landed_clear = col([p.landed_clear_m for p in ps])
        # Actuator limits of the plant (u, tau_phi, tau_theta, tau_psi); none for unlimited params.
        lo, hi = [], []
        for p, un in zip(ps, unl, strict=True):
            a, y = p.max_ang_acc_rad_s2, p.max_yaw_acc_rad_s2
            lo.append((-inf,) * 4 if un else (p.min_thrust_n, -a, -a, -y))
            hi.append((inf,) * 4 if un else (p.max_thrust_n, a, a, y))
        self.w_lo = np.array(lo, dtype=float).T.copy()
        self.w_hi = np.array(hi, dtype=float).T.copy()
        # Controller constants (TrackingController._constants and the position loop's).
        cs = [cc._constants() for cc in self.ctrls]
        (
            self.to, self.kv, self.ka, self.kr, self.kyr, self.gto, self.m_to, self.umin, self.umax,
            self.rmax, self.yrmax, self.tmax, self.ytmax, self.b3lo, self.b3hi, self.bmax, self.tant,
            self.bxy,
        ) = (col(v) for v in zip(*cs, strict=True))  # fmt: skip
        self.rate_clip = np.array([self.rmax, self.rmax, self.yrmax])
        self.tau_clip = np.array([self.tmax, self.tmax, self.ytmax])
        self.kr3 = np.array([self.kr, self.kr, self.kyr])
        cp = [cc.params for cc in self.ctrls]
        gs = [cc.gains for cc in self.ctrls]
        self.kp_fb = col([(1.0 - g.k_pos) / g.period_s for g in gs])
        self.fa_xy = col([g.brake_fraction * p.max_accel_xy_m_s2 for p, g in zip(cp, gs, strict=True)])
        self.fa_down = col([g.brake_fraction * p.max_accel_down_m_s2 for p, g in zip(cp, gs, strict=True)])
        self.fa_up = col([g.brake_fraction * p.max_accel_up_m_s2 for p, g in zip(cp, gs, strict=True)])
        self.smax_xy = col([p.max_speed_xy_m_s for p in cp])
        self.s_down = col([-p.max_descent_m_s for p in cp])
        self.s_up = col([p.max_climb_m_s for p in cp])
        self.hv = col([g.ff_horizon_s for g in gs])
        self.k_yaw = col([g.k_yaw for g in gs])
        self.age_cap = col([max(g.ff_horizon_s, g.estimate_max_gap_s) + g.period_s for g in gs])

    def params_changed(self, i: int) -> None:
        """Vehicle ``i`` replaced its params or gains and reset its controller (VehicleModel.set_param)."""
        self._load_params()
        self._reset_memories(i, None)
        self._read_setpoint(i)
        self._pack_setpoints()

    # --- setpoints ----------------------------------------------------------------------------------
    def _read_setpoint(self, i: int) -> None:
        """Copy what controller ``i`` follows (setpoint, acceleration feed-forward, hold) into row i."""
        cc = self.ctrls[i]
        sp = cc._setpoint
        pos = sp.pos_enu if sp is not None else None
        vel = sp.vel_enu if sp is not None else None
        acc = cc._acc
        if pos is None and vel is None:  # hold: the latched stopping point (latched at the next update)
            acc = None
            pos = cc._hold
            if pos is None:
                self._need_hold.add(i)
            hp = True
        else:
            self._need_hold.discard(i)
            hp = pos is not None
        yaw = sp.yaw_rad if sp is not None else None
        rate = sp.yaw_rate_rad_s if sp is not None else None
        hv = vel is not None
        p = pos if pos is not None else _ZERO3
        v = vel if hv else _ZERO3
        a = acc if (hv and acc is not None) else _ZERO3
        self._sp_rows[i] = (
            p[0], p[1], p[2], v[0], v[1], v[2], a[0], a[1], a[2], cc._horizon_s,
            yaw if yaw is not None else 0.0, rate if rate is not None else 0.0,
            hp, hv, yaw is not None, rate is not None,
        )  # fmt: skip

    def _pack_setpoints(self) -> None:
        # (16, N), one conversion for all fields (fromiter over the flattened rows: ~half the time
        # np.array takes to inspect a list of tuples; the same doubles)
        rows = np.fromiter(chain.from_iterable(self._sp_rows), float, 16 * self.n).reshape(self.n, 16).T
        self.P = rows[0:3].copy()
        self.V = rows[3:6].copy()
        self.A = rows[6:9].copy()
        self.ha = rows[9].copy()
        self.yaw = rows[10].copy()
        self.rate = rows[11].copy()
        flags = rows[12:16] != 0.0
        self.HP, self.HV, self.HY, self.HR = flags[0], flags[1], flags[2], flags[3]
        self.all_pos = bool(self.HP.all())
        self.any_pos = self.all_pos or bool(self.HP.any())
        self.HPV = self.HP & self.HV
        self.rate_mode = self.HR & ~self.HY
        self.any_rate_mode = bool(self.rate_mode.any())
        self.all_yaw_rate = bool((self.HY & self.HR).all())

    def _reset_memories(self, i: int, row: Sequence[float] | None) -> None:
        """TrackingController.reset(row) for slot i (the controller object resets itself too)."""
        self.ctrls[i].reset(row)
        self.has_prev[i] = False
        self.VM[:, i] = 0.0
        self.AR[:, i] = 0.0
        self.RM[:, i] = 0.0
        self.psi_d[i] = 0.0
        self.init[i] = False
        self._uninit = self._no_prev = True
        if row is not None:
            self._initialise(i, row)

    def _initialise(self, i: int, s: Sequence[float]) -> None:
        self.VM[:, i] = (s[1], s[3], s[5])
        self.AR[:, i] = (s[6], s[8])
        self.RM[:, i] = (s[7], s[9], s[11])
        self.psi_d[i] = s[10]
        self.init[i] = True

    def _accept(self, setpoints: Sequence[Setpoint | None], fresh: Sequence[bool]) -> None:
        """VehicleModel.step's engagement and setpoint handling, per vehicle (scalar)."""
        models, ctrls = self.models, self.ctrls
        ages = None
        accepted: list[int] = []  # setpoints taken: age 0, fresh
        changed = False
        for i, sp in enumerate(setpoints):
            m = models[i]
            if sp is None:
                if m._engaged:
                    m._engaged = False
                    self.engaged[i] = False
                continue
            fr = fresh[i]
            reset = not m._engaged
            if reset:
                self._reset_memories(i, self._row(i))  # clears the hold point: read again below
                m._engaged = True
                self.engaged[i] = True
                fr = True
            if fr:
                cc = ctrls[i]
                if ages is None:
                    ages = self.age.tolist()
                cc._age_s = ages[i]  # the acceleration estimate needs the gap since the last one
                if cc.set_setpoint(sp):
                    accepted.append(i)
                    self._read_setpoint(i)
                    changed = True
                    continue
                m.rejected_setpoints += 1  # the previous setpoint stays, and so does its age
            if reset:
                self._read_setpoint(i)
                changed = True
        if accepted:
            self.age[accepted] = 0.0
            self.fresh[accepted] = True
        if changed:
            self._pack_setpoints()

    # --- one step -------------------------------------------------------------------------------------
    def step(
        self,
        setpoints: Sequence[Setpoint | None] | None,
        fresh: Sequence[bool] | None,
        dt_s: float,
        publish: bool = True,
    ) -> None:
        """Advance every vehicle by ``dt_s`` (one control period); see the class docstring.

        ``publish=False``: the vehicles' ``landed`` flags are set, their states only by the next
        ``publish()`` (the caller's promise that nothing reads them before)."""
        if setpoints is not None:
            self._accept(setpoints, fresh if fresh is not None else [True] * self.n)
        eng = self.engaged
        all_on = bool(eng.all())
        w = self._control(eng, all_on) if all_on or eng.any() else np.zeros((4, self.n))
        if not all_on:
            w[:, ~eng] = 0.0
        self._physics(w, dt_s)
        self._stale = True
        self._publish_landed()
        if publish:
            self.publish()

    # --- the tracking controller (TrackingController.update for every engaged vehicle) ------------------
    def _control(self, eng: np.ndarray, all_on: bool) -> np.ndarray:
        S = self.S
        if not all_on:  # memories of vehicles with motors off must not move
            saved = (self.VM.copy(), self.AR.copy(), self.RM.copy(), self.psi_d.copy(), self.age.copy(),
                     self.prev.copy(), self.has_prev.copy(), self.fresh.copy())  # fmt: skip
        if self._uninit:
            for i in np.flatnonzero(~self.init & eng):
                self._initialise(int(i), self._row(int(i)))
            self._uninit = not self.init.all()
        if self._need_hold:
            for i in sorted(self._need_hold):
                if eng[i]:
                    hold = self.ctrls[i]._hold_point(self._row(i))
                    self.P[:, i] = hold
                    self._need_hold.discard(i)
                    self._sp_rows[i] = (*hold, *self._sp_rows[i][3:])
        to = self.to
        X = S[0:6:2]
        age = self.age
        vd = self._vel_ref(age + to, X)
        fresh = self.fresh
        if fresh.any():
            prev = self.prev
            if self._no_prev:
                prev = np.where(self.has_prev, prev, X - S[1:6:2] * to)
            back = self._vel_ref(age, prev)
            self.VM = np.where(fresh, back, self.VM)
            self.fresh = np.zeros(self.n, dtype=bool)
        self.prev = X.copy()
        if self._no_prev:
            self.has_prev = np.ones(self.n, dtype=bool)
            self._no_prev = False
        ryd = self._yaw_rate_ref(S[10], age)
        self.age = np.minimum(age + to, self.age_cap)
        w = self._cascade(vd, ryd)
        if not all_on:
            off = ~eng
            for arr, old in zip(
                ("VM", "AR", "RM", "psi_d", "age", "prev", "has_prev", "fresh"), saved, strict=True
            ):
                cur = getattr(self, arr)
                cur[..., off] = old[..., off]
            self._no_prev = not self.has_prev.all()
        return w

    def _vel_ref(self, t: np.ndarray, X: np.ndarray) -> np.ndarray:
        """TrackingController._vel_ref: v_d (3, N) due ``t`` after the setpoint, from positions X (3, N)."""
        to = self.to
        ta = np.minimum(t, self.ha)
        vr = self.V + self.A * ta  # V and A are 0 without a velocity
        if self.any_pos:
            hv = self.hv
            tv = np.minimum(t, hv)
            c = 0.5 * ta * ta + ta * (tv - ta)
            pr = self.P + self.V * tv + self.A * c
            stop = self.HPV & (t > hv)  # a moving position reference has stopped
            if stop.any():
                vr = np.where(stop, 0.0, vr)
            f = self._feedback(pr - vr * to - X)
            vr = vr + f if self.all_pos else np.where(self.HP, vr + f, vr)
        return self._clamp_speed(vr)

    def _feedback(self, e: np.ndarray) -> np.ndarray:
        """TrackingController._position_feedback with limits (square-root braking curves)."""
        ex, ey, ez = e
        exy = np.hypot(ex, ey)
        kp = self.kp_fb
        vxy = sqrt_controller_array(exy, kp, self.fa_xy)
        with np.errstate(invalid="ignore", divide="ignore"):
            sc = np.where(exy > 0.0, vxy / exy, 0.0)
        vz = sqrt_controller_array(ez, kp, np.where(ez > 0.0, self.fa_down, self.fa_up))
        out = np.empty_like(e)
        np.multiply(ex, sc, out=out[0])
        np.multiply(ey, sc, out=out[1])
        out[2] = vz
        return out

    def _clamp_speed(self, v: np.ndarray) -> np.ndarray:
        """TrackingController._clamp_speed: horizontal norm, then climb and descent limits."""
        h = np.hypot(v[0], v[1])
        over = h > self.smax_xy
        if over.any():
            with np.errstate(invalid="ignore", divide="ignore"):
                sc = np.where(over, self.smax_xy / h, 1.0)
            v = v.copy()
            v[0] *= sc
            v[1] *= sc
        else:
            v = v.copy()
        v[2] = np.minimum(np.maximum(v[2], self.s_down), self.s_up)
        return v

    def _yaw_rate_ref(self, psi: np.ndarray, age: np.ndarray) -> np.ndarray:
        """TrackingController._yaw_rate_ref: psidot_d(n+1) (N,), and the yaw memory."""
        to = self.to
        t1a = age + to
        hv = self.hv
        rate = self.rate
        t1 = np.minimum(t1a, hv)
        if self.all_yaw_rate:  # a heading and a rate for every vehicle (the autopilot's shaper)
            ff = np.where(t1a <= hv, rate, 0.0)
            psi1 = self.yaw + rate * t1
            self.psi_d = wrap_pi_array(psi1)
        else:
            hy = self.HY
            ff = np.where(self.HR & (t1a <= hv), rate, 0.0)
            psi1 = np.where(hy, self.yaw + rate * t1, self.psi_d)
            ff = np.where(hy, ff, 0.0)
            new_psi_d = np.where(hy, wrap_pi_array(psi1), self.psi_d)
            if self.any_rate_mode:
                new_psi_d = np.where(self.rate_mode, psi, new_psi_d)
            self.psi_d = new_psi_d
        psi0 = psi1 - ff * to
        ryd = (wrap_pi_array(psi1 - psi) - self.k_yaw * wrap_pi_array(psi0 - psi)) / to
        if self.any_rate_mode:
            ryd = np.where(self.rate_mode, rate, ryd)
        return ryd

    def _cascade(self, vd: np.ndarray, ryd: np.ndarray) -> np.ndarray:
        """TrackingController._cascade with limits: w (4, N); memories updated."""
        S = self.S
        to = self.to
        xd3 = S[1:6:2]
        b = vd - xd3 - self.kv * (self.VM - xd3)
        b1, b2 = b[0], b[1]
        b3 = np.minimum(np.maximum(b[2] + self.gto, self.b3lo), self.b3hi)
        bh_max = np.minimum(b3 * self.tant, self.bxy)
        rem = self.bmax * self.bmax - b3 * b3
        low = rem < bh_max * bh_max
        if low.any():
            bh_max = np.where(low, np.sqrt(np.maximum(rem, 0.0)), bh_max)
        bh = np.sqrt(b1 * b1 + b2 * b2)
        over = bh > bh_max
        if over.any():
            with np.errstate(invalid="ignore", divide="ignore"):
                sc = np.where(over, bh_max / bh, 1.0)
            b1 = b1 * sc
            b2 = b2 * sc
        ar = np.empty((2, self.n))
        np.arctan2(b2, b3, out=ar[0])
        np.arctan2(-b1, np.sqrt(b2 * b2 + b3 * b3), out=ar[1])
        sp, cp, st, ct = self.trig  # sin/cos of the current phi, theta
        u = self.m_to * (-st * b1 + ct * (sp * b2 + cp * b3))
        ang = S[6:10:2]
        rd = np.empty((3, self.n))
        rd[:2] = (ar - ang - self.ka * (self.AR - ang)) / to
        rd[2] = ryd
        u = np.minimum(np.maximum(u, self.umin), self.umax)
        rc = self.rate_clip
        rd = np.minimum(np.maximum(rd, -rc), rc)
        rates = S[7:12:2]
        tq = (rd - rates - self.kr3 * (self.RM - rates)) / to
        tc = self.tau_clip
        tq = np.minimum(np.maximum(tq, -tc), tc)
        self.VM = vd
        self.AR = ar
        self.RM = rd
        w = np.empty((4, self.n))
        w[0] = u
        w[1:] = tq
        return w

    # --- the plant (Quadrotor.step for every vehicle) ----------------------------------------------------
    def _physics(self, w: np.ndarray, dt_s: float) -> None:
        if not np.isfinite(w).all():
            raise ValueError("VectorFleet: input w must be finite")
        if not dt_s > 0.0:
            raise ValueError(f"VectorFleet.step: dt_s must be > 0, got {dt_s!r}")
        w = np.minimum(np.maximum(w, self.w_lo), self.w_hi)
        self.last_w = w
        pdt = self.physics_dt_s
        n = 1 if dt_s <= pdt else math.ceil(dt_s / pdt - 1e-9)
        h = dt_s / n
        for _ in range(n):
            self._substep(w, h)

    def _substep(self, w: np.ndarray, h: float) -> None:
        S = self.S
        u = w[0]
        tq = w[1:]
        rest = None
        g0 = self.on_ground
        if g0.any():
            rest = g0 & (u <= self.weight)  # resting: the ground carries the rest of the weight
            self.on_ground = rest  # the others lift off
            if not rest.any():
                rest = None
            else:
                s_old = S.copy()
        um = u / self.mass
        g = self.g
        ang = S[6:12:2]
        rate = S[7:12:2]
        hh = 0.5 * h
        q = 0.125 * h * h
        q2 = 0.5 * h * h
        ang1 = ang + h * rate + q2 * tq
        mid = ang[:2] + hh * rate[:2] + q * tq[:2]
        m4 = np.concatenate((mid, ang1[:2]))  # phi_m, theta_m, phi_1, theta_1
        sn = np.sin(m4)
        cs = np.cos(m4)
        sp0, cp0, st0, ct0 = self.trig
        num = -um
        a0 = np.empty((3, self.n))
        am = np.empty((3, self.n))
        a1 = np.empty((3, self.n))
        for a, sp_, cp_, st_, ct_ in ((a0, sp0, cp0, st0, ct0), (am, sn[0], cs[0], sn[1], cs[1]),
                                      (a1, sn[2], cs[2], sn[3], cs[3])):  # fmt: skip
            uc = um * ct_
            np.multiply(num, st_, out=a[0])
            np.multiply(uc, sp_, out=a[1])
            np.multiply(uc, cp_, out=a[2])
            a[2] -= g
        h6 = h / 6.0
        hq = h * h6
        X = S[0:6:2]
        Xd = S[1:6:2]
        newX = X + (h * Xd + hq * (a0 + 2.0 * am))
        newXd = Xd + h6 * (a0 + 4.0 * am + a1)
        newRate = rate + h * tq
        ps1 = ang1[2]
        ang1[2] = wrap_pi_array(ps1)
        S[0:6:2] = newX
        S[1:6:2] = newXd
        S[6:12:2] = ang1
        S[7:12:2] = newRate
        trig = np.empty((4, self.n))
        trig[0] = sn[2]
        trig[1] = cs[2]
        trig[2] = sn[3]
        trig[3] = cs[3]
        self.last_accel = a1
        if rest is not None:
            S[:, rest] = s_old[:, rest]
            trig[:, rest] = self.trig[:, rest]
            a1[:, rest] = 0.0
        self.trig = trig
        z = S[4]
        zd = S[5]
        c = (z <= 0.0) & ((z < 0.0) | (zd <= 0.0))
        if rest is not None:
            c &= ~rest
        if c.any():
            self._ground(np.flatnonzero(c), um, cs)
            moving = ~c if rest is None else ~(c | rest)
        else:
            moving = ~rest if rest is not None else None
        # In the air: no contact; `landed` clears a few cm up.
        if moving is None:
            self.contact[:] = False
            if self.landed.any():
                self.landed &= ~(z >= self.landed_clear)
        else:
            self.contact &= ~moving
            if self.landed.any():
                self.landed &= ~(moving & (z >= self.landed_clear))

    def _ground(self, idx: np.ndarray, um: np.ndarray, cs: np.ndarray) -> None:
        """Quadrotor._substep's ground contact for the vehicles at z <= 0 (scalar; rare)."""
        S = self.S
        for i in idx.tolist():
            um_i = float(um[i])
            ct1, cp1 = float(cs[3, i]), float(cs[2, i])
            s = S[:, i]
            if um_i * ct1 * cp1 < float(self.rest_g[i]):
                if not self.contact[i]:
                    self.touchdown_speed[i] = math.sqrt(s[1] * s[1] + s[3] * s[3] + s[5] * s[5])
                x, y, psi = float(s[0]), float(s[2]), float(s[10])
                S[:, i] = (x, 0.0, y, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, psi, 0.0)
                self.trig[:, i] = (0.0, 1.0, 0.0, 1.0)
                self.on_ground[i] = True
                self.contact[i] = True
                self.landed[i] = True
                continue
            if not self.contact[i]:
                xd, yd, zd = float(s[1]), float(s[3]), float(s[5])
                self.touchdown_speed[i] = math.sqrt(xd * xd + yd * yd + zd * zd)
                self.contact[i] = True
            S[4, i] = 0.0  # skimming: the ground stops the descent only
            S[5, i] = 0.0
            self.last_accel[2, i] = 0.0

    # --- read-outs --------------------------------------------------------------------------------------
    def _row(self, i: int) -> list[float]:
        """Vehicle i's state now (its row of ``rows``, published or not)."""
        return self.S[:, i].tolist()

    def _publish_landed(self) -> None:
        """Each vehicle's Quadrotor gets its ``landed`` flag (read every period, by the autopilot)."""
        landed = self.landed.tolist()
        if landed != self._landed_published:
            for qq, ld in zip(self.quads, landed, strict=True):
                qq._landed = ld
            self._landed_published = landed

    def publish(self) -> None:
        """Each vehicle's Quadrotor gets its state row: what the autopilot's navigation layer, the
        reference telemetry builders and the message handlers read. ``step`` does it, unless told
        not to: sitl.simclock then calls this before any of those runs (converting the (12, N)
        state to lists is ~50 us a period for 100 vehicles, and most periods nobody reads it)."""
        if self._stale:
            rows = self.S.T.tolist()
            self.rows = rows
            for qq, r in zip(self.quads, rows, strict=True):
                qq._s = r
            self._stale = False

    def sync_back(self) -> None:
        """Write everything back into the per-vehicle objects (they can then step on their own)."""
        trig = self.trig.T.tolist()
        for i, (qq, cc) in enumerate(zip(self.quads, self.ctrls, strict=True)):
            qq._s = self._row(i)
            qq._sp, qq._cp, qq._st, qq._ct = trig[i]
            qq._on_ground = bool(self.on_ground[i])
            qq._contact = bool(self.contact[i])
            qq._landed = bool(self.landed[i])
            qq.last_touchdown_speed_m_s = float(self.touchdown_speed[i])
            qq.last_w = tuple(self.last_w[:, i].tolist())
            qq.last_accel_enu = tuple(self.last_accel[:, i].tolist())
            cc._init = bool(self.init[i])
            cc._vdx, cc._vdy, cc._vdz = self.VM[:, i].tolist()
            cc._phr, cc._thr = self.AR[:, i].tolist()
            cc.phi_ref_rad, cc.theta_ref_rad = cc._phr, cc._thr
            cc._rdp, cc._rdt, cc._rdy = self.RM[:, i].tolist()
            cc._psi_d = float(self.psi_d[i])
            cc._prev_pos = tuple(self.prev[:, i].tolist()) if self.has_prev[i] else None
            cc._age_s = float(self.age[i])
            cc._fresh = bool(self.fresh[i])

    def detach(self) -> None:
        """Stop vectorising: state back into the vehicles, which then step on their own again."""
        self.sync_back()
        for m in self.models:
            m._fleet, m._slot = None, -1
