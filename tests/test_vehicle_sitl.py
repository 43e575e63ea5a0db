"""The vehicle proxy against the bundled SITL (a separate process on real UDP), both flavours.

The emulator runs sped up (x10): every wait here is on a vehicle event or the vehicles' own
clock (time_boot_ms), never a wall-clock sleep standing in for one.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from test_fly_helpers import assert_px4_offboard_launch, px4_launch
from test_link_peer import async_test

from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mavlink import CommandDenied, Link, NotReady, TlogWriter, VehicleError
from gcs_formation.vehicles.vehicle import Vehicle, positions_enu

SPEEDUP = 10.0
ROOT = Path(__file__).resolve().parents[1]
NOT_READY_TEXT = {
    "ardupilot": "PreArm: Need Position Estimate",
    "px4": "Preflight Fail: No valid position estimate",
}
FLAVOURS = ["ardupilot", "px4"]


@contextlib.asynccontextmanager
async def sitl(flavour: str, count: int = 3, *, ready_delay_s: float = 2.0, extra: tuple[str, ...] = ()):
    """Start ``count`` emulated vehicles; yield their announced lines as dicts; stop them (by PID)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sitl", "--count", str(count), "--flavour", flavour,
        "--speedup", str(SPEEDUP), "--base-port", "0", "--out-base", "0",
        "--ready-delay", str(ready_delay_s), *extra,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
    )  # fmt: skip
    try:
        lines = []
        while True:
            line = (await asyncio.wait_for(proc.stdout.readline(), 30)).decode()
            if not line:
                raise AssertionError(f"sitl exited: {(await proc.stderr.read()).decode()}")
            if line.startswith("SITL vehicle"):
                lines.append(dict(re.findall(r"(\w+)=(\S+)", line)))
            if line.startswith("SITL ready"):
                break
        yield lines
    finally:
        if proc.returncode is None:
            proc.terminate()
        await proc.wait()


@contextlib.asynccontextmanager
async def flying_fleet(
    flavour: str, count: int = 3, *, positions: bool = True, tlog: TlogWriter | None = None, **kw
):
    """SITL vehicles behind one udpout link each (we talk first), heartbeats (and positions) in."""
    async with sitl(flavour, count, **kw) as lines:
        links = [await Link(f"udpout:{ln['listen']}", heartbeat_hz=SPEEDUP, tlog=tlog).open() for ln in lines]
        try:
            vs = [
                Vehicle(link, name=f"R{i + 1}", command_retry_s=0.3, setpoint_keepalive_hz=10.0)
                for i, link in enumerate(links)
            ]
            await asyncio.gather(*(v.wait_heartbeat(10) for v in vs))
            if positions:
                await asyncio.gather(*(v.wait_position(10) for v in vs))
                # The keep-alive runs at 10 Hz of vehicle time once the clock rate is measured
                # (>= 0.5 s of positions); before that, 10 Hz of wall time is 1 Hz at x10,
                # PX4's COM_OF_LOSS_T, and OFFBOARD would be left again (as the station does,
                # in its preflight).
                await asyncio.gather(
                    *(v.global_position.wait_for(lambda _g, v=v: v.sim_rate > 0.8 * SPEEDUP, 5) for v in vs)
                )
            yield vs
        finally:
            for link in links:
                await link.close()


async def fly_for(vs: list[Vehicle], vehicle_s: float, send) -> None:
    """Call ``send(v)`` for each vehicle at 20 Hz of vehicle time for ``vehicle_s`` vehicle seconds."""
    t_end = vs[0].vehicle_time_s() + vehicle_s
    while vs[0].vehicle_time_s() < t_end:
        for v in vs:
            send(v)
        await vs[0].global_position.next()  # paced by telemetry, i.e. by the vehicle's clock


