"""The paper's mission flown by `gcs-formation fly` against three real ArduCopter SITL instances.

Opt-in: runs only when GCS_FORMATION_ARDUCOPTER gives the path of an ArduCopter SITL binary
(ardupilot/build/sitl/bin/arducopter; README, "Real ArduCopter SITL"):

    GCS_FORMATION_ARDUCOPTER=/path/to/arducopter ./dev test tests/test_real_arducopter.py

Optional: GCS_FORMATION_ARDUCOPTER_DEFAULTS (copter.parm; default: found next to the binary),
GCS_FORMATION_ARDUCOPTER_OUT_BASE (default 14550: fly listens on 14550, 14560, 14570) and
GCS_FORMATION_ARDUCOPTER_INSTANCE_BASE (ArduPilot -I of the first instance, default 0), to keep
clear of another SITL or ground station on this machine.

The launcher starts the three instances at the paper's start positions (speed-up 1) and `fly`
is started right after them, as a user would: it waits through the SITLs' start-up (GPS lock,
EKF origin, pre-arm checks: ~40 s) by itself. The figures asserted are the issue's:
phase A end shape <= 0.2, orientation <= 0.02 rad, centroid <= 0.05 m; phase B end centroid
<= 0.015 m, B RMS centroid over 8-14.9 s <= 0.02 m; landed x-y within 0.05 m of SPEC §6.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import io
import json
import os
import socket
import time

import numpy as np
import pytest
from launcher_helpers import fly_paper
from test_fly_helpers import PAPER, SPEC6_FINAL_XY, FlyProcess, Watcher, skip_if_bound, wellknown_ports_lock

from gcs_formation.autopilots import ArduCopterSitl
from gcs_formation.autopilots.ardupilot import ardupilot_ports
from gcs_formation.autopilots.common import mission_homes
from gcs_formation.errors import FlightAborted
from gcs_formation.figures import figures, table_header, table_row
from gcs_formation.mavlink import mavlink2 as mav2
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine

BINARY = os.environ.get("GCS_FORMATION_ARDUCOPTER", "")
DEFAULTS = os.environ.get("GCS_FORMATION_ARDUCOPTER_DEFAULTS") or None
OUT_BASE = int(os.environ.get("GCS_FORMATION_ARDUCOPTER_OUT_BASE", "14550"))
INSTANCE_BASE = int(os.environ.get("GCS_FORMATION_ARDUCOPTER_INSTANCE_BASE", "0"))
FLY_TIMEOUT_S = 240.0

LIMITS = {  # the issue's figures
    "a_end_shape": 0.2,
    "a_end_orientation_rad": 0.02,
    "a_end_centroid_m": 0.05,
    "b_end_centroid_m": 0.015,
    "b_rms_centroid_m": 0.02,
    "landed_xy_max_m": 0.05,
}

pytestmark = pytest.mark.skipif(
    not BINARY,
    reason="GCS_FORMATION_ARDUCOPTER is not set: set it to the path of an ArduCopter SITL binary "
    "(ardupilot/build/sitl/bin/arducopter) to fly against real ArduCopter",
)


@contextlib.contextmanager
def ports_for_us(out_ports: list[int], instances: list[int]):
    """The well-known ports' lock when we use 14550 (as test_fly_wellknown_ports does), then a
    skip if anything is bound to our ports or to the instances' own UDP ports."""
    lock = wellknown_ports_lock() if 14550 in out_ports else contextlib.nullcontext()
    with lock:
        wanted = [(p, "fly's") for p in out_ports]
        wanted += [(p, f"instance {n}'s {use}") for n in instances for p, use in ardupilot_ports(n).items()]
        for port, what in wanted:
            skip_if_bound(port, what, socket.SOCK_STREAM if "TCP" in what else socket.SOCK_DGRAM)
        yield


@pytest.mark.wellknown_ports
@pytest.mark.timeout(FLY_TIMEOUT_S + 60)
def test_paper_mission_on_three_real_arducopter_sitl_meets_the_issues_figures(tmp_path):
    plan = mission_homes(load_mission(PAPER), 3)
    log_dir = tmp_path / "fly"
    sitl = ArduCopterSitl(BINARY, DEFAULTS, plan.homes, 1.0, tmp_path / "sitl", OUT_BASE, INSTANCE_BASE)
    with ports_for_us(sitl.out_ports, sitl.instances), sitl:
        fly, tails = fly_paper(sitl, log_dir, FLY_TIMEOUT_S)
    assert fly.returncode == 0, f"fly exited {fly.returncode}:\n{fly.stderr[-3000:]}\n{tails}"

    f = figures(log_dir)
    print(f"\n{table_header()}\n{table_row(f)}")
    # The same comparison as the bundled-SITL smoke test (tests/test_fly_sitl.py): SPEC §6's x-y.
    landed = np.array(json.loads((log_dir / "summary.json").read_text())["landed_positions_enu_m"])
    xy = np.linalg.norm(landed[:, :2] - SPEC6_FINAL_XY, axis=1)
    assert np.allclose(xy, f["landed_xy_m"])
    over = {k: (f[k], lim) for k, lim in LIMITS.items() if f[k] is None or not f[k] <= lim}
    assert not over, f"figures over the issue's limits (value, limit): {over}\n{table_row(f)}"


