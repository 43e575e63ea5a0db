"""MAVLink 2 message signing of one emulated vehicle, as ArduPilot does it (GCS_Signing.cpp).

ArduPilot, read in libraries/GCS_MAVLink/GCS_Signing.cpp and the C library's
mavlink_helpers.h:

* SETUP_SIGNING (no ack exists) is refused while armed with the STATUSTEXT "ERROR: Won't setup
  signing when armed"; otherwise the key and its initial timestamp are saved and loaded at
  once on every link (``load_signing_key``): the link's timestamp becomes the stored one plus
  60 s, every frame sent is signed, and incoming frames must be signed. A key of 32 zero bytes
  with timestamp 0 turns signing off.
* Unsigned frames (and badly signed ones) are accepted only for RADIO_STATUS and RADIO, and
  on channel 0 (USB on a flight controller, "assumed to be secure"). The emulator has no such
  channel: every link is the network, and none takes unsigned frames.
* A signed frame (incompat flag 0x01, then link id 1 byte, timestamp 6 bytes in 10 us units
  since 2015-01-01, signature 6 bytes) is checked: signature first (sha256 of the key and the
  frame up to the signature, first 6 bytes), then the timestamp, which must be newer than the
  last one of its stream (link id, system id, component id), and for a stream not seen yet at
  most one minute behind the vehicle's own timestamp; at most 16 streams. Only a frame that
  passes both updates the stream and moves the vehicle's timestamp up to its own.
* The timestamp is saved with the key every 30 s (on a HEARTBEAT) and when the real-time
  clock is set from GPS, when the timestamp is raised to the UTC time; at boot the stored
  timestamp plus 60 s is used, so frames from before a restart cannot be replayed.

The emulator differs in three small ways: one timestamp per vehicle, shared by its links
(ArduPilot keeps one per link; the stream table is shared in both), and it never goes back (a
new SETUP_SIGNING moves it to ``initial_timestamp + 60 s`` only if that is ahead); the key
store is a file per vehicle (``--signing-key-file``), written whole and atomically, also on
exit; a damaged key file stops the launcher instead of starting the vehicle unsigned.

This module never touches a socket: sitl.endpoint asks ``check`` about each frame received
and signs what it sends with ``key`` / ``timestamp`` (``next_timestamp``).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
import sys
from pathlib import Path

KEY_BYTES = 32
SIGNATURE_BLOCK_LEN = 13  # link id, timestamp (6), signature (6)
MAVLINK_IFLAG_SIGNED = 0x01
EPOCH_2015_UNIX_S = 1420070400  # signing timestamps count 10 us units from 2015-01-01 UTC
UNITS_PER_S = 100_000
BOOT_MARGIN = 60 * UNITS_PER_S  # load_signing_key: stored timestamp + 1 minute
NEW_STREAM_MAX_LAG = 60 * UNITS_PER_S  # mavlink_signature_check: a new stream's oldest timestamp
MAX_STREAMS = 16  # MAVLINK_MAX_SIGNING_STREAMS
SAVE_INTERVAL_S = 30.0  # save_signing_timestamp: at most every 30 s
ACCEPT_UNSIGNED = frozenset({109, 166})  # RADIO_STATUS, RADIO (accept_unsigned_callback)

# ArduPilot's stored struct SigningKey { uint32_t magic; uint64_t timestamp; uint8_t secret_key[32]; }
SIGNING_KEY_MAGIC = 0x3852FCD1
_RECORD = struct.Struct("<IQ32s")

# Why a frame was dropped (Counters field names in sitl.autopilot).
UNSIGNED = "rx_unsigned"
BAD_SIGNATURE = "rx_bad_signature"
REPLAYED = "rx_replayed"
STALE = "rx_stale"
TOO_MANY_STREAMS = "rx_signing_streams_full"


class KeyFileError(ValueError):
    """A key file that exists but is not a stored signing key (the message names the file)."""


def utc_timestamp(unix_s: float) -> int:
    """A signing timestamp (10 us units since 2015-01-01) for a UNIX time."""
    return max(0, int((unix_s - EPOCH_2015_UNIX_S) * UNITS_PER_S))


def read_key_file(path: Path) -> tuple[bytes, int] | None:
    """(key, stored timestamp) from ArduPilot's 44-byte record, None if the file does not exist."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise KeyFileError(f"signing key file {path}: {e.strerror or e}") from None
    if len(raw) != _RECORD.size:
        raise KeyFileError(f"signing key file {path}: {len(raw)} bytes, expected {_RECORD.size}")
    magic, timestamp, key = _RECORD.unpack(raw)
    if magic != SIGNING_KEY_MAGIC:
        raise KeyFileError(f"signing key file {path}: bad magic 0x{magic:08x}")
    return key, timestamp


