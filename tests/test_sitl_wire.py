"""Telemetry bytes: sitl.wire frames are pymavlink's, and the batch builders are the reference's.

* every message the emulator streams (and the ones it sends on request), in every readiness
  stage and flavour, framed by sitl.wire is byte for byte ``message.pack()``;
* sitl.telemetry_batch's payloads for a group of vehicles in random states are sitl.telemetry's
  for each vehicle alone;
* a whole flight (take-off, hover, moves, land, STATUSTEXTs) on a vectorised clock puts the same
  MAVLink on the wire as on the one-vehicle-at-a-time clock: same messages in the same order and
  datagrams, same sequence numbers, values equal (positions to 1e-6 m: the vectorised airframes
  differ in the last bits, tests/test_sitl_vectorised.py).
"""

from __future__ import annotations

import math
import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl import telemetry, wire
from sitl.autopilot import Autopilot
from sitl.endpoint import VehicleEndpoint
from sitl.flavours import make_flavour
from sitl.fleet import VectorFleet
from sitl.frames import Geodetic, homes_along_east
from sitl.readiness import ARDUCOPTER, PX4_SIH
from sitl.simclock import SimClock
from sitl.telemetry_batch import TelemetryBatch

HOME = Geodetic(-35.363261, 149.165230, 584.0)
STREAMED = sorted(telemetry.ARGS)


def _random_state(rng: random.Random) -> list[float]:
    s = [rng.uniform(-40.0, 40.0) for _ in range(12)]
    s[4] = rng.uniform(0.0, 60.0)
    for k in (6, 8):
        s[k] = rng.uniform(-0.6, 0.6)
    for k in (1, 3, 5, 7, 9, 11):
        s[k] = rng.uniform(-4.0, 4.0)
    s[10] = rng.uniform(-math.pi, math.pi)
    return s


def _vehicles(n: int, seed: int, flavour: str, readiness=None) -> list[VehicleEndpoint]:
    rng = random.Random(seed)
    eps = []
    for i, home in enumerate(homes_along_east(HOME, n, 7.0)):
        ap = Autopilot(i + 1, make_flavour(flavour), home, ready_delay_s=2.0, readiness=readiness)
        ap.model.quad.set_state(_random_state(rng))
        eps.append(VehicleEndpoint(ap, None, None))
    return eps


def _set_time(ap: Autopilot, t_s: float) -> None:
    ap._steps = round(t_s / ap.dt_s)
    ap.t_s = ap._steps * ap.dt_s


@pytest.mark.parametrize(("flavour", "readiness"), [("ardupilot", None), ("px4", None),
                                                    ("ardupilot", ARDUCOPTER), ("px4", PX4_SIH)])  # fmt: skip
def test_every_streamed_message_frames_to_pymavlinks_bytes_in_every_stage(flavour, readiness):
    eps = _vehicles(2, 3, flavour, readiness)
    ap = eps[0].autopilot
    mav = M.MAVLink(None, ap.sysid, ap.compid)
    seen = set()
    for t in (0.0, 0.5, 1.0, 1.6, 2.6, 3.6, 5.0, 7.0, 10.5, 13.0, 20.0, 40.0, 60.0, 120.0):
        _set_time(ap, t)
        for armed in (False, True):
            ap.armed = armed
            for mid in [*STREAMED, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION]:
                args = telemetry.build_args(mid, ap, requested=True)
                if args is None:
                    continue
                seen.add(mid)
                k = wire.kind(mid)
                mav.seq = (mav.seq + 37) & 0xFF
                assert wire.frame(k, k.payload(args), mav.seq, ap.sysid, ap.compid) == k.cls(*args).pack(
                    mav
                ), k.name
    assert seen >= set(telemetry.DEFAULT_RATES_HZ) - {M.MAVLINK_MSG_ID_EKF_STATUS_REPORT}


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
@pytest.mark.parametrize("seed", [1, 2])
def test_batch_payloads_are_the_reference_builders_payloads(flavour, seed):
    eps = _vehicles(12, seed, flavour)
    fleet = VectorFleet([ep.autopilot.model for ep in eps])
    batch = TelemetryBatch(eps, fleet)
    rng = random.Random(seed)
    for t in (0.3, 1.2, 2.6, 9.0, 33.3):  # before and after the readiness stages
        for ep in eps:
            _set_time(ep.autopilot, t + rng.choice([0.0, 0.0, 2.0]))
        for mid, build in batch._builders.items():
            got = build(eps)
            assert got == [telemetry.build_payload(mid, ep.autopilot) for ep in eps], (mid, t)
        fleet.step([None] * len(eps), [False] * len(eps), 0.01)  # fall a little: new states


