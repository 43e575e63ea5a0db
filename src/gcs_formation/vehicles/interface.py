"""What an autopilot flavour calls on the vehicle it drives: the narrow side of ``Vehicle``.

The flavours (``flavours.py``) run their command sequences against this Protocol, never against
``vehicle.Vehicle`` itself, so the layering is one way: ``vehicle`` imports ``flavours``, which
imports this module, and neither of these imports ``vehicle``, not even for its type hints.
``Vehicle`` satisfies it structurally (no base class); tests/test_import_layers.py checks that it
offers every member named here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from gcs_formation.mavlink.codec import MAVLinkMessage
from gcs_formation.vehicles.setpoints import Setpoint
from gcs_formation.vehicles.state import GlobalPosition, Latest


class FlavourVehicle(Protocol):
    """The state a flavour reads and the acknowledged commands and setpoint stream it drives."""

    landed_state: Latest[str]
    global_position: Latest[GlobalPosition]
    setpoint_keepalive_hz: float

    @property
    def armed(self) -> bool: ...

    @property
    def mode(self) -> str | None: ...

    def vehicle_time_s(self) -> float | None: ...

    async def command_long(
        self,
        command: int,
        *params: float,
        tries: int | None = None,
        retry_s: float | None = None,
        done: Callable[[], bool] | None = None,
    ) -> MAVLinkMessage | None: ...

    async def set_mode(self, mode: str) -> None: ...

    async def get_param(
        self, name: str, *, tries: int | None = None, retry_s: float | None = None
    ) -> float: ...

    async def here_ned(self, *, timeout_s: float = 5.0) -> tuple[tuple[float, float, float], float]: ...

    async def prime_setpoints(self, count: int = 5) -> None: ...

    def stream_setpoints(self, setpoint: Callable[[float], Setpoint]) -> bool: ...

    def stop_setpoint_keepalive(self) -> None: ...
