"""The tick on plain floats (station/tick.py, station/plan_tick.py) against the numpy code it replaced:
the same references, commands and log views, bit for bit where the operations are the same (all but
the braking curve's feed-forward, which is exact where eq. 21 rounded), over random states of every
bundled mission, before and after the end, in a controlled descent, saturated, degenerate."""

from __future__ import annotations

import dataclasses
import math
import random
import zlib
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.formation import ControlOutput, direct, inverse, wrap_angle
from gcs_formation.formation.braking import braking_scale
from gcs_formation.formation.priority import saturate
from gcs_formation.mission import Reference, load_plan
from gcs_formation.station.plan_tick import PlanTick
from gcs_formation.station.safety import limit_speed
from gcs_formation.station.tick import Command, FormationTick, TickOutput, _direct_floats

ROOT = Path(__file__).resolve().parents[1]
PLANS = ["paper.toml", "showcase.toml", "fleet-30.toml"]


def _ro(a):
    a.flags.writeable = False
    return a


class OldTick(FormationTick):
    """FormationTick as it was before (commit 2139b60): numpy on every step."""

    def reference(self, t_s: float) -> Reference:
        end = self.mission.end_s
        ref = self.mission.reference(min(t_s, end), min_altitude_m=self._floor)
        if t_s > end:
            z = np.zeros(9)
            ref = Reference(ref.t_s, ref.phase_index, ref.phase_name, ref.q_d, _ro(z), _ro(z.copy()))
        if self._descent is None:
            return ref
        t0, z0, rate, z_end = self._descent
        z = max(z_end, z0 - rate * (t_s - t0))
        q_d, qdot_d, qddot_d = ref.q_d.copy(), ref.qdot_d.copy(), ref.qddot_d.copy()
        q_d[2], qdot_d[2], qddot_d[2] = z, (-rate if z > z_end else 0.0), 0.0
        return Reference(ref.t_s, ref.phase_index, ref.phase_name, _ro(q_d), _ro(qdot_d), _ro(qddot_d))

    def command(self, t_s, x_enu, lookahead_s=0.0) -> Command:
        ref = self.reference(t_s + lookahead_s)
        if self.braking_accel_m_s2 is None:
            out, k = self.controller.step(x_enu, ref.q_d, ref.qdot_d), 1.0
        else:
            out, k = self._braked_step(x_enu, ref)
        v = out.xdot_d.reshape(3, 3).copy()
        a = None
        if self.accel_feedforward:
            a = np.array(ref.qddot_d[0:3], dtype=float) * out.speed_scale
            norm = math.sqrt(float(a @ a))
            if norm > self.max_accel_m_s2:
                a *= self.max_accel_m_s2 / norm
            if self.lead_s:
                v += self.lead_s * a
        clamped = limit_speed(v, self.max_speed_m_s)
        return Command(ref, out, v, a, clamped, k)

    def _braked_step(self, x_enu, ref):
        full = self._free.step(x_enu, ref.q_d, ref.qdot_d)
        ff = self._free.step(x_enu, full.q, ref.qdot_d).xdot_d
        corr = full.xdot_d - ff
        k = braking_scale(corr.reshape(3, 3), self._gain, self.braking_accel_m_s2)
        free = ff + k * corr
        xdot, saturated = saturate(free, self.max_speed_m_s)
        scale = float(np.linalg.norm(xdot) / np.linalg.norm(free)) if saturated else 1.0
        return ControlOutput(xdot, full.q, full.error, full.degenerate, saturated, full.damped, scale), k

    def observe(self, t_s, x_enu, command) -> TickOutput:
        ref = self.reference(t_s)
        q = direct(x_enu)
        err = ref.q_d - q
        err[6:9] = wrap_angle(err[6:9])
        return TickOutput(t_s, ref, q, err, command)


def _same(a, b, what, tol=0.0):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if tol == 0.0:
        np.testing.assert_array_equal(a, b, err_msg=what)
    else:
        np.testing.assert_allclose(a, b, rtol=0, atol=tol, err_msg=what)


def _states(mission, rng: random.Random, n: int):
    """(t, x) near the reference formation (the flight's case), far from it, and degenerate."""
    end = mission.end_s
    for k in range(n):
        t = rng.choice(
            [rng.uniform(0, end), rng.uniform(end, end + 5), 0.0, end] + [p.start_s for p in mission.phases]
        )
        q = np.array(mission.reference(min(t, end), min_altitude_m=mission.min_altitude_m).q_d)
        x = inverse(q) + np.array([rng.gauss(0, rng.choice((0.01, 0.3, 3.0))) for _ in range(9)])
        if k % 17 == 0:
            x[3:6] = x[0:3]  # two vehicles in one place
        elif k % 19 == 0:
            x[6:9] = 2 * x[3:6] - x[0:3]  # collinear
        yield t, x