@pytest.mark.wellknown_ports
@pytest.mark.timeout(FLY_TIMEOUT_S + 60)
def test_sigkill_of_the_station_mid_mission_and_real_arducopter_lands_by_itself(tmp_path):
    """Issue 9, part 3: `fly` set FS_GCS_ENABLE 5 (Land) and FS_GCS_TIMEOUT 5 s; killed, nothing
    of it lands the vehicles: ArduCopter's own GCS failsafe does, on its own telemetry."""
    plan = mission_homes(load_mission(PAPER), 3)
    sitl = ArduCopterSitl(BINARY, DEFAULTS, plan.homes, 1.0, tmp_path / "sitl", OUT_BASE, INSTANCE_BASE)
    with ports_for_us(sitl.out_ports, sitl.instances), sitl:
        with FlyProcess(sitl.vehicles_arg, tmp_path / "fly") as fly:
            fly.wait_for("fly: flying", FLY_TIMEOUT_S)
            time.sleep(4.0)  # speed-up 1: 4 s into the mission, the formation moving (not a sync)
            fly.proc.kill()  # SIGKILL, to the process this test started, by its PID
            returncode = fly.finish(10)
        killed = time.monotonic()
        # fly's ports are free now: listen there, never sending (a HEARTBEAT would count as the GCS).
        with Watcher(sitl.out_ports[0], count=3) as watcher:
            watcher.wait(lambda v: all(v[i].custom_mode == 9 for i in (1, 2, 3)), 30, "LAND on all three")
            tripped_s = time.monotonic() - killed
            watcher.wait_all_landed(timeout_s=60)
            down_s = time.monotonic() - killed
        sitl.poll()
    assert returncode == -9
    assert tripped_s <= 5.0 + 2.0, f"LAND {tripped_s:.1f} s after the kill"
    print(
        f"\nreal ArduCopter: LAND on all {tripped_s:.1f} s, landed and disarmed {down_s:.1f} s after SIGKILL"
    )


@pytest.mark.wellknown_ports
@pytest.mark.timeout(FLY_TIMEOUT_S + 60)
@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned-control"])
def test_a_signed_flight_over_serial1_and_a_forged_disarm_changes_nothing(signed, tmp_path):
    """Issue 10: the station's link on SERIAL1 (ArduPilot takes unsigned frames on channel 0
    whatever its key), SETUP_SIGNING to each, then a third program on R1's SERIAL2 link sends the
    flying R1 an unsigned force-disarm with the station's system id: ArduCopter drops it and the
    flight lands in formation. The control, unsigned, shows the same forgery obeyed: R1 disarms
    in the air and the flight aborts. (ArduCopter SITL's udpclient sockets are connected: they take
    datagrams only from their own destination, so the third party listens on R1's SERIAL2 port.)"""
    key = hashlib.sha256(b"gcs-formation real arducopter").digest()
    plan = mission_homes(load_mission(PAPER), 3)
    third = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    third.bind(("127.0.0.1", 0))
    third.settimeout(5.0)
    base2 = third.getsockname()[1]  # R1's SERIAL2 sends here (R2, R3: +10, +20, nobody listens)
    sitl = ArduCopterSitl(
        BINARY, DEFAULTS, plan.homes, 1.0, tmp_path / "sitl", OUT_BASE, INSTANCE_BASE, serial=1,
        serial2_base=base2,
    )  # fmt: skip
    forged = mav2.MAVLink(None, srcSystem=255, srcComponent=190)  # the station's own ids
    disarm = forged.command_long_encode(1, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    with third, ports_for_us(sitl.out_ports, sitl.instances), sitl:
        endpoints = [parse_connection_string(s) for s in sitl.vehicles_arg.split(",")]
        config = FlightConfig(signing_key=key if signed else None)
        station = Station(
            load_mission(PAPER), endpoints, tmp_path / "fly", config, StatusLine(io.StringIO(), tty=False)
        )

        async def scenario():
            task = asyncio.ensure_future(fly(station, plots=False))
            deadline = time.monotonic() + FLY_TIMEOUT_S
            while station.report.mission_time_s < 5.0 and not task.done():
                assert time.monotonic() < deadline, "the mission did not start"
                await asyncio.sleep(0.1)  # polling the report, not a synchronisation
            _, r1 = await asyncio.to_thread(third.recvfrom, 2048)  # R1's SERIAL2 address
            for _ in range(20):
                third.sendto(disarm.pack(forged), r1)
            try:
                return await task
            except FlightAborted as e:
                return e

        result = asyncio.run(scenario())
        sitl.poll()
    if not signed:
        assert isinstance(result, FlightAborted) and "R1" in str(result), repr(result)
        print(f"\nunsigned control: the forged disarm was obeyed: {result}")
        return
    report = result
    assert report.outcome == "landed" and report.exit_code == 0, report.reason
    assert report.verdict["in_formation"], report.verdict
    sig = report.signing
    assert sig["signed_ok"] > 1000 and sig["unsigned"] == sig["bad_signature"] == sig["replayed"] == 0, sig
    print(
        f"\nsigned flight on real ArduCopter: {sig}; landed within {max(report.verdict['landed_xy_m']):.3f} m"
    )
