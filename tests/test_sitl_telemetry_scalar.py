"""sitl.telemetry_scalar's payloads are sitl.telemetry's, byte for byte; the inlined geodetic
conversion is ecef_to_geodetic's.

Vehicles of both flavours and readiness profiles, in random states (angles, rates, yaws beyond
(-pi, pi], speeds beyond GLOBAL_POSITION_INT's int16 centimetres, near-vertical and level
attitudes), at random times past their readiness stages: every hot kind from ScalarTelemetry
must be the reference builder's payload. Before the stages end the endpoint does not use it.
"""

from __future__ import annotations

import math
import random
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M
from test_sitl_wire import HOME, _random_state, _set_time, _vehicles

from sitl import telemetry
from sitl.frames import Geodetic, TangentPlane, ecef_to_geodetic, homes_along_east
from sitl.readiness import ARDUCOPTER, PX4_SIH
from sitl.telemetry_scalar import ScalarTelemetry

HOT = (
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    M.MAVLINK_MSG_ID_ATTITUDE,
    M.MAVLINK_MSG_ID_GPS_RAW_INT,
)


def _odd_state(rng: random.Random) -> list[float]:
    s = _random_state(rng)
    pick = rng.randrange(6)
    if pick == 0:
        s[1], s[3], s[5] = (rng.choice([-1, 1]) * rng.uniform(300.0, 400.0) for _ in range(3))  # int16 clips
    elif pick == 1:
        s[6] = s[7] = s[8] = s[9] = s[11] = 0.0  # level, still: signed zeros
        s[1] = s[3] = 0.0
    elif pick == 2:
        s[10] = rng.choice([math.pi, -math.pi + 1e-12, math.pi / 2, -math.pi / 2])  # wrap boundaries
    elif pick == 3:
        s[8] = rng.choice([1.5707, -1.5707])  # near-vertical thrust axis
    elif pick == 4:
        s[1], s[3] = rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)  # GPS_RAW_INT: no course
    return s


class _Args:
    """Stands in for a packer: returns the values it is given (compared as doubles, not float32)."""

    @staticmethod
    def payload(args):
        return tuple(args)


def _doubles(values) -> list:
    return [struct.pack("<d", v) if isinstance(v, float) else v for v in values]


@pytest.mark.parametrize(("flavour", "readiness"), [("ardupilot", None), ("px4", None),
                                                    ("ardupilot", ARDUCOPTER), ("px4", PX4_SIH)])  # fmt: skip
def test_hot_payloads_are_the_reference_builders_bytes(flavour, readiness):
    """The payloads' bytes, and before packing the values themselves (a last-bit difference in a
    double rarely survives float32 packing: the values must be the same doubles, signed zeros too)."""
    rng = random.Random(f"{flavour} {readiness is None}")
    eps = _vehicles(3, 11, flavour, readiness)
    for ep in eps:
        ap = ep.autopilot
        fast = ScalarTelemetry(ap)
        raw = ScalarTelemetry(ap)
        raw._gpi_pack = raw._lpn_pack = raw._att_pack = lambda *a: a
        raw._gps_kind = _Args
        assert set(fast.builders) == set(HOT)
        for _ in range(400):
            ap.model.quad._s = _odd_state(rng)  # as the plant writes it (no re-wrapping of the yaw)
            _set_time(ap, fast.up_s + rng.uniform(0.0, 5000.0))
            ap.armed = rng.random() < 0.5
            for mid in [*HOT, *telemetry.DEFAULT_RATES_HZ]:
                assert fast.payload(mid, ap) == telemetry.build_payload(mid, ap), (mid, ap.model.quad._s)
            for mid in HOT:
                ref = telemetry.wire.kind(mid).full_args(telemetry.build_args(mid, ap))
                assert _doubles(raw.payload(mid, ap)) == _doubles(ref), (mid, ap.model.quad._s)


def test_the_endpoint_uses_it_only_past_the_readiness_stages():
    eps = _vehicles(1, 5, "ardupilot", ARDUCOPTER)
    ep = eps[0]
    assert ep._scalar.up_s == max(t for _, t in ARDUCOPTER.stages())
    calls = []
    ep._scalar.builders = {mid: (lambda m=mid: calls.append(m) or b"x") for mid in HOT}
    link = ep.out_reply_link
    for t, expect in ((ep._scalar.up_s - 0.5, False), (ep._scalar.up_s + 0.5, True)):
        _set_time(ep.autopilot, t)
        calls.clear()
        ep.send_due([(link, [M.MAVLINK_MSG_ID_LOCAL_POSITION_NED])], None)
        assert bool(calls) == expect, t
        link._pending.clear()
        link._pending_len = 0


def test_inlined_geodetic_conversion_is_ecef_to_geodetic():
    rng = random.Random(3)
    homes = [
        *homes_along_east(HOME, 3, 500.0),
        Geodetic(89.9, -179.0, 10.0),
        Geodetic(0.0, 0.0, 0.0),
    ]
    for home in homes:
        plane = TangentPlane(home)
        for _ in range(2000):
            enu = (rng.uniform(-3e4, 3e4), rng.uniform(-3e4, 3e4), rng.uniform(-500.0, 3000.0))
            e, n, u = enu
            sl, cl, so, co = plane._sl, plane._cl, plane._so, plane._co
            x = plane._o[0] - so * e - sl * co * n + cl * co * u
            y = plane._o[1] + co * e - sl * so * n + cl * so * u
            z = plane._o[2] + cl * n + sl * u
            assert plane.to_geodetic(enu) == ecef_to_geodetic(x, y, z), (home, enu)
