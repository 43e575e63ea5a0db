"""The one-vehicle-at-a-time airframe's fast path is its reference arithmetic, bit for bit.

``TrackingController.update`` (limits on) inlines its levels and ``Quadrotor.step`` keeps its
per-step constants (docs/notes-sitl.md, "Speed"). Here two identical sets of vehicles fly the
random scenario of tests/test_sitl_vectorised.py (every kind of setpoint, holds, junk, bursts,
motors off, ground contact, parameter sets in flight): one through ``VehicleModel.step``, the
other through a frozen copy of the code before those changes (below: the plant's step as it
was, and the controller's ``_update_reference``, the level-by-level original). Every state,
flag and controller memory must be the same double (compared as bytes, so signed zeros count)
at every step.
"""

from __future__ import annotations

import math
import random
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M
from test_sitl_vectorised import TO, _pair, _setpoint

from sitl.autopilot import Autopilot
from sitl.flavours import make_flavour
from sitl.frames import Geodetic, wrap_pi
from sitl.readiness import ARDUCOPTER, PX4_SIH
from sitl.tracking import Setpoint, TrackingController
from sitl.vehicle_model import VehicleModel

HOME = Geodetic(-35.363261, 149.165230, 584.0)


# --- the reference: Quadrotor.step / _substep and VehicleModel.step before the fast path -----------
def _ref_quad_step(q, w, dt_s: float) -> None:
    u, tp, tt, ts = w
    if not (math.isfinite(u) and math.isfinite(tp) and math.isfinite(tt) and math.isfinite(ts)):
        raise ValueError(f"Quadrotor.step: input w must be finite, got {tuple(w)!r}")
    if not dt_s > 0.0:
        raise ValueError(f"Quadrotor.step: dt_s must be > 0, got {dt_s!r}")
    p = q.params
    if not p.is_unlimited:
        lo, hi = p.min_thrust_n, p.max_thrust_n
        u = lo if lo > u else u
        u = hi if hi < u else u
        a = p.max_ang_acc_rad_s2
        tp = -a if -a > tp else tp
        tp = a if a < tp else tp
        tt = -a if -a > tt else tt
        tt = a if a < tt else tt
        a = p.max_yaw_acc_rad_s2
        ts = -a if -a > ts else ts
        ts = a if a < ts else ts
    q.last_w = (u, tp, tt, ts)
    if dt_s <= p.physics_dt_s:
        _ref_substep(q, u, tp, tt, ts, dt_s)
        return
    n = math.ceil(dt_s / p.physics_dt_s - 1e-9)
    h = dt_s / n
    for _ in range(n):
        _ref_substep(q, u, tp, tt, ts, h)


def _ref_substep(self, u: float, tp: float, tt: float, ts: float, h: float) -> None:
    p = self.params
    if self._on_ground:
        if u <= p.mass_kg * p.g_m_s2:
            self.last_accel_enu = (0.0, 0.0, 0.0)
            return
        self._on_ground = False
    x, xd, y, yd, z, zd, ph, phd, th, thd, ps, psd = self._s
    um = u / p.mass_kg
    g = p.g_m_s2
    hh = 0.5 * h
    q = 0.125 * h * h
    ph_m = ph + hh * phd + q * tp
    th_m = th + hh * thd + q * tt
    q = 0.5 * h * h
    ph_1 = ph + h * phd + q * tp
    th_1 = th + h * thd + q * tt
    ps_1 = ps + h * psd + q * ts
    sp0, cp0, st0, ct0 = self._sp, self._cp, self._st, self._ct
    spm, cpm, stm, ctm = math.sin(ph_m), math.cos(ph_m), math.sin(th_m), math.cos(th_m)
    sp1, cp1, st1, ct1 = math.sin(ph_1), math.cos(ph_1), math.sin(th_1), math.cos(th_1)
    ax0, ay0, az0 = -um * st0, um * ct0 * sp0, um * ct0 * cp0 - g
    axm, aym, azm = -um * stm, um * ctm * spm, um * ctm * cpm - g
    ax1, ay1, az1 = -um * st1, um * ct1 * sp1, um * ct1 * cp1 - g
    h6 = h / 6.0
    hq = h * h6
    x += h * xd + hq * (ax0 + 2.0 * axm)
    y += h * yd + hq * (ay0 + 2.0 * aym)
    z += h * zd + hq * (az0 + 2.0 * azm)
    xd += h6 * (ax0 + 4.0 * axm + ax1)
    yd += h6 * (ay0 + 4.0 * aym + ay1)
    zd += h6 * (az0 + 4.0 * azm + az1)
    if ps_1 > math.pi or ps_1 <= -math.pi:
        ps_1 = wrap_pi(ps_1)
    self._s = [x, xd, y, yd, z, zd, ph_1, phd + h * tp, th_1, thd + h * tt, ps_1, psd + h * ts]
    self._sp, self._cp, self._st, self._ct = sp1, cp1, st1, ct1
    self.last_accel_enu = (ax1, ay1, az1)
    if z <= 0.0 and (z < 0.0 or zd <= 0.0):
        if um * ct1 * cp1 < p.rest_thrust_ratio * g:
            self._touch_down()
            return
        if not self._contact:
            self.last_touchdown_speed_m_s = math.sqrt(xd * xd + yd * yd + zd * zd)
            self._contact = True
        s = self._s
        s[4] = s[5] = 0.0
        self.last_accel_enu = (ax1, ay1, 0.0)
    else:
        self._contact = False
        if self._landed and z >= p.landed_clear_m:
            self._landed = False


