"""Several formations in one flight (issue 11): configs/showcase.toml's three formations (nine
bundled emulated vehicles) cross each other and pass a pillar under the avoidance task; when the
separation cannot be kept, all hold and land with exit 3.

The showcase's references come within 0.01 m of each other (tests/test_mission_formations.py):
without the avoidance task in the station's tick these flights would not keep 1 m.
"""

from __future__ import annotations

import asyncio
import json
import types

import numpy as np
import pytest
from pymavlink import mavutil
from test_fly_helpers import ROOT

from gcs_formation.errors import FlightAborted
from gcs_formation.formation import wrap_angle
from gcs_formation.frames import LocalTangentPlane
from gcs_formation.logs import read_formation_csv, read_separation_csv
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_flight_plan
from gcs_formation.simulate_plan import avoidance_obstacles
from gcs_formation.station import demo
from gcs_formation.station.flight import FlightConfig, Station, _Abort
from gcs_formation.station.report import summary_lines
from gcs_formation.station.status import error_norms

SHOWCASE = ROOT / "configs" / "showcase.toml"
SPEEDUP = 3.0  # nine vehicles and the station share two cores: 10x leaves ticks late


def _tracks(run_dir, names):
    """Every vehicle's GLOBAL_POSITION_INT from the flight's tlog, world ENU m, by receipt time."""
    summary = json.loads((run_dir / "summary.json").read_text())
    plane = LocalTangentPlane(*summary["origin"])
    ids = {v["system_id"]: i for i, v in enumerate(summary["vehicles"])}
    rows: list[list[tuple[float, float, float, float]]] = [[] for _ in names]
    m = mavutil.mavlink_connection(str(run_dir / "flight.tlog"))
    while (msg := m.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        i = ids.get(msg.get_srcSystem())
        if i is not None and (msg.lat, msg.lon) != (0, 0):  # (0, 0): no position yet (no GPS fix)
            p = plane.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            rows[i].append((msg._timestamp, *np.asarray(p, dtype=float).reshape(3)))
    return [np.array(r) for r in rows]


def _closest_over_the_whole_flight(tracks):
    """(the smallest distance between two vehicles at any instant of the tlog: arming, take-off,
    mission, landing; m, the positions (T, N, 3) world ENU m), on one 0.02 s wall-time grid."""
    t0 = max(tr[0, 0] for tr in tracks)
    t1 = min(tr[-1, 0] for tr in tracks)
    grid = np.arange(t0, t1, 0.02)
    x = np.stack(
        [np.column_stack([np.interp(grid, tr[:, 0], tr[:, k]) for k in (1, 2, 3)]) for tr in tracks], 1
    )
    iu, ju = np.triu_indices(x.shape[1], 1)
    d = np.linalg.norm(x[:, ju] - x[:, iu], axis=2)
    return float(d.min()), x


@pytest.mark.timeout(180)
def test_the_showcase_flies_nine_vehicles_that_never_come_closer_than_its_minimum(tmp_path):
    plan = load_flight_plan(SHOWCASE)
    out = tmp_path / "showcase"
    station = asyncio.run(demo.run_demo(plan, speedup=SPEEDUP, flavour="ardupilot", out_dir=out))
    r = station.report
    assert r.outcome == "landed" and r.exit_code == 0, r.reason
    assert r.verdict["in_formation"], r.verdict["reasons"]
    names = [v["name"] for v in r.vehicles]
    assert names[:3] == ["west.R1", "west.R2", "west.R3"] and len(names) == 9
    # The logs: a CSV per formation and the separation log, whose closest approach is the report's.
    sep = read_separation_csv(out / "separation.csv")
    assert r.separation["min_separation_m"] == pytest.approx(sep.min_separation_m.min(), abs=1e-4)
    assert r.separation["min_separation_m"] >= plan.min_separation_m, r.separation
    assert sep.engaged.any(), "the avoidance task never acted, though the references cross within 0.01 m"
    margins = {o.name: o.margin_m for o in plan.obstacles}
    for clearance, name in zip(sep.min_clearance_m, sep.obstacle, strict=True):
        assert clearance >= margins[name], (name, clearance)
    for f, m in enumerate(plan.formations):
        log = read_formation_csv(out / f"formation-{m.name}.csv")
        assert log.t[-1] >= plan.end_s
        err = log.q_d[-1] - log.q[-1]
        err[6:9] = wrap_angle(err[6:9])
        shape, orient, centroid = error_norms(err)
        assert shape < 0.05 and orient < 0.05 and centroid < 0.05, (m.name, shape, orient, centroid)
        ends = [p for p in r.phase_ends if p.formation == m.name]
        assert [p.phase for p in ends] == ["gather", "cross", "hold"], f
    # Take-off, mission and landing: the tlog's positions never bring two vehicles within the
    # minimum (the climbs and LAND descents are vertical from positions that keep it), nor any
    # vehicle inside an obstacle's margin.
    closest, x = _closest_over_the_whole_flight(_tracks(out, names))
    assert closest >= plan.min_separation_m, closest
    flat = x.reshape(-1, 3)
    for o in avoidance_obstacles(plan):
        clearance, _ = o.clearance(flat)
        assert clearance.min() >= o.margin_m, (o, clearance.min())


@pytest.mark.timeout(180)
def test_a_flight_that_cannot_keep_the_minimum_holds_and_lands_all_with_exit_3(tmp_path):
    # The avoidance task told to keep 0.5 m only (a buffer of -0.5 m): where the references cross,
    # the vehicles come closer than the mission's 1 m, which the station must not fly on.
    plan = load_flight_plan(SHOWCASE)
    out = tmp_path / "squeezed"
    holder: dict = {}
    cfg = FlightConfig(separation_buffer_m=-0.5)
    with pytest.raises(FlightAborted) as e:
        asyncio.run(
            demo.run_demo(plan, speedup=SPEEDUP, flavour="ardupilot", out_dir=out, config=cfg, holder=holder)
        )
    assert e.value.exit_code == 3
    text = str(e.value)
    assert "separation lost" in text and "m apart (the mission's min_separation_m is 1 m)" in text, text
    r = holder["station"].report
    assert r.outcome == "aborted" and r.exit_code == 3
    assert 0.4 < r.separation["min_separation_m"] < plan.min_separation_m, r.separation
    assert "landing: " in text and text.count(" landed") == 9, text  # each of the nine landed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["separation"]["pair"] == r.separation["pair"] and summary["exit_code"] == 3


def test_avoidance_steps_stopped_at_the_solvers_bound_are_counted_in_the_report(tmp_path):
    plan = load_flight_plan(SHOWCASE)
    endpoints = [parse_connection_string("udpin:127.0.0.1:0") for _ in range(9)]
    station = Station(plan, endpoints, tmp_path, FlightConfig())
    x = plan.reference_positions_enu(5.0)
    ok = station.plan_tick.separation(x)

    def step(complete: bool) -> types.SimpleNamespace:
        status = types.SimpleNamespace(satisfied=True)
        return types.SimpleNamespace(avoidance=types.SimpleNamespace(status=status, complete=complete))

    for t, complete in ((5.0, True), (5.05, False), (5.1, True), (5.15, False), (5.2, False)):
        station._check_separation(t, ok, step(complete))
    summary = station.separation.summary()
    assert summary["avoidance_steps_cut"] == 3
    station.report.separation = summary
    lines = "\n".join(summary_lines(station.report))
    assert "3 avoidance steps stopped at the solver's bound" in lines, lines
    station._check_separation(5.25, ok, step(True))
    assert station.separation.summary()["avoidance_steps_cut"] == 3  # only the cut ones count


def test_an_avoidance_level_left_unmet_for_the_grace_period_holds_and_lands(tmp_path):
    plan = load_flight_plan(SHOWCASE)
    endpoints = [parse_connection_string("udpin:127.0.0.1:0") for _ in range(9)]
    station = Station(plan, endpoints, tmp_path, FlightConfig(separation_grace_s=0.25))
    x = plan.reference_positions_enu(5.0)
    ok = station.plan_tick.separation(x)
    assert not ok.breached
    unmet = types.SimpleNamespace(
        avoidance=types.SimpleNamespace(
            status=types.SimpleNamespace(satisfied=False, worst_margin_m_s=-0.3, min_separation_m=1.6),
            complete=True,
        )
    )
    met = types.SimpleNamespace(
        avoidance=types.SimpleNamespace(status=types.SimpleNamespace(satisfied=True), complete=True)
    )
    station._check_separation(5.0, ok, unmet)
    station._check_separation(5.2, ok, unmet)  # within the grace period
    station._check_separation(5.3, ok, met)  # met again: the period starts over
    station._check_separation(5.4, ok, unmet)
    with pytest.raises(_Abort, match=r"cannot keep the separation .* since t = 5\.40 s"):
        station._check_separation(5.65, ok, unmet)