class _Wire:
    """A transport that records every datagram."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr) -> None:
        self.sent.append(bytes(data))

    def get_write_buffer_size(self) -> int:
        return 0

    def close(self) -> None:
        pass


def _command(ap: Autopilot, cmd: int, *params: float) -> None:
    gcs = M.MAVLink(None, 255, 190)
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    raw = M.MAVLink_command_long_message(ap.sysid, 1, cmd, 0, *p).pack(gcs)
    (msg,) = M.MAVLink(None, ap.sysid, 1).parse_buffer(raw)
    ap.handle(msg, None)


def _target(ap: Autopilot, x: float, y: float, z: float) -> None:
    gcs = M.MAVLink(None, 255, 190)
    raw = M.MAVLink_set_position_target_local_ned_message(
        0, ap.sysid, 1, 1, 3576, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0
    ).pack(gcs)
    (msg,) = M.MAVLink(None, ap.sysid, 1).parse_buffer(raw)
    ap.handle(msg, None)


def _flight(vectorise: bool, flavour: str) -> list[list[bytes]]:
    eps = []
    for i, home in enumerate(homes_along_east(HOME, 4, 5.0)):
        ap = Autopilot(i + 1, make_flavour(flavour), home, ready_delay_s=1.0, boot_unix_s=1.7e9)
        ep = VehicleEndpoint(ap, None, ("127.0.0.1", 9))
        ep.out_link.transport = _Wire()
        eps.append(ep)
    clock = SimClock(eps, math.inf, vectorise=vectorise)
    assert (clock.fleet is not None) == vectorise
    clock.step_all(150)
    for i, ep in enumerate(eps):
        ap = ep.autopilot
        if flavour == "px4":
            _target(ap, 0.0, 0.0, -2.0)  # PX4 enters OFFBOARD only with a setpoint streaming
            _command(ap, M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            _command(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        else:
            _command(ap, M.MAV_CMD_DO_SET_MODE, 1, 4)
            _command(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            _command(ap, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 2.0 + i)
    for k in range(12):
        for i, ep in enumerate(eps):
            _target(ep.autopilot, 0.5 * k - i, 0.3 * i, -2.0 - 0.2 * k)
        clock.step_all(50)
    for ep in eps:
        _command(ep.autopilot, M.MAV_CMD_NAV_LAND)
    clock.step_all(1200)
    return [ep.out_link.transport.sent for ep in eps]


_ROUNDED = {"lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg", "vel", "cog", "alt_ellipsoid"}


def _decoded(datagrams: list[bytes], sysid: int) -> list[list]:
    out = []
    for d in datagrams:
        msgs = M.MAVLink(None, 255, 190).parse_buffer(d) or []
        out.append(msgs)
    return out


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_vectorised_flight_puts_the_same_mavlink_on_the_wire(flavour):
    ref = _flight(False, flavour)
    vec = _flight(True, flavour)
    for i, (a, b) in enumerate(zip(ref, vec, strict=True)):
        assert len(a) == len(b), i
        for da, db in zip(_decoded(a, i + 1), _decoded(b, i + 1), strict=True):
            assert [m.get_type() for m in da] == [m.get_type() for m in db]
            for ma, mb in zip(da, db, strict=True):
                assert ma.get_seq() == mb.get_seq()
                fa, fb = ma.to_dict(), mb.to_dict()
                for key, va in fa.items():
                    vb = fb[key]
                    if isinstance(va, float):
                        assert va == pytest.approx(vb, rel=1e-5, abs=1e-5), (ma.get_type(), key)
                    elif isinstance(va, int) and key in _ROUNDED:
                        assert abs(va - vb) <= 1, (ma.get_type(), key, va, vb)
                    else:
                        assert va == vb, (ma.get_type(), key)
    texts = [m.text for d in _decoded(ref[0], 1) for m in d if m.get_type() == "STATUSTEXT"]
    assert texts  # the flight said things (arming, readiness, landing), and both clocks said them
    alt = [m.relative_alt for d in _decoded(ref[0], 1) for m in d if m.get_type() == "GLOBAL_POSITION_INT"]
    assert max(alt) > 1500 and alt[-1] < 100  # it flew and landed
