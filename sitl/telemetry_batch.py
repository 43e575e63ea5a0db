"""Telemetry for many vehicles at once: each message kind built once per period for every vehicle
that sends it, from the fleet's state arrays (sitl.fleet), and sent in one pass.

sitl.telemetry's builders are the reference, one vehicle at a time. Here the four kinds that
make up three quarters of the traffic (GLOBAL_POSITION_INT and LOCAL_POSITION_NED at 25 Hz,
ATTITUDE at 12.5 Hz, GPS_RAW_INT at 5 Hz) are computed for a whole group with numpy, in the
reference's operation order, and their payloads cut from one buffer (sitl.wire.Kind.payloads):
the bytes are the reference's (``tests/test_sitl_wire.py``). ``math.hypot`` stays scalar (per
element): numpy's hypot can differ in the last bit, which the 1e-6 s central differences of the
body rates would magnify into float32 differences. Vehicles not yet through their readiness
stages (a rarer state with more branches), and the other kinds, use the reference builders.

``TelemetryBatch.send`` is ``VehicleEndpoint.after_step`` for every vehicle of a clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import wire
from sitl.endpoint import VehicleEndpoint
from sitl.fleet import VectorFleet, wrap_pi_array
from sitl.frames import WGS84_A_M, WGS84_B_M, WGS84_E2
from sitl.telemetry import build_payload

M = mavlink
_EP2B = WGS84_E2 / (1.0 - WGS84_E2) * WGS84_B_M
_E2A = WGS84_E2 * WGS84_A_M
_ONE_E2 = 1.0 - WGS84_E2
_HALF_PI = math.pi / 2.0
_RAD_TO_DEG = 180.0 / math.pi  # math.degrees(x) == x * (180 / pi), bit for bit


def hypot_exact(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """math.hypot element-wise (correctly rounded, as the scalar reference computes it)."""
    return np.array(list(map(math.hypot, a.tolist(), b.tolist())), dtype=float)


def ecef_to_geodetic_array(x: np.ndarray, y: np.ndarray, z: np.ndarray):
    """sitl.frames.ecef_to_geodetic element-wise: (lat deg, lon deg, h m)."""
    lon = np.arctan2(y, x)
    p = hypot_exact(x, y)
    beta = np.arctan2(z * WGS84_A_M, p * WGS84_B_M)
    lat = np.arctan2(z + _EP2B * np.sin(beta) ** 3, p - _E2A * np.cos(beta) ** 3)
    for _ in range(2):
        slat = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * slat * slat)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    slat, clat = np.sin(lat), np.cos(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * slat * slat)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = np.where(np.abs(clat) > 1e-3, p / clat - n, z / slat - n * _ONE_E2)
    return lat * _RAD_TO_DEG, lon * _RAD_TO_DEG, h


def _ned_frd_array(ph: np.ndarray, th: np.ndarray, ps: np.ndarray):
    """sitl.quadrotor._ned_frd element-wise: ATTITUDE's (roll, pitch, yaw)."""
    st, ct = np.sin(th), np.cos(th)
    dx, dy, dz = -st, ct * np.sin(ph), ct * np.cos(ph)
    cs, ss = np.cos(ps), np.sin(ps)
    d1 = cs * dx + ss * dy
    d2 = -ss * dx + cs * dy
    roll = np.arctan2(-d2, hypot_exact(d1, dz))
    pitch = np.arctan2(d1, dz)
    return roll, -pitch, wrap_pi_array(_HALF_PI - wrap_pi_array(ps))


