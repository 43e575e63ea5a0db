"""SITL smoke test: three emulated vehicles over real UDP fly configs/paper.toml sped up (both
flavours); the errors at each phase end and the landed positions are checked, the landing by an
independent pymavlink listener on the vehicles' own telemetry.

Tolerances (docs/notes-station.md, docs/notes-transients.md; the worst seen in brackets, over 6
flights at 5x and 4 at 10x with the braking curve; the test flies at 5x):

* phase A end (t = 5 s): |shape| <= 0.3 [0.32 once at 10x, else 0.039], |orientation| <= 0.05 rad
  [0.015], |centroid| <= 0.15 m [0.085]. The mission starts 3.2 m and 135 deg away from its
  reference; with the corrections on the braking curve (1 m/s^2) the transient is over by ~4.3 s
  (before it: shape 0.35-0.61 at 5 s, the tolerance was 1.0 / 0.15 / 0.8).
* phase B end (t = 15 s): shape <= 0.05 [0.010], orientation <= 0.03 rad [0.005], centroid
  <= 0.12 m [0.052]: steady tracking of the figure-eight at up to 2.2 m/s; what is left is the
  vehicles' lag behind the 0.1 s look-ahead, the 20 Hz ticks and the 40 ms telemetry grid.
* phase C end (t = 20 s): shape <= 0.10 [0.025], orientation <= 0.05 rad [0.008], centroid
  <= 0.08 m [0.023]: 5 s of positioning at <= 3 m/s, settled.
* landed within 0.05 m (x-y) of SPEC §6's final formation [0.008], the formation settled before
  LAND (station/settle.py; 0.15 m before that rule, worst 0.043), on the ground: z within
  0.05 m of the world frame's 0 (the homes' altitude) and disarmed.

PX4 also launches the offboard way (read back from the .tlog): setpoints before OFFBOARD, OFFBOARD
before arming, the climb in OFFBOARD (never NAV_TAKEOFF / AUTO.TAKEOFF), no overshoot.
"""

from __future__ import annotations

import asyncio
import io

import numpy as np
import pytest
from pymavlink import mavutil
from test_fly_helpers import (
    ORIGIN,
    PAPER,
    SPEC6_FINAL_XY,
    SitlProcess,
    Watcher,
    assert_px4_offboard_launch,
    enu_of,
    free_out_base,
    norms,
    paper_homes,
    phase_end_errors,
    px4_launch,
)

from gcs_formation.logs import read_formation_csv
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine

TOLERANCES = {  # phase: (|[d1, d2, beta]|, |[phi, theta, psi]| rad, |[x, y, z]| m) at its end
    "A": (0.3, 0.05, 0.15),
    "B": (0.05, 0.03, 0.12),
    "C": (0.10, 0.05, 0.08),
}
# 5x, not the demo's 10x: the phase-A transient is what a stalled station (a 2-core CI VM not
# scheduling it for tens of ms) hurts most, and at 5x a stall costs half the simulated time.
SPEEDUP = 5.0
FINAL_XY_TOL_M = 0.05
LANDED_Z_TOL_M = 0.05


@pytest.mark.timeout(90)
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_paper_mission_ends_each_phase_in_tolerance_and_lands_on_the_spec_formation(flavour, tmp_path):
    mission = load_mission(PAPER)
    q = free_out_base()
    status = io.StringIO()
    with (
        SitlProcess(flavour, homes=paper_homes(), out_base=q, speedup=SPEEDUP) as sitl,
        Watcher(q) as watcher,
    ):
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        station = Station(mission, eps, tmp_path, FlightConfig(origin=ORIGIN), StatusLine(status, tty=False))
        report = asyncio.run(fly(station))
        watcher.wait_all_landed(timeout_s=10)  # the vehicles' own word, not the station's
        landed = {i: watcher.views[i].history[-1] for i in (1, 2, 3)}
        armed_ever = [watcher.views[i].armed_ever for i in (1, 2, 3)]

    assert report.outcome == "landed" and report.exit_code == 0, report.reason
    assert report.verdict["in_formation"] and max(report.verdict["landed_xy_m"]) <= FINAL_XY_TOL_M
    assert all(armed_ever)
    log = read_formation_csv(tmp_path / "formation.csv")
    assert len(log.t) >= 0.9 * 20 * mission.end_s  # 20 Hz of mission time
    assert np.all(np.diff(log.t) > 0)
    assert 0.04 < float(np.median(np.diff(log.t))) < 0.06

    for (t, e), (phase, (tol_s, tol_o, tol_c)) in zip(
        phase_end_errors(tmp_path / "formation.csv"), TOLERANCES.items(), strict=True
    ):
        s, o, c = norms(e)
        assert s <= tol_s and o <= tol_o and c <= tol_c, (
            f"{flavour} phase {phase} end t={t:.2f}: shape {s:.3f} (<= {tol_s}), orientation {o:.3f} "
            f"(<= {tol_o}), centroid {c:.3f} (<= {tol_c}); {report.late_ticks} late ticks"
        )

    final = np.array([enu_of(landed[i]) for i in (1, 2, 3)])
    xy_err = np.linalg.norm(final[:, :2] - SPEC6_FINAL_XY, axis=1)
    assert np.all(xy_err <= FINAL_XY_TOL_M), f"{flavour}: landed x-y errors {xy_err} m"
    assert np.all(np.abs(final[:, 2]) <= LANDED_Z_TOL_M), f"{flavour}: landed z {final[:, 2]} m"
    # The station's own record agrees with the vehicles'.
    assert np.allclose(np.array(report.landed_positions_enu_m), final, atol=0.05)

    # Every MAVLink message in and out is in the .tlog, readable by pymavlink.
    tlog = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    seen: dict[tuple[str, int], int] = {}
    while (m := tlog.recv_match()) is not None:
        key = (m.get_type(), m.get_srcSystem())
        seen[key] = seen.get(key, 0) + 1
    for sid in (1, 2, 3):
        assert seen.get(("GLOBAL_POSITION_INT", sid), 0) > 300
    assert seen.get(("SET_POSITION_TARGET_LOCAL_NED", 255), 0) >= 3 * len(log.t)
    assert seen.get(("COMMAND_LONG", 255), 0) >= 9  # mode, arm, take-off, land ... per vehicle
    if flavour == "px4":  # setpoints -> OFFBOARD -> arm -> the climb in OFFBOARD, each vehicle
        for sid in (1, 2, 3):
            launch = px4_launch(tmp_path / "flight.tlog", sid, mission.takeoff_altitude_m)
            assert_px4_offboard_launch(launch, mission.takeoff_altitude_m)
            assert max(h for h, _ in launch.climb) <= mission.takeoff_altitude_m + 0.03
    assert (tmp_path / "errors.png").stat().st_size > 10_000
    assert (tmp_path / "formation3d.png").stat().st_size > 10_000
    assert "phase B" in status.getvalue()  # the status line showed up