@pytest.mark.parametrize("flavour", FLAVOURS)
@async_test
async def test_arm_takeoff_velocity_land_on_three_sitl_vehicles(flavour):
    async with flying_fleet(flavour) as vs:
        assert [v.system_id for v in vs] == [1, 2, 3]
        assert all(v.heartbeat.value.flavour == flavour for v in vs)
        home = await vs[0].wait_home(5)
        plane = LocalTangentPlane(home.lat_deg, home.lon_deg, home.alt_amsl_m)
        for v in vs:
            v.set_frame(plane)
        p0, _ = positions_enu(vs)
        # Separate EKF origins (each LOCAL_NED starts at its own home) but one common frame:
        # the emulator spaces the homes 5 m apart toward east.
        np.testing.assert_allclose(p0[:, 0], [0.0, 5.0, 10.0], atol=0.05)
        np.testing.assert_allclose(p0[:, 1:], 0.0, atol=0.05)
        assert all(abs(v.local_position.value.position_ned_m[0]) < 0.05 for v in vs)

        await asyncio.gather(*(v.start_offboard() for v in vs))
        await asyncio.gather(*(v.arm(readiness_timeout_s=30, retry_s=0.1) for v in vs))
        assert all(v.armed for v in vs)
        await asyncio.gather(*(v.takeoff(2.0) for v in vs))
        p1, t1 = positions_enu(vs)
        assert np.all(p1[:, 2] > 1.6) and np.all(p1[:, 2] < 2.5)
        mode = {"ardupilot": "GUIDED", "px4": "OFFBOARD"}[flavour]
        await asyncio.gather(*(v.wait_mode(mode, 5) for v in vs))

        # 1 m/s north for 3 vehicle-seconds, with the acceleration feed-forward form too.
        await fly_for(vs, 1.0, lambda v: v.send_velocity_ned(1.0, 0.0, 0.0))
        await fly_for(vs, 2.0, lambda v: v.send_velocity_accel_ned((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
        p2, t2 = positions_enu(vs)
        north = p2[:, 1] - p1[:, 1]
        assert np.all(north > 0.6 * (t2 - t1)) and np.all(north < 1.2 * (t2 - t1)), (north, t2 - t1)
        np.testing.assert_allclose(p2[:, 0] - p1[:, 0], 0.0, atol=0.3)  # no drift east or west
        # ENU east 1 m/s through the ENU helper.
        await fly_for(vs, 2.0, lambda v: v.send_velocity_enu([1.0, 0.0, 0.0]))
        p3, t3 = positions_enu(vs)
        assert np.all(p3[:, 0] - p2[:, 0] > 0.6 * (t3 - t2) - 0.5)

        await asyncio.gather(*(v.hold() for v in vs))
        hold = {"ardupilot": "BRAKE", "px4": "AUTO.LOITER"}[flavour]
        await asyncio.gather(*(v.wait_mode(hold, 5) for v in vs))
        await asyncio.gather(*(v.land() for v in vs))
        await asyncio.gather(*(v.wait_disarmed(60) for v in vs))
        assert [await v.wait_landed_state("ON_GROUND", 10) for v in vs] == ["ON_GROUND"] * 3
        p4, _ = positions_enu(vs)
        np.testing.assert_allclose(p4[:, 2], 0.0, atol=0.2)
        assert all(v.link.counters.bad == 0 for v in vs)


@async_test
async def test_px4_launches_the_offboard_way_and_climbs_in_offboard_without_overshoot(tmp_path):
    # Setpoints streaming before DO_SET_MODE OFFBOARD (the emulator, like PX4, refuses OFFBOARD
    # otherwise), OFFBOARD acknowledged and in the HEARTBEAT before arming, then the climb in
    # OFFBOARD to a position target above the vehicle's own x, y: never NAV_TAKEOFF or
    # AUTO.TAKEOFF. Read back from the .tlog of the link, in the order it was sent and heard.
    with TlogWriter(tmp_path / "launch.tlog") as tlog:
        async with flying_fleet("px4", 1, tlog=tlog) as (v,):
            await v.start_offboard()
            assert v.mode == "OFFBOARD" and not v.armed
            await v.arm(readiness_timeout_s=30, retry_s=0.1)
            n0, e0, _ = v.local_position.value.position_ned_m
            g = await v.takeoff(2.0)
            # takeoff's contract: within 5 cm, or past 85 % and settling (<= 0.15 m/s vertical)
            near = g.relative_alt_m >= 1.95
            settling = g.relative_alt_m >= 1.7 and abs(g.velocity_ned_mps[2]) <= 0.15
            assert (near or settling) and v.mode == "OFFBOARD", g
            # Held there by the keep-alive (repeating the climb target) for 3 vehicle seconds.
            t_end = v.vehicle_time_s() + 3.0
            alts = [(await v.global_position.next()).relative_alt_m]
            while v.vehicle_time_s() < t_end:
                alts.append((await v.global_position.next()).relative_alt_m)
            n1, e1, _ = v.local_position.value.position_ned_m
            assert v.mode == "OFFBOARD" and v.armed
            await v.land()
            await v.wait_disarmed(30)
    r = px4_launch(tmp_path / "launch.tlog", 1)
    assert_px4_offboard_launch(r)
    assert r.hold_target_ned_m[:2] == pytest.approx((n0, e0), abs=0.01)  # straight up, held
    climb = [h for h, _ in r.climb]
    assert max(climb) <= 2.03, max(climb)  # no overshoot of the 2 m target
    assert abs(alts[-1] - 2.0) <= 0.02, alts[-1]  # settled on it
    assert np.hypot(n1 - n0, e1 - e0) <= 0.05  # x, y kept


@pytest.mark.parametrize("flavour", FLAVOURS)
@async_test
async def test_arm_waits_through_the_pre_arm_refusals(flavour):
    # Ready 30 vehicle-seconds after boot (3 s of wall time at x10); positions from 15 s, the
    # clock rate measured by about 20 s: the first tries are refused.
    async with flying_fleet(flavour, 1, ready_delay_s=30.0) as (v,):
        await v.start_offboard()
        await v.arm(readiness_timeout_s=30, retry_s=0.1)
        texts = [s.text for s in v.statustexts]
        assert NOT_READY_TEXT[flavour] in texts
        assert v.armed
        await v.disarm()
        await v.wait_disarmed(5)


@pytest.mark.parametrize("flavour", FLAVOURS)
@async_test
async def test_arm_never_ready_gives_a_clear_error(flavour):
    # No GPS fix for a long time: no position either, and every arm is refused.
    async with flying_fleet(flavour, 1, ready_delay_s=3000.0, positions=False) as (v,):
        with pytest.raises(NotReady) as e:
            await v.arm(readiness_timeout_s=0.5, retry_s=0.1)
        msg = str(e.value)
        # ArduCopter's reasons in its first seconds (STABILIZE); sitl.readiness.prearm_failures
        early = {"ardupilot": "Arm: AHRS: not using configured AHRS type"}
        reason = early.get(flavour, NOT_READY_TEXT[flavour])
        assert reason in msg and "system id 1" in msg and "udpout:127.0.0.1:" in msg
        assert not v.armed


@async_test
async def test_ardupilot_takeoff_while_disarmed_is_refused_with_the_reason():
    async with flying_fleet("ardupilot", 1) as (v,):
        await v.start_offboard()
        with pytest.raises(CommandDenied) as e:
            await v.takeoff(2.0)
        assert e.value.command == "NAV_TAKEOFF" and "Takeoff: vehicle not armed" in e.value.reason
        assert e.value.result == "FAILED"


@async_test
async def test_px4_takeoff_while_disarmed_is_an_error_and_sends_no_climb_target():
    # PX4 climbs on a setpoint (no NAV_TAKEOFF to refuse): the proxy refuses it itself.
    async with flying_fleet("px4", 1) as (v,):
        await v.start_offboard()
        with pytest.raises(VehicleError, match=r"vehicle R1 \(system id 1, .*cannot take off while disarmed"):
            await v.takeoff(2.0)
        assert v._keepalive_stream is None and v.mode == "OFFBOARD" and not v.armed


@async_test
async def test_ardupilot_will_not_arm_in_land_mode():
    async with flying_fleet("ardupilot", 1) as (v,):
        await v.set_mode("LAND")
        await v.wait_mode("LAND", 5)
        with pytest.raises(CommandDenied, match="Arm: Mode not armable"):
            await v.arm(readiness_timeout_s=0.0)


@async_test
async def test_params_on_both_flavours_including_px4_bytewise_integers():
    async with flying_fleet("ardupilot", 1) as (ap,):
        assert await ap.get_param("PSC_JERK_XY") == 5.0
        assert await ap.set_param("PSC_JERK_XY", 20.0) == 20.0
        assert await ap.get_param("PSC_JERK_XY") == 20.0
        assert await ap.get_param("MAV_SYSID") == 1.0
    async with flying_fleet("px4", 2) as (_, px4):
        assert await px4.get_param("MAV_SYS_ID") == 2.0  # INT32, packed bitwise on the wire
        assert await px4.set_param("MIS_TAKEOFF_ALT", 3.0) == 3.0


@async_test
async def test_three_vehicles_sharing_one_listening_port():
    # The emulator's --gcs sends every vehicle to one address: one udpin link, three vehicles,
    # each command routed to its own vehicle's address.
    async with Link("udpin:127.0.0.1:0", heartbeat_hz=SPEEDUP) as link:
        port = link.local_address[1]
        async with sitl("ardupilot", 3, extra=("--gcs", f"127.0.0.1:{port}")):
            vs = [Vehicle(link, sid, command_retry_s=0.3) for sid in (1, 2, 3)]
            await asyncio.gather(*(v.wait_heartbeat(10) for v in vs))
            await vs[1].set_mode("GUIDED")
            await vs[1].wait_mode("GUIDED", 5)
            assert [v.mode for v in vs] == ["STABILIZE", "GUIDED", "STABILIZE"]
