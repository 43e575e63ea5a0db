"""Landing: the normal end (LAND all, wait for disarm), the emergency landing (brake and land
every armed vehicle, bounded wait), and where each came down (report.landed_positions_enu_m).
The descent under formation control (PX4) is the mission's last ticks (station/ticks.py); the
vehicles it put down are ``down`` here.

``Landing(context, logbook, params, interrupt)``: ``await land_all(down)`` (raises
``FlightAborted`` when LAND is refused or a vehicle does not disarm); ``await emergency(reason,
hold_first=..., lost=...)`` (never raises); ``summary`` says how the last landing went. A set
``interrupt`` event (a second signal) stops the emergency landing's wait.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Collection

from gcs_formation.errors import FlightAborted
from gcs_formation.station.context import FlightContext
from gcs_formation.station.logbook import Logbook
from gcs_formation.station.params import FlightParams
from gcs_formation.vehicles.vehicle import Vehicle, VehicleError


class Landing:
    def __init__(
        self, context: FlightContext, logbook: Logbook, params: FlightParams, interrupt: asyncio.Event
    ) -> None:
        self._ctx = context
        self._logbook = logbook
        self._params = params
        self._interrupt = interrupt
        self.summary = "the vehicles were told to land"

    async def land_all(self, down: Collection[Vehicle] = ()) -> None:
        """End of the mission: LAND all where they are (vertical descent) but those already
        ``down``, wait for every disarm, put the parameters back."""
        ctx = self._ctx
        ctx.stage = "landing"
        ctx.status.message(f"fly: mission time {ctx.report.mission_time_s:.2f} s: landing all")
        self._logbook.close_tick_logs()
        flying = [v for v in ctx.vehicles if v not in down]
        results = await asyncio.gather(*(v.land() for v in flying), return_exceptions=True)
        errors = [r for r in results if isinstance(r, Exception)]
        if errors:
            await self.emergency("LAND refused", hold_first=False)
            raise FlightAborted(f"landing: {'; '.join(map(str, errors))}; {self.summary}")
        timeout = ctx.clock.wall_s(ctx.config.land_timeout_s) + 2.0
        results = await asyncio.gather(
            *(v.wait_disarmed(timeout=timeout) for v in ctx.vehicles), return_exceptions=True
        )
        errors = [r for r in results if isinstance(r, Exception)]
        self._record_landed()
        if errors:
            raise FlightAborted(
                f"landing: {'; '.join(map(str, errors))} (LAND was accepted; check the vehicles)"
            )
        ctx.status.message("fly: all landed and disarmed")
        await self._params.restore()

    async def emergency(self, reason: str, *, hold_first: bool, lost: Collection[Vehicle] = ()) -> None:
        """Stop now: zero velocity to all, then (brake, but not those ``lost``: not heard from)
        and land every armed vehicle, and wait, bounded, for them to disarm. Never raises;
        ``summary`` says what happened."""
        ctx = self._ctx
        ctx.stage = "emergency landing"
        ctx.status.message(f"fly: {reason}: stopping and landing all")
        self._logbook.close_tick_logs()
        for v in ctx.vehicles:
            if v.system_id is not None:
                with contextlib.suppress(Exception):
                    v.send_velocity_enu((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        wait_s = ctx.clock.wall_s(ctx.config.land_timeout_s) + 2.0

        async def one(v: Vehicle) -> str:
            if v.heartbeat.value is None or not v.armed:
                return f"{v.name} not armed"
            if hold_first and v not in lost:
                with contextlib.suppress(VehicleError):
                    await v.hold()
            try:
                await v.land()
            except VehicleError as e:
                g = v.global_position.value
                if g is not None and g.relative_alt_m < 0.3:  # still on the ground: just disarm
                    with contextlib.suppress(VehicleError):
                        await v.disarm()
                        return f"{v.name} disarmed on the ground"
                return f"{v.name}: LAND not confirmed ({e})"
            try:
                await v.wait_disarmed(timeout=wait_s)
                return f"{v.name} landed"
            except VehicleError:
                return f"{v.name} not disarmed within {wait_s:.0f} s"

        task = asyncio.ensure_future(asyncio.gather(*(one(v) for v in ctx.vehicles), return_exceptions=True))
        sig = asyncio.ensure_future(self._interrupt.wait())
        done, _ = await asyncio.wait({task, sig}, return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            sig.cancel()
            outcomes = [str(r) for r in task.result()]
            await self._params.restore()
        else:  # a second signal: stop waiting (LAND has gone out)
            task.cancel()
            outcomes = ["not waiting for the landing (second signal)"]
        self._record_landed()
        self.summary = "landing: " + ", ".join(outcomes)
        ctx.status.message(f"fly: {self.summary}")

    def _record_landed(self) -> None:
        """Landed: each vehicle's position when it disarmed (else its latest); final: the latest."""
        ctx = self._ctx
        with contextlib.suppress(VehicleError, ValueError):
            latest = ctx.positions()
            ctx.report.final_positions_enu_m = [[round(c, 4) for c in r] for r in latest.tolist()]
            landed = [
                v.disarmed_snapshot.position_enu_m if v.disarmed_snapshot is not None else tuple(row)
                for v, row in zip(ctx.vehicles, latest, strict=True)
            ]
            ctx.report.landed_positions_enu_m = [[round(float(c), 4) for c in r] for r in landed]
