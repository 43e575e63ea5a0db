"""Launch: every vehicle into its offboard mode, armed and at the take-off altitude.

``Launch(context, landing)``: ``await run()``; a vehicle that refuses lands all that flew and
raises ``FlightAborted`` (exit 3). ``armed_any`` is True from the first arm command on: from then
an abort lands or disarms.
"""

from __future__ import annotations

import asyncio

from gcs_formation.errors import FlightAborted
from gcs_formation.station.context import FlightContext
from gcs_formation.station.landing import Landing
from gcs_formation.vehicles.vehicle import Vehicle


class Launch:
    def __init__(self, context: FlightContext, landing: Landing) -> None:
        self._ctx = context
        self._landing = landing
        self.armed_any = False

    async def run(self) -> None:
        ctx = self._ctx
        ctx.stage_is("arming and take-off")
        results = await asyncio.gather(*(self._one(v) for v in ctx.vehicles), return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        for e in errors:
            if not isinstance(e, Exception):
                raise e
        if errors:
            await self._landing.emergency(str(errors[0]), hold_first=False)
            raise FlightAborted(
                f"before the formation moved: {'; '.join(map(str, errors))}; {self._landing.summary}"
            )
        ctx.status.message(f"fly: all at the take-off altitude ({ctx.mission.takeoff_altitude_m:g} m)")

    async def _one(self, v: Vehicle) -> None:
        """Offboard mode, arm (retried while pre-arm checks refuse), take off; the flavour says
        how (vehicles/flavours.py). Each vehicle climbs as soon as it is armed (an armed vehicle
        left on the ground disarms itself)."""
        cfg, clock = self._ctx.config, self._ctx.clock
        alt = self._ctx.mission.takeoff_altitude_m
        # Wall-clock budgets from simulated ones (rounded: they appear in error messages).
        mode_s = round(clock.wall_s(v.command_budget_s) + 1.0, 1)
        await v.start_offboard(timeout_s=mode_s)  # ArduPilot GUIDED; PX4 setpoints, then OFFBOARD
        self.armed_any = True
        ready_s = round(clock.wall_s(cfg.readiness_timeout_s) + 1.0, 1)
        await v.arm(readiness_timeout_s=ready_s, retry_s=clock.wall_s(1.0))
        climb = cfg.takeoff_timeout_s if cfg.takeoff_timeout_s is not None else 20.0 + 5.0 * alt
        await v.takeoff(alt, timeout_s=round(clock.wall_s(climb) + 1.0, 1))
        await v.wait_mode(v.flavour.offboard_mode, timeout=mode_s)
