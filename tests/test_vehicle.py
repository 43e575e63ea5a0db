"""The vehicle proxy against a scripted pymavlink autopilot: state, acks, refusals, timeouts, setpoints."""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
import socket
import struct
import time

import numpy as np
import pytest
from test_link_peer import PymavlinkPeer, async_test, default_script, mav2, refusing

from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mavlink import CommandDenied, CommandTimeout, Link, LinkError, NotReady, VehicleTimeout
from gcs_formation.vehicles.vehicle import (
    MASK_VELOCITY,
    MASK_VELOCITY_ACCEL,
    Vehicle,
    close_vehicles,
    keepalive_wake_delay_s,
    open_vehicles,
    positions_enu,
)


@contextlib.asynccontextmanager
async def vehicle_with_peer(system_id: int = 1, *, autopilot=mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, **peer_kw):
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        with PymavlinkPeer(
            f"udpout:127.0.0.1:{link.local_address[1]}", system_id=system_id, autopilot=autopilot, **peer_kw
        ) as peer:
            v = Vehicle(link, name="R1", command_retry_s=0.2)
            await v.wait_heartbeat(timeout=5)
            yield v, peer


def commands_received(peer: PymavlinkPeer, command: int) -> list:
    return [r.msg for r in peer.of_type("COMMAND_LONG") if r.msg.command == command]


# ---- state ---------------------------------------------------------------------------------
@async_test
async def test_heartbeat_gives_system_id_flavour_mode_and_armed():
    async with vehicle_with_peer(5) as (v, peer):
        hb = v.heartbeat.value
        assert (v.system_id, hb.flavour, hb.mode, hb.armed) == (5, "ardupilot", "STABILIZE", False)
        peer.state.custom_mode, peer.state.armed = 4, True
        hb = await v.wait_armed(True, timeout=5)
        assert hb.mode == "GUIDED" and v.armed and v.mode == "GUIDED"


@async_test
async def test_px4_flavour_and_mode_names_come_from_the_heartbeat():
    async with vehicle_with_peer(2, autopilot=mav2.MAV_AUTOPILOT_PX4) as (v, peer):
        assert v.heartbeat.value.flavour == "px4"
        peer.state.custom_mode = (4 << 16) | (3 << 24)
        assert (await v.wait_mode("AUTO.LOITER", timeout=5)).custom_mode == peer.state.custom_mode


@async_test
async def test_discovery_ignores_ground_stations_and_other_components():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        port = link.local_address[1]
        v = Vehicle(link)
        gcs = PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=9, autopilot=mav2.MAV_AUTOPILOT_INVALID)
        camera = PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=4, component_id=100)
        seen: set[tuple[int, int]] = set()
        both = asyncio.Event()

        def on(m):
            if m.get_type() == "HEARTBEAT":
                seen.add((m.get_srcSystem(), m.get_srcComponent()))
                if {(9, 1), (4, 100)} <= seen:
                    both.set()

        link.add_handler(on)
        with gcs, camera:
            # Both have talked, and neither is an autopilot on component 1.
            await asyncio.wait_for(both.wait(), 5)
            assert v.system_id is None and v.heartbeat.value is None
            with PymavlinkPeer(f"udpout:127.0.0.1:{port}", system_id=4):
                await v.wait_heartbeat(timeout=5)
        assert v.system_id == 4


