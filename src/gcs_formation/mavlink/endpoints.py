"""Connection strings in pymavlink's convention, parsed strictly.

    udpin:HOST:PORT    listen on HOST:PORT; replies go to the last sender (what ArduCopter SITL needs)
    udp:HOST:PORT      the same as udpin
    udpout:HOST:PORT   talk first to HOST:PORT from an ephemeral port
    tcp:HOST:PORT      connect to a TCP server (e.g. SITL's tcp:127.0.0.1:5760)

PORT is 1-65535; a listening string (udpin/udp) may also use 0 for an OS-chosen port (tests).
Anything else raises ``LinkError`` (a ``UserError``) naming the string and what is wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from gcs_formation.mavlink.errors import LinkError

Kind = Literal["udpin", "udpout", "tcp"]

_SCHEMES: dict[str, Kind] = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp"}
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9-]{1,63})*$")
_DOTTED = re.compile(r"^[0-9.]+$")


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string: ``kind`` is udpin/udpout/tcp, ``text`` the string as given."""

    kind: Kind
    host: str
    port: int
    text: str

    @property
    def listens(self) -> bool:
        """True when this side waits for the peer to talk first (udpin)."""
        return self.kind == "udpin"

    def __str__(self) -> str:
        return self.text


def _bad(text: str, why: str) -> LinkError:
    return LinkError(
        f"connection string {text!r}: {why} (expected udpin:HOST:PORT, udpout:HOST:PORT, "
        f"udp:HOST:PORT or tcp:HOST:PORT)"
    )


def _check_host(text: str, host: str) -> None:
    if not host:
        raise _bad(text, "missing host")
    if _DOTTED.match(host):
        octets = host.split(".")
        if len(octets) != 4 or not all(o.isdigit() and int(o) <= 255 and len(o) <= 3 for o in octets):
            raise _bad(text, f"host {host!r} is not an IPv4 address (four numbers 0-255)")
    elif not _HOSTNAME.match(host):
        raise _bad(text, f"host {host!r} is not an IPv4 address or host name")


def parse_connection_string(text: str) -> Endpoint:
    """Parse one connection string (see module docstring) -> ``Endpoint``; raises ``LinkError``."""
    if not isinstance(text, str) or not text.strip():
        raise _bad(str(text), "empty")
    s = text.strip()
    parts = s.split(":")
    scheme = parts[0].lower()
    if scheme not in _SCHEMES:
        raise _bad(text, f"unknown scheme {parts[0]!r}; supported: udpin, udpout, udp, tcp")
    kind = _SCHEMES[scheme]
    if len(parts) == 2:
        raise _bad(text, "missing port" if parts[1] else "missing host and port")
    if len(parts) != 3:
        raise _bad(text, f"{len(parts) - 1} fields after the scheme, need exactly HOST:PORT")
    host, port_text = parts[1], parts[2]
    _check_host(text, host)
    if not port_text:
        raise _bad(text, "missing port")
    if not (port_text.isascii() and port_text.isdigit()):  # str.isdigit accepts "１５" and "²"
        raise _bad(text, f"port {port_text!r} is not a number")
    port = int(port_text)
    low = 0 if kind == "udpin" else 1
    if not low <= port <= 65535:
        raise _bad(text, f"port {port} out of range {low}-65535")
    return Endpoint(kind=kind, host=host, port=port, text=s)


def parse_connection_list(text: str, *, count: int | None = None) -> list[Endpoint]:
    """Comma-separated connection strings (``--vehicles``) -> endpoints, optionally exactly ``count``.

    Each item is checked as ``parse_connection_string``; duplicates are refused because two links
    on one address would steal each other's traffic.
    """
    items = [t.strip() for t in (text or "").split(",")]
    if count is not None and len(items) != count:
        raise LinkError(
            f"--vehicles {text!r}: {len(items)} connection strings, need {count} (comma-separated)"
        )
    endpoints = []
    for i, item in enumerate(items, start=1):
        try:
            endpoints.append(parse_connection_string(item))
        except LinkError as e:
            raise LinkError(f"--vehicles item {i}: {e}") from None
    seen: dict[tuple[str, str, int], str] = {}
    for ep in endpoints:
        key = (ep.kind, ep.host, ep.port)
        if key in seen and not (ep.kind == "udpin" and ep.port == 0):
            raise LinkError(f"--vehicles {text!r}: {ep.text!r} repeats {seen[key]!r}; one link per vehicle")
        seen[key] = ep.text
    return endpoints
