"""The simulated clock: steps every vehicle at To (simulated) and paces that to the wall clock.

Simulated time runs ``speedup`` times faster than the wall clock. The loop computes how many
control periods are due by now, runs them (vehicle logic, physics, telemetry, in that order
for every vehicle and every period), then sleeps until the next one is due, at least
``MIN_SLEEP_S`` so that at high speed-ups the periods run in small batches and sockets are
served between batches. When it falls behind it catches up flat out, at most
``MAX_CATCH_UP_S`` of wall time's worth; beyond that it drops the debt (the simulation then
runs slower than asked) and reports the lag on stderr.

``speedup = inf`` runs flat out (the benchmark), yielding to the event loop between batches.

With ``VECTOR_MIN_VEHICLES`` or more vehicles (or ``vectorise=True``) a period runs in phases
across all vehicles instead of one vehicle after the other: every navigation layer, then every
airframe at once (sitl.fleet.VectorFleet), then every clock, then every vehicle's telemetry
(sitl.telemetry_batch). Vehicles do not interact, so each one's sequence of events is the same.
"""

from __future__ import annotations

import asyncio
import math
import sys
import time
from collections.abc import Callable, Sequence

from sitl.autopilot import NAV_DIVIDER
from sitl.endpoint import VehicleEndpoint
from sitl.fleet import VECTOR_MIN_VEHICLES, VectorFleet
from sitl.telemetry_batch import TelemetryBatch

MIN_SLEEP_S = 0.001
MAX_CATCH_UP_S = 0.5
FLAT_OUT_BATCH = 20


class SimClock:
    """Runs N vehicles on one simulated clock, paced to ``speedup`` x wall time."""

    def __init__(
        self,
        vehicles: Sequence[VehicleEndpoint],
        speedup: float = 1.0,
        report: Callable[[str], None] | None = None,
        vectorise: bool | None = None,
    ) -> None:
        """``vectorise``: step the airframes as one VectorFleet (default: from
        VECTOR_MIN_VEHICLES vehicles on, where it is faster)."""
        if not (speedup > 0.0):
            raise ValueError(f"speed-up {speedup!r} must be > 0")
        self.vehicles = list(vehicles)
        self.speedup = speedup
        self.dt_s = self.vehicles[0].autopilot.dt_s if self.vehicles else 0.01
        self.steps = 0
        self.slips = 0  # times the loop gave up catching up
        self.max_lag_s = 0.0  # worst wall-clock lag seen, s
        self._report = report if report is not None else (lambda s: print(s, file=sys.stderr, flush=True))
        self._last_report = -math.inf
        if vectorise is None:
            vectorise = len(self.vehicles) >= VECTOR_MIN_VEHICLES
        self._aps = [v.autopilot for v in self.vehicles]
        if vectorise and self.vehicles:
            if len({ap._steps for ap in self._aps}) != 1:
                raise ValueError("SimClock: vectorised vehicles must start on the same period")
            self.fleet: VectorFleet | None = VectorFleet([ap.model for ap in self._aps])
        else:
            self.fleet = None
        self.telemetry = TelemetryBatch(self.vehicles, self.fleet) if self.fleet is not None else None
        self._setpoints: list = []

    @property
    def t_s(self) -> float:
        """Simulated seconds since start."""
        return self.steps * self.dt_s

    def step_all(self, n: int) -> None:
        """Run ``n`` control periods of every vehicle, unpaced.

        Nothing is received while they run, so each link's telemetry of these periods goes out
        together (a datagram per link, up to MAX_DATAGRAM_BYTES, in order), after the last one:
        n datagrams become about n x 200 / 1200 (a hovering vehicle's period is ~200 bytes)."""
        vehicles = self.vehicles
        hold = n > 1
        if hold:
            for v in vehicles:
                v.hold = True
        try:
            if self.fleet is not None:
                self._step_fleet(n)
            else:
                # Autopilot.step and VehicleEndpoint.after_step, inlined (every vehicle, every To).
                pairs = [(v, v.autopilot, v.autopilot.model) for v in vehicles]
                for _ in range(n):
                    for v, ap, model in pairs:
                        fresh = ap.pre_step()
                        model.step(ap.setpoint, ap.dt_s, fresh)
                        ap.post_step()
                        if v.housekeeping():
                            v.send_due(v.due_jobs(), None)
                self.steps += n
        finally:
            if hold:
                for v in vehicles:
                    v.hold = False
                    v.flush()

    def _step_fleet(self, n: int) -> None:
        aps = self._aps
        fleet = self.fleet
        send = self.telemetry.send
        dt = self.dt_s
        try:
            for _ in range(n):
                fresh = [ap.pre_step() for ap in aps]
                sps = [ap.setpoint for ap in aps]
                # Setpoints change on navigation ticks, and to None when a command disarms.
                if sps != self._setpoints or True in fresh:
                    fleet.step(sps, fresh, dt, publish=False)
                    self._setpoints = sps
                else:
                    fleet.step(None, None, dt, publish=False)
                for ap in aps:
                    ap.post_step()
                send()  # publishes the states itself before a builder that reads them
                # The airframes' states reach the vehicles' objects only for what reads them: the
                # navigation layer (the next period's, on its ticks: the vehicles step in lockstep).
                if aps[0]._steps % NAV_DIVIDER == 0:
                    fleet.publish()
        finally:
            fleet.publish()  # for the message handlers, between runs of periods
        self.steps += n

    async def run(self, stop: asyncio.Event | None = None, until_s: float | None = None) -> None:
        """Run until ``stop`` is set or simulated time reaches ``until_s``."""
        stop = stop if stop is not None else asyncio.Event()
        end_steps = math.inf if until_s is None else round(until_s / self.dt_s)
        if math.isinf(self.speedup):
            while not stop.is_set() and self.steps < end_steps:
                self.step_all(int(min(FLAT_OUT_BATCH, end_steps - self.steps)))
                await asyncio.sleep(0)
            return
        wall_per_step = self.dt_s / self.speedup
        wall0 = time.monotonic()
        base_steps = self.steps
        while not stop.is_set() and self.steps < end_steps:
            now = time.monotonic()
            due = base_steps + int((now - wall0) / wall_per_step) + 1
            n = int(min(due - self.steps, end_steps - self.steps))
            lag_s = (due - self.steps) * wall_per_step
            if lag_s > MAX_CATCH_UP_S:
                # Too far behind: drop the debt instead of sprinting.
                self.slips += 1
                self.max_lag_s = max(self.max_lag_s, lag_s)
                self._lag_report(lag_s)
                n = max(1, int(MAX_CATCH_UP_S / wall_per_step))
                wall0 = now - (n - 1) * wall_per_step
                base_steps = self.steps
            if n > 0:
                self.step_all(n)
            next_wall = wall0 + (self.steps - base_steps) * wall_per_step
            delay = next_wall - time.monotonic()
            await asyncio.sleep(max(delay, MIN_SLEEP_S) if delay > 0 else 0)

    def _lag_report(self, lag_s: float) -> None:
        now = time.monotonic()
        if now - self._last_report >= 10.0:
            self._last_report = now
            self._report(
                f"sitl: behind the wall clock by {lag_s:.2f} s at speed-up {self.speedup:g} "
                f"({len(self.vehicles)} vehicles); running slower than asked"
            )
