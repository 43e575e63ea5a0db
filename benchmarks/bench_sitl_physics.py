"""Cost of the emulated airframe (eq. 40 physics + SPEC §5 tracking controller) and its flying figures.

Prints, for 1, 3 and 30 vehicles and no telemetry: microseconds per vehicle per control period
To = 0.01 s (controller + physics), and the implied real-time factor To / (N * cost). Two setpoint
patterns: the ground station's (a velocity setpoint every 5th sample, 20 Hz) and the autopilot's
(a shaped position + velocity + acceleration setpoint every sample). Then the velocity step
response, a 5 m position step, and the lag of the paper's centroid velocity command
(d/dt of (4 sin 0.5t, 4 cos 0.25t)) sent at 20 Hz.

Run: .venv/bin/python benchmarks/bench_sitl_physics.py
"""

from __future__ import annotations

import math
import time

from sitl.quadrotor import Quadrotor, QuadrotorParams
from sitl.tracking import Setpoint, TrackingController, TrackingGains

TO = 0.01


def _centroid(t: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """Paper's centroid path (SPEC §6 phase A) and its derivatives: position, velocity, acceleration (ENU)."""
    pos = (4 * math.sin(0.5 * t), 4 * math.cos(0.25 * t), 2.0)
    vel = (2 * math.cos(0.5 * t), -math.sin(0.25 * t), 0.0)
    acc = (-math.sin(0.5 * t), -0.25 * math.cos(0.25 * t), 0.0)
    return pos, vel, acc


def _fleet(n: int) -> list[tuple[Quadrotor, TrackingController]]:
    p = QuadrotorParams()
    return [
        (Quadrotor(p, [0.0, 2.0, 4.0, 0.0, 2.0 + i, 0.0, 0, 0, 0, 0, 0, 0]), TrackingController(p))
        for i in range(n)
    ]


def time_fleet(n: int, pattern: str, seconds: float = 10.0) -> float:
    """Best of three: microseconds per vehicle per To."""
    steps = round(seconds / TO)
    best = math.inf
    for _ in range(3):
        fleet = _fleet(n)
        t0 = time.perf_counter()
        for k in range(steps):
            t = k * TO
            if pattern == "gcs":
                if k % 5 == 0:
                    sp = Setpoint(vel_enu=_centroid(t)[1])
                    for _, ctrl in fleet:
                        ctrl.set_setpoint(sp)
            else:
                pos, vel, acc = _centroid(t)
                sp = Setpoint(pos, vel, acc, 0.0, 0.0)
                for _, ctrl in fleet:
                    ctrl.set_setpoint(sp)
            for quad, ctrl in fleet:
                quad.step(ctrl.update(quad.state), TO)
        best = min(best, (time.perf_counter() - t0) / (steps * n) * 1e6)
    return best


def time_parts(n: int = 20000) -> tuple[float, float]:
    """(physics step, controller update) in microseconds, airborne."""
    p = QuadrotorParams()
    quad = Quadrotor(p, [0.0, 1.0, 0.0, 0.5, 1e4, 0.0, 0.1, 0.0, -0.1, 0.0, 0.3, 0.0])
    w = (p.weight_n / math.cos(0.1) ** 2, 0.0, 0.0, 0.0)
    t0 = time.perf_counter()
    for _ in range(n):
        quad.step(w, TO)
    phys = (time.perf_counter() - t0) / n * 1e6
    ctrl = TrackingController(p)
    ctrl.set_setpoint(Setpoint(vel_enu=(1.0, 0.5, 0.0)))
    s = quad.state
    t0 = time.perf_counter()
    for _ in range(n):
        ctrl.update(s)
    return phys, (time.perf_counter() - t0) / n * 1e6


def fly(setpoint_at, seconds: float, state0: list[float], rate_hz: float = 100.0, gains=None) -> list:
    p = QuadrotorParams()
    quad, ctrl = Quadrotor(p, state0), TrackingController(p, gains)
    every = round(1.0 / (rate_hz * TO))
    log = []
    for k in range(round(seconds / TO)):
        if k % every == 0:
            ctrl.set_setpoint(setpoint_at(k * TO))
        quad.step(ctrl.update(quad.state), TO)
        log.append(((k + 1) * TO, quad.state))
    return log


def step_figures(log: list, idx: int, start: float, target: float) -> str:
    span = target - start
    frac = [(t, (s[idx] - start) / span) for t, s in log]
    t10 = next(t for t, f in frac if f >= 0.1)
    t90 = next(t for t, f in frac if f >= 0.9)
    settle = next((t for t, f in reversed(frac) if abs(f - 1.0) > 0.02), 0.0)
    over = max(f for _, f in frac) - 1.0
    return (
        f"rise 10-90 % {t90 - t10:.2f} s (t90 {t90:.2f} s), overshoot {100 * max(over, 0):.2f} %,"
        f" 2 % settling {settle:.2f} s"
    )


def lag_figures(log: list, after: float = 3.0) -> str:
    rows = [(t, s) for t, s in log if t >= after]

    def rms(delay: float) -> float:
        e = 0.0
        for t, s in rows:
            v = _centroid(t - delay)[1]
            e += (s[1] - v[0]) ** 2 + (s[3] - v[1]) ** 2 + (s[5] - v[2]) ** 2
        return math.sqrt(e / len(rows))

    best = min(range(-50, 400), key=lambda ms: rms(ms / 1000))
    return f"lag {best:4d} ms (best-fit delay), RMS velocity error {rms(0.0):.4f} m/s unshifted"


def main() -> None:
    phys, ctrl = time_parts()
    print(f"physics step {phys:.2f} us, controller update {ctrl:.2f} us (one vehicle, airborne)")
    print("vehicles  pattern                     us/vehicle/To  real-time factor")
    for n in (1, 3, 30):
        for pattern, label in (("gcs", "velocity setpoint 20 Hz"), ("shaped", "p+v+a setpoint 100 Hz")):
            us = time_fleet(n, pattern, seconds=10.0 if n < 30 else 3.0)
            print(f"{n:8d}  {label:26s}  {us:12.2f}  {TO / (n * us * 1e-6):14.0f}x")
    hover = [0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    print(
        "velocity step 0.5 m/s:",
        step_figures(fly(lambda t: Setpoint(vel_enu=(0.5, 0, 0)), 3, hover), 1, 0, 0.5),
    )
    print(
        "velocity step 3 m/s:  ",
        step_figures(fly(lambda t: Setpoint(vel_enu=(3, 0, 0)), 3, hover), 1, 0, 3.0),
    )
    print(
        "position step 5 m:    ",
        step_figures(fly(lambda t: Setpoint(pos_enu=(5, 0, 2)), 6, hover), 0, 0, 5.0),
    )
    s0 = [0.0, 2.0, 4.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    print("centroid velocity at 20 Hz (velocity only; default: acceleration estimated from the setpoints):")
    print("   ", lag_figures(fly(lambda t: Setpoint(vel_enu=_centroid(t)[1]), 20, s0, 20.0)))
    print("centroid velocity at 20 Hz, estimate_acc_ff=False (the bare velocity loop, k_vel = 0.9):")
    off = TrackingGains(estimate_acc_ff=False)
    print("   ", lag_figures(fly(lambda t: Setpoint(vel_enu=_centroid(t)[1]), 20, s0, 20.0, off)))
    print("centroid velocity + acceleration at 20 Hz:")
    print(
        "   ",
        lag_figures(fly(lambda t: Setpoint(vel_enu=_centroid(t)[1], acc_enu=_centroid(t)[2]), 20, s0, 20.0)),
    )


if __name__ == "__main__":
    main()
