"""pymavlink's MAVLink 2 codec (ardupilotmega dialect), made safe for datagrams and cheap to call.

``parse_buffer`` keeps a partial frame across calls, which is right for a TCP stream but wrong for
UDP, where a datagram is whole or lost: ``decode(data, stream=False)`` drops a truncated tail and
counts it. Bad CRC, bad prefix and truncation are counted in ``bad`` and never raise.

Whole MAVLink 2 frames are read by ``wire.FrameReader`` (the same message objects, without
pymavlink's per-byte parser and Python CRC); the rest of a datagram, if any, goes through
pymavlink's parser as before. Setpoints are packed by hand (``encode_set_position_target_local_ned``,
byte for byte pymavlink's frame, signed when signing is on).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_formation.mavlink import wire
from gcs_formation.mavlink.signing import SigningState

MAVLinkMessage = mavlink2.MAVLink_message
_SETPOINT = mavlink2.MAVLink_set_position_target_local_ned_message
_SETPOINT_PACK = _SETPOINT.unpacker.pack
_SETPOINT_ID, _SETPOINT_CRC_EXTRA = _SETPOINT.id, _SETPOINT.crc_extra


class Codec:
    """Encode with our own (system, component) and sequence; decode with bad-input counting.

    With ``signing`` (mavlink/signing.py) every frame sent is signed with ``link_id`` and the
    shared clock's next timestamp. Decoding never checks signatures (pymavlink's check records a
    stream's timestamp before the signature: ``SigningState.check`` does it, in the link).
    """

    def __init__(
        self,
        system_id: int = 255,
        component_id: int = mavlink2.MAV_COMP_ID_MISSIONPLANNER,
        *,
        signing: SigningState | None = None,
        link_id: int = 0,
    ) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.signing = signing
        if signing is not None:
            s = self.mav.signing
            s.secret_key, s.link_id, s.sign_outgoing = signing.key, link_id & 0xFF, True
        self._rx = mavlink2.MAVLink(None)  # its signing stays off
        # Robust parsing turns bad CRC / bad prefix into MAVLink_bad_data objects instead of raising.
        self._rx.robust_parsing = True
        self._reader = wire.FrameReader(self._rx)
        self.bad = 0
        self.unknown = 0

    def encode(self, msg: MAVLinkMessage) -> bytes:
        """Pack ``msg`` as MAVLink 2 with the next sequence number -> the bytes to send."""
        mav = self.mav
        if self.signing is not None:
            mav.signing.timestamp = self.signing.clock.next()
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF  # pack() does not advance seq (send() would)
        return buf

    def encode_payload(self, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
        """A message packed by the caller (its payload, wire order) as MAVLink 2 with the next
        sequence number, signed as ``encode`` signs -> the bytes to send."""
        mav = self.mav
        if self.signing is not None:
            mav.signing.timestamp = self.signing.clock.next()
        buf = wire.frame(mav, msg_id, crc_extra, payload)
        mav.seq = (mav.seq + 1) & 0xFF
        return buf

    def encode_set_position_target_local_ned(
        self,
        time_boot_ms: int,
        target_system: int,
        target_component: int,
        coordinate_frame: int,
        type_mask: int,
        x: float, y: float, z: float,
        vx: float, vy: float, vz: float,
        afx: float, afy: float, afz: float,
        yaw: float,
        yaw_rate: float,
    ) -> bytes:  # fmt: skip
        """``encode(mav.set_position_target_local_ned_encode(...))`` (the same arguments), the
        same bytes, without building the message object."""
        payload = _SETPOINT_PACK(
            time_boot_ms, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate,
            type_mask, target_system, target_component, coordinate_frame,
        )  # fmt: skip
        return self.encode_payload(_SETPOINT_ID, _SETPOINT_CRC_EXTRA, payload)

    def decode(self, data: bytes, *, stream: bool = False) -> list[MAVLinkMessage]:
        """Bytes -> the good messages in them, in order; bad input is counted in ``bad``.

        ``stream=False`` (UDP): a frame cut short at the end of ``data`` is dropped and counted.
        ``stream=True`` (TCP): it is kept for the next call.
        Messages whose id the dialect does not know are counted in ``unknown`` and dropped.
        """
        rx = self._rx
        if rx.buf_index < len(rx.buf):  # a partial frame from the last piece of a stream: read on with it
            data = bytes(rx.buf[rx.buf_index :]) + data
            self.reset()
        good, bad, unknown, pos = self._reader.read(data)
        if bad:
            self.bad += bad
        if unknown:
            self.unknown += unknown
        if pos == len(data):
            return good
        # Not a whole MAVLink 2 frame from here on: pymavlink's parser, as always.
        for m in rx.parse_buffer(data[pos:]) or []:
            t = m._type
            if t == "BAD_DATA":
                self.bad += 1
            elif t.startswith("UNKNOWN"):
                self.unknown += 1
            else:
                good.append(m)
        if not stream and self._rx.buf_len() > 0:
            self.bad += 1
            self.reset()
        return good

    def reset(self) -> None:
        """Forget any partial frame (the parser's private state in pymavlink 2.4.50)."""
        mav = self._rx
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