def write_key_file(path: Path, key: bytes, timestamp: int) -> None:
    """Write the record whole (temporary file, then rename), readable by its owner only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(_RECORD.pack(SIGNING_KEY_MAGIC, timestamp & 0xFFFFFFFFFFFFFFFF, key))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def frame_is_signed(frame: bytes) -> bool:
    """A MAVLink 2 frame with the signed incompatibility flag (MAVLink 1 cannot be signed)."""
    return len(frame) > 2 and frame[0] == 0xFD and bool(frame[2] & MAVLINK_IFLAG_SIGNED)


class Signing:
    """One vehicle's key, timestamp and stream table; ``store``: its key file (None: memory only)."""

    def __init__(self, store: Path | None = None) -> None:
        self.key: bytes | None = None  # None: signing off
        self.timestamp = 0  # the vehicle's signing clock, 10 us units since 2015
        self.streams: dict[tuple[int, int, int], int] = {}  # (link id, sysid, compid) -> last timestamp
        self.store = store
        self._saved_timestamp: int | None = None  # what the store holds
        self._last_save_s = 0.0
        self._save_error_reported = False
        if store is not None:
            rec = read_key_file(store)
            if rec is not None:
                key, ts = rec
                self._saved_timestamp = ts
                self._load(key, ts)

    @property
    def active(self) -> bool:
        return self.key is not None

    def _load(self, key: bytes, timestamp: int) -> None:
        """load_signing_key: the key in force, the clock at the stored timestamp + 60 s."""
        if timestamp == 0 and not any(key):
            self.key = None  # all zero: signing off
            return
        self.key = bytes(key)
        self.timestamp = max(self.timestamp, timestamp + BOOT_MARGIN)

    def setup(self, key: bytes, initial_timestamp: int) -> None:
        """SETUP_SIGNING (the caller refuses it while armed): save, then use at once.
        OSError if the key cannot be saved; nothing changes then."""
        key = bytes(key)
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key of {len(key)} bytes")
        if self.store is not None:
            write_key_file(self.store, key, initial_timestamp)
            self._saved_timestamp = initial_timestamp
        self._load(key, initial_timestamp)

    def next_timestamp(self) -> int:
        """The timestamp for the next frame sent (mavlink_sign_packet: then one up)."""
        ts = self.timestamp
        self.timestamp = ts + 1
        return ts

    def check(self, frame: bytes, msg_id: int, sysid: int, compid: int) -> str | None:
        """None if the frame is taken, else why not (a Counters field name). Signing off: None."""
        if self.key is None:
            return None
        if not frame_is_signed(frame) or len(frame) < 12 + SIGNATURE_BLOCK_LEN:
            return None if msg_id in ACCEPT_UNSIGNED else UNSIGNED
        why = self._check_signed(frame, sysid, compid)
        if why is not None and msg_id in ACCEPT_UNSIGNED:
            return None  # accept_unsigned_callback also takes a badly signed RADIO_STATUS
        return why

    def _check_signed(self, frame: bytes, sysid: int, compid: int) -> str | None:
        """mavlink_signature_check: signature, then timestamp; the stream moves only if both pass."""
        digest = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, frame[-6:]):
            return BAD_SIGNATURE
        link_id = frame[-SIGNATURE_BLOCK_LEN]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self.streams.get(stream)
        if last is None:
            if len(self.streams) >= MAX_STREAMS:
                return TOO_MANY_STREAMS
            if ts + NEW_STREAM_MAX_LAG < self.timestamp:
                return STALE
        elif ts <= last:
            return REPLAYED
        self.streams[stream] = ts
        if ts > self.timestamp:
            self.timestamp = ts  # our next timestamp is at least this one
        return None

    def utc_update(self, unix_s: float) -> None:
        """update_signing_timestamp (the real-time clock set from GPS): up to UTC, then saved."""
        if self.key is None:
            return
        self.timestamp = max(self.timestamp, utc_timestamp(unix_s))
        self.save()

    def tick(self, now_s: float) -> None:
        """save_signing_timestamp(false): at most every SAVE_INTERVAL_S (simulated s)."""
        if now_s - self._last_save_s < SAVE_INTERVAL_S:
            return
        self._last_save_s = now_s
        self.save()

    def save(self) -> None:
        """Save the timestamp with the key if it moved past the stored one (signing on only)."""
        if self.store is None or self.key is None or self._saved_timestamp is None:
            return
        if self.timestamp <= self._saved_timestamp:
            return
        try:
            write_key_file(self.store, self.key, self.timestamp)
        except OSError as e:
            if not self._save_error_reported:
                self._save_error_reported = True
                print(f"sitl: cannot save the signing timestamp to {self.store}: {e}", file=sys.stderr)
            return
        self._saved_timestamp = self.timestamp
