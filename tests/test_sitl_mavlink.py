"""A pymavlink ground station (mavutil udpout) drives every command path of the emulated vehicle.

Vehicles run in-process on a background thread (sitl.harness) with ephemeral ports, at a
speed-up; every duration asserted here is simulated time read from the vehicle's own
timestamps, and every wait is an awaited message with a wall-clock timeout.
"""

from __future__ import annotations

import math
import socket
import struct
import sys
import time
from itertools import pairwise

import pytest
from test_sitl_mavlink_helpers import Client, M

from sitl.frames import TangentPlane
from sitl.harness import SitlThread

SPEED = 10.0
PX4_LOITER = (4 << 16) | (3 << 24)
PX4_OFFBOARD = 6 << 16


@pytest.fixture
def ardupilot():
    with SitlThread(1, "ardupilot", SPEED, ready_delay_s=0.0) as sitl, Client(sitl.listen_ports[0]) as c:
        c.wait_type("HEARTBEAT")
        yield sitl, c


@pytest.fixture
def px4():
    with SitlThread(1, "px4", SPEED, ready_delay_s=0.0) as sitl, Client(sitl.listen_ports[0]) as c:
        c.wait_type("HEARTBEAT")
        yield sitl, c


def _px4_takeoff(c: Client) -> None:
    c.wait_armable()
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == 0
    c.wait_alt(2.5, 0.05, timeout_s=5.0)


def _speed(p) -> float:
    return math.sqrt(p.vx**2 + p.vy**2 + p.vz**2)


# --- identity and streams -------------------------------------------------------------------------


@pytest.mark.parametrize(("flavour", "autopilot", "mode"), [("ardupilot", 3, 0), ("px4", 12, PX4_LOITER)])
def test_heartbeat_names_a_quadrotor_autopilot_on_component_1(flavour, autopilot, mode):
    with SitlThread(1, flavour, SPEED) as sitl, Client(sitl.listen_ports[0]) as c:
        hb = c.wait_type("HEARTBEAT")
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert (hb.type, hb.autopilot, hb.custom_mode) == (M.MAV_TYPE_QUADROTOR, autopilot, mode)
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == M.MAV_STATE_STANDBY