@pytest.mark.parametrize("plan_name", PLANS)
@pytest.mark.parametrize(
    "kw",
    [
        {"braking_accel_m_s2": 1.0},
        {"braking_accel_m_s2": 1.0, "max_speed_m_s": 0.5},  # mostly saturated
        {"braking_accel_m_s2": None},
        {"braking_accel_m_s2": 2.5, "lead_s": 0.1},
        {"braking_accel_m_s2": 1.0, "accel_feedforward": False},
    ],
)
def test_the_formation_tick_is_the_numpy_ticks(plan_name, kw):
    plan = load_plan(ROOT / "configs" / plan_name)
    rng = random.Random(zlib.crc32(repr((plan_name, sorted(kw.items()))).encode()))
    for m in plan.formations[:3]:
        capped = dataclasses.replace(m, flight_max_accel_m_s2=0.3) if "lead_s" in kw else m
        new, old = FormationTick(capped, **kw), OldTick(capped, **kw)
        for i, (t, x) in enumerate(_states(m, rng, 100)):
            if i == 100:  # the rest in a controlled descent
                assert new.descend(t, 0.5, -0.3) == old.descend(t, 0.5, -0.3)
            for h in (0.0, 0.1):
                a, b = new.reference(t + h), old.reference(t + h)
                assert (a.t_s, a.phase_index, a.phase_name) == (b.t_s, b.phase_index, b.phase_name)
                for f in ("q_d", "qdot_d", "qddot_d"):
                    _same(getattr(a, f), getattr(b, f), f"{f} t={t + h}")
                    assert not getattr(a, f).flags.writeable
                ca, cb = new.command(t, x, h), old.command(t, x, h)
                # eq. 21 at zero error as the centroid's rate: exact where the old code rounded
                tol = 1e-12 if cb.control.degenerate or cb.control.damped else 0.0
                tol = max(tol, 1e-13)  # the general solver rounds its ff
                _same(ca.velocity_enu, cb.velocity_enu, f"velocity t={t} h={h} x={x.tolist()}", tol)
                assert (ca.accel_enu is None) == (cb.accel_enu is None)
                if ca.accel_enu is not None:
                    _same(ca.accel_enu, cb.accel_enu, "accel", 1e-13)
                if (
                    not tol > 1e-13
                ):  # (near the general solver's rounding a row at the limit may go either way)
                    assert ca.clamped == cb.clamped, f"t={t} h={h} x={x.tolist()}"
                assert ca.correction_scale == pytest.approx(cb.correction_scale, abs=1e-12)
                assert ca.control.saturated == cb.control.saturated
                assert ca.control.speed_scale == pytest.approx(cb.control.speed_scale, abs=1e-12)
                oa, ob = new.observe(t, x, ca), old.observe(t, x, cb)
                _same(oa.q, ob.q, f"q x={x.tolist()}")
                _same(oa.error, ob.error, "error")


def test_the_direct_map_on_floats_is_numpys():
    rng = random.Random(3)
    for _ in range(20000):
        x = np.array([rng.uniform(-20, 20) for _ in range(9)])
        if rng.random() < 0.1:
            x[6:9] = x[0:3] + rng.choice((1e-9, 1e-4)) * (x[3:6] - x[0:3])
        q = _direct_floats(x.tolist())
        if q is not None:
            _same(q, direct(x), f"x={x.tolist()}")


def test_the_plan_tick_is_the_formation_ticks_and_the_old_observe():
    plan = load_plan(ROOT / "configs" / "fleet-30.toml")
    pt = PlanTick(plan, braking_accel_m_s2=1.0)
    olds = [OldTick(m, braking_accel_m_s2=1.0, max_speed_m_s=pt.max_speed_m_s) for m in plan.formations]
    rng = random.Random(4)
    for t in (0.0, 3.3, 7.7, 15.0, 19.9, 22.0):
        x = np.concatenate([inverse(o.reference(t).q_d).reshape(3, 3) for o in olds])
        x += np.array([[rng.gauss(0, 0.2) for _ in range(3)] for _ in range(len(x))])
        cmd = pt.command(t, x, 0.1)
        outs = pt.observe(t, x, cmd)
        for f, (o, out) in enumerate(zip(olds, outs, strict=True)):
            ob = o.observe(t, x[3 * f : 3 * f + 3].reshape(9), cmd.formations[f])
            _same(out.q, ob.q, "q")
            _same(out.error, ob.error, "error")
            _same(out.reference.q_d, ob.reference.q_d, "q_d")
