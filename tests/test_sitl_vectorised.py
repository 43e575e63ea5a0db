"""The vectorised airframes (sitl.fleet.VectorFleet) fly as the per-vehicle classes do.

Two identical sets of vehicles fly the same random scenario, one vehicle at a time through
``VehicleModel.step`` (sitl.quadrotor + sitl.tracking, the reference) and all at once through
``VectorFleet.step``; every state, flag and controller memory must agree to ~1e-12 at every
step. Each vehicle gets its own setpoints: position, velocity, acceleration and yaw in every
combination, holds, yaw-rate-only, bursts, junk (rejected), motors off and on again, take-off
from and landing on the ground, parameter changes in flight.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from sitl.fleet import VectorFleet, sqrt_controller_array, wrap_pi_array
from sitl.frames import wrap_pi
from sitl.quadrotor import QuadrotorParams
from sitl.shaper import sqrt_controller
from sitl.tracking import Setpoint
from sitl.vehicle_model import VehicleModel

TO = 0.01


def _initial_states(rng: random.Random, n: int) -> list[list[float] | None]:
    out = []
    for i in range(n):
        if i % 4 == 0:
            out.append(None)  # on the ground at home
            continue
        s = [rng.uniform(-3, 3) for _ in range(12)]
        s[4] = rng.uniform(0.5, 8.0)  # airborne
        for k in (6, 8):
            s[k] = rng.uniform(-0.3, 0.3)
        for k in (7, 9, 11):
            s[k] = rng.uniform(-1.0, 1.0)
        s[10] = rng.uniform(-math.pi, math.pi)
        out.append(s)
    return out


def _vec(rng: random.Random, scale: float) -> tuple[float, float, float]:
    return (rng.uniform(-scale, scale), rng.uniform(-scale, scale), rng.uniform(-scale, scale))


def _setpoint(rng: random.Random, kind: int, t: float) -> Setpoint | None:
    yaw = rng.choice([None, rng.uniform(-4, 4)])
    rate = rng.choice([None, None, rng.uniform(-1, 1)])
    if kind == 0:
        return Setpoint(_vec(rng, 6), _vec(rng, 2), _vec(rng, 2), yaw, rate)
    if kind == 1:
        v = (2 * math.cos(0.5 * t), -math.sin(0.25 * t), 0.3 * math.sin(t))
        return Setpoint(None, v, None, yaw, rate)
    if kind == 2:
        return Setpoint(None, _vec(rng, 3), _vec(rng, 1), yaw, rate)
    if kind == 3:
        return Setpoint(_vec(rng, 10), None, None, yaw, rate)
    if kind == 4:
        return Setpoint(None, None, None, yaw, rate)  # hold (with or without a heading)
    if kind == 5:
        return Setpoint(None, None, None, None, rng.uniform(-1, 1))  # yaw rate only: hold + rate
    if kind == 6:
        return Setpoint((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), None, None, None)  # land
    if kind == 7:
        return Setpoint((math.nan, 0.0, 1.0), None, None)  # junk: rejected, the previous one stays
    if kind == 8:
        return Setpoint((0.0, 0.0, 3.0), (0.0, 0.0, 0.5), None)  # take off
    return None  # motors off


def _pair(n: int, seed: int) -> tuple[list[VehicleModel], list[VehicleModel]]:
    rng = random.Random(seed)
    states = _initial_states(rng, n)
    a, b = [], []
    for s in states:
        for out in (a, b):
            m = VehicleModel(yaw0_enu_rad=0.3)
            if s is not None:
                m.quad.set_state(s)
            out.append(m)
    return a, b


def _compare(ref: list[VehicleModel], fleet: VectorFleet, step: int, tol: float) -> float:
    fleet.sync_back()
    worst = 0.0
    for i, m in enumerate(ref):
        q, c = m.quad, m.controller
        fq, fc = fleet.quads[i], fleet.ctrls[i]
        for k, (x, y) in enumerate(zip(q.state, fq.state, strict=True)):
            d = abs(x - y)
            if k == 10:
                d = abs(wrap_pi(x - y))
            worst = max(worst, d / max(1.0, abs(x)))
            assert d <= tol * max(1.0, abs(x)), (step, i, k, x, y)
        assert (q.landed, q.on_ground, q.in_contact) == (fq.landed, fq.on_ground, fq.in_contact), (step, i)
        assert q.last_touchdown_speed_m_s == pytest.approx(fq.last_touchdown_speed_m_s, abs=tol), (step, i)
        assert m.rejected_setpoints == fleet.models[i].rejected_setpoints
        mem = (c._vdx, c._vdy, c._vdz, c._phr, c._thr, c._rdp, c._rdt, c._rdy, c._age_s)
        fmem = (fc._vdx, fc._vdy, fc._vdz, fc._phr, fc._thr, fc._rdp, fc._rdt, fc._rdy, fc._age_s)
        if m._engaged:
            for k, (x, y) in enumerate(zip(mem, fmem, strict=True)):
                # Memories are references the dead-beat levels divide by To: compare relatively.
                assert abs(x - y) <= 1e3 * tol * max(1.0, abs(x)), (step, i, "memory", k, x, y)
    return worst


def _fly(seed: int, n: int = 16, steps: int = 1500) -> float:
    """The random scenario on both paths; the worst relative state difference seen (every step)."""
    ref, vec = _pair(n, seed)
    fleet = VectorFleet(vec)
    rng = random.Random(100 + seed)
    kinds = [rng.randrange(10) for _ in range(n)]
    sps: list[Setpoint | None] = [None] * n
    worst = 0.0
    for step in range(steps):
        t = step * TO
        nav = step % 4 == 0
        if nav:
            for i in range(n):
                if rng.random() < 0.08:
                    kinds[i] = rng.randrange(10)
                # Most vehicles fly; a few kinds re-draw values each tick (streamed setpoints).
                if (kinds[i] in (0, 2) and rng.random() < 0.3) or kinds[i] == 1 or sps[i] is None:
                    sps[i] = _setpoint(rng, kinds[i], t)
                elif kinds[i] == 9:
                    sps[i] = None
        fresh = [nav] * n
        if step % 97 == 5:  # a burst: a second setpoint within the same sample
            fresh = [True] * n
        for i, m in enumerate(ref):
            m.step(sps[i], TO, fresh[i])
        fleet.step(sps if (nav or any(fresh)) else None, fresh, TO)
        if step == 700:  # a parameter set in flight (PARAM_SET SIM_TWR / TRK_K_VEL)
            for m in (ref[3], vec[3]):
                m.set_param("thrust_to_weight", 1.6)
            for m in (ref[5], vec[5]):
                m.set_param("k_vel", 0.8)
        for i, m in enumerate(ref):
            for k, (x, y) in enumerate(zip(m.quad._s, fleet.rows[i], strict=True)):
                d = abs(wrap_pi(x - y)) if k == 10 else abs(x - y)
                worst = max(worst, d / max(1.0, abs(x)))
        if step % 50 == 0 or step == steps - 1:
            _compare(ref, fleet, step, 1e-9)
    landed = [m.quad.landed for m in ref]
    assert any(landed) and not all(landed)  # the scenario had vehicles on the ground and in the air
    return worst


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_vectorised_fleet_is_the_per_vehicle_arithmetic_bit_for_bit(seed, monkeypatch):
    """With the reference's math.hypot replaced by numpy's (the one function whose rounding differs:
    CPython's hypot is correctly rounded, libm's may be 1 ulp off), every state of every vehicle
    at every step is the same double."""
    monkeypatch.setattr(math, "hypot", lambda x, y: float(np.hypot(x, y)))
    assert _fly(seed) == 0.0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_vectorised_fleet_matches_the_per_vehicle_models_on_a_random_scenario(seed):
    """As they run: hypot's last-ulp differences, amplified by the dead-beat levels (1/To^2),
    stay below 1e-10 of the state over 15 s of aggressive flying (measured 5e-12 - 4e-11)."""
    assert _fly(seed) < 1e-10


def test_a_detached_fleet_hands_its_vehicles_back_to_step_on_their_own():
    ref, vec = _pair(6, 7)
    fleet = VectorFleet(vec)
    sp = Setpoint((1.0, 2.0, 3.0), None, None, 0.5)
    for m in ref:
        for _ in range(40):
            m.step(sp, TO, True)
    for _ in range(40):
        fleet.step([sp] * 6, [True] * 6, TO)
    with pytest.raises(RuntimeError, match="VectorFleet"):
        vec[0].step(sp, TO)
    fleet.detach()
    for a, b in zip(ref, vec, strict=True):
        for _ in range(100):
            a.step(sp, TO, False)
            b.step(sp, TO, False)
        assert a.quad.state == pytest.approx(b.quad.state, abs=1e-9)


def test_array_helpers_match_their_scalar_originals():
    rng = random.Random(5)
    xs = [rng.uniform(-20, 20) for _ in range(500)] + [math.pi, -math.pi, 3 * math.pi, 0.0]
    got = wrap_pi_array(np.array(xs))
    assert got.tolist() == [wrap_pi(x) for x in xs]
    es = np.array(xs)
    kp, acc = np.full(len(xs), 3.0), np.full(len(xs), 2.5)
    assert sqrt_controller_array(es, kp, acc).tolist() == [sqrt_controller(e, 3.0, 2.5) for e in xs]


def test_fleet_refuses_unlimited_controllers_and_mixed_physics_steps():
    from sitl.tracking import TrackingController

    m = VehicleModel()
    m.controller = TrackingController(m.params, m.gains, limits=False)
    with pytest.raises(ValueError, match="limited"):
        VectorFleet([m])
    a = VehicleModel(QuadrotorParams(physics_dt_s=0.005))
    with pytest.raises(ValueError, match="physics_dt_s"):
        VectorFleet([a, VehicleModel()])