def test_default_streams_arrive_with_positions_at_25_hz(ardupilot):
    _, c = ardupilot
    for t in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "HOME_POSITION", "SYS_STATUS",
              "BATTERY_STATUS", "SYSTEM_TIME", "EKF_STATUS_REPORT", "VFR_HUD"):  # fmt: skip
        c.wait_type(t)
    assert c.wait_type("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_ON_GROUND
    gps = c.wait_type("GPS_RAW_INT")
    assert gps.fix_type >= 3 and gps.satellites_visible > 0  # ArduCopter SITL reports 6
    stamps = [c.wait_type("LOCAL_POSITION_NED").time_boot_ms for _ in range(6)]
    assert all(b - a == 40 for a, b in pairwise(stamps)), stamps


def test_every_timestamp_on_the_wire_is_simulated_time_running_at_the_speed_up(ardupilot):
    """--speedup S: the vehicle's clock runs S times the wall clock, and time_boot_ms, time_usec,
    SYSTEM_TIME's UNIX time and the TIMESYNC answer all read that one simulated clock."""
    _, c = ardupilot
    t0_sim = c.wait_type("LOCAL_POSITION_NED").time_boot_ms / 1000
    w0 = time.monotonic()
    c.wait_sim(10.0)
    rate = (c.t_sim_s - t0_sim) / (time.monotonic() - w0)
    # Loose below (a loaded machine may run it slower than asked), firm above (it never runs ahead).
    assert 0.5 * SPEED < rate < 1.3 * SPEED, rate
    s0 = c.wait_type("SYSTEM_TIME")
    c.wait_sim(2.0)
    s1 = c.wait_type("SYSTEM_TIME")
    dt_boot_us = (s1.time_boot_ms - s0.time_boot_ms) * 1000
    assert dt_boot_us >= 1_900_000
    # UNIX time moves with simulated time (1 ms resolution of time_boot_ms), not with the wall clock.
    assert abs((s1.time_unix_usec - s0.time_unix_usec) - dt_boot_us) <= 1000
    for mtype in ("GPS_RAW_INT", "HOME_POSITION"):
        m = c.wait_type(mtype)
        assert abs(m.time_usec / 1e6 - c.t_sim_s) <= 0.05, mtype  # t_sim_s: the last time_boot_ms seen
    c.mav.timesync_send(0, 123456789)
    ts = c.wait_type("TIMESYNC", lambda m: m.ts1 == 123456789)
    assert abs(ts.tc1 / 1e9 - c.t_sim_s) <= 0.05


# socket.IP_RECVERR is Python >= 3.12; the value is Linux's <linux/in.h>.
IP_RECVERR = getattr(socket, "IP_RECVERR", 11 if sys.platform.startswith("linux") else None)


@pytest.mark.skipif(IP_RECVERR is None, reason="needs Linux IP_RECVERR")
def test_icmp_port_unreachable_at_the_out_address_is_counted_and_harmless():
    """Nobody listens at the out address. Linux keeps ICMP "port unreachable" from an unconnected
    UDP socket unless IP_RECVERR is set (Windows always reports it); with it set, every error
    reaches the vehicle's socket, which must count it and carry on serving its clients."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        nobody = s.getsockname()[1]
    with SitlThread(1, "ardupilot", SPEED, extra_args=["--out-base", str(nobody)]) as sitl:
        ep, ap = sitl.endpoints[0], sitl.autopilots[0]
        ep.out_link.transport.get_extra_info("socket").setsockopt(socket.IPPROTO_IP, IP_RECVERR, 1)
        with Client(sitl.listen_ports[0]) as c:
            c.wait_type("HEARTBEAT")
            tx0 = sitl.call(lambda: ap.counters.tx_datagrams)
            for _ in range(20):
                c.wait_sim(0.5)
                if sitl.call(lambda: ap.counters.tx_errors) >= 3:
                    break
            errors = sitl.call(lambda: ap.counters.tx_errors)
            assert errors >= 3, errors
            c.wait_sim(1.0)
            assert sitl.call(lambda: ap.counters.tx_datagrams) > tx0 + 20
            assert not sitl.call(ep.out_link.transport.is_closing)  # the out socket is still open
            assert sitl.call(lambda: ap.counters.tx_errors) > errors  # and still sending to nobody
            assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
            c.wait_type("AUTOPILOT_VERSION")
            assert c.set_mode(4).result == M.MAV_RESULT_ACCEPTED


# --- arming and take-off refusals -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("flavour", "refusal", "text"),
    [("ardupilot", M.MAV_RESULT_FAILED, "PreArm: Need Position Estimate"), ("px4", 1, "Preflight Fail")],
)
def test_arm_is_refused_with_a_reason_until_the_position_estimate_is_ready(flavour, refusal, text):
    with SitlThread(1, flavour, SPEED, ready_delay_s=3.0) as sitl, Client(sitl.listen_ports[0]) as c:
        c.wait_type("HEARTBEAT")
        if flavour == "ardupilot":  # GUIDED: its pre-arm checks need the position estimate
            assert c.set_mode(4).result == M.MAV_RESULT_ACCEPTED
        sys_status = c.wait_type("SYS_STATUS")
        assert not sys_status.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
        ack = c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == refusal
        assert ack.target_system == 255 and ack.target_component == 190
        c.wait_type("STATUSTEXT", lambda s: s.text.startswith(text))
        assert c.t_sim_s < 3.0
        c.wait_armable(timeout_s=3.0)
        assert c.t_sim_s >= 2.9  # SYS_STATUS has no timestamp: the last one seen is <= 40 ms older
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        c.wait_type("HEARTBEAT", lambda h: h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


def test_force_arm_skips_the_checks():
    with SitlThread(1, "ardupilot", SPEED, ready_delay_s=100.0) as sitl, Client(sitl.listen_ports[0]) as c:
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196).result == M.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize(("flavour", "refusal"), [("ardupilot", M.MAV_RESULT_FAILED), ("px4", 1)])
def test_takeoff_while_disarmed_is_refused(flavour, refusal):
    with SitlThread(1, flavour, SPEED) as sitl, Client(sitl.listen_ports[0]) as c:
        if flavour == "ardupilot":
            c.set_mode(4)
        assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, math.nan).result == refusal
        c.wait_type("STATUSTEXT", lambda s: "akeoff" in s.text)
        assert c.wait_type("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_ON_GROUND


def test_takeoff_in_stabilize_is_refused_and_in_guided_accepted(ardupilot):
    _, c = ardupilot
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0).result == M.MAV_RESULT_FAILED
    assert c.set_mode(4).result == 0
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0).result == 0
    c.wait_type("EXTENDED_SYS_STATE", lambda e: e.landed_state == M.MAV_LANDED_STATE_TAKEOFF)
    c.wait_alt(2.0, 0.05)
    c.wait_type("EXTENDED_SYS_STATE", lambda e: e.landed_state == M.MAV_LANDED_STATE_IN_AIR, 1.0)
    assert c.wait_type("HEARTBEAT").system_status == M.MAV_STATE_ACTIVE


def test_unknown_commands_are_unsupported_and_others_systems_commands_ignored(ardupilot):
    _, c = ardupilot
    assert c.command(M.MAV_CMD_USER_1, 1, 2, 3).result == M.MAV_RESULT_UNSUPPORTED
    assert c.command_int(M.MAV_CMD_USER_2, 0).result == M.MAV_RESULT_UNSUPPORTED
    # A command for system 7 gets no ack: the next ack is for the next command.
    c.mav.command_long_send(7, 1, M.MAV_CMD_USER_3, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = c.command(M.MAV_CMD_USER_1)
    assert ack.command == M.MAV_CMD_USER_1
    assert c.command(M.MAV_CMD_REQUEST_PROTOCOL_VERSION).result == M.MAV_RESULT_UNSUPPORTED


def test_do_set_mode_ignores_the_armed_bit_and_refuses_unknown_modes(ardupilot):
    _, c = ardupilot
    assert c.command(M.MAV_CMD_DO_SET_MODE, 129, 5).result == M.MAV_RESULT_ACCEPTED
    assert c.wait_type("HEARTBEAT", lambda h: h.custom_mode == 5).custom_mode == 5
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 99).result == M.MAV_RESULT_FAILED
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, math.nan).result == M.MAV_RESULT_DENIED
    c.mav.set_mode_send(1, 1, 4)  # the SET_MODE message form
    c.wait_type("HEARTBEAT", lambda h: h.custom_mode == 4)


# --- parameters, message requests, intervals, MAVFTP ---------------------------------------------------


def test_parameter_list_read_and_set(ardupilot):
    _, c = ardupilot
    c.mav.param_request_list_send(1, 1)
    first = c.wait_type("PARAM_VALUE")
    seen = {first.param_index: first}
    while len(seen) < first.param_count:
        p = c.wait_type("PARAM_VALUE")
        seen[p.param_index] = p
    names = {p.param_id: p.param_value for p in seen.values()}
    assert names["MAV_SYSID"] == 1.0
    for n in (
        "WPNAV_SPEED",
        "PSC_JERK_XY",
        "DISARM_DELAY",
        "SIM_MASS",
        "SIM_TILT_MAX",
        "TRK_K_POS",
        "TRK_K_VEL",
    ):
        assert n in names
    c.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)  # no answer ...
    c.mav.param_request_read_send(1, 1, b"PSC_JERK_XY", -1)  # ... so the next one is this
    p = c.wait_type("PARAM_VALUE")
    assert (p.param_id, p.param_value) == ("PSC_JERK_XY", 5.0)
    c.mav.param_request_read_send(1, 1, b"", 0)
    assert c.wait_type("PARAM_VALUE").param_index == 0
    c.mav.param_set_send(1, 1, b"PSC_JERK_XY", 20.0, M.MAV_PARAM_TYPE_REAL32)
    assert c.wait_type("PARAM_VALUE").param_value == 20.0
    c.mav.param_set_send(1, 1, b"PSC_JERK_XY", 1e9, M.MAV_PARAM_TYPE_REAL32)
    assert c.wait_type("PARAM_VALUE").param_value == 50.0  # clamped to the range
    c.mav.param_set_send(1, 1, b"PSC_JERK_XY", math.nan, M.MAV_PARAM_TYPE_REAL32)
    assert c.wait_type("PARAM_VALUE").param_value == 50.0  # unchanged


def test_px4_parameters_are_bytewise_and_include_mis_takeoff_alt(px4):
    _, c = px4
    c.mav.param_request_read_send(1, 1, b"MAV_SYS_ID", -1)
    p = c.wait_type("PARAM_VALUE")
    assert p.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", p.param_value))[0] == 1
    c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 4.0, M.MAV_PARAM_TYPE_REAL32)
    assert c.wait_type("PARAM_VALUE", lambda p: p.param_id == "MIS_TAKEOFF_ALT").param_value == 4.0
    c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    assert c.wait_type("PARAM_VALUE").param_value == 1.0


@pytest.mark.parametrize(
    ("flavour", "param", "value", "alt_m"),
    [("ardupilot", b"PILOT_TKOFF_ALT", 350.0, 3.5), ("px4", b"MIS_TAKEOFF_ALT", 4.0, 4.0)],
)
def test_take_off_without_an_altitude_climbs_to_the_parameter(flavour, param, value, alt_m):
    """NAV_TAKEOFF with a NaN altitude uses PILOT_TKOFF_ALT (cm) / MIS_TAKEOFF_ALT (m), as set."""
    with SitlThread(1, flavour, SPEED) as sitl, Client(sitl.listen_ports[0]) as c:
        c.mav.param_set_send(1, 1, param, value, M.MAV_PARAM_TYPE_REAL32)
        assert c.wait_type("PARAM_VALUE", lambda p: p.param_id == param.decode()).param_value == value
        if flavour == "ardupilot":
            assert c.set_mode(4).result == M.MAV_RESULT_ACCEPTED
        c.wait_armable()
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        nan = math.nan
        assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan).result == M.MAV_RESULT_ACCEPTED
        c.wait_alt(alt_m, 0.05, timeout_s=10.0)
        c.wait_sim(2.0)
        assert abs(c.alt_m() - alt_m) < 0.05  # it stays there: the parameter, not the default 2.5 m


def test_speed_parameter_limits_what_is_flown(ardupilot):
    """WPNAV_SPEED (cm/s) set over MAVLink caps a faster velocity target."""
    _, c = ardupilot
    c.mav.param_set_send(1, 1, b"WPNAV_SPEED", 150.0, M.MAV_PARAM_TYPE_REAL32)
    assert c.wait_type("PARAM_VALUE", lambda p: p.param_id == "WPNAV_SPEED").param_value == 150.0
    c.takeoff_ardupilot(2.0, SPEED)
    _fly_velocity(c, 4.0, 0.0, 0.0, 3.0)
    lp = c.wait_type("LOCAL_POSITION_NED")
    assert lp.vx == pytest.approx(1.5, abs=0.05) and abs(lp.vy) < 0.05


def test_request_message_and_capabilities(ardupilot):
    sitl, c = ardupilot
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    v = c.wait_type("AUTOPILOT_VERSION")
    assert v.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert c.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == 0
    c.wait_type("AUTOPILOT_VERSION")
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    home = c.wait_type("HOME_POSITION")
    h = sitl.plan.homes[0]
    assert (home.latitude, home.longitude, home.altitude) == (
        round(h.lat_deg * 1e7),
        round(h.lon_deg * 1e7),
        round(h.alt_m * 1000),
    )
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, 9999).result == M.MAV_RESULT_UNSUPPORTED
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, math.inf).result == M.MAV_RESULT_DENIED


def _gpi_stamps(c: Client, n: int) -> list[int]:
    return [c.wait_type("GLOBAL_POSITION_INT").time_boot_ms for _ in range(n)]


def test_set_message_interval_changes_the_measured_rate(ardupilot):
    _, c = ardupilot
    gpi = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert c.set_message_interval(gpi, 200_000).result == 0
    s = _gpi_stamps(c, 5)
    assert [b - a for a, b in pairwise(s[1:])] == [200, 200, 200]
    assert c.set_message_interval(gpi, 20_000).result == 0
    s = _gpi_stamps(c, 6)
    assert [b - a for a, b in pairwise(s[1:])] == [20] * 4
    c.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, gpi)
    assert c.wait_type("MESSAGE_INTERVAL").interval_us == 20_000
    assert c.set_message_interval(gpi, -1).result == 0
    t_off = c.t_sim_s
    c.wait_sim(2.0)
    assert c.last["GLOBAL_POSITION_INT"].time_boot_ms <= t_off * 1000 + 50
    assert c.set_message_interval(gpi, 0).result == 0  # back to the default, 25 Hz
    s = _gpi_stamps(c, 5)
    assert [b - a for a, b in pairwise(s[1:])] == [40, 40, 40]
    assert c.set_message_interval(9999, 1000).result == M.MAV_RESULT_UNSUPPORTED
    assert c.set_message_interval(gpi, math.nan).result == M.MAV_RESULT_DENIED


def test_mavftp_requests_get_a_nak(ardupilot):
    _, c = ardupilot
    path = b"@PARAM/param.pck?withdefaults=1"
    payload = struct.pack("<HBBBBBBI", 7, 0, 4, len(path), 0, 0, 0, 0) + path
    c.mav.file_transfer_protocol_send(0, 1, 1, list(payload.ljust(251, b"\0")))
    r = c.wait_type("FILE_TRANSFER_PROTOCOL")
    seq, _session, opcode, size, req_opcode = struct.unpack("<HBBBB", bytes(r.payload[:6]))
    assert (seq, opcode, req_opcode, size) == (8, 129, 4, 1)
    assert r.target_system == 255 and r.target_component == 190


def test_mission_list_is_empty(ardupilot):
    _, c = ardupilot
    c.mav.mission_request_list_send(1, 1, 0)
    assert c.wait_type("MISSION_COUNT").count == 0


# --- flight -----------------------------------------------------------------------------------------


def _fly_velocity(c: Client, vn: float, ve: float, vd: float, sim_s: float, frame: int = 1, mask: int = 3527,
                  yaw: float = 0.0) -> None:  # fmt: skip
    """Stream a velocity target at 10 Hz (simulated) for ``sim_s``."""
    for _ in range(round(sim_s * 10)):
        c.velocity_ned(vn, ve, vd, frame, mask, yaw)
        c.wait_sim(0.1)


def test_guided_velocity_flight_moves_as_commanded_in_local_and_global_frames(ardupilot):
    sitl, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    lp0, gp0 = c.wait_type("LOCAL_POSITION_NED"), c.wait_type("GLOBAL_POSITION_INT")
    assert abs(gp0.relative_alt - 2000) < 60 and abs(gp0.alt - (584_000 + 2000)) < 60
    _fly_velocity(c, 1.0, 0.0, 0.0, 3.0)  # north
    lp1, gp1 = c.wait_type("LOCAL_POSITION_NED"), c.wait_type("GLOBAL_POSITION_INT")
    assert lp1.x - lp0.x > 2.0 and abs(lp1.y - lp0.y) < 0.05 and abs(lp1.z - lp0.z) < 0.1
    assert lp1.vx > 0.9 and gp1.vx > 90
    plane = TangentPlane(sitl.plan.homes[0])
    e0, n0, _ = plane.to_enu(gp0.lat * 1e-7, gp0.lon * 1e-7, gp0.alt / 1000)
    e1, n1, _ = plane.to_enu(gp1.lat * 1e-7, gp1.lon * 1e-7, gp1.alt / 1000)
    assert gp1.lat > gp0.lat and abs((n1 - n0) - (lp1.x - lp0.x)) < 0.1 and abs(e1 - e0) < 0.05
    _fly_velocity(c, 0.0, 0.0, -0.5, 2.0)  # up
    lp2, gp2 = c.wait_type("LOCAL_POSITION_NED"), c.wait_type("GLOBAL_POSITION_INT")
    assert lp2.z < lp1.z - 0.5 and gp2.relative_alt > gp1.relative_alt + 500 and gp2.alt > gp1.alt + 500


def test_body_ned_velocity_is_rotated_by_the_heading(ardupilot):
    _, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    _fly_velocity(c, 0, 0, 0, 3.0, mask=2503, yaw=math.pi / 2)  # face east, stand still
    att = c.wait_type("ATTITUDE")
    assert abs(att.yaw - math.pi / 2) < 0.02
    lp0 = c.wait_type("LOCAL_POSITION_NED")
    _fly_velocity(c, 1.0, 0.0, 0.0, 2.0, frame=M.MAV_FRAME_BODY_NED)  # forward = east
    lp1 = c.wait_type("LOCAL_POSITION_NED")
    assert lp1.y - lp0.y > 1.2 and abs(lp1.x - lp0.x) < 0.05


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_hover_holds_altitude_within_10_cm(flavour):
    with SitlThread(1, flavour, SPEED) as sitl, Client(sitl.listen_ports[0]) as c:
        if flavour == "ardupilot":
            c.takeoff_ardupilot(2.0, SPEED)
            alt = 2.0
        else:
            _px4_takeoff(c)
            alt = 2.5
        t_end = c.t_sim_s + 5.0
        zs = []
        while c.t_sim_s < t_end:
            zs.append(-c.wait_type("LOCAL_POSITION_NED").z)
        gp = c.wait_type("GLOBAL_POSITION_INT")
        assert max(abs(z - alt) for z in zs) < 0.1, (min(zs), max(zs))
        assert abs(gp.relative_alt / 1000 - alt) < 0.1


def test_ardupilot_stops_3_s_after_the_last_velocity_target(ardupilot):
    _, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    _fly_velocity(c, 1.0, 0.0, 0.0, 1.5)
    t_last = c.t_sim_s - 0.1  # the last target went out one 0.1 s step ago
    c.wait_type("LOCAL_POSITION_NED", lambda p: p.time_boot_ms / 1000 >= t_last + 2.7)
    assert c.last["LOCAL_POSITION_NED"].vx > 0.9  # still flying the old target
    c.wait_type("STATUSTEXT", lambda s: "timed out" in s.text, timeout_s=2.0)
    stopped = c.wait_type("LOCAL_POSITION_NED", lambda p: _speed(p) < 0.02, timeout_s=3.0)
    assert t_last + 3.0 < stopped.time_boot_ms / 1000 < t_last + 5.5
    assert c.wait_type("HEARTBEAT").custom_mode == 4  # still GUIDED


def test_px4_offboard_needs_a_setpoint_stream_and_is_left_when_it_stops(px4):
    _, c = px4
    _px4_takeoff(c)
    c.wait_type("HEARTBEAT", lambda h: h.custom_mode == PX4_LOITER, 1.0)  # AUTO.TAKEOFF ends in AUTO.LOITER
    assert c.set_mode(6).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    _fly_velocity(c, 0.0, 0.5, 0.0, 0.5)
    assert c.set_mode(6).result == M.MAV_RESULT_ACCEPTED
    c.wait_type("HEARTBEAT", lambda h: h.custom_mode == PX4_OFFBOARD)
    lp0 = c.wait_type("LOCAL_POSITION_NED")
    _fly_velocity(c, 0.0, 0.5, 0.0, 2.0)  # east
    lp1 = c.wait_type("LOCAL_POSITION_NED")
    assert lp1.y - lp0.y > 0.6 and abs(lp1.x - lp0.x) < 0.05
    t_stop = c.t_sim_s - 0.1
    c.wait_type("STATUSTEXT", lambda s: "offboard" in s.text, timeout_s=2.0)
    assert 1.0 - 0.05 <= c.t_sim_s - t_stop <= 1.0 + 0.1  # COM_OF_LOSS_T = 1 s
    c.wait_type("HEARTBEAT", lambda h: h.custom_mode == PX4_LOITER, timeout_s=1.0)
    c.wait_type("LOCAL_POSITION_NED", lambda p: _speed(p) < 0.02, timeout_s=3.0)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_land_touches_down_then_disarms(flavour):
    with SitlThread(1, flavour, SPEED) as sitl, Client(sitl.listen_ports[0]) as c:
        if flavour == "ardupilot":
            c.takeoff_ardupilot(2.0, SPEED)
        else:
            _px4_takeoff(c)
        assert c.command(M.MAV_CMD_NAV_LAND).result == 0
        c.wait_type("EXTENDED_SYS_STATE", lambda e: e.landed_state == M.MAV_LANDED_STATE_LANDING)
        c.wait_type("EXTENDED_SYS_STATE", lambda e: e.landed_state == M.MAV_LANDED_STATE_ON_GROUND, 6.0)
        c.wait_type("HEARTBEAT", lambda h: not h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 2.0)
        assert abs(c.wait_type("LOCAL_POSITION_NED").z) < 0.01


def test_ardupilot_disarms_itself_10_s_after_arming_without_take_off(ardupilot):
    _, c = ardupilot
    assert c.set_mode(4).result == 0
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    t_arm = c.wait_type("LOCAL_POSITION_NED").time_boot_ms / 1000
    c.wait_type("STATUSTEXT", lambda s: s.text == "Disarming motors", 3.0)
    assert 9.9 <= c.t_sim_s - t_arm <= 10.1
    c.wait_type("HEARTBEAT", lambda h: not h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 1.0)


def test_disarm_in_flight_is_refused_unless_forced(ardupilot):
    _, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_FAILED
    assert c.wait_type("HEARTBEAT").base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == M.MAV_RESULT_ACCEPTED
    c.wait_type("EXTENDED_SYS_STATE", lambda e: e.landed_state == M.MAV_LANDED_STATE_ON_GROUND, 3.0)


def test_arm_while_falling_after_a_forced_disarm_is_refused_until_on_the_ground(ardupilot):
    """Force-disarmed at 2 m it falls; an arm (not forced) while it is still in the air is refused
    with a reason. GUIDED is armable and the estimate is ready, so only the not-landed check stands
    in the way: once it is on the ground the very same command arms it."""
    _, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    seen = len(c.texts)
    # Back to back (a 2 m fall takes 0.64 s, 64 ms of wall time at 10x): the forced disarm, then arm.
    c.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    c.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    acks = [c.wait_type("COMMAND_ACK").result for _ in range(2)]
    assert acks == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_FAILED]
    # Sent after the refusal, so no higher than the vehicle was then: still up, disarmed, falling.
    lp = c.wait_type("LOCAL_POSITION_NED")
    assert -lp.z > 1.0 and lp.vz > 0.1, (lp.z, lp.vz)
    assert c.wait_type("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert not c.wait_type("HEARTBEAT").base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    if "Arm: Mode not armable" not in c.texts[seen:]:
        c.wait_type("STATUSTEXT", lambda s: s.text == "Arm: Mode not armable", 1.0)
    c.wait_type("EXTENDED_SYS_STATE", lambda e: e.landed_state == M.MAV_LANDED_STATE_ON_GROUND, 3.0)
    assert c.wait_type("HEARTBEAT").custom_mode == 4  # still GUIDED
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    c.wait_type("HEARTBEAT", lambda h: h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 1.0)


def test_bad_setpoints_are_rejected_and_never_flown(ardupilot):
    sitl, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    nan, inf = math.nan, math.inf
    c.target_local(3527, vel=(nan, 0, 0))
    c.target_local(3527, vel=(0, inf, 0))
    c.target_local(3527, vel=(1e6, 0, 0))
    c.target_local(3576, pos=(1e7, 0, -2))
    c.target_local(3527, frame=99, vel=(1, 0, 0))
    c.target_local(3135, acc=(1, 0, 0))  # acceleration only
    c.target_local(2503, vel=(0, 0, 0), yaw=nan)
    c.wait_type("SYS_STATUS", lambda s: s.errors_count1 >= 7)
    assert sitl.call(lambda: sitl.autopilots[0].counters.setpoints_rejected) == 7
    c.wait_sim(2.0)
    lp = c.wait_type("LOCAL_POSITION_NED")
    assert abs(lp.z + 2.0) < 0.1 and math.hypot(lp.x, lp.y) < 0.05 and _speed(lp) < 0.05


def test_position_targets_fly_to_a_point_relative_to_home(ardupilot):
    _, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    c.target_local(3576, pos=(3.0, -2.0, -4.0))  # position only, LOCAL_NED
    c.wait_type("LOCAL_POSITION_NED", lambda p: math.dist((p.x, p.y, p.z), (3, -2, -4)) < 0.05, 15.0)
    c.target_local(3576, frame=M.MAV_FRAME_LOCAL_OFFSET_NED, pos=(-1.0, 0.0, 0.0))
    c.wait_type("LOCAL_POSITION_NED", lambda p: math.dist((p.x, p.y, p.z), (2, -2, -4)) < 0.05, 15.0)


def test_each_vehicle_has_its_own_home_and_local_origin():
    with SitlThread(3, "ardupilot", SPEED, extra_args=["--spacing", "5"]) as sitl:
        plane = TangentPlane(sitl.plan.homes[0])
        for i, port in enumerate(sitl.listen_ports):
            with Client(port, target=i + 1) as c:
                assert c.wait_type("HEARTBEAT").get_srcSystem() == i + 1
                lp = c.wait_type("LOCAL_POSITION_NED")
                assert (lp.x, lp.y, lp.z) == (0.0, 0.0, 0.0)
                gp = c.wait_type("GLOBAL_POSITION_INT")
                e, n, u = plane.to_enu(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt / 1000)
                assert abs(e - 5.0 * i) < 0.02 and abs(n) < 0.02 and abs(u) < 0.01
                home = c.wait_type("HOME_POSITION")
                assert (home.latitude, home.longitude) == (gp.lat, gp.lon)


def test_global_targets_and_reposition_fly_to_lat_lon(ardupilot):
    sitl, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    plane = TangentPlane(sitl.plan.homes[0])
    lat, lon, _ = plane.to_geodetic((2.0, 3.0, 0.0))  # 2 m east, 3 m north
    c.mav.set_position_target_global_int_send(
        0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 3576, round(lat * 1e7), round(lon * 1e7), 3.0,
        0, 0, 0, 0, 0, 0, 0, 0,
    )  # fmt: skip
    c.wait_type("LOCAL_POSITION_NED", lambda p: math.dist((p.x, p.y, p.z), (3, 2, -3)) < 0.05, 15.0)
    lat, lon, alt = plane.to_geodetic((-1.0, 0.0, 4.0))
    ack = c.command_int(
        M.MAV_CMD_DO_REPOSITION,
        M.MAV_FRAME_GLOBAL,
        -1,
        0,
        0,
        math.nan,
        round(lat * 1e7),
        round(lon * 1e7),
        alt,
    )
    assert ack.result == M.MAV_RESULT_ACCEPTED
    c.wait_type("LOCAL_POSITION_NED", lambda p: math.dist((p.x, p.y, p.z), (0, -1, -4)) < 0.05, 15.0)
    assert c.command_int(M.MAV_CMD_DO_REPOSITION, 0, x=10**9, y=0, z=math.nan).result == M.MAV_RESULT_DENIED


def _ramp_error(c: Client, mask: int, a: float = 0.5, sim_s: float = 2.0) -> float:
    """Fly a north velocity ramp v = a t at 10 Hz with ``mask``; return v_cmd - v_flown at the end."""
    v = t_sent = 0.0
    for _ in range(round(sim_s * 10)):
        v += a * 0.1
        t_sent = c.t_sim_s
        c.target_local(mask, vel=(v, 0.0, 0.0), acc=(a, 0.0, 0.0))
        c.wait_sim(0.1)
    lp = c.wait_type("LOCAL_POSITION_NED")
    return v + a * (lp.time_boot_ms / 1000 - t_sent) - lp.vx  # the ramp's value when measured


def test_acceleration_feed_forward_removes_the_velocity_lag(ardupilot):
    """ArduCopter shapes velocity targets with tau = WPNAV_ACCEL / PSC_JERK_XY = 0.5 s; a matching
    acceleration (type_mask 3079) leaves nothing to correct (MAVLINK.md, measured on ArduCopter)."""
    _, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    lag_vel_only = _ramp_error(c, 3527)  # acceleration ignored
    _fly_velocity(c, 0.0, 0.0, 0.0, 3.0)
    lag_vel_acc = _ramp_error(c, 3079)
    assert 0.15 < lag_vel_only < 0.35  # ~ a tau = 0.25 m/s
    assert abs(lag_vel_acc) < 0.06


def test_position_plus_velocity_targets_track_a_moving_point(ardupilot):
    _, c = ardupilot
    c.takeoff_ardupilot(2.0, SPEED)
    t0 = c.t_sim_s
    for _ in range(30):  # a point moving east at 1 m/s from (0, 0, 2), type_mask 3520
        t = c.t_sim_s - t0
        c.target_local(3520, pos=(0.0, t, -2.0), vel=(0.0, 1.0, 0.0))
        c.wait_sim(0.1)
    lp = c.wait_type("LOCAL_POSITION_NED")
    expected_e = lp.time_boot_ms / 1000 - t0
    assert abs(lp.vy - 1.0) < 0.05 and abs(lp.y - expected_e) < 0.35 and abs(lp.x) < 0.02
