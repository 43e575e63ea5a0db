"""MAVSDK (an independent C++ MAVLink implementation) flies three emulated vehicles.

One MAVSDK instance, three ``udpout://`` connections (one per vehicle's listen port, as a
ground station talks to three real autopilots): arm once ready, take off, fly velocity
setpoints through MAVSDK's offboard plugin (GUIDED on ardupilot, OFFBOARD on px4), climb,
land. Each vehicle flies a different direction, and each must move that way in both
LOCAL_POSITION_NED (MAVSDK's position_velocity_ned) and GLOBAL_POSITION_INT (MAVSDK's
position): north is north, up is up.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

# A hard import on purpose: mavsdk is a pinned test dependency (.ci/run installs it), and a
# skipped MAVSDK test would let CI pass without the independent client ever flying.
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import VelocityNedYaw

from sitl.frames import TangentPlane
from sitl.harness import SitlThread

SPEED = 5.0
# Velocity (north, east) each vehicle flies, m/s.
DIRECTIONS = {1: (1.0, 0.0), 2: (0.0, 1.0), 3: (-0.7, -0.7)}


async def _systems(m: Mavsdk, n: int, timeout_s: float) -> dict[int, object]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        systems = {await s.get_system_id(): s for s in await m.get_systems()}
        if len(systems) >= n and all([await s.has_autopilot() for s in systems.values()]):
            return systems
        await asyncio.sleep(0.05)
    raise AssertionError(f"MAVSDK found {len(systems)} of {n} autopilots within {timeout_s} s")


async def _arm_when_ready(action: ActionAsync, timeout_s: float) -> int:
    """Arm, retrying while the vehicle refuses (not ready yet); returns the refusals seen."""
    refusals = 0
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            await action.arm()
            return refusals
        except ActionError:
            refusals += 1
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


async def _until(agen, pred, timeout_s: float, what: str):
    async def first():
        async for x in agen:
            if pred(x):
                return x
        return None

    try:
        return await asyncio.wait_for(first(), timeout_s)
    except TimeoutError:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}") from None


async def _sim_wait(sitl: SitlThread, sim_s: float, timeout_s: float = 30.0) -> None:
    """Let ``sim_s`` seconds of the vehicles' simulated time pass (not wall time: a loaded
    machine runs the emulator slower than its speed-up, and the flight must still last as long)."""
    t_end = sitl.clock.t_s + sim_s
    deadline = time.monotonic() + timeout_s
    while sitl.clock.t_s < t_end:
        if time.monotonic() > deadline:
            raise AssertionError(f"simulated time did not reach {t_end:.2f} s within {timeout_s} s")
        await asyncio.sleep(0.01)


async def _fly_one(sitl: SitlThread, sysid: int, system, flavour: str) -> None:
    action, tel, off = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
    plane = TangentPlane(sitl.plan.homes[sysid - 1])
    refusals = await _arm_when_ready(action, timeout_s=10.0)
    assert refusals >= 1, "the vehicle should refuse to arm before its position estimate is ready"
    alt = await action.get_takeoff_altitude()
    await action.takeoff()
    await _until(
        tel.subscribe_position(), lambda p: p.relative_altitude_m > alt - 0.1, 15.0, "take-off altitude"
    )
    await _sim_wait(sitl, 5.0)  # hover a little
    lp0, gp0 = await tel.position_velocity_ned(), await tel.position()
    assert abs(gp0.relative_altitude_m - alt) < 0.1 and abs(-lp0.position.down_m - alt) < 0.1

    vn, ve = DIRECTIONS[sysid]
    await off.set_velocity_ned(VelocityNedYaw(vn, ve, 0.0, 0.0))
    await off.start()
    await _sim_wait(sitl, 4.0)
    lp1, gp1 = await tel.position_velocity_ned(), await tel.position()
    await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -0.5, 0.0))  # up
    await _sim_wait(sitl, 3.0)
    lp2, gp2 = await tel.position_velocity_ned(), await tel.position()
    await off.stop()

    # LOCAL_POSITION_NED: moved along the commanded direction, at the commanded speed.
    dn, de = lp1.position.north_m - lp0.position.north_m, lp1.position.east_m - lp0.position.east_m
    along = (dn * vn + de * ve) / math.hypot(vn, ve)
    across = (-dn * ve + de * vn) / math.hypot(vn, ve)
    assert along > 2.0 and abs(across) < 0.1, (sysid, dn, de)
    v = lp1.velocity
    assert abs(v.north_m_s - vn) < 0.1 and abs(v.east_m_s - ve) < 0.1 and abs(v.down_m_s) < 0.1
    # GLOBAL_POSITION_INT: the same displacement on the globe.
    e0, n0, _ = plane.to_enu(gp0.latitude_deg, gp0.longitude_deg, gp0.absolute_altitude_m)
    e1, n1, _ = plane.to_enu(gp1.latitude_deg, gp1.longitude_deg, gp1.absolute_altitude_m)
    assert abs((n1 - n0) - dn) < 0.15 and abs((e1 - e0) - de) < 0.15, (sysid, n1 - n0, e1 - e0, dn, de)
    assert (gp1.latitude_deg - gp0.latitude_deg) * vn >= 0 and (
        gp1.longitude_deg - gp0.longitude_deg
    ) * ve >= 0
    # Up is up in both.
    assert lp2.position.down_m < lp1.position.down_m - 0.5
    assert gp2.relative_altitude_m > gp1.relative_altitude_m + 0.5
    assert gp2.absolute_altitude_m > gp1.absolute_altitude_m + 0.5

    await action.land()
    await _until(tel.subscribe_armed(), lambda a: not a, 20.0, "disarm after landing")
    assert not await tel.in_air()
    lp3 = await tel.position_velocity_ned()
    assert abs(lp3.position.down_m) < 0.02


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_flies_three_vehicles(flavour):
    async def main() -> None:
        # 3 s of simulated boot (0.6 s of wall time): MAVSDK finds the three autopilots and tries
        # to arm before they are ready, whatever the machine's load.
        with SitlThread(3, flavour, SPEED, ready_delay_s=3.0) as sitl:
            cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            async with Mavsdk(cfg) as m:
                for port in sitl.listen_ports:
                    await m.add_any_connection(f"udpout://127.0.0.1:{port}")
                systems = await _systems(m, 3, timeout_s=10.0)
                assert sorted(systems) == [1, 2, 3]
                await asyncio.gather(*(_fly_one(sitl, i, systems[i], flavour) for i in (1, 2, 3)))
            counters = sitl.call(lambda: [ap.counters for ap in sitl.autopilots])
            for c in counters:
                assert c.rx_dropped == 0 and c.setpoints_rejected == 0 and c.setpoints_accepted > 10

    asyncio.run(main())