def _ref_model_step(m: VehicleModel, setpoint: Setpoint | None, dt_s: float, fresh: bool = True) -> None:
    q = m.quad
    if setpoint is None:
        m._engaged = False
        _ref_quad_step(q, (0.0, 0.0, 0.0, 0.0), dt_s)
        return
    state = q._s
    if not m._engaged:
        m.controller.reset(state)
        m._engaged = True
        fresh = True
    if fresh and not m.controller.set_setpoint(setpoint):
        m.rejected_setpoints += 1
    _ref_quad_step(q, m.controller._update_reference(state), dt_s)


# --- comparison ---------------------------------------------------------------------------------
def _bits(*values) -> bytes:
    out = []
    for v in values:
        if v is None:
            out.append(b"N")
        elif isinstance(v, tuple):
            out.append(b"(" + _bits(*v) + b")")
        elif isinstance(v, bool):
            out.append(b"T" if v else b"F")
        else:
            out.append(struct.pack("<d", v))
    return b"".join(out)


def _snapshot(m: VehicleModel) -> bytes:
    q, c = m.quad, m.controller
    return _bits(
        *q._s, q._sp, q._cp, q._st, q._ct, q.last_w, q.last_accel_enu, q.last_touchdown_speed_m_s,
        q._landed, q._on_ground, q._contact, m._engaged, float(m.rejected_setpoints),
        c._vdx, c._vdy, c._vdz, c._phr, c._thr, c._rdp, c._rdt, c._rdy, c._psi_d, c._age_s,
        c._prev_pos, c._hold, c._acc, c._horizon_s, c._fresh, c.phi_ref_rad, c.theta_ref_rad,
    )  # fmt: skip


def _fly(seed: int, n: int = 16, steps: int = 1500, physics_dt_s: float | None = None) -> int:
    fast, ref = _pair(n, seed)
    if physics_dt_s is not None:  # sub-stepped plants (two sub-steps per control period)
        for m in fast + ref:
            m.set_param("physics_dt_s", physics_dt_s)
    rng = random.Random(100 + seed)
    kinds = [rng.randrange(10) for _ in range(n)]
    sps: list[Setpoint | None] = [None] * n
    compared = 0
    for step in range(steps):
        t = step * TO
        nav = step % 4 == 0
        if nav:
            for i in range(n):
                if rng.random() < 0.08:
                    kinds[i] = rng.randrange(10)
                if (kinds[i] in (0, 2) and rng.random() < 0.3) or kinds[i] == 1 or sps[i] is None:
                    sps[i] = _setpoint(rng, kinds[i], t)
                elif kinds[i] == 9:
                    sps[i] = None
        fresh = nav or step % 97 == 5  # and a burst: a second setpoint within one sample
        for i in range(n):
            fast[i].step(sps[i], TO, fresh)
            _ref_model_step(ref[i], sps[i], TO, fresh)
        if step == 700:  # parameter sets in flight: the cached constants must follow
            for m in (fast[3], ref[3]):
                m.set_param("thrust_to_weight", 1.6)
            for m in (fast[5], ref[5]):
                m.set_param("k_vel", 0.8)
            for m in (fast[6], ref[6]):
                m.set_param("max_speed_xy_m_s", 1.5)
        for i in range(n):
            assert _snapshot(fast[i]) == _snapshot(ref[i]), (seed, step, i)
            compared += 1
    landed = [m.quad.landed for m in ref]
    assert any(landed) and not all(landed)
    return compared


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_fast_scalar_airframe_is_the_reference_bit_for_bit(seed):
    assert _fly(seed) == 16 * 1500