class TelemetryBatch:
    """Sends every vehicle's due telemetry, building each hot message kind once for all of them."""

    def __init__(self, endpoints: Sequence[VehicleEndpoint], fleet: VectorFleet) -> None:
        self.endpoints = list(endpoints)
        self.fleet = fleet
        aps = [ep.autopilot for ep in self.endpoints]
        # Simulated time from which a vehicle is through every readiness stage.
        self._up_s = {id(ap): max(t for _, t in ap.readiness.stages()) for ap in aps}
        self._all_up_s = max(self._up_s.values(), default=0.0)  # every vehicle through them
        # The whole fleet, slot i = endpoint i (how SimClock builds them): its arrays as they are.
        self._n = len(aps) if all(ap.model._slot == i for i, ap in enumerate(aps)) else -1
        planes = [ap.plane for ap in aps]
        o = np.array([pl._o for pl in planes], dtype=float).T
        sl = np.array([p._sl for p in planes], dtype=float)
        cl = np.array([p._cl for p in planes], dtype=float)
        so = np.array([p._so for p in planes], dtype=float)
        co = np.array([p._co for p in planes], dtype=float)
        self._o = o
        self._so, self._co, self._cl, self._sl = so, co, cl, sl
        self._slco, self._clco, self._slso, self._clso = sl * co, cl * co, sl * so, cl * so
        self._home_alt = np.array([ap.home.alt_m for ap in aps], dtype=float)
        ard = [ap.flavour.name == "ardupilot" for ap in aps]
        self._gps_fix = np.array([(6, 121, 200, 10) if a else (3, 80, 120, 12) for a in ard], dtype=float).T
        self._builders = {
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
        }
        self._slot_of = {id(ep): i for i, ep in enumerate(self.endpoints)}

    def send(self) -> None:
        """After a period of every vehicle: what is due goes out (VehicleEndpoint.after_step)."""
        jobs = []
        need: dict[int, list[VehicleEndpoint]] = {}
        fleet = self.fleet
        for ep in self.endpoints:
            if ep.autopilot.outbox:
                fleet.publish()  # housekeeping builds the queued message ids from the state
            if not ep.housekeeping():
                continue
            js = ep.due_jobs()
            if not js:
                continue
            if ep.signed:
                fleet.publish()  # every message from the reference builders
                ep.send_due(js, None)
                continue
            jobs.append((ep, js))
            mids = js[0][1] if len(js) == 1 else {m for _, due in js for m in due}
            for mid in mids:
                group = need.get(mid)
                if group is None:
                    need[mid] = [ep]
                else:
                    group.append(ep)
        if not jobs:
            return
        payloads: dict[int, dict[int, bytes | None]] = {id(ep): {} for ep, _ in jobs}
        for mid, group in need.items():
            b = self._builders.get(mid)
            if b is not None and len(group) > 1:
                pls = b(group)
            else:
                fleet.publish()  # the reference builders read each vehicle's state
                pls = [build_payload(mid, ep.autopilot) for ep in group]
            for ep, p in zip(group, pls, strict=True):
                payloads[id(ep)][mid] = p
        for ep, js in jobs:
            ep.send_due(js, payloads[id(ep)])

    # --- the batch builders: payloads for a group, the reference for vehicles not yet up ----------------
    def _split(self, group: list[VehicleEndpoint], mid: int):
        """(indices in group of vehicles through their readiness, their fleet slots, their t_s);
        the others' payloads filled in from the reference builder. When the group is the whole
        fleet and all are through (what a hovering fleet sends), the slots are ``slice(None)``:
        the builders read the fleet's arrays as they are, no gather."""
        ts_all = [ep.autopilot.t_s for ep in group]
        if len(group) == self._n and min(ts_all) >= self._all_up_s:
            return [None] * len(group), range(len(group)), slice(None), np.array(ts_all, dtype=float)
        out: list[bytes | None] = [None] * len(group)
        idx, slots, ts = [], [], []
        up_s = self._up_s
        for j, ep in enumerate(group):
            ap = ep.autopilot
            if ap.t_s >= up_s[id(ap)]:
                idx.append(j)
                slots.append(ap.model._slot)
                ts.append(ap.t_s)
            else:
                self.fleet.publish()
                out[j] = build_payload(mid, ap)
        return out, idx, np.array(slots, dtype=np.intp), np.array(ts, dtype=float)

    @staticmethod
    def _fill(out: list, idx: Sequence[int], payloads: list[bytes]) -> list:
        if len(payloads) == len(out):
            return payloads  # every vehicle of the group (idx is all of them, in order)
        for j, p in zip(idx, payloads, strict=True):
            out[j] = p
        return out

    def _geodetic(self, slots: np.ndarray, s: np.ndarray):
        e, n, u = s[0], s[2], s[4]
        o = self._o[:, slots]
        x = o[0] - self._so[slots] * e - self._slco[slots] * n + self._clco[slots] * u
        y = o[1] + self._co[slots] * e - self._slso[slots] * n + self._clso[slots] * u
        z = o[2] + self._cl[slots] * n + self._sl[slots] * u
        return ecef_to_geodetic_array(x, y, z)

    def _global_position_int(self, group: list[VehicleEndpoint]) -> list:
        mid = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
        out, idx, slots, ts = self._split(group, mid)
        if not idx:
            return out
        s = self.fleet.S[:, slots]
        lat, lon, alt = self._geodetic(slots, s)
        rel = alt - self._home_alt[slots]
        yaw_ned = wrap_pi_array(_HALF_PI - s[10])
        cols = {
            "time_boot_ms": (ts * 1000.0).astype(np.int64) & 0xFFFFFFFF,
            "lat": np.rint(lat * 1e7),
            "lon": np.rint(lon * 1e7),
            "alt": np.rint(alt * 1000.0),
            "relative_alt": np.rint(rel * 1000.0),
            "vx": np.clip(np.rint(s[3] * 100.0), -32768, 32767),
            "vy": np.clip(np.rint(s[1] * 100.0), -32768, 32767),
            "vz": np.clip(np.rint(-s[5] * 100.0), -32768, 32767),
            "hdg": np.mod(np.rint(yaw_ned * _RAD_TO_DEG * 100.0), 36000.0),
        }
        return self._fill(out, idx, wire.kind(mid).payloads(cols, len(idx)))

    def _local_position_ned(self, group: list[VehicleEndpoint]) -> list:
        mid = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        out, idx, slots, ts = self._split(group, mid)
        if not idx:
            return out
        s = self.fleet.S[:, slots]
        cols = {
            "time_boot_ms": (ts * 1000.0).astype(np.int64) & 0xFFFFFFFF,
            "x": s[2],
            "y": s[0],
            "z": -s[4],
            "vx": s[3],
            "vy": s[1],
            "vz": -s[5],
        }
        return self._fill(out, idx, wire.kind(mid).payloads(cols, len(idx)))

    def _attitude(self, group: list[VehicleEndpoint]) -> list:
        mid = M.MAVLINK_MSG_ID_ATTITUDE
        out, idx, slots, ts = self._split(group, mid)
        if not idx:
            return out
        s = self.fleet.S[:, slots]
        k = len(idx)
        ph, phd, th, thd, ps, psd = s[6], s[7], s[8], s[9], s[10], s[11]
        h = 1e-6
        # The attitude and the two samples of the body rates' central difference, in one pass.
        r, p, y = _ned_frd_array(
            np.concatenate((ph, ph - h * phd, ph + h * phd)),
            np.concatenate((th, th - h * thd, th + h * thd)),
            np.concatenate((ps, ps - h * psd, ps + h * psd)),
        )
        roll, pitch, yaw = r[:k], p[:k], y[:k]
        kk = 0.5 / h
        rr = wrap_pi_array(r[2 * k :] - r[k : 2 * k]) * kk
        pr = wrap_pi_array(p[2 * k :] - p[k : 2 * k]) * kk
        yr = wrap_pi_array(y[2 * k :] - y[k : 2 * k]) * kk
        sr, cr = np.sin(roll), np.cos(roll)
        sp, cp = np.sin(pitch), np.cos(pitch)
        cols = {
            "time_boot_ms": (ts * 1000.0).astype(np.int64) & 0xFFFFFFFF,
            "roll": roll,
            "pitch": pitch,
            "yaw": yaw,
            "rollspeed": rr - yr * sp,
            "pitchspeed": pr * cr + yr * sr * cp,
            "yawspeed": -pr * sr + yr * cr * cp,
        }
        return self._fill(out, idx, wire.kind(mid).payloads(cols, k))

    def _gps_raw_int(self, group: list[VehicleEndpoint]) -> list:
        mid = M.MAVLINK_MSG_ID_GPS_RAW_INT
        out, idx, slots, ts = self._split(group, mid)
        if not idx:
            return out
        s = self.fleet.S[:, slots]
        lat, lon, alt = self._geodetic(slots, s)
        ve, vn = s[1], s[3]
        gs = hypot_exact(ve, vn)
        cog = np.where(gs > 0.2, np.mod(np.rint(np.arctan2(ve, vn) * _RAD_TO_DEG * 100.0), 36000.0), 65535.0)
        alt_mm = np.rint(alt * 1000.0)
        fix, eph, epv, sats = self._gps_fix[:, slots]
        cols = {
            "time_usec": (ts * 1e6).astype(np.int64),
            "fix_type": fix,
            "lat": np.rint(lat * 1e7),
            "lon": np.rint(lon * 1e7),
            "alt": alt_mm,
            "eph": eph,
            "epv": epv,
            "vel": np.rint(gs * 100.0),
            "cog": cog,
            "satellites_visible": sats,
            "alt_ellipsoid": alt_mm,
            "h_acc": 300,
            "v_acc": 500,
            "vel_acc": 100,
            "hdg_acc": 0,
            "yaw": 0,
        }
        return self._fill(out, idx, wire.kind(mid).payloads(cols, len(idx)))
