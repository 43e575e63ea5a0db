"""The wire: connection strings, asyncio transports, pymavlink codec, the station's heartbeat, .tlog.

Public API: ``Link``, ``LinkCounters``, ``Endpoint``, ``parse_connection_string``,
``parse_connection_list``, ``TlogWriter``, ``mavlink2`` (the pymavlink dialect module, for
constants), and the errors ``LinkError``, ``VehicleError``, ``VehicleTimeout``,
``CommandTimeout``, ``CommandDenied``, ``NotReady``.
"""

from gcs_formation.mavlink.codec import Codec, mavlink2
from gcs_formation.mavlink.endpoints import Endpoint, parse_connection_list, parse_connection_string
from gcs_formation.mavlink.errors import (
    CommandDenied,
    CommandTimeout,
    LinkError,
    NotReady,
    VehicleError,
    VehicleTimeout,
)
from gcs_formation.mavlink.link import Link, LinkCounters
from gcs_formation.mavlink.tlog import TlogWriter

__all__ = [
    "Codec",
    "CommandDenied",
    "CommandTimeout",
    "Endpoint",
    "Link",
    "LinkCounters",
    "LinkError",
    "NotReady",
    "TlogWriter",
    "VehicleError",
    "VehicleTimeout",
    "mavlink2",
    "parse_connection_list",
    "parse_connection_string",
]
