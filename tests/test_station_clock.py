"""Mission time from the vehicles' clocks (pure, synthetic timestamps): speed-up, delay-robust
current time, median over vehicles, pause/resume, reboot, silence in simulated seconds."""

from __future__ import annotations

import itertools
import random

import pytest

from gcs_formation.station.clock import MissionClock, VehicleClock

B = 10.0  # simulated seconds per wall second
PERIOD_SIM = 0.04  # telemetry every 40 ms of vehicle time


def feed(clock: MissionClock, t0_wall: float, t1_wall: float, *, rng, boots=(0.0, 3.7, 12.2), skip=()):
    """Telemetry from each vehicle, emitted every PERIOD_SIM of its clock, arriving after a random
    delay (0.1 ms + exponential, mean 0.4 ms, a 5 ms spike now and then); returns the last wall time."""
    events = []
    n0, n1 = int(t0_wall * B / PERIOD_SIM), int(t1_wall * B / PERIOD_SIM)
    for i, boot in enumerate(boots):
        if i in skip:
            continue
        for n in range(n0, n1):
            emitted = n * PERIOD_SIM / B
            delay = 1e-4 + rng.expovariate(1 / 4e-4) + (5e-3 if rng.random() < 0.02 else 0.0)
            events.append((emitted + delay, i, boot + n * PERIOD_SIM))
    events.sort()
    for recv, i, sim in events:
        clock.observe(i, sim, recv)
    return events[-1][0]


def started(seed: int) -> tuple[MissionClock, random.Random, float]:
    """A clock fed 2 s of wall time, started then; (clock, rng, wall time of the start)."""
    rng = random.Random(seed)
    c = MissionClock(3)
    t = feed(c, 0.0, 2.0, rng=rng)
    c.start(t)
    return c, rng, t


def test_the_speedup_and_the_current_vehicle_time_are_measured_despite_delays():
    rng = random.Random(1)
    c = MissionClock(3)
    last = feed(c, 0.0, 3.0, rng=rng)
    assert c.speedup == pytest.approx(B, rel=2e-3)
    for i, boot in enumerate((0.0, 3.7, 12.2)):
        for dt in (0.0, 0.002, 0.0039):
            truth = boot + B * (last + dt)
            # The least-delayed sample wins: within a few ms of vehicle time (a plain "latest
            # sample" estimate is off by B x its delay: up to 55 ms for a 5 ms spike).
            assert abs(c.vehicles[i].now(last + dt) - truth) < 0.006


def test_a_late_datagram_does_not_pull_the_time_back():
    vc = VehicleClock()
    for k in range(200):
        vc.observe(k * 0.04, k * 0.004 + 1e-4)
    before = vc.now(0.8)
    vc.observe(200 * 0.04, 0.8 + 5e-3)  # sent at wall 0.8, 5 ms late
    assert vc.now(0.8 + 5e-3) == pytest.approx(before + B * 5e-3, abs=2e-3)


def test_mission_time_is_the_same_for_vehicles_that_booted_at_different_times():
    c, rng, last = started(2)
    last = feed(c, 2.0, 3.0, rng=rng)
    assert c.elapsed(last) == pytest.approx(B * 1.0, abs=0.05)
    assert c.mission_time(last) == c.elapsed(last)


def test_a_silent_vehicle_neither_stops_nor_moves_mission_time():
    c, rng, t = started(3)
    t = feed(c, 2.0, 2.5, rng=rng, skip={1})  # R2 silent
    assert c.elapsed(t) == pytest.approx(B * 0.5, abs=0.05)
    assert c.silence_s(1, t) == pytest.approx(B * 0.5, abs=0.1)
    assert c.silence_s(0, t) < 0.1
    # Nobody at all: the clocks extrapolate at the measured rate.
    assert c.elapsed(t + 0.2) == pytest.approx(B * 0.7, abs=0.05)


def test_a_rebooted_vehicle_is_reanchored_and_the_median_holds():
    c, rng, t = started(4)
    t = feed(c, 2.0, 2.5, rng=rng)
    e = c.elapsed(t)
    c.observe(2, 0.5, t + 0.001)  # R3's clock restarts near zero
    assert c.vehicles[2].resets == 1
    assert c.elapsed(t + 0.001) == pytest.approx(e + B * 0.001, abs=0.02)


def test_pause_freezes_mission_time_and_resume_continues_from_there():
    c, rng, t = started(5)
    t = feed(c, 2.0, 2.3, rng=rng)
    c.pause(t)
    frozen = c.mission_time(t)
    t = feed(c, 2.3, 2.6, rng=rng)
    assert c.mission_time(t) == frozen and c.paused
    assert c.elapsed(t) == pytest.approx(B * 0.6, abs=0.05)  # elapsed keeps running
    c.resume(t)
    t = feed(c, 2.6, 2.8, rng=rng)
    assert c.mission_time(t) == pytest.approx(frozen + B * 0.2, abs=0.05)


def test_every_pause_is_subtracted_not_just_the_last():
    c, rng, t = started(6)
    e0 = c.mission_time(t)
    edges = [2.0, 2.2, 2.4, 2.5, 2.8, 3.0, 3.1, 3.2]  # wall s: fly, hold, fly, hold, fly, hold, fly
    for k, (a, b) in enumerate(itertools.pairwise(edges)):
        t = feed(c, a, b, rng=rng)
        if k in (0, 2, 4):
            c.pause(t)
        elif k in (1, 3, 5):
            c.resume(t)
    flown = B * (0.2 + 0.1 + 0.2 + 0.1)  # simulated s outside the three holds
    assert c.mission_time(t) - e0 == pytest.approx(flown, abs=0.05)


def test_time_never_goes_back_and_wall_seconds_follow_the_speedup():
    rng = random.Random(6)
    c = MissionClock(3)
    assert c.speedup is None and c.wall_s(5.0) == 5.0  # unknown: 1x
    t = feed(c, 0.0, 2.0, rng=rng)
    c.start(t)
    prev = 0.0
    for k in range(50):
        e = c.elapsed(t + k * 1e-4)
        assert e >= prev
        prev = e
    assert c.wall_s(5.0) == pytest.approx(0.5, rel=2e-3)
    with pytest.raises(RuntimeError):
        MissionClock(3).elapsed(0.0)
