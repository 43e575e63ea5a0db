"""Several formations in one mission file (issue 11, part 1): `load_plan` -> `MissionPlan`.

configs/paper.toml loads as a plan of one formation identical to load_mission's; configs/showcase.toml
as three formations whose references cross; every new error is the loader's one line (file, key
path, value); crossings between formations are reported, not refused.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs_formation.errors import UserError
from gcs_formation.mission import (
    CrossApproach,
    CylinderObstacle,
    Mission,
    MissionError,
    MissionPlan,
    SphereObstacle,
    check_flyable,
    load_mission,
    load_plan,
    loader,
)
from gcs_formation.simulate import run_simulation

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
SHOWCASE = ROOT / "configs" / "showcase.toml"
PAPER_TEXT = PAPER.read_text(encoding="utf-8")
SHOWCASE_TEXT = SHOWCASE.read_text(encoding="utf-8")

# Two formations crossing at the origin at t = 5 s, a pillar at (3, 3) and a sphere far off.
BASE = """\
[mission]
name = "base"
end_s = 10.0

[gains]
lambda1 = 2.5
lambda2 = 2.5

[flight]
max_speed_m_s = 3.0
min_separation_m = 1.0
obstacle_margin_m = 1.0

[geofence]
max_horizontal_m = 20.0
max_altitude_m = 10.0

[[obstacles]]
name = "pillar"
kind = "cylinder"
x_m = 3.0
y_m = 3.0
radius_m = 0.5

[[obstacles]]
kind = "sphere"
centre_enu_m = [10.0, -10.0, 5.0]
radius_m = 1.0

[[formations]]
name = "alpha"

[formations.initial_positions]
r1_enu_m = [-4.8, 0.0, 0.0]
r2_enu_m = [-6.6, 1.0, 0.0]
r3_enu_m = [-6.6, -1.0, 0.0]

[[formations.phases]]
name = "go"
start_s = 0.0
[formations.phases.centroid]
x = { terms = [{ amplitude_m = -6.0, omega_rad_s = 0.3141592653589793, kind = "cos" }] }
y = 0.0
z = 3.0
[formations.phases.shape]
d1_m = 2.0
d2_m = 2.0
beta_deg = 60.0
[formations.phases.orientation]
phi_deg = 0.0
theta_deg = 0.0
psi_deg = 0.0

[[formations]]
name = "bravo"

[formations.initial_positions]
r1_enu_m = [0.0, -3.5, 0.0]
r2_enu_m = [1.2, -5.6, 0.0]
r3_enu_m = [-1.2, -5.6, 0.0]

