"""The flight's vehicle parameters: set in preflight, each old value remembered, put back once
the vehicles are down (or when a preflight fails after setting some).

``FlightParams(config, status)``: ``await tune(v)`` -> the drag (1/s) to feed forward for ``v``;
``await restore()``.
"""

from __future__ import annotations

import asyncio

import numpy as np

from gcs_formation.station.config import FlightConfig
from gcs_formation.station.status import StatusLine
from gcs_formation.vehicles.vehicle import Vehicle, VehicleError


class FlightParams:
    def __init__(self, config: FlightConfig, status: StatusLine) -> None:
        self._config = config
        self._status = status
        self._restore: list[tuple[Vehicle, str, float]] = []

    async def tune(self, v: Vehicle) -> float:
        """Set the flight's parameters for this flavour, remembering the old values; returns the
        drag its velocity controller leaves out (PX4 SIH: SIH_KDV / SIH_MASS, fed forward), 1/s."""
        cfg, status = self._config, self._status
        drag = 0.0
        params = dict(cfg.vehicle_params.get(v.flavour.name, {}))
        params.update(v.flavour.failsafe_params(cfg.gcs_loss_timeout_s, cfg.setpoint_timeout_s))
        if cfg.simulator_compensation:
            sim = await v.flavour.simulator_compensation(v)
            drag = sim.drag_1_s
            if sim.drag_1_s:
                status.message(f"fly: {v.name}: drag {sim.drag_1_s:g} 1/s fed forward (SIH_KDV / SIH_MASS)")
            params.update(sim.params)

        async def one(name: str, value: float) -> None:
            try:
                old = await v.get_param(name)
                if float(np.float32(old)) != float(np.float32(value)):
                    await v.set_param(name, value)
                    self._restore.append((v, name, old))
                    status.message(f"fly: {v.name}: {name} = {value:g} for the flight (was {old:g})")
            except VehicleError as e:
                status.message(f"fly: note: {v.name}: {name} not set ({e}); flying with its own value")

        # At once: an autopilot without one of them does not answer, for the whole retry budget.
        await asyncio.gather(*(one(n, x) for n, x in params.items()))
        return drag

    async def restore(self) -> None:
        """Put back what ``tune`` changed (the vehicles are on the ground, disarmed)."""
        restore, self._restore = self._restore, []
        for v, name, old in restore:
            try:
                await v.set_param(name, old)
            except VehicleError as e:
                self._status.message(f"fly: warning: {v.name}: {name} not restored to {old:g}: {e}")
