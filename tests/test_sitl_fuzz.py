"""Hostile input: random, truncated, corrupted and CRC-valid-but-absurd datagrams at a flying vehicle.

A ground station (mavutil ``udpin``, the vehicle's out link) takes off and watches; a fuzzer
fires thousands of datagrams at both of the vehicle's sockets. The vehicle must keep
heartbeating, keep its mode and hover, drop and count the junk, and never fly a bad setpoint.
Seeded, so a failure is reproducible.
"""

from __future__ import annotations

import math
import random
import socket
import struct

import pytest
from test_sitl_mavlink_helpers import Client, M

from sitl.harness import SitlThread

SPEED = 5.0
SEED = 20240603

# Message types whose valid random contents would be legitimate commands (they could land,
# re-mode or re-tune the vehicle); they are fuzzed below only with values that must be refused.
_CONTROL = {
    "COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
    "SET_MODE", "PARAM_SET", "REQUEST_DATA_STREAM",
}  # fmt: skip
_INT_RANGES = {
    "int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
    "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255),
}  # fmt: skip
_NASTY_FLOATS = (math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38, 0.0, -0.0, 1e-45)


def _random_value(rng: random.Random, ftype: str, length: int):
    def one():
        if ftype in ("float", "double"):
            return rng.choice(_NASTY_FLOATS) if rng.random() < 0.5 else rng.uniform(-1e4, 1e4)
        lo, hi = _INT_RANGES.get(ftype, (0, 255))
        return rng.randint(lo, hi)

    if ftype == "char":
        return bytes(rng.randint(0, 255) for _ in range(max(length, 1)))
    if length > 1:
        return [one() for _ in range(length)]
    return one()


def _random_message(rng: random.Random, classes):
    cls = rng.choice(classes)
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    args = [_random_value(rng, t, lengths[n]) for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return cls(*args)


def _bad_setpoint(rng: random.Random):
    """A SET_POSITION_TARGET_LOCAL_NED for system 1 that must be refused: every used field is junk."""
    mask = rng.choice((3527, 2503, 3520, 3079, 3576, 0, 3135))
    frame = rng.choice((1, 7, 8, 9, 1, 1, 0, 12, 99))
    junk = [rng.choice((math.nan, math.inf, -math.inf, 1e6, -1e7)) for _ in range(11)]
    return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *junk)


def _harmless_command(rng: random.Random):
    """COMMAND_LONG/INT that must not change the flight: unknown ids, garbage requests, other systems."""
    p = [rng.choice((math.nan, math.inf, rng.uniform(-1e9, 1e9), 0.0)) for _ in range(7)]
    kind = rng.randrange(4)
    if kind == 0:
        cmd, target = rng.randint(40000, 65535), 1  # not a MAV_CMD this vehicle knows
    elif kind == 1:
        cmd, target = M.MAV_CMD_REQUEST_MESSAGE, 1
    elif kind == 2:
        cmd, target = rng.choice((21, 20, 400, 176)), rng.randint(2, 255)  # land/RTL/disarm for others
        p[1] = 21196.0
    else:
        cmd, target = M.MAV_CMD_NAV_TAKEOFF, 1  # refused: already flying
    if rng.random() < 0.5:
        return M.MAVLink_command_long_message(target, 1, cmd, rng.randint(0, 255), *p)
    return M.MAVLink_command_int_message(
        target, 1, 0, cmd, 0, 0, *p[:4], rng.randint(-(2**31), 2**31 - 1), 0, p[6]
    )