@async_test
async def test_position_snapshot_is_in_the_common_enu_frame():
    async with vehicle_with_peer(1, position_hz=50) as (v, peer):
        st = peer.state
        g = await v.wait_position(timeout=5)
        assert v.snapshot() is None  # no frame yet
        # Put the common origin 10 m south and 20 m west of the vehicle, 2 m below it.
        ref = LocalTangentPlane(g.lat_deg, g.lon_deg, g.alt_amsl_m).to_geodetic([-20.0, -10.0, -2.0])
        v.set_frame(LocalTangentPlane(*(float(x) for x in ref)))
        s = v.snapshot()
        # Exact up to the planes' relative tilt (22 m / 6.4e6 m ~ 3.5e-6 rad, i.e. < 0.1 mm here).
        np.testing.assert_allclose(s.position_enu_m, [20.0, 10.0, 2.0], atol=1e-4)
        # GLOBAL_POSITION_INT vx, vy, vz = 10, -20, 30 cm/s NED -> ENU (-0.2, 0.1, -0.3) m/s.
        np.testing.assert_allclose(s.velocity_enu_mps, [-0.2, 0.1, -0.3], atol=1e-9)
        assert s.system_id == 1 and s.time_boot_s == pytest.approx(g.time_boot_ms / 1000, abs=1.0)
        # New telemetry moves the snapshot (1e-5 deg north ~ 1.1 m).
        st.lat_e7 += 100
        await v.global_position.wait_for(lambda p: p.lat_deg > g.lat_deg, timeout=5)
        p, t = positions_enu([v])
        assert p.shape == (1, 3) and p[0, 1] == pytest.approx(10.0 + 1.11, abs=0.01)
        assert t[0] >= s.time_boot_s and v.time_boot_ms is not None


@async_test
async def test_vehicle_clock_rate_is_measured_for_a_sped_up_vehicle():
    async with vehicle_with_peer(1, position_hz=50, clock_rate=5.0) as (v, _):
        assert v.sim_rate == 1.0
        await v.global_position.wait_for(lambda g: v.sim_rate != 1.0, timeout=5)
        assert v.sim_rate == pytest.approx(5.0, rel=0.05)
        assert v._keepalive_period_s() == pytest.approx(1 / (10 * v.sim_rate))
        t_vehicle = v.vehicle_time_s()
        assert t_vehicle >= v.global_position.value.time_boot_ms / 1000


@async_test
async def test_vehicle_time_never_runs_backwards_when_the_rate_estimate_is_high():
    async with vehicle_with_peer(1, position_hz=50, clock_rate=5.0) as (v, _):
        await v.wait_position(timeout=5)
        seen, drops_without_clamp = [], 0
        for _ in range(30):  # ~0.3 s: 15 new positions, each 20 ms x (40 - 5) = 0.7 s "behind"
            v.sim_rate = 40.0  # an over-estimate, as a sped-up clock measured early can give
            g = v.global_position.value
            raw = g.time_boot_ms * 1e-3 + (time.monotonic() - g.received_s) * v.sim_rate
            drops_without_clamp += bool(seen) and raw < seen[-1]
            seen.append(v.vehicle_time_s())
            await asyncio.sleep(0.01)  # let positions arrive (pacing, not synchronisation)
        assert drops_without_clamp > 0  # the extrapolation alone would step back
        assert seen == sorted(seen)


@async_test
async def test_statustext_landed_state_and_home_are_tracked():
    async with vehicle_with_peer(1) as (v, peer):
        peer.send(peer.conn.mav.extended_sys_state_encode(0, mav2.MAV_LANDED_STATE_ON_GROUND))
        assert await v.wait_landed_state("ON_GROUND", timeout=5) == "ON_GROUND"
        peer.statustext("EKF3 IMU0 is using GPS", severity=6)
        s = await v.statustext.wait_for(timeout=5)
        assert (s.severity, s.text) == (6, "EKF3 IMU0 is using GPS")
        peer.send(
            peer.conn.mav.home_position_encode(
                -353632620, 1491652370, 584000, 1.0, 2.0, -0.5, [1, 0, 0, 0], 0, 0, 0
            )
        )
        h = await v.wait_home(timeout=5, request=False)
        assert (h.lat_deg, h.lon_deg, h.alt_amsl_m) == pytest.approx((-35.363262, 149.165237, 584.0))
        assert h.position_ned_m == (1.0, 2.0, -0.5)


@async_test
async def test_waiting_for_a_silent_vehicle_says_where_we_listen():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        v = Vehicle(link, name="R2")
        with pytest.raises(VehicleTimeout) as e:
            await v.wait_heartbeat(timeout=0.2)
        msg = str(e.value)
        assert "vehicle R2" in msg and "udpin:127.0.0.1:0" in msg
        assert f"listening on 127.0.0.1:{link.local_address[1]}" in msg


