"""The station's side of the live view (``fly --live [HOST:]PORT``): frames from each tick.

`StationLive` starts a `live.LiveView` for the flight's plan, publishes one frame per control tick
(``Ticks.on_tick``: the formations as of now, their references, errors, each link's health and
the separation; schema in ``gcs_formation.live``) and one when the stage changes outside the
mission (preflight, take-off, landing), and stops it when the flight ends. Publishing only keeps
a reference (``LiveView.publish``): a slow browser never slows the tick.
"""

from __future__ import annotations

import time

import numpy as np

from gcs_formation.errors import UserError
from gcs_formation.formation import inverse
from gcs_formation.formation.avoidance import SeparationStatus
from gcs_formation.live import LiveView, plan_summary
from gcs_formation.station.context import FlightContext
from gcs_formation.station.plan_tick import PlanTick
from gcs_formation.station.status import error_norms
from gcs_formation.station.tick import TickOutput


def parse_live_address(text: str) -> tuple[str, int]:
    """``--live [HOST:]PORT`` -> (host, port); host 127.0.0.1 by default; port 0-65535."""
    host, sep, port_text = text.rpartition(":")
    host = host if sep else "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not host or not 0 <= port <= 65535:
        raise UserError(f"--live {text!r}: expected [HOST:]PORT with PORT 0-65535 (0: any free port)")
    return host, port


class StationLive:
    """One flight's live view: ``await start()``, ``on_tick`` for `Ticks`, ``stage(s)``, ``await stop()``."""

    def __init__(self, context: FlightContext, plan_tick: PlanTick, host: str, port: int) -> None:
        self._ctx = context
        self._plan_tick = plan_tick
        self.view = LiveView(host, port, plan=plan_summary(context.plan))
        self._frame: dict | None = None

    async def start(self) -> str:
        """Listen; the page's URL. A port that cannot be bound is a UserError (exit 2)."""
        try:
            await self.view.start()
        except OSError as e:
            raise UserError(
                f"--live: cannot listen on {self.view.host}:{self.view.port}: {e.strerror or e}"
            ) from None
        return self.view.url

    async def stop(self) -> None:
        await self.view.stop()

    def stage(self, stage: str) -> None:
        """A frame for a stage outside the ticks (the last formations kept, if any)."""
        last = self._frame or {"t": None, "phase": None, "formations": [], "separation": None}
        self.view.publish({**last, "stage": stage, "links": self._links()})

    def on_tick(
        self, t: float, x_now: np.ndarray, outs: list[TickOutput], sep: SeparationStatus | None
    ) -> None:
        names = self._ctx.plan.formation_names
        formations = []
        for f, out in enumerate(outs):
            err = out.error
            formations.append(
                {
                    "name": names[f],
                    "positions_enu": x_now[3 * f : 3 * f + 3].tolist(),
                    "reference_enu": inverse(out.reference.q_d).reshape(3, 3).tolist(),
                    "error": err.tolist(),
                    "norms": list(error_norms(err)),
                }
            )
        frame = {
            "t": t,
            "stage": self._ctx.stage,
            "phase": outs[0].reference.phase_name if outs else None,
            "formations": formations,
            "links": self._links(),
            "separation": self._separation(sep if sep is not None else self._plan_tick.separation(x_now)),
        }
        self._frame = frame
        self.view.publish(frame)

    def _links(self) -> list[dict]:
        ctx, now = self._ctx, time.monotonic()
        out = []
        silences = ctx.clock.silences_s(now) if ctx.clock.vehicles else [float("inf")] * len(ctx.vehicles)
        for i, v in enumerate(ctx.vehicles):
            silence = silences[i]
            lost = silence > ctx.config.lost_after_s
            out.append(
                {"name": v.name or ctx.names[i], "silence_s": silence, "state": "LOST" if lost else "ok"}
            )
        return out

    def _separation(self, sep: SeparationStatus | None) -> dict | None:
        if sep is None or sep.closest_pair is None:
            return None
        names, plan = self._ctx.names, self._ctx.plan
        i, j = sep.closest_pair
        obstacle = None if sep.closest_obstacle is None else plan.obstacle_names[sep.closest_obstacle[1]]
        return {
            "min_m": sep.min_separation_m,
            "pair": [names[i], names[j]],
            "clearance_m": sep.min_clearance_m if obstacle is not None else None,
            "obstacle": obstacle,
        }