def test_fast_scalar_airframe_with_sub_steps_is_the_reference_bit_for_bit():
    assert _fly(5, n=8, steps=800, physics_dt_s=0.005) == 8 * 800


def test_unlimited_controller_takes_the_reference_path():
    """``limits=False`` (the SPEC vectors' exact formulas) is the level-by-level code itself."""
    a, b = VehicleModel(), VehicleModel()
    for m in (a, b):
        m.controller = TrackingController(m.params, m.gains, limits=False)
        m.quad.set_state([0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0])
    sp = Setpoint((1.0, -2.0, 3.0), (0.1, 0.0, 0.0), None, 0.5)
    for k in range(300):
        a.step(sp, TO, k % 4 == 0)
        _ref_model_step(b, sp, TO, k % 4 == 0)
        assert _snapshot(a) == _snapshot(b), k


@pytest.mark.parametrize(
    ("flavour", "readiness"), [("ardupilot", ARDUCOPTER), ("px4", PX4_SIH), ("ardupilot", None)]
)
def test_readiness_announcements_skip_only_quiet_periods(flavour, readiness):
    """Autopilot._announce returns early until the next stage or pre-arm display is due; with the
    skip defeated before every period the same texts and messages come out at the same periods."""
    aps = []
    for _ in range(2):
        ap = Autopilot(1, make_flavour(flavour), HOME, ready_delay_s=3.0, readiness=readiness)
        ap.params.values["ARMING_CHECK"] = 1.0
        aps.append(ap)
    fast, ref = aps
    prearm = 0
    for step in range(12000):  # 120 s: every stage, and the 30 s reminders while disarmed
        if step == 300 and flavour == "ardupilot":
            for ap in aps:
                ap._set_mode(4)  # GUIDED needs the position estimate: pre-arm failures until then
        if step == 9000:
            for ap in aps:
                ap._last_prearm_display += 0.004  # off the period grid
        ref._quiet_until = -math.inf
        fast.step()
        ref.step()
        assert [_bits_of(m) for m in fast.outbox] == [_bits_of(m) for m in ref.outbox], step
        prearm += sum(b"PreArm" in _bits_of(m) for m in fast.outbox)
        fast.outbox.clear()
        ref.outbox.clear()
        assert fast._last_prearm_display == ref._last_prearm_display
    if readiness is ARDUCOPTER:
        assert prearm >= 1  # the reminder came, at the same period


def test_pre_arm_display_every_period_skips_only_while_armed():
    """With no readiness delays ArduCopter's pre-arm display is due every period: armed it shows
    nothing and _announce skips it; disarmed again it shows at once, as with the skip defeated."""
    aps = []
    for _ in range(2):
        ap = Autopilot(1, make_flavour("ardupilot"), HOME, ready_delay_s=0.0)
        ap.params.values["ARMING_CHECK"] = 1.0
        ap.prearm_failures = lambda: ["Test check"]  # failing checks: texts whenever disarmed
        aps.append(ap)
    fast, ref = aps
    assert fast.readiness.prearm_display_s == 0.0
    shown = []
    for step in range(600):
        for ap in aps:
            if step in (100, 400):
                ap._arm()
            elif step in (300, 500):
                ap._disarm("test")
        ref._quiet_until = -math.inf
        fast.step()
        ref.step()
        assert [_bits_of(m) for m in fast.outbox] == [_bits_of(m) for m in ref.outbox], step
        shown.append(any(b"PreArm" in _bits_of(m) for m in fast.outbox))
        fast.outbox.clear()
        ref.outbox.clear()
    assert shown[:100] == [True] * 100 and not any(shown[100:300]) and all(shown[300:400])
    assert not any(shown[400:500]) and all(shown[500:])


def _bits_of(m) -> bytes:
    return repr(m).encode() if isinstance(m, int) else bytes(m.pack(M.MAVLink(None, 1, 1)))