[[formations.phases]]
name = "go"
start_s = 0.0
[formations.phases.centroid]
x = 0.0
y = { terms = [{ amplitude_m = -5.0, omega_rad_s = 0.3141592653589793, kind = "cos" }] }
z = 3.5
[formations.phases.shape]
d1_m = 2.5
d2_m = 2.5
beta_deg = 70.0
[formations.phases.orientation]
phi_deg = 0.0
theta_deg = 0.0
psi_deg = 90.0
"""


NO_OBSTACLES = BASE[: BASE.index("[[obstacles]]")] + BASE[BASE.index("[[formations]]") :]
BRAVO_WITHOUT_PHASES = BASE[: BASE.index("[[formations.phases]]", BASE.index('name = "bravo"'))]


def _write(tmp_path: Path, text: str, name: str = "plan.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _variant(tmp_path: Path, base: str, old: str, new: str) -> Path:
    assert base.count(old) == 1, f"test case does not apply to the base file: {old!r}"
    return _write(tmp_path, base.replace(old, new))


def _one_line_error(path: Path, key: str, fragments: tuple[str, ...] | str, load=load_plan) -> MissionError:
    with pytest.raises(MissionError) as info:
        load(path)
    err, msg = info.value, str(info.value)
    assert isinstance(err, UserError) and "\n" not in msg
    assert msg.startswith(f"{path}: {key}: "), msg
    assert err.file == str(path) and err.key == key
    for fragment in (fragments,) if isinstance(fragments, str) else fragments:
        assert fragment in msg, msg
    return err


@pytest.fixture(scope="module")
def showcase() -> MissionPlan:
    return load_plan(SHOWCASE)


# -- one-formation files --------------------------------------------------------------------------
def _same_mission(a: Mission, b: Mission) -> None:
    for f in dataclasses.fields(Mission):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
        else:
            assert va == vb, f.name
    for t in np.linspace(0.0, a.end_s, 41):
        ra, rb = a.reference(t), b.reference(t)
        for x, y in ((ra.q_d, rb.q_d), (ra.qdot_d, rb.qdot_d), (ra.qddot_d, rb.qddot_d)):
            np.testing.assert_array_equal(x, y)


def test_the_paper_mission_is_a_plan_of_one_formation_identical_to_load_mission():
    plan = load_plan(PAPER)
    assert isinstance(plan, MissionPlan) and not plan.multi_formation_file
    assert len(plan.formations) == 1 and plan.n_vehicles == 3
    _same_mission(plan.formations[0], load_mission(PAPER))
    assert plan.formations[0].key_prefix == "" and plan.formation_names == ("paper-section-v",)
    assert plan.name == "paper-section-v" and plan.end_s == 20.0 and plan.source == PAPER
    assert plan.obstacles == () and plan.approaches == () and plan.closest_approach is None
    assert plan.min_separation_m == 1.0 and plan.obstacle_margin_m == 1.0  # the defaults
    np.testing.assert_array_equal(plan.initial_positions_enu, [[0, 0, 0], [3, 0, 0], [0, 3, 0]])


def test_a_one_formation_file_may_have_obstacles_and_a_separation_but_only_for_load_plan(tmp_path):
    text = PAPER_TEXT.replace(
        "max_accel_m_s2 = 3.0\n", "max_accel_m_s2 = 3.0\nmin_separation_m = 1.5\nobstacle_margin_m = 0.5\n"
    )
    text += '\n[[obstacles]]\nkind = "cylinder"\nx_m = 10.0\ny_m = 0.0\nradius_m = 1.0\n'
    path = _write(tmp_path, text)
    plan = load_plan(path)
    assert plan.min_separation_m == 1.5 and plan.obstacle_margin_m == 0.5
    assert plan.obstacles == (CylinderObstacle(10.0, 0.0, 1.0, 0.5),)
    # A Mission cannot carry them: load_mission refuses, naming load_plan, rather than ignore them.
    _one_line_error(path, "obstacles", ("holds 1 obstacle ([[obstacles]])", "use load_plan"), load_mission)
    only_flight = _write(tmp_path, text[: text.index("\n[[obstacles]]")], "flight.toml")
    _one_line_error(only_flight, "flight.min_separation_m", ("read by load_plan only", "1.5"), load_mission)


def test_load_plan_checks_a_one_formation_file_load_mission_accepts(tmp_path):
    # Phase C squeezed: R2 and R3 0.42 m apart. load_mission keeps its behaviour (no such check).
    path = _variant(tmp_path, PAPER_TEXT, "d2_m = 3.0\nbeta_deg = 45.0", "d2_m = 3.0\nbeta_deg = 8.0")
    load_mission(path)
    _one_line_error(path, "phases[2].shape", ("R2 and R3 0.419 m apart", "flight.min_separation_m = 1"))
    close = _variant(tmp_path, PAPER_TEXT, "r2_enu_m = [3.0, 0.0, 0.0]", "r2_enu_m = [0.5, 0.0, 0.0]")
    load_mission(close)
    _one_line_error(
        close,
        "initial_positions.r2_enu_m",
        ("starts 0.5 m from initial_positions.r1_enu_m", "[0.5, 0.0, 0.0]"),
    )


def test_a_pillar_on_the_figure_eight_is_refused_with_the_phase_and_time(tmp_path):
    # The figure-eight passes (4 sin 0.5t, 4 cos 0.25t) = (3.37, 3.41) at t = 2 s.
    text = (
        PAPER_TEXT
        + '\n[[obstacles]]\nname = "mast"\nkind = "cylinder"\nx_m = 3.4\ny_m = 3.4\nradius_m = 0.3\n'
    )
    err = _one_line_error(_write(tmp_path, text), "phases[0]", ("reference takes R", "obstacles[0] ('mast'"))
    assert "flight.obstacle_margin_m = 1" in str(err)


def test_the_obstacle_check_uses_the_reference_as_a_flight_floors_it(tmp_path):
    # Phase C goes to z = 0; a flight holds its triangle at min_altitude_m = 1 m, above a 0.5 m post
    # under R1's final position (1.85, 0).
    post = (
        '\n[[obstacles]]\nkind = "cylinder"\nx_m = 1.85\ny_m = 0.0\nradius_m = 0.2\nz_max_m = 0.5\n'
        "margin_m = 0.3\n"
    )
    load_plan(_write(tmp_path, PAPER_TEXT + post))
    higher = post.replace("z_max_m = 0.5", "z_max_m = 0.8")
    _one_line_error(
        _write(tmp_path, PAPER_TEXT + higher, "b.toml"), "phases[2]", "< obstacles[0].margin_m = 0.3"
    )


# -- the showcase ---------------------------------------------------------------------------------
def test_the_showcase_has_three_formations_nine_start_positions_and_a_pillar(showcase: MissionPlan):
    assert showcase.multi_formation_file and showcase.formation_names == ("west", "south", "east")
    assert showcase.n_vehicles == 9 and showcase.initial_positions_enu.shape == (9, 3)
    np.testing.assert_array_equal(
        showcase.initial_positions_enu[3:6], showcase.formations[1].initial_positions_enu
    )
    pillar, balloon = showcase.obstacles
    assert isinstance(pillar, CylinderObstacle) and pillar.name == "pillar" and pillar.margin_m == 1.0
    assert (pillar.x_m, pillar.y_m, pillar.radius_m, pillar.z_min_m, pillar.z_max_m) == (0, 0, 0.5, 0, 8)
    assert isinstance(balloon, SphereObstacle) and balloon.margin_m == 0.5
    assert showcase.min_separation_m == 1.0 and 20.0 <= showcase.end_s <= 30.0
    for i, m in enumerate(showcase.formations):
        assert isinstance(m, Mission) and m.source == SHOWCASE and m.key_prefix == f"formations[{i}]."
        assert [p.name for p in m.phases] == ["gather", "cross", "hold"] and m.end_s == showcase.end_s
        assert m.flight_max_speed_m_s == 3.0 and m.geofence == showcase.formations[0].geofence
        check_flyable(m)  # the station's check of each formation passes


def test_load_mission_refuses_the_showcase_naming_load_plan():
    err = _one_line_error(SHOWCASE, "formations", ("holds 3 formations ([[formations]])", "use load_plan"),
                          load_mission)  # fmt: skip
    assert isinstance(err, UserError)


def test_fly_wants_three_connection_strings_per_formation_before_opening_anything(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "fly",
         "--vehicles", "udpin:127.0.0.1:0,udpin:127.0.0.1:0,udpin:127.0.0.1:0",
         "--mission", str(SHOWCASE), "--log", str(tmp_path / "log")],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "3 connection strings, need 9" in lines[0], r.stderr
    assert not (tmp_path / "log").exists()


def test_the_showcase_references_cross_below_the_minimum_separation(showcase: MissionPlan):
    by_pair = {a.names: a for a in showcase.approaches}
    assert list(by_pair) == [("west", "south"), ("west", "east"), ("south", "east")]
    closest = showcase.closest_approach
    assert isinstance(closest, CrossApproach) and closest.distance_m < showcase.min_separation_m
    ws, we, se = by_pair[("west", "south")], by_pair[("west", "east")], by_pair[("south", "east")]
    assert ws.distance_m < 0.05 and 10.0 < ws.t_s < 11.5 and ws.first_below_s < ws.t_s
    assert se.distance_m < 0.05 and 13.5 < se.t_s < 14.5 and se.first_below_s < se.t_s
    assert we.distance_m > 5.0 and we.first_below_s is None and we.time_below_s == 0.0
    assert 2.0 < ws.time_below_s < 3.5 and 2.0 < se.time_below_s < 3.5
    assert ws.sample_dt_s == 0.01 and ws.vehicles == (3 * 0 + ws.robots[0], 3 * 1 + ws.robots[1])


def test_the_reported_minimum_matches_an_independent_sampling(showcase: MissionPlan):
    for a in showcase.approaches:
        (f, g), (r, s) = a.formations, a.robots
        x = showcase.reference_positions_enu(a.t_s, min_altitude_m=1.0)
        assert np.linalg.norm(x[3 * f + r] - x[3 * g + s]) == pytest.approx(a.distance_m, abs=1e-12)
        ts = np.arange(max(0.0, a.t_s - 1.0), min(showcase.end_s, a.t_s + 1.0), 0.001)
        fine = min(
            np.linalg.norm(xs[3 * f : 3 * f + 3, None] - xs[None, 3 * g : 3 * g + 3], axis=2).min()
            for xs in (showcase.reference_positions_enu(t, min_altitude_m=1.0) for t in ts)
        )
        assert fine - 1e-9 <= a.distance_m <= fine + 0.03  # 10 ms at under 3.2 m/s of closing speed


def test_the_showcase_references_keep_clear_of_the_pillar_and_each_triangle_intact(showcase: MissionPlan):
    ts = np.arange(0.0, showcase.end_s, 0.005)
    xs = np.array([showcase.reference_positions_enu(t, min_altitude_m=1.0) for t in ts])
    for o in showcase.obstacles:
        assert o.clearance_m(xs.reshape(-1, 3)).min() >= o.margin_m
    for f in range(3):
        tri = xs[:, 3 * f : 3 * f + 3]
        d = np.linalg.norm(tri[:, [0, 0, 1]] - tri[:, [1, 2, 2]], axis=2)
        np.testing.assert_allclose(d, 2.0, atol=1e-9)


def test_the_straightened_east_formation_is_refused_by_the_pillar(tmp_path):
    old = ('y = { constant_m = 2.0, terms = [{ amplitude_m = -2.0, omega_rad_s = 0.3490658503988659, '
           'phase_deg = -60.0, kind = "cos" }] }')  # fmt: skip
    path = _variant(tmp_path, SHOWCASE_TEXT, old, "y = 0.0")
    _one_line_error(
        path, "formations[2].phases[1]", ("reference takes R1 ", " m into obstacles[0] ('pillar'")
    )


def test_each_formation_of_the_showcase_flies_in_the_existing_simulation(showcase: MissionPlan):
    for m in showcase.formations:
        result = run_simulation(m, 0.01)
        assert np.abs(result.error[-1]).max() < 1e-3  # angles wrapped: "east" flies at psi = 180 deg


# -- errors ---------------------------------------------------------------------------------------
def test_the_base_plan_loads(tmp_path):
    plan = load_plan(_write(tmp_path, BASE))
    assert plan.formation_names == ("alpha", "bravo") and plan.obstacles[1].name == ""
    assert plan.closest_approach.distance_m < 1.0 and plan.closest_approach.names == ("alpha", "bravo")


# (id, text to replace in BASE, replacement, expected key path, expected fragments of the message)
CASES = [
    # obstacles
    ("kind-unknown", 'kind = "cylinder"', 'kind = "cube"', "obstacles[0].kind", "'cube'"),
    ("kind-missing", 'kind = "cylinder"\n', "", "obstacles[0].kind", "missing"),
    ("radius-negative", "radius_m = 0.5", "radius_m = -0.5", "obstacles[0].radius_m",
     "must be > 0, got -0.5"),
    ("radius-zero", "radius_m = 1.0", "radius_m = 0", "obstacles[1].radius_m", "must be > 0, got 0"),
    ("radius-missing", "radius_m = 0.5\n", "", "obstacles[0].radius_m", "missing"),
    ("axis-missing", "x_m = 3.0\n", "", "obstacles[0].x_m", "missing"),
    ("centre-missing", "centre_enu_m = [10.0, -10.0, 5.0]\n", "", "obstacles[1].centre_enu_m", "missing"),
    ("centre-short", "centre_enu_m = [10.0, -10.0, 5.0]", "centre_enu_m = [10.0, -10.0]",
     "obstacles[1].centre_enu_m", "must be an array of 3 numbers, got [10.0, -10.0]"),
    ("centre-nan", "centre_enu_m = [10.0, -10.0, 5.0]", "centre_enu_m = [10.0, nan, 5.0]",
     "obstacles[1].centre_enu_m[1]", "nan"),
    ("radius-typo", "radius_m = 0.5", "radius = 0.5", "obstacles[0].radius", "did you mean 'radius_m'"),
    ("unknown-in-obstacle", 'name = "pillar"', 'name = "pillar"\ncolour = "red"', "obstacles[0].colour",
     "'red'"),
    ("sphere-with-axis", 'kind = "cylinder"', 'kind = "sphere"', "obstacles[0].x_m",
     ("not a key of a sphere", "centre_enu_m")),
    ("cylinder-with-centre", 'kind = "sphere"', 'kind = "cylinder"', "obstacles[1].centre_enu_m",
     "not a key of a cylinder"),
    ("caps-inverted", "radius_m = 0.5", "radius_m = 0.5\nz_min_m = 5.0\nz_max_m = 2.0",
     "obstacles[0].z_max_m",
     "must be above obstacles[0].z_min_m = 5, got 2.0"),
    ("margin-negative", "radius_m = 0.5", "radius_m = 0.5\nmargin_m = -1.0", "obstacles[0].margin_m",
     "must be >= 0, got -1.0"),
    ("obstacle-name-number", 'name = "pillar"', "name = 7", "obstacles[0].name", "must be a string"),
    # [flight]
    ("separation-zero", "min_separation_m = 1.0", "min_separation_m = 0", "flight.min_separation_m",
     "must be > 0, got 0"),
    ("separation-typo", "min_separation_m = 1.0", "min_separation = 1.0", "flight.min_separation",
     "did you mean 'min_separation_m'"),
    ("separation-string", "min_separation_m = 1.0", 'min_separation_m = "1 m"', "flight.min_separation_m",
     "'1 m'"),
    ("margin-default-negative", "obstacle_margin_m = 1.0", "obstacle_margin_m = -0.1",
     "flight.obstacle_margin_m", "-0.1"),
    # formations
    ("duplicate-names", 'name = "bravo"', 'name = "alpha"', "formations[1].name",
     ("duplicate: formations[0].name is the same", "'alpha'")),
    ("name-missing", 'name = "bravo"\n', "", "formations[1].name", "missing"),
    ("name-spaces", 'name = "bravo"', 'name = "b r"', "formations[1].name", ("letters, digits", "'b r'")),
    ("name-empty", 'name = "bravo"', 'name = ""', "formations[1].name", "''"),
    ("formation-typo", 'name = "bravo"', 'name = "bravo"\nphase = 1', "formations[1].phase",
     "did you mean 'phases'"),
    ("formation-no-starts", "[formations.initial_positions]\nr1_enu_m = [0.0, -3.5, 0.0]\n"
     "r2_enu_m = [1.2, -5.6, 0.0]\nr3_enu_m = [-1.2, -5.6, 0.0]\n", "", "formations[1].initial_positions",
     "missing (required table)"),
    ("start-short", "r2_enu_m = [1.2, -5.6, 0.0]", "r2_enu_m = [1.2, -5.6]",
     "formations[1].initial_positions.r2_enu_m", "must be an array of 3 numbers"),
    ("phase-typo", "beta_deg = 70.0", "bta_deg = 70.0", "formations[1].phases[0].shape.bta_deg",
     "did you mean 'beta_deg'"),
    ("beta-over", "beta_deg = 70.0", "beta_deg = 190.0", "formations[1].phases[0].shape.beta_deg", "190.0"),
    ("start-not-zero", 'name = "go"\nstart_s = 0.0\n[formations.phases.centroid]\nx = 0.0',
     'name = "go"\nstart_s = 1.0\n[formations.phases.centroid]\nx = 0.0', "formations[1].phases[0].start_s",
     "the first phase must start at 0 s"),
    ("geofence", "max_horizontal_m = 20.0", "max_horizontal_m = 5.5", "formations[0].phases[0].centroid",
     "leaves the geofence: horizontal distance 6 m"),
    ("acceleration", "amplitude_m = -5.0, omega_rad_s = 0.3141592653589793",
     "amplitude_m = -5.0, omega_rad_s = 1.2", "formations[1].phases[0].centroid",
     "asks for an acceleration of 7.2 m/s^2"),
    # the reference's own formation
    ("squeezed", "d1_m = 2.0", "d1_m = 0.6", "formations[0].phases[0].shape",
     ("R1 and R2 0.6 m apart < flight.min_separation_m = 1", "d1_m = 0.6")),
    ("squeezed-by-beta", "beta_deg = 70.0", "beta_deg = 20.0", "formations[1].phases[0].shape",
     "R2 and R3 0.868 m apart"),
    ("separation-over-the-triangle", "min_separation_m = 1.0", "min_separation_m = 2.2",
     "formations[0].phases[0].shape", "R1 and R2 2 m apart < flight.min_separation_m = 2.2"),
    ("through-the-pillar", "y_m = 3.0", "y_m = 0.0", "formations[0].phases[0]",
     ("reference takes R1 0.491 m into obstacles[0] ('pillar', a cylinder at x = 3, y = 0 m of "
      "radius 0.5 m) at t = 6 s, needs flight.obstacle_margin_m = 1",)),
    ("grazing-the-pillar", "y_m = 3.0", "y_m = 2.0", "formations[0].phases[0]",
     ("reference takes R2 to 0.5 m of obstacles[0]", "< flight.obstacle_margin_m = 1")),
    ("into-the-sphere", "centre_enu_m = [10.0, -10.0, 5.0]", "centre_enu_m = [0.0, -4.0, 4.0]",
     "formations[1].phases[0]",
     "R1 0.381 m into obstacles[1] (a sphere at (0, -4, 4) m of radius 1 m) at t = 0"),
    ("sphere-margin-own", "radius_m = 1.0", "radius_m = 1.0\nmargin_m = 12.0",
     "formations[1].initial_positions.r1_enu_m",
     ("starts 11.9 m from obstacles[1]", "< obstacles[1].margin_m = 12")),
    # start positions
    ("starts-across-formations", "r1_enu_m = [0.0, -3.5, 0.0]", "r1_enu_m = [-4.8, 0.4, 0.0]",
     "formations[1].initial_positions.r1_enu_m",
     ("starts 0.4 m from formations[0].initial_positions.r1_enu_m < flight.min_separation_m = 1",
      "[-4.8, 0.4, 0.0]")),
    ("starts-within-formation", "r3_enu_m = [-6.6, -1.0, 0.0]", "r3_enu_m = [-6.6, 0.5, 0.0]",
     "formations[0].initial_positions.r3_enu_m",
     "starts 0.5 m from formations[0].initial_positions.r2_enu_m"),
    ("starts-in-pillar", "r1_enu_m = [-4.8, 0.0, 0.0]", "r1_enu_m = [3.0, 3.2, 0.0]",
     "formations[0].initial_positions.r1_enu_m",
     ("starts 0.3 m inside obstacles[0] ('pillar'", "needs flight.obstacle_margin_m = 1", "[3.0, 3.2, 0.0]")),
    ("starts-by-pillar", "r1_enu_m = [-4.8, 0.0, 0.0]", "r1_enu_m = [3.0, 4.0, 0.0]",
     "formations[0].initial_positions.r1_enu_m", ("starts 0.5 m from obstacles[0]", "margin_m = 1")),
    # the top level
    ("root-typo", "[mission]\n", "formatons = 1\n[mission]\n", "formatons", "did you mean 'formations'"),
    ("root-initial-positions", "[mission]\n", "[initial_positions]\nr1_enu_m = [0, 0, 0]\n[mission]\n",
     "initial_positions", "not allowed beside [[formations]]"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("old", "new", "key", "fragments"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_plan_names_file_key_and_value(tmp_path, old, new, key, fragments):
    _one_line_error(_variant(tmp_path, BASE, old, new), key, fragments)


@pytest.mark.parametrize(
    ("text", "key", "fragment"),
    [
        ("formations = []\n" + BASE[: BASE.index("[[formations]]")], "formations",
         "must be a non-empty array of tables ([[formations]]), got []"),
        ("formations = 3\n" + BASE[: BASE.index("[[formations]]")], "formations", "got 3"),
        ("obstacles = 3\n" + NO_OBSTACLES, "obstacles", "must be an array of tables ([[obstacles]]), got 3"),
        (BASE + "\n[[phases]]\nstart_s = 0.0\n", "phases", "not allowed beside [[formations]]"),
        (BRAVO_WITHOUT_PHASES, "formations[1].phases", "missing"),
        (BRAVO_WITHOUT_PHASES.replace('name = "bravo"', 'name = "bravo"\nphases = []'),
         "formations[1].phases",
         "must be a non-empty array of tables"),
    ],
    ids=["zero-formations", "formations-number", "obstacles-number", "root-phases", "no-phases",
         "empty-phases"],
)  # fmt: skip
def test_bad_plan_structure_gives_one_line(tmp_path, text, key, fragment):
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        pytest.fail("the test's file is not valid TOML")
    _one_line_error(_write(tmp_path, text), key, fragment)


def test_an_empty_obstacle_array_is_no_obstacle(tmp_path):
    assert load_plan(_write(tmp_path, "obstacles = []\n" + NO_OBSTACLES)).obstacles == ()
    assert load_plan(_write(tmp_path, NO_OBSTACLES, "none.toml")).obstacles == ()


def test_too_many_formations_or_obstacles(tmp_path, monkeypatch):
    path = _write(tmp_path, BASE)
    monkeypatch.setattr(loader, "MAX_FORMATIONS", 1)
    _one_line_error(path, "formations", "at most 1 formations, got 2")
    monkeypatch.setattr(loader, "MAX_FORMATIONS", 64)
    monkeypatch.setattr(loader, "MAX_OBSTACLES", 1)
    _one_line_error(path, "obstacles", "at most 1 obstacles, got 2")


def test_check_flyable_names_the_formation(tmp_path):
    # Without [flight] the file is for simulation: acceleration is not checked at load, fly checks it.
    text = BASE.replace(
        "[flight]\nmax_speed_m_s = 3.0\nmin_separation_m = 1.0\nobstacle_margin_m = 1.0\n", ""
    )
    path = _variant(tmp_path, text, "amplitude_m = -5.0, omega_rad_s = 0.3141592653589793",
                    "amplitude_m = -5.0, omega_rad_s = 1.2")  # fmt: skip
    plan = load_plan(path)
    check_flyable(plan.formations[0])
    with pytest.raises(MissionError, match=r": formations\[1\]\.phases\[0\]\.centroid: reference asks for"):
        check_flyable(plan.formations[1])


def test_a_pillar_passed_over_or_under_is_clear(tmp_path):
    # alpha flies at z = 3 (its vehicles too: a level triangle) straight over a post up to 1.5 m ...
    post = _variant(tmp_path, BASE, "y_m = 3.0\nradius_m = 0.5", "y_m = 0.0\nradius_m = 0.5\nz_max_m = 1.5")
    load_plan(post)
    # ... and under a canopy from 4.5 m; a canopy from 3.5 m is within the 1 m margin.
    load_plan(
        _variant(tmp_path, BASE, "y_m = 3.0\nradius_m = 0.5", "y_m = 0.0\nradius_m = 0.5\nz_min_m = 4.5")
    )
    low = _variant(tmp_path, BASE, "y_m = 3.0\nradius_m = 0.5", "y_m = 0.0\nradius_m = 0.5\nz_min_m = 3.5")
    _one_line_error(low, "formations[0].phases[0]", "reference takes R1 to 0.5 m of obstacles[0]")


def test_the_checks_keep_to_the_work_budget(tmp_path, monkeypatch):
    # Past the budget, the obstacle check takes the box the centroid's terms allow: "east"'s
    # box (x in [-9, 9], y in [0, 4]) holds the pillar, so the showcase is refused, not sampled.
    monkeypatch.setattr(loader, "MAX_CHECK_WORK", 1_000)
    _one_line_error(SHOWCASE, "formations[2].phases[1]",
                    ("reference may take R1 into obstacles[0] ('pillar'",
                     "(bound from its terms, too much to sample in one mission)"))  # fmt: skip
    # The cross-formation report coarsens its sampling to what is left, and still sees the crossing.
    missions = load_plan(PAPER).formations  # one formation: nothing to report
    assert loader._cross_approaches(missions, 1.0, loader._Budget(0)) == ()
    monkeypatch.setattr(loader, "MAX_CHECK_WORK", 100_000_000)
    plan = load_plan(SHOWCASE)
    coarse = loader._cross_approaches(plan.formations, 1.0, loader._Budget(0))
    assert coarse[0].sample_dt_s == pytest.approx(plan.end_s / 1000) and coarse[0].distance_m < 0.1
    assert coarse[2].distance_m < 0.1 and coarse[1].distance_m > 5.0


@pytest.mark.timeout(60)
def test_a_fast_term_in_a_formation_is_judged_by_its_bound(tmp_path):
    # 1e7 rad/s: 10^9 samples; the bound of its tiny amplitude still keeps clear of the pillar.
    term = 'amplitude_m = -5.0, omega_rad_s = 0.3141592653589793, kind = "cos" }'
    path = _variant(tmp_path, BASE, term, term + ", { amplitude_m = 1e-15, omega_rad_s = 1e7 }")
    plan = load_plan(path)
    assert plan.approaches[0].sample_dt_s < 1e-3  # the report: coarsened to its budget, finer than 10 ms


# -- obstacle geometry ------------------------------------------------------------------------------
def test_cylinder_and_sphere_clearances():
    c = CylinderObstacle(1.0, 2.0, 0.5, 1.0, z_min_m=0.0, z_max_m=4.0)
    p = np.array([[1.0, 4.0, 2.0], [1.0, 2.0, 6.0], [4.0, 6.0, 7.0], [1.2, 2.0, 2.0], [1.0, 2.0, -1.0]])
    np.testing.assert_allclose(c.clearance_m(p), [1.5, 2.0, math.hypot(4.5, 3.0), -0.3, 1.0])
    infinite = CylinderObstacle(0.0, 0.0, 1.0, 0.0)
    np.testing.assert_allclose(infinite.clearance_m([[0.0, 3.0, -1e6], [0.0, 0.5, 1e6]]), [2.0, -0.5])
    s = SphereObstacle((0.0, 0.0, 2.0), 1.0, 0.5)
    np.testing.assert_allclose(s.clearance_m([[0.0, 0.0, 5.0], [0.0, 0.0, 2.5]]), [2.0, -0.5])


@settings(max_examples=200, deadline=None)
@given(
    lo=st.tuples(*[st.floats(-5, 5)] * 3),
    size=st.tuples(*[st.floats(0, 3)] * 3),
    u=st.tuples(*[st.floats(0, 1)] * 3),
    caps=st.sampled_from([(-math.inf, math.inf), (0.0, 2.0), (-1.0, 0.5), (1.0, math.inf)]),
)
def test_the_box_bound_is_below_every_clearance_in_the_box(lo, size, u, caps):
    lo, hi = np.array(lo), np.array(lo) + np.array(size)
    point = lo + np.array(u) * (hi - lo)
    both = (CylinderObstacle(0.5, -0.5, 0.7, 1.0, *caps), SphereObstacle((0.5, -0.5, 1.0), 0.7, 1.0))
    for o in both:
        assert o.box_clearance_m(lo, hi) <= o.clearance_m(point)[0] + 1e-12
    # The loader's pass over all obstacles at once gives each one's bound.
    at_once = loader._Obstacles(both, ("flight.obstacle_margin_m",) * 2).box_clearances(lo, hi)
    np.testing.assert_allclose(at_once, [o.box_clearance_m(lo, hi) for o in both], rtol=0, atol=1e-12)


@pytest.mark.timeout(60)
def test_the_largest_plan_is_checked_in_bounded_time(tmp_path):
    # 64 formations (192 vehicles), 256 obstacles, 20 phases each with a fast term, 10 minutes: the
    # budget leaves most phases to the bound and the report to its 1000 samples (3 s, 1.2 s of
    # them tomllib's, on a 2-core machine).
    parts = ["[mission]\nend_s = 600.0\n[gains]\nlambda1 = 2.5\nlambda2 = 2.5\n"]
    parts += [f'[[obstacles]]\nkind = "sphere"\ncentre_enu_m = [{500 + 3 * j}.0, 500.0, 3.0]\n'
              "radius_m = 0.5\n" for j in range(loader.MAX_OBSTACLES)]  # fmt: skip
    for f in range(loader.MAX_FORMATIONS):
        x0 = -300 + 9.0 * f
        parts.append(f'[[formations]]\nname = "f{f}"\n[formations.initial_positions]\n'
                     f"r1_enu_m = [{x0}, 0.0, 0.0]\nr2_enu_m = [{x0 + 2}, 0.0, 0.0]\n"
                     f"r3_enu_m = [{x0}, 2.0, 0.0]\n")  # fmt: skip
        for p in range(20):
            parts.append(
                f"[[formations.phases]]\nstart_s = {p * 30.0}\n[formations.phases.centroid]\n"
                f"x = {{ constant_m = {x0}, terms = [{{ amplitude_m = 3.0, omega_rad_s = 0.5 }}, "
                "{ amplitude_m = 1e-9, omega_rad_s = 50.0 }] }\n"
                'y = { terms = [{ amplitude_m = 3.0, omega_rad_s = 0.3, kind = "cos" }] }\nz = 3.0\n'
                "[formations.phases.shape]\nd1_m = 2.0\nd2_m = 2.0\nbeta_deg = 60.0\n"
                "[formations.phases.orientation]\nphi_deg = 0.0\ntheta_deg = 0.0\npsi_deg = 0.0\n"
            )
    plan = load_plan(_write(tmp_path, "".join(parts)))
    assert plan.n_vehicles == 192 and len(plan.approaches) == 64 * 63 // 2
    assert plan.approaches[0].sample_dt_s == pytest.approx(0.6)  # 1000 samples over 600 s
    # Neighbours 9 m apart move in step: R1 of one (1.15 m ahead), R2 of the next (0.58 m behind, 1 m aside).
    expected = math.hypot(9.0 - 2 / math.sqrt(3) - 1 / math.sqrt(3), 1.0)
    assert plan.closest_approach.distance_m == pytest.approx(expected, abs=1e-9)


# -- any mutation of the showcase: a plan or one line ---------------------------------------------------
SHOWCASE_DATA = tomllib.loads(SHOWCASE_TEXT)


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "{" + ", ".join(f'"{k}" = {_toml(x)}' for k, x in v.items()) + "}"


def _slots(node):
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in list(items):
        yield node, k
        yield from _slots(v)


VALUES = st.one_of(
    st.booleans(), st.integers(-10, 10), st.floats(), st.sampled_from([0.0, -1.0, 1e300, 0.3, 2.0, 180.0]),
    st.text(max_size=6), st.lists(st.floats(-20, 20), max_size=4), st.just({}), st.just([]),
)  # fmt: skip


@st.composite
def mutated_showcase(draw) -> str:
    import copy

    doc = copy.deepcopy(SHOWCASE_DATA)
    for _ in range(draw(st.integers(1, 3))):
        parent, k = draw(st.sampled_from(list(_slots(doc))))
        op = draw(st.sampled_from(["replace", "replace", "delete", "repeat"]))
        if op == "replace":
            parent[k] = draw(VALUES)
        elif op == "delete":
            del parent[k]
        elif isinstance(parent, list):
            parent.append(copy.deepcopy(parent[k]))
    return "".join(f'"{k}" = {_toml(v)}\n' for k, v in doc.items())


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_showcase())
def test_any_mutation_of_the_showcase_loads_or_gives_one_line(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("mutated", numbered=True) / "plan.toml"
    path.write_text(text, encoding="utf-8")
    try:
        plan = load_plan(path)
    except UserError as e:
        assert isinstance(e, MissionError) and "\n" not in str(e) and str(e).startswith(f"{path}: "), str(e)
        return
    assert isinstance(plan, MissionPlan)
    for t in (0.0, plan.end_s / 2, plan.end_s):
        plan.reference_positions_enu(t)
