"""MAVLink 2 message signing: the key, one forward-only timestamp, and the check of every frame.

The 32-byte secret comes from a file (``fly --signing-key-file FILE``) or the environment
(``GCS_FORMATION_SIGNING_KEY``), never the command line, where ``ps`` shows it. Accepted forms,
as Skybrush's server and MAVProxy take them: 64 hex digits; base64 of 32 bytes; or any other
text, a passphrase, hashed to the secret as MAVProxy's ``signing setup PASSPHRASE`` does
(sha256 of its ASCII bytes), so that MAVProxy with the same passphrase drives the same vehicles.

Signing (MAVLink 2 spec, "Message signing"): a signed frame carries incompat flag 0x01 and 13
bytes after its CRC: link id (1), timestamp (6, units of 10 us since 2015-01-01 UTC) and the first
6 bytes of sha256(secret + header + payload + CRC + link id + timestamp). A receiver accepts a
frame only if the signature matches and its timestamp is newer than the last one of the same
stream (link id, system, component); a new stream may not be more than a minute behind the
receiver's own clock (``MAX_NEW_STREAM_LAG``), which stops replays of old captures.

``SigningState.check`` verifies the signature *before* it records a stream's timestamp:
pymavlink's ``check_signature`` records it first, so one forged frame with a far-future
timestamp would make every genuine frame of that stream "old" after it (a denial of service).
So the station decodes with pymavlink's signing off and checks here.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import os
import string
import time
from dataclasses import dataclass, field
from pathlib import Path

from gcs_formation.errors import UserError

KEY_ENV = "GCS_FORMATION_SIGNING_KEY"
KEY_BYTES = 32
SIGNATURE_LEN = 13  # link id 1, timestamp 6, signature 6
MAVLINK_IFLAG_SIGNED = 0x01
EPOCH_2015_UNIX_S = 1420070400
MAX_NEW_STREAM_LAG = 6_000_000  # 10 us units: one minute (ArduPilot, pymavlink)


def key_from_text(text: str, source: str) -> bytes:
    """The 32-byte secret from ``text`` (hex, base64 or a passphrase); ``source`` names where
    it came from in errors ("file K", "$GCS_FORMATION_SIGNING_KEY")."""
    t = text.strip()
    if not t:
        raise UserError(f"signing key from {source}: empty")
    if len(t) == 64 and all(c in string.hexdigits for c in t):
        return bytes.fromhex(t)
    if len(t) == 44 and t.endswith("="):
        try:
            raw = base64.b64decode(t, validate=True)
        except (binascii.Error, ValueError):
            raw = b""
        if len(raw) == KEY_BYTES:
            return raw
    if not t.isascii() or not t.isprintable():
        raise UserError(
            f"signing key from {source}: neither 64 hex digits, base64 of 32 bytes nor a printable "
            "ASCII passphrase"
        )
    return passphrase_to_key(t)


def passphrase_to_key(passphrase: str) -> bytes:
    """MAVProxy's ``signing setup`` (mavproxy_signing.py passphrase_to_key): sha256 of the ASCII."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def load_key(path: str | None, environ: dict[str, str] | None = None) -> bytes | None:
    """The key from the file ``path`` if given, else from ``$GCS_FORMATION_SIGNING_KEY``, else None.
    A missing, unreadable or malformed file is a one-line ``UserError``."""
    env = os.environ if environ is None else environ
    if path is not None:
        p = Path(path)
        try:
            if not p.is_file():
                raise UserError(
                    f"--signing-key-file {path}: not a file"
                    if p.exists()
                    else f"--signing-key-file {path}: no such file"
                )
            raw = p.read_bytes()[:4097]
        except OSError as e:
            raise UserError(f"--signing-key-file {path}: cannot read it: {e.strerror or e}") from None
        if len(raw) > 4096:
            raise UserError(f"--signing-key-file {path}: over 4 KiB, not a key")
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            raise UserError(
                f"--signing-key-file {path}: not ASCII text (hex, base64 or a passphrase)"
            ) from None
        return key_from_text(text, f"--signing-key-file {path}")
    text = env.get(KEY_ENV)
    if text is None:
        return None
    return key_from_text(text, f"${KEY_ENV}")


def now_10us() -> int:
    """The signing clock: 10 us units since 2015-01-01 UTC."""
    return int((time.time() - EPOCH_2015_UNIX_S) * 100_000)


class SigningClock:
    """One timestamp for every frame the station signs, on every link: never repeats, never goes
    back (a wall clock stepped backwards, or a vehicle's newer clock seen, cannot undo it)."""

    def __init__(self) -> None:
        self._last = now_10us()

    def next(self) -> int:
        self._last = max(self._last + 1, now_10us())
        return self._last

    def saw(self, timestamp: int) -> None:
        """A genuine frame with ``timestamp``: send no older than it (MAVLink spec)."""
        self._last = max(self._last, timestamp)

    @property
    def last(self) -> int:
        return self._last


@dataclass
class SigningCounters:
    """Incoming frames dropped, by why, and accepted signed."""

    signed_ok: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0  # timestamp not newer than the stream's last
    stale: int = 0  # a new stream over a minute behind our clock

    @property
    def rejected(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed + self.stale


def signature_of(key: bytes, frame_without_signature: bytes) -> bytes:
    """The 6 signature bytes over ``frame_without_signature`` (header ... timestamp)."""
    return hashlib.sha256(key + frame_without_signature).digest()[:6]


def is_signed(frame: bytes) -> bool:
    """A MAVLink 2 frame with the signed incompat flag."""
    return len(frame) > 2 and frame[0] == 0xFD and bool(frame[2] & MAVLINK_IFLAG_SIGNED)


@dataclass
class SigningState:
    """The station's view of signing on its links: the key, the shared clock, each stream's last
    timestamp, the counters. ``check`` decides on every received frame."""

    key: bytes
    clock: SigningClock = field(default_factory=SigningClock)
    counters: SigningCounters = field(default_factory=SigningCounters)
    _streams: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def check(self, frame: bytes, src_system: int, src_component: int) -> str | None:
        """None if ``frame`` (one whole MAVLink frame as received) is genuine, else why not:
        "unsigned", "bad signature", "replayed" or "stale". Counts either way."""
        c = self.counters
        if not is_signed(frame) or len(frame) < 12 + SIGNATURE_LEN:
            c.unsigned += 1
            return "unsigned"
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        if not hmac.compare_digest(signature_of(self.key, frame[:-6]), frame[-6:]):
            c.bad_signature += 1
            return "bad signature"
        stream = (link_id, src_system, src_component)
        last = self._streams.get(stream)
        if last is not None and timestamp <= last:
            c.replayed += 1
            return "replayed"
        if last is None and timestamp + MAX_NEW_STREAM_LAG < self.clock.last:
            c.stale += 1
            return "stale"
        self._streams[stream] = timestamp
        self.clock.saw(timestamp)
        c.signed_ok += 1
        return None
