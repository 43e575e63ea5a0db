"""The paper's mission flown by `gcs-formation fly` against three real PX4 SITL (SIH) instances.

Opt-in: runs only when GCS_FORMATION_PX4_BUILD gives a PX4 SITL build directory
(PX4-Autopilot/build/px4_sitl_default, with bin/px4; README, "Real PX4 SITL (SIH)"):

    GCS_FORMATION_PX4_BUILD=/path/to/PX4-Autopilot/build/px4_sitl_default ./dev test tests/test_real_px4.py

Optional: GCS_FORMATION_PX4_INSTANCE_BASE (PX4 -i of the first instance, default 0: fly sends
to 18570, 18571, 18572), to keep clear of other PX4 instances on this machine.

The launcher starts the three instances at the paper's start positions (speed-up 1, fresh
parameters) and `fly` is started right after them, as a user would: it waits through their
start-up (~5-8 s to pre-arm healthy) by itself. The figures asserted are issue 8's for PX4:
phase B end shape <= 0.1, orientation <= 0.05 rad, centroid <= 0.2 m, B RMS centroid over
8-14.9 s <= 0.2 m; landed x-y within 0.3 m of SPEC §6.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from launcher_helpers import fly_paper
from test_fly_helpers import PAPER, SPEC6_FINAL_XY, wellknown_ports_lock

from gcs_formation.autopilots import Px4Sitl
from gcs_formation.autopilots.common import mission_homes
from gcs_formation.autopilots.px4 import DEFAULT_HOME, DEFAULT_HOME_NAME
from gcs_formation.errors import UserError
from gcs_formation.figures import figures, table_header, table_row
from gcs_formation.mission import load_mission

BUILD = os.environ.get("GCS_FORMATION_PX4_BUILD", "")
INSTANCE_BASE = int(os.environ.get("GCS_FORMATION_PX4_INSTANCE_BASE", "0"))
FLY_TIMEOUT_S = 240.0

LIMITS = {  # issue 8's figures for PX4
    "b_end_shape": 0.1,
    "b_end_orientation_rad": 0.05,
    "b_end_centroid_m": 0.2,
    "b_rms_centroid_m": 0.2,
    "landed_xy_max_m": 0.3,
}

pytestmark = pytest.mark.skipif(
    not BUILD,
    reason="GCS_FORMATION_PX4_BUILD is not set: set it to a PX4 SITL build directory "
    "(PX4-Autopilot/build/px4_sitl_default, made by `make px4_sitl_default`) to fly against real PX4",
)


@pytest.mark.wellknown_ports
@pytest.mark.timeout(FLY_TIMEOUT_S + 180)
def test_paper_mission_on_three_real_px4_sih_instances_meets_the_issues_figures(tmp_path):
    plan = mission_homes(load_mission(PAPER), 3, default_home=DEFAULT_HOME, default_name=DEFAULT_HOME_NAME)
    log_dir = tmp_path / "fly"
    # Until fly talks to them, PX4 instances send to 127.0.0.1:14550: keep clear of the tests there.
    with wellknown_ports_lock(what="127.0.0.1:14550, where PX4 sends until fly talks to it"):
        try:
            sitl = Px4Sitl(BUILD, plan.homes, 1.0, tmp_path / "sitl", INSTANCE_BASE)
        except UserError as e:
            if "--build" in str(e):
                raise
            pytest.skip(f"{e} (or set GCS_FORMATION_PX4_INSTANCE_BASE)")  # instance or ports in use
        with sitl:
            fly, tails = fly_paper(sitl, log_dir, FLY_TIMEOUT_S)
    assert fly.returncode == 0, f"fly exited {fly.returncode}:\n{fly.stderr[-3000:]}\n{tails}"

    f = figures(log_dir)
    print(f"\n{table_header()}\n{table_row(f)}")
    print("float32 home offsets (E, N, U m):", np.round(sitl.home_offsets_enu(), 3).tolist())
    # The same comparison as the bundled-SITL smoke test (tests/test_fly_sitl.py): SPEC §6's x-y.
    landed = np.array(json.loads((log_dir / "summary.json").read_text())["landed_positions_enu_m"])
    xy = np.linalg.norm(landed[:, :2] - SPEC6_FINAL_XY, axis=1)
    assert np.allclose(xy, f["landed_xy_m"])
    over = {k: (f[k], lim) for k, lim in LIMITS.items() if f[k] is None or not f[k] <= lim}
    assert not over, f"figures over the issue's limits (value, limit): {over}\n{table_row(f)}"
