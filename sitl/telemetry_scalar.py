"""The hot telemetry of one vehicle, built straight from its state: the reference's bytes, cheaper.

sitl.telemetry's builders are the reference: each reads the autopilot through its properties
(readiness stages, flavour, clock) and returns constructor arguments, which sitl.wire packs.
GLOBAL_POSITION_INT and LOCAL_POSITION_NED (25 Hz), ATTITUDE (12.5 Hz) and GPS_RAW_INT (5 Hz),
three quarters of the messages a vehicle streams, are built here instead once the vehicle is
through every readiness stage (where the reference's branches all go one way): the same
operations on the same values in the same order, packed in wire order, so the payloads are the
reference's bytes (``tests/test_sitl_telemetry_scalar.py``). Before that, and for every other
kind, the reference builds them.

What one vehicle at a time (``VehicleEndpoint.send_due``) uses; sitl.telemetry_batch does the
same for a vectorised fleet with numpy.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import wire
from sitl.frames import wrap_pi
from sitl.telemetry import build_payload

if TYPE_CHECKING:
    from sitl.autopilot import Autopilot

M = mavlink
_PI = math.pi
_HALF_PI = math.pi / 2.0  # frames.yaw_enu_to_ned's constant
_sin, _cos, _atan2, _degrees = math.sin, math.cos, math.atan2, math.degrees


def _ned_frd(phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """sitl.quadrotor._ned_frd (attitude_enu_flu, then attitude_enu_flu_to_ned_frd), inlined."""
    st, ct = _sin(theta), _cos(theta)
    dx, dy, dz = -st, ct * _sin(phi), ct * _cos(phi)
    cs, ss = _cos(psi), _sin(psi)
    d1 = cs * dx + ss * dy
    d2 = -ss * dx + cs * dy
    if not -_PI < psi <= _PI:
        psi = wrap_pi(psi)
    yaw = _HALF_PI - psi
    if not -_PI < yaw <= _PI:
        yaw = wrap_pi(yaw)
    return (_atan2(-d2, math.hypot(d1, dz)), -_atan2(d1, dz), yaw)


def _in_wire_order(kind: wire.Kind) -> bool:
    return list(kind.cls.fieldnames) == list(kind.cls.ordered_fieldnames) and not any(kind.cls.array_lengths)


class ScalarTelemetry:
    """One vehicle's hot payloads once it is through its readiness stages (``payload``)."""

    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap
        self.up_s = max(t for _, t in ap.readiness.stages())  # through every stage from then on
        self._ardupilot = ap.flavour.name == "ardupilot"
        self._gps_fix = (6, 121, 200, 10) if self._ardupilot else (3, 80, 120, 12)
        kinds = {
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
        }
        for mid in kinds:
            if not _in_wire_order(wire.kind(mid)):  # pragma: no cover - the dialect's layout
                raise ValueError(f"{wire.kind(mid).name}: fields not in wire order")
        self._gpi_pack = wire.kind(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)._pack
        self._lpn_pack = wire.kind(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)._pack
        self._att_pack = wire.kind(M.MAVLINK_MSG_ID_ATTITUDE)._pack
        self._gps_kind = wire.kind(M.MAVLINK_MSG_ID_GPS_RAW_INT)
        kinds[M.MAVLINK_MSG_ID_GPS_RAW_INT] = self._gps_raw_int
        self.builders = kinds

    def payload(self, msg_id: int, ap: Autopilot) -> bytes | None:
        """``sitl.telemetry.build_payload(msg_id, ap)`` (``ap`` is this vehicle, past ``up_s``)."""
        b = self.builders.get(msg_id)
        return b() if b is not None else build_payload(msg_id, ap)

    # --- the builders: sitl.telemetry's, with every readiness test true ----------------------------
    def _global_position_int(self) -> bytes:
        ap = self.ap
        lat, lon, alt = ap.geodetic()
        rel = alt - ap.home.alt_m
        s = ap.model.quad._s
        vn = round(s[3] * 100.0)
        ve = round(s[1] * 100.0)
        vd = round(-s[5] * 100.0)
        yaw = _HALF_PI - s[10]  # _heading_cdeg: frames.yaw_enu_to_ned
        if not -_PI < yaw <= _PI:
            yaw = wrap_pi(yaw)
        return self._gpi_pack(
            int(ap.t_s * 1000.0) & 0xFFFFFFFF,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            round(rel * 1000.0),
            -32768 if vn < -32768 else 32767 if vn > 32767 else vn,  # _clip_i16
            -32768 if ve < -32768 else 32767 if ve > 32767 else ve,
            -32768 if vd < -32768 else 32767 if vd > 32767 else vd,
            round(_degrees(yaw) * 100.0) % 36000,
        )

    def _local_position_ned(self) -> bytes:
        ap = self.ap
        s = ap.model.quad._s
        return self._lpn_pack(int(ap.t_s * 1000.0) & 0xFFFFFFFF, s[2], s[0], -s[4], s[3], s[1], -s[5])

    def _attitude(self) -> bytes:
        ap = self.ap
        s = ap.model.quad._s
        # sitl.quadrotor.attitude_and_rates_ned_frd, then frames.euler_rates_to_body_frd.
        h = 1e-6
        ph, phd, th, thd, ps, psd = s[6], s[7], s[8], s[9], s[10], s[11]
        r0, p0, y0 = _ned_frd(ph - h * phd, th - h * thd, ps - h * psd)
        r1, p1, y1 = _ned_frd(ph + h * phd, th + h * thd, ps + h * psd)
        r, p, y = _ned_frd(ph, th, ps)
        k = 0.5 / h
        d = r1 - r0
        rr = (d if -_PI < d <= _PI else wrap_pi(d)) * k
        d = p1 - p0
        pr = (d if -_PI < d <= _PI else wrap_pi(d)) * k
        d = y1 - y0
        yr = (d if -_PI < d <= _PI else wrap_pi(d)) * k
        sr, cr = _sin(r), _cos(r)
        sp, cp = _sin(p), _cos(p)
        return self._att_pack(
            int(ap.t_s * 1000.0) & 0xFFFFFFFF,
            r,
            p,
            y,
            rr - yr * sp,
            pr * cr + yr * sr * cp,
            -pr * sr + yr * cr * cp,
        )

    def _gps_raw_int(self) -> bytes:
        ap = self.ap
        fix, eph, epv, sats = self._gps_fix
        lat, lon, alt = ap.geodetic()
        s = ap.model.quad._s
        ve, vn = s[1], s[3]
        gs = math.hypot(ve, vn)
        cog = round(_degrees(_atan2(ve, vn)) * 100.0) % 36000 if gs > 0.2 else 65535
        alt_mm = round(alt * 1000.0)
        args = (
            int(ap.t_s * 1e6), fix, round(lat * 1e7), round(lon * 1e7), alt_mm, eph, epv,
            round(gs * 100.0), cog, sats, alt_mm, 300, 500, 100, 0, 0,
        )  # fmt: skip
        return self._gps_kind.payload(args)
