"""Errors a user can fix. The CLI prints them as one line and exits with their code."""


class UserError(Exception):
    """A problem with the user's input (file, key, value, connection string); no traceback."""

    exit_code = 2


class FlightAborted(Exception):
    """The flight was stopped (refusal, link loss, geofence, Ctrl-C) after the vehicles were told to land."""

    exit_code = 3
