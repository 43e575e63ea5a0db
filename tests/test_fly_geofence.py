"""Geofence breach in flight: paper.toml with a 5.5 m fence (its centroid reaches 5.0 m, so the
mission is valid, but the vehicles swing out to about 6.2 m): the first vehicle past the fence
stops the formation, all brake and land, exit 3; checked on the vehicles' own telemetry."""

from __future__ import annotations

import asyncio
import io

import numpy as np
import pytest
from test_fly_helpers import ORIGIN, PAPER, SitlProcess, Watcher, enu_of, free_out_base, paper_homes

from gcs_formation.errors import FlightAborted
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine


@pytest.mark.timeout(90)
def test_a_vehicle_crossing_the_geofence_stops_the_formation_and_lands_all(tmp_path):
    tight = tmp_path / "tight.toml"
    tight.write_text(PAPER.read_text().replace("max_horizontal_m = 15.0", "max_horizontal_m = 5.5"))
    mission = load_mission(tight)
    assert mission.geofence.max_horizontal_m == 5.5
    q = free_out_base()
    with SitlProcess(homes=paper_homes(), out_base=q) as sitl, Watcher(q) as watcher:
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        station = Station(
            mission, eps, tmp_path / "log", FlightConfig(origin=ORIGIN), StatusLine(io.StringIO())
        )
        with pytest.raises(FlightAborted) as info:
            asyncio.run(fly(station, plots=False))
        watcher.wait_all_landed(timeout_s=15)
        radius = [
            max(float(np.hypot(*enu_of(row)[:2])) for row in watcher.views[i].history) for i in (1, 2, 3)
        ]
    err = info.value
    assert err.exit_code == 3
    assert "geofence breach" in str(err) and "geofence 5.5 m" in str(err)
    assert "landing: R1 landed, R2 landed, R3 landed" in str(err)
    assert station.report.outcome == "aborted" and station.report.mission_time_s < 15.0
    assert 5.5 < max(radius) < 6.5  # it got past the fence, and braked soon after