def _datagrams(rng: random.Random, n: int):
    codec = M.MAVLink(None, 200, 1)
    classes = [c for c in M.mavlink_map.values() if c.msgname not in _CONTROL]

    def pack(msg, v1: bool = False) -> bytes:
        b = msg.pack(codec, force_mavlink1=v1)
        codec.seq = (codec.seq + 1) % 256
        return b

    for _ in range(n):
        k = rng.randrange(11)
        if k == 0:
            yield bytes(rng.randint(0, 255) for _ in range(rng.randint(0, 300)))
        elif k == 1:  # looks like a header, then junk
            yield bytes([rng.choice((0xFD, 0xFE))]) + bytes(
                rng.randint(0, 255) for _ in range(rng.randint(0, 60))
            )
        elif k == 2:  # truncated valid message
            b = pack(_random_message(rng, classes))
            yield b[: rng.randint(1, len(b) - 1)]
        elif k == 3:  # one corrupted byte (bad CRC, bad length, ...)
            b = bytearray(pack(_random_message(rng, classes)))
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            yield bytes(b)
        elif k == 4:  # CRC-valid, random contents (some as MAVLink 1, which has 8-bit ids)
            msg = _random_message(rng, classes)
            yield pack(msg, v1=msg.get_msgId() < 256 and rng.random() < 0.2)
        elif k == 5:  # several in one datagram, one of them broken
            parts = [pack(_random_message(rng, classes)) for _ in range(rng.randint(2, 5))]
            parts[rng.randrange(len(parts))] = b"\xfd\x09\x00\x00"
            yield b"".join(parts)
        elif k == 6:
            yield pack(_bad_setpoint(rng))
        elif k == 7:
            yield pack(_harmless_command(rng))
        elif k == 8:  # PARAM_SET: unknown names, or known names with junk values
            name = rng.choice(
                (b"PSC_JERK_XY", b"SIM_MASS", b"TRK_K_POS", bytes(rng.randint(1, 255) for _ in range(16)))
            )
            yield pack(
                M.MAVLink_param_set_message(1, 1, name, rng.choice((math.nan, math.inf, -math.inf)), 9)
            )
        elif k == 9:  # unknown message id with a plausible frame (the CRC cannot be checked)
            payload = bytes(rng.randint(0, 255) for _ in range(rng.randint(0, 40)))
            mid = rng.randint(60000, 2**24 - 1)
            hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 200, 1, mid & 0xFFFF, mid >> 16)
            yield hdr + payload + b"\x00\x00"
        else:  # unsupported incompatibility flags / a signature that cannot be checked
            b = bytearray(pack(_random_message(rng, classes)))
            b[2] = rng.choice((0x01, 0x02, 0x80))
            yield bytes(b) + (bytes(13) if b[2] == 0x01 else b"")


@pytest.mark.timeout(120)
def test_vehicle_keeps_flying_through_hostile_datagrams():
    rng = random.Random(SEED)
    monitor_port = None
    with Client(0, device="udpin:127.0.0.1:0") as mon:
        monitor_port = mon.conn.port.getsockname()[1]
        with SitlThread(1, "ardupilot", SPEED, extra_args=["--out-base", str(monitor_port)]) as sitl:
            mon.wait_type("HEARTBEAT")
            mon.takeoff_ardupilot(2.0, SPEED)
            mon.wait_sim(1.0)
            ep = sitl.endpoints[0]
            targets = [ep.listen_addr, ep.out_local_addr]
            fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sent = 0
            try:
                for burst in range(10):
                    for d in _datagrams(rng, 300):
                        fuzz.sendto(d, targets[sent % 2])
                        sent += 1
                    # Between bursts the ground station still hears the vehicle, and it hovers.
                    hb = mon.wait_type("HEARTBEAT", timeout_s=2.0)
                    assert hb.custom_mode == 4 and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, burst
            finally:
                fuzz.close()
            mon.wait_sim(2.0)
            zs = []
            t_end = mon.t_sim_s + 2.0
            while mon.t_sim_s < t_end:
                lp = mon.wait_type("LOCAL_POSITION_NED")
                zs.append(lp.z)
                assert math.hypot(lp.x, lp.y) < 0.1 and math.sqrt(lp.vx**2 + lp.vy**2 + lp.vz**2) < 0.05
            assert max(abs(z + 2.0) for z in zs) < 0.1
            st = mon.wait_type("SYS_STATUS")
            assert st.errors_comm > 0 and st.errors_count1 > 0  # drops and refused setpoints, on the wire
            c = sitl.call(lambda: sitl.autopilots[0].counters)
            assert c.rx_datagrams >= sent * 0.9  # loopback UDP: (almost) nothing lost before the vehicle
            assert c.rx_bad > 100 and c.rx_truncated > 100 and c.rx_unknown > 50
            assert c.setpoints_rejected > 100 and c.setpoints_accepted == 0
            assert c.rx_not_for_us > 0 and c.params_rejected > 0
            # The ground station's commands still work after the storm.
            assert mon.command(M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
            mon.wait_type("EXTENDED_SYS_STATE", lambda e: e.landed_state == M.MAV_LANDED_STATE_ON_GROUND, 5.0)
