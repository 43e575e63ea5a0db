"""What every stage of one flight shares (``FlightContext``), and the errors the stages raise.

The stages (station/preflight.py, launch.py, ticks.py, landing.py) each receive this context and
own the rest of their state; station/flight.py composes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs_formation.errors import UserError
from gcs_formation.mavlink import Link
from gcs_formation.mission import Mission, MissionPlan
from gcs_formation.station.clock import MissionClock
from gcs_formation.station.config import FlightConfig
from gcs_formation.station.report import FlightReport
from gcs_formation.station.status import StatusLine, format_status
from gcs_formation.vehicles.vehicle import Vehicle, VehicleError

EXIT_PREFLIGHT = 4


class PreflightFailed(UserError):
    """Something was wrong before anything armed (no heartbeat, bad position, geofence, ...)."""

    exit_code = EXIT_PREFLIGHT


def preflight_failed(what: str) -> PreflightFailed:
    return PreflightFailed(f"preflight: {what}; nothing was armed")


class Abort(Exception):
    """Stop the formation now, brake and land all (geofence, link loss, mode change, separation)."""


@dataclass(eq=False)
class FlightContext:
    """One flight's plan, settings, status line, report and mission clock, and its links and
    vehicles (empty until preflight connects them, in the plan's order). ``stage`` names what
    the flight is doing, for the messages of a fault or a signal."""

    plan: MissionPlan
    names: tuple[str, ...]
    config: FlightConfig
    status: StatusLine
    report: FlightReport
    clock: MissionClock
    links: list[Link] = field(default_factory=list)
    vehicles: list[Vehicle] = field(default_factory=list)
    stage: str = "preflight"

    @property
    def mission(self) -> Mission:
        """What every formation shares (end time, take-off, limits, geofence, origin): the first's."""
        return self.plan.formations[0]

    def stage_is(self, stage: str) -> None:
        self.stage = stage
        self.status.show(format_status(stage, None, None, self.mission.end_s, None, ()), force=True)

    def positions(self) -> np.ndarray:
        """(3k, 3) world ENU m, the latest position of each vehicle (VehicleError before the first)."""
        rows = []
        for v in self.vehicles:
            s = v.snapshot()
            if s is None:
                raise VehicleError(f"{v}: no position in the common frame yet")
            rows.append(s.position_enu_m)
        return np.array(rows, dtype=float)

    def who(self, i: int) -> str:
        """Vehicle i as messages name it: with its system id once connected."""
        return str(self.vehicles[i]) if self.vehicles else self.names[i]
