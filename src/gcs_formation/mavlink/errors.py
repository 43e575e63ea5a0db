"""Errors of the link and of remote vehicles; each message names the vehicle, system id and connection."""

from __future__ import annotations

from gcs_formation.errors import UserError


class LinkError(UserError):
    """A connection string could not be parsed or opened (bad syntax, port in use, refused)."""


class VehicleError(Exception):
    """A remote vehicle did not do what was asked; the message says which vehicle and why."""


class VehicleTimeout(VehicleError):
    """A vehicle state (heartbeat, position, altitude, disarm...) did not arrive in time."""


class CommandTimeout(VehicleError):
    """A command got no COMMAND_ACK (or a parameter no PARAM_VALUE) after all its tries."""


class CommandDenied(VehicleError):
    """A command was acknowledged with a result other than ACCEPTED.

    ``result`` is the MAV_RESULT name (e.g. ``"FAILED"``), ``reason`` the vehicle's STATUSTEXT
    around the refusal (``""`` if it sent none).
    """

    def __init__(self, message: str, *, command: str, result: str, reason: str) -> None:
        super().__init__(message)
        self.command = command
        self.result = result
        self.reason = reason


class NotReady(CommandDenied):
    """A vehicle kept refusing to arm (pre-arm checks) until the readiness timeout; ``result``
    and ``reason`` are those of the last refusal."""