# ---- commands ------------------------------------------------------------------------------
@async_test
async def test_set_mode_is_acknowledged_and_seen_in_the_heartbeat():
    async with vehicle_with_peer(3) as (v, peer):
        await v.set_mode("GUIDED")
        cmd = commands_received(peer, mav2.MAV_CMD_DO_SET_MODE)[0]
        assert (cmd.param1, cmd.param2, cmd.target_system, cmd.target_component) == (1, 4, 3, 1)
        await v.wait_mode("GUIDED", timeout=5)
        with pytest.raises(ValueError, match="unknown ArduCopter mode 'OFFBOARD'"):
            await v.set_mode("OFFBOARD")


@async_test
async def test_denied_command_carries_the_result_and_statustext_reason():
    script = refusing(
        mav2.MAV_CMD_COMPONENT_ARM_DISARM, mav2.MAV_RESULT_FAILED, "PreArm: Need Position Estimate"
    )
    async with vehicle_with_peer(2, script=script) as (v, _):
        with pytest.raises(CommandDenied) as e:
            await v.command_long(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert (e.value.result, e.value.reason) == ("FAILED", "PreArm: Need Position Estimate")
        msg = str(e.value)
        assert "COMPONENT_ARM_DISARM refused by vehicle R1 (system id 2, udpin:127.0.0.1:0): FAILED" in msg
        assert msg.endswith("PreArm: Need Position Estimate")


@async_test
async def test_a_long_reason_sent_in_statustext_chunks_arrives_whole():
    reason = "PreArm: Battery voltage 9.8V is below minimum threshold 10.5V set by BATT_ARM_VOLT"
    script = refusing(mav2.MAV_CMD_COMPONENT_ARM_DISARM, mav2.MAV_RESULT_FAILED, reason)
    async with vehicle_with_peer(2, script=script) as (v, _):
        with pytest.raises(CommandDenied) as e:
            await v.command_long(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert e.value.reason == reason  # two chunks on the wire (id 1, chunk_seq 0 and 1), one text
        assert [s.text for s in v.statustexts] == [reason]


@async_test
async def test_an_ack_addressed_to_another_ground_station_is_not_ours():
    def script(peer, m):
        if m.command == mav2.MAV_CMD_COMPONENT_ARM_DISARM:  # first a DENIED for GCS 42, then ours
            peer.send(peer.conn.mav.command_ack_encode(m.command, mav2.MAV_RESULT_DENIED, 0, 0, 42, 190))
        return default_script(peer, m)

    async with vehicle_with_peer(2, script=script) as (v, _):
        ack = await v.command_long(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == mav2.MAV_RESULT_ACCEPTED and ack.target_system == v.link.mav.srcSystem


@async_test
async def test_arm_waits_for_readiness_then_arms():
    script = refusing(
        mav2.MAV_CMD_COMPONENT_ARM_DISARM, mav2.MAV_RESULT_FAILED, "PreArm: Need Position Estimate", times=3
    )
    async with vehicle_with_peer(1, script=script) as (v, peer):
        await v.arm(readiness_timeout_s=10, retry_s=0.05)
        assert v.armed
        arms = commands_received(peer, mav2.MAV_CMD_COMPONENT_ARM_DISARM)
        assert len(arms) >= 4 and all(c.param1 == 1 for c in arms)  # 3 refusals, then the arm


@async_test
async def test_arm_gives_up_after_the_readiness_timeout_with_the_last_reason():
    script = refusing(
        mav2.MAV_CMD_COMPONENT_ARM_DISARM, mav2.MAV_RESULT_TEMPORARILY_REJECTED, "PreArm: GPS 1: Bad fix"
    )
    async with vehicle_with_peer(1, script=script) as (v, peer):
        with pytest.raises(NotReady) as e:
            await v.arm(readiness_timeout_s=0.5, retry_s=0.1)
        msg = str(e.value)
        assert "not ready to arm after 0.5 s" in msg and "TEMPORARILY_REJECTED: PreArm: GPS 1: Bad fix" in msg
        assert "system id 1" in msg
        assert len(commands_received(peer, mav2.MAV_CMD_COMPONENT_ARM_DISARM)) >= 3


@async_test
async def test_unanswered_command_is_resent_for_its_budget_then_times_out():
    async with vehicle_with_peer(6, script=lambda peer, m: None) as (v, peer):
        v.command_budget_s = 1.0
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout) as e:
            await v.command_long(mav2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
        waited = time.monotonic() - t0
        msg = str(e.value)
        assert "NAV_TAKEOFF to vehicle R1 (system id 6, udpin:127.0.0.1:0)" in msg
        sends = int(re.search(r"no COMMAND_ACK after (\d+) tries 0.2 s apart", msg).group(1))
        assert 3 <= sends <= 6 and waited >= 1.0  # 1 s of retries 0.2 s apart, not a fixed count
        got = await asyncio.to_thread(
            peer.wait, lambda rs: sum(r.msg.get_type() == "COMMAND_LONG" for r in rs) >= sends
        )
        tries = [r.msg for r in got if r.msg.get_type() == "COMMAND_LONG"]
        assert [c.confirmation for c in tries] == list(range(sends))


@async_test
async def test_a_mode_change_whose_ack_is_lost_is_confirmed_by_the_heartbeat():
    def script(peer, m):
        default_script(peer, m)  # the vehicle changes mode ...
        return None  # ... and its ack is lost, every time

    async with vehicle_with_peer(1, script=script) as (v, _):
        assert await v.command_long(mav2.MAV_CMD_DO_SET_MODE, 1, 4, done=lambda: v.mode == "GUIDED") is None
        await v.set_mode("BRAKE")
        assert v.mode == "BRAKE"
        await v.arm()
        assert v.armed


@async_test
async def test_a_refused_retry_of_a_takeoff_that_worked_counts_as_done():
    sent = {"n": 0}

    def script(peer, m):
        if m.command != mav2.MAV_CMD_NAV_TAKEOFF:
            return default_script(peer, m)
        sent["n"] += 1
        if sent["n"] == 1:
            return None  # it climbs, but the ack is lost
        peer.state.relative_alt_mm = 1200  # the climb shows in its telemetry only now
        return mav2.MAV_RESULT_FAILED, "Takeoff: already flying"  # Mode::do_user_takeoff

    async with vehicle_with_peer(1, script=script, position_hz=10.0) as (v, peer):
        peer.state.armed, peer.state.custom_mode = True, 4
        await v.wait_armed(True)
        await v.wait_position()
        await v.flavour.takeoff(v, 2.0)
        assert sent["n"] == 2


@async_test
async def test_a_refused_first_takeoff_still_raises():
    script = refusing(mav2.MAV_CMD_NAV_TAKEOFF, mav2.MAV_RESULT_FAILED, "Takeoff: not armed")
    async with vehicle_with_peer(1, script=script) as (v, peer):
        with pytest.raises(CommandDenied, match="Takeoff: not armed"):
            await v.flavour.takeoff(v, 2.0)
        assert len(commands_received(peer, mav2.MAV_CMD_NAV_TAKEOFF)) == 1


@async_test
async def test_a_lost_first_try_is_resent_and_then_acknowledged():
    seen = {"n": 0}

    def script(peer, m):
        seen["n"] += 1
        return None if seen["n"] == 1 else default_script(peer, m)

    async with vehicle_with_peer(1, script=script) as (v, peer):
        ack = await v.command_long(mav2.MAV_CMD_REQUEST_MESSAGE, 242)
        assert ack.result == mav2.MAV_RESULT_ACCEPTED
        assert [c.confirmation for c in commands_received(peer, mav2.MAV_CMD_REQUEST_MESSAGE)] == [0, 1]


@async_test
async def test_in_progress_waits_for_the_final_ack():
    def script(peer, m):
        peer.send(peer.conn.mav.command_ack_encode(m.command, mav2.MAV_RESULT_IN_PROGRESS, 50, 0, 255, 190))
        return mav2.MAV_RESULT_ACCEPTED, None

    async with vehicle_with_peer(1, script=script) as (v, peer):
        ack = await v.command_long(mav2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2)
        assert ack.result == mav2.MAV_RESULT_ACCEPTED
        assert len(commands_received(peer, mav2.MAV_CMD_NAV_TAKEOFF)) == 1


@async_test
async def test_ardupilot_land_falls_back_to_mode_land_when_nav_land_is_unsupported():
    script = refusing(mav2.MAV_CMD_NAV_LAND, mav2.MAV_RESULT_UNSUPPORTED, None)
    async with vehicle_with_peer(1, script=script) as (v, _):
        await v.land()
        await v.wait_mode("LAND", timeout=5)


# ---- parameters ----------------------------------------------------------------------------
@async_test
async def test_set_and_get_param_round_trip():
    async with vehicle_with_peer(1) as (v, peer):
        assert await v.set_param("PSC_JERK_XY", 20.0) == 20.0
        assert peer.state.params["PSC_JERK_XY"] == (20.0, mav2.MAV_PARAM_TYPE_REAL32)
        peer.state.params["WPNAV_ACCEL"] = (250.0, mav2.MAV_PARAM_TYPE_REAL32)
        assert await v.get_param("WPNAV_ACCEL") == 250.0
        assert v.params["WPNAV_ACCEL"] == 250.0


@async_test
async def test_px4_integer_params_are_packed_bitwise():
    async with vehicle_with_peer(1, autopilot=mav2.MAV_AUTOPILOT_PX4) as (v, peer):
        bitwise_7 = struct.unpack("<f", struct.pack("<i", 7))[0]
        peer.state.params["COM_RCL_EXCEPT"] = (bitwise_7, mav2.MAV_PARAM_TYPE_INT32)
        assert await v.get_param("COM_RCL_EXCEPT") == 7.0
        assert await v.set_param("COM_RCL_EXCEPT", 4) == 4.0
        wire, ptype = peer.state.params["COM_RCL_EXCEPT"]
        assert ptype == mav2.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", wire))[0] == 4


@async_test
async def test_unanswered_param_read_times_out_clearly():
    async with vehicle_with_peer(1) as (v, _):
        want = r"PARAM_REQUEST_READ NO_SUCH to vehicle R1 \(system id 1.*no PARAM_VALUE after 2 tries"
        with pytest.raises(CommandTimeout, match=want):
            await v.get_param("NO_SUCH", tries=2, retry_s=0.2)


# ---- setpoints -----------------------------------------------------------------------------
def _setpoints(peer: PymavlinkPeer, n: int) -> list:
    got = peer.wait(lambda rs: sum(r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for r in rs) >= n)
    return [r.msg for r in got if r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


@async_test
async def test_velocity_setpoints_reach_the_vehicle_in_local_ned():
    async with vehicle_with_peer(8) as (v, peer):
        assert v.send_velocity_ned(1.0, -2.0, 0.5)
        assert v.send_velocity_accel_ned((0.1, 0.2, 0.3), (1.0, 0.0, -1.0))
        assert v.send_velocity_enu([1.0, 2.0, 3.0])  # east 1, north 2, up 3
        assert v.send_velocity_ned(0.0, 0.0, 0.0, yaw=1.5)
        sp = await asyncio.to_thread(_setpoints, peer, 4)
        assert all((m.target_system, m.target_component, m.coordinate_frame) == (8, 1, 1) for m in sp)
        assert (sp[0].type_mask, sp[0].vx, sp[0].vy, sp[0].vz) == (3527, 1.0, -2.0, 0.5)
        assert sp[1].type_mask == 3079 == MASK_VELOCITY_ACCEL
        assert (sp[1].afx, sp[1].afz) == pytest.approx((1.0, -1.0))
        assert (sp[2].type_mask, sp[2].vx, sp[2].vy, sp[2].vz) == (MASK_VELOCITY, 2.0, 1.0, -3.0)
        assert sp[3].type_mask == 2503 and sp[3].yaw == pytest.approx(1.5)


@async_test
async def test_keepalive_sends_zero_velocity_while_the_station_is_silent():
    async with vehicle_with_peer(1) as (v, peer):
        v.setpoint_keepalive_hz = 50.0
        v.send_velocity_ned(1.0, 0.0, 0.0)
        v.start_setpoint_keepalive()
        sp = await asyncio.to_thread(_setpoints, peer, 4)
        v.stop_setpoint_keepalive()
        assert sp[0].vx == 1.0
        assert all((m.vx, m.vy, m.vz, m.type_mask) == (0.0, 0.0, 0.0, 3527) for m in sp[1:])


def test_keepalives_of_vehicles_with_different_clock_rates_wake_at_the_same_instants():
    # 10 Hz of vehicle time on clocks measured at 0.999x-1.001x (and 10x): one grid per fleet.
    for now in (0.0, 12.3456789, 1e5 + 0.0623):
        for periods in ((0.1 / 0.999, 0.1, 0.1 / 1.001), (0.01 / 0.999, 0.01 / 1.001)):
            wakes = {now + keepalive_wake_delay_s(now, p) for p in periods}
            assert len(wakes) == 1, (now, periods, wakes)
            for p in periods:
                d = keepalive_wake_delay_s(now, p)
                step = 2.0 ** math.floor(math.log2(p))
                assert step <= p < 2 * step and 0 < d <= step  # never later than one step: gap < 2 periods
                assert (now + d) / step == pytest.approx(round((now + d) / step), abs=1e-6)


@async_test
async def test_px4_offboard_start_streams_setpoints_before_the_mode_change():
    async with vehicle_with_peer(1, autopilot=mav2.MAV_AUTOPILOT_PX4) as (v, peer):
        await v.start_offboard()
        v.stop_setpoint_keepalive()
        await v.wait_mode("OFFBOARD", timeout=5)
        with peer._cond:
            kinds = [r.msg.get_type() for r in peer.received if r.msg.get_type() != "HEARTBEAT"]
        first_mode = kinds.index("COMMAND_LONG")
        assert kinds[:first_mode].count("SET_POSITION_TARGET_LOCAL_NED") >= 3
        cmd = commands_received(peer, mav2.MAV_CMD_DO_SET_MODE)[0]
        assert (cmd.param1, cmd.param2, cmd.param3) == (1, 6, 0)


def px4_offboard_rules(peer: PymavlinkPeer, m: object) -> tuple[int, str | None]:
    """PX4's rules that matter here: OFFBOARD only while setpoints arrive (within 1 s, as
    COM_OF_LOSS_T); LOCAL_POSITION_NED on REQUEST_MESSAGE (north 1.5, east -2.5, down -0.1 m)."""
    if m.command == mav2.MAV_CMD_DO_SET_MODE and int(m.param2) == 6:
        recent = [r for r in peer.of_type("SET_POSITION_TARGET_LOCAL_NED") if time.monotonic() - r.t_s < 1.0]
        if not recent:
            return mav2.MAV_RESULT_TEMPORARILY_REJECTED, "Switching to Offboard is currently not available"
    if m.command == mav2.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        peer.send(peer.conn.mav.local_position_ned_encode(peer.time_boot_ms(), 1.5, -2.5, -0.1, 0, 0, 0))
    return default_script(peer, m)


def _kinds(peer: PymavlinkPeer) -> list[tuple[str, object]]:
    """What the peer received, in order, as (kind, message): "sp" setpoints, command names."""
    out = []
    with peer._cond:
        for r in peer.received:
            t = r.msg.get_type()
            if t == "SET_POSITION_TARGET_LOCAL_NED":
                out.append(("sp", r.msg))
            elif t == "COMMAND_LONG":
                out.append((mav2.enums["MAV_CMD"][r.msg.command].name, r.msg))
    return out


@async_test
async def test_px4_launch_order_at_the_vehicle_setpoints_offboard_arm_then_a_climb_setpoint():
    px4 = {"autopilot": mav2.MAV_AUTOPILOT_PX4, "position_hz": 50, "script": px4_offboard_rules}
    async with vehicle_with_peer(1, **px4) as (v, peer):
        await v.wait_position(5)
        await v.start_offboard()
        assert v.mode == "OFFBOARD"
        await v.arm(readiness_timeout_s=2, retry_s=0.1)
        climb = asyncio.ensure_future(v.takeoff(2.0, timeout_s=10))

        def climbing(rs) -> bool:
            return any(getattr(r.msg, "type_mask", None) == 3072 for r in rs)

        await asyncio.to_thread(peer.wait, climbing)
        peer.state.relative_alt_mm = 2000  # "there": takeoff() returns, the stream goes on
        await climb
        v.send_velocity_ned(0.5, 0.0, 0.0)  # the caller's own setpoint ends the climb stream
        n_before = len(_setpoints(peer, 1))
        later = (await asyncio.to_thread(_setpoints, peer, n_before + 3))[n_before:]
        v.stop_setpoint_keepalive()

    kinds = _kinds(peer)
    names = [k for k, _ in kinds]
    offboard = next(i for i, (k, m) in enumerate(kinds) if k == "MAV_CMD_DO_SET_MODE" and m.param2 == 6)
    arm = next(i for i, (k, m) in enumerate(kinds) if k == "MAV_CMD_COMPONENT_ARM_DISARM" and m.param1 == 1)
    first_climb = next(i for i, (k, m) in enumerate(kinds) if k == "sp" and m.type_mask == 3072)
    assert names[:offboard].count("sp") >= 3 and names.index("sp") < offboard  # streaming first
    assert offboard < arm < first_climb
    assert names[offboard + 1 : arm].count("MAV_CMD_DO_SET_MODE") == 0
    assert "MAV_CMD_NAV_TAKEOFF" not in names
    # The climb: straight above the vehicle's own LOCAL_NED x, y, starting at its z, upward.
    points = [m for k, m in kinds[first_climb:] if k == "sp" and m.type_mask == 3072]
    assert all((m.x, m.y, m.vx, m.vy) == pytest.approx((1.5, -2.5, 0.0, 0.0)) for m in points)
    assert -0.1 - 0.2 < points[0].z <= -0.1 and all(m.vz <= 0 for m in points)
    assert [m.z for m in points] == sorted((m.z for m in points), reverse=True)  # only up
    assert all(m.type_mask == MASK_VELOCITY and (m.vx, m.vy, m.vz) == (0, 0, 0) for m in later[1:])


@async_test
async def test_px4_offboard_refused_says_which_vehicle_and_that_setpoints_must_arrive():
    always_refused = refusing(
        mav2.MAV_CMD_DO_SET_MODE,
        mav2.MAV_RESULT_TEMPORARILY_REJECTED,
        "Switching to Offboard is currently not available",
    )
    async with vehicle_with_peer(4, autopilot=mav2.MAV_AUTOPILOT_PX4, script=always_refused) as (v, peer):
        with pytest.raises(CommandDenied) as e:
            await v.start_offboard()
        v.stop_setpoint_keepalive()
    msg = str(e.value)
    assert msg.startswith("DO_SET_MODE refused by vehicle R1 (system id 4, udpin:127.0.0.1:")
    assert "TEMPORARILY_REJECTED: Switching to Offboard is currently not available" in msg
    assert "PX4 enters OFFBOARD only while setpoints arrive" in msg and "are they reaching it?" in msg
    assert e.value.result == "TEMPORARILY_REJECTED" and not v.armed
    assert not commands_received(peer, mav2.MAV_CMD_COMPONENT_ARM_DISARM)


@async_test
async def test_setpoints_before_the_first_heartbeat_are_an_error():
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=0) as link:
        v = Vehicle(link, name="R3")
        with pytest.raises(Exception, match="before the vehicle's first HEARTBEAT"):
            v.send_velocity_ned(0, 0, 0)


@async_test
async def test_open_vehicles_waits_for_all_and_closes_everything_on_a_silent_one():
    with PymavlinkPeer("udpin:127.0.0.1:0", system_id=1) as peer:
        silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        silent.bind(("127.0.0.1", 0))
        try:
            good = f"udpout:127.0.0.1:{peer.port}"
            bad = f"udpout:127.0.0.1:{silent.getsockname()[1]}"
            vs = await open_vehicles([good], heartbeat_timeout_s=5)
            assert vs[0].system_id == 1 and vs[0].name == "R1" and vs[0].link.is_open
            await close_vehicles(vs)
            assert not vs[0].link.is_open
            with pytest.raises(VehicleTimeout, match=rf"vehicle R2 \(system id \?, {bad}\)"):
                await open_vehicles([good, bad], heartbeat_timeout_s=0.5)
        finally:
            silent.close()
    with pytest.raises(LinkError, match=r"udpin:1\.2\.3.*missing port"):
        await open_vehicles(["udpin:1.2.3"])
