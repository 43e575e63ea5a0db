"""The station dies (SIGKILL) mid-mission: the vehicles land by themselves.

`fly` turns on each autopilot's own ground-station-loss failsafe for the flight (ArduCopter
FS_GCS_ENABLE 5 = Land after FS_GCS_TIMEOUT 5 s without the station's HEARTBEAT; PX4
NAV_DLL_ACT 3 = Land after COM_DL_LOSS_T 5 s and its COM_FAIL_ACT_T hold of 5 s, and before
that COM_OBL_RC_ACT 5 = Hold once the setpoints stop for COM_OF_LOSS_T 1 s). Nothing of the
station survives a SIGKILL: no landing command, no parameter restored. Checked on the
vehicles' own telemetry by an independent listener.
"""

from __future__ import annotations

import pytest
from test_fly_helpers import FlyProcess, SitlProcess, Watcher, free_out_base, paper_homes

SPEEDUP = 5.0
GCS_LOSS_S = 5.0  # FlightConfig.gcs_loss_timeout_s
ARDUPILOT_LAND = 9
PX4_HOLD = (4 << 16) | (3 << 24)  # AUTO.LOITER
PX4_LAND = (4 << 16) | (6 << 24)  # AUTO.LAND


def _mode_since(watcher: Watcher, sysid: int, mode: int, timeout_s: float) -> float:
    """The vehicle's clock (simulated s) when ``mode`` was first heard from ``sysid``."""
    watcher.wait(lambda v: v[sysid].custom_mode == mode, timeout_s, f"R{sysid} in mode {mode}")
    return watcher.views[sysid].history[-1][0]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_sigkill_mid_mission_and_every_vehicle_lands_and_disarms_on_its_own(flavour, tmp_path):
    q = free_out_base()
    with (
        SitlProcess(flavour, homes=paper_homes(), out_base=q, speedup=SPEEDUP) as sitl,
        Watcher(q) as watcher,
    ):
        vehicles = ",".join(sitl.udpout(i) for i in range(3))
        with FlyProcess(vehicles, tmp_path) as fly:
            fly.wait_for("fly: flying", 60)
            watcher.wait_sim_time(watcher.sim_time_s() + 4.0, 20, "4 s of mission time")
            assert all(watcher.views[i].relative_alt_m > 1.0 for i in (1, 2, 3))
            killed_at = watcher.sim_time_s()
            height_m = max(watcher.views[i].relative_alt_m for i in (1, 2, 3))
            fly.proc.kill()  # SIGKILL, to the process this test started, by its PID
            returncode = fly.finish(10)
        held = None
        if flavour == "px4":  # the setpoints stopped: Hold after COM_OF_LOSS_T
            held = {i: _mode_since(watcher, i, PX4_HOLD, 10) - killed_at for i in (1, 2, 3)}
        land = ARDUPILOT_LAND if flavour == "ardupilot" else PX4_LAND
        tripped = {i: _mode_since(watcher, i, land, 30) - killed_at for i in (1, 2, 3)}
        # Down: the height at the land speed (0.5 m/s ArduCopter LAND_SPEED, 0.7 PX4
        # MPC_LAND_SPEED), then the land detector and the auto-disarm (PX4 COM_DISARM_LAND 2 s).
        watcher.wait_all_landed(timeout_s=30)
        down_s = watcher.sim_time_s() - killed_at

    assert returncode == -9
    # ArduCopter: LAND FS_GCS_TIMEOUT after the last station HEARTBEAT (4 Hz of vehicle time, so
    # 0-0.25 s before the kill), then it hovers LAND_WITH_DELAY 4 s before descending. PX4: the
    # link counts as up while a GCS HEARTBEAT is < 2.5 s old (mavlink_receiver.cpp), lost
    # COM_DL_LOSS_T later, then Hold for COM_FAIL_ACT_T (5 s) before Land. Each seen here on the
    # vehicle's next HEARTBEAT (1 Hz); the listener's clock is its latest position's (50 ms).
    expected, hover = (GCS_LOSS_S, 4.0) if flavour == "ardupilot" else (2.5 + GCS_LOSS_S + 5.0, 0.0)
    for i, dt in tripped.items():
        assert expected - 0.5 <= dt <= expected + 1.5, f"R{i} landed {dt:.2f} s after the kill"
    if held is not None:
        for i, dt in held.items():
            assert 0.5 <= dt <= 1.0 + 1.5, f"R{i} held {dt:.2f} s after the kill (COM_OF_LOSS_T 1 s)"
    limit = expected + 1.5 + hover + height_m / 0.5 + 5.0
    assert down_s <= limit, (
        f"all down {down_s:.1f} s after the kill (from {height_m:.1f} m; limit {limit:.1f} s)"
    )
