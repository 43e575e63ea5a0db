"""Mission files: configs/paper.toml gives SPEC §6's reference; the reference's derivatives are exact."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_formation.formation import inverse
from gcs_formation.mission import (
    AxisSignal,
    Mission,
    MissionError,
    Reference,
    SinusoidTerm,
    check_flyable,
    load_mission,
)

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper.toml"
PI = math.pi


@pytest.fixture(scope="module")
def paper() -> Mission:
    return load_mission(PAPER)


def spec_q_d(t: float) -> np.ndarray:
    """SPEC §6 written out independently of the mission code."""
    if t < 5:
        return np.array([4 * math.sin(0.5 * t), 4 * math.cos(0.25 * t), 2, 2, 2, PI / 2, 0, 0, 0])
    if t < 15:
        centroid = [4 * math.sin(0.5 * t), 4 * math.cos(0.25 * t), 2]
        return np.array([*centroid, 2, 2, PI / 2, PI / 8, PI / 16, PI / 4])
    return np.array([0, 0, 0, 3, 3, PI / 4, 0, 0, 0])


def spec_qdot_d(t: float) -> np.ndarray:
    if t < 15:
        return np.array([2 * math.cos(0.5 * t), -math.sin(0.25 * t), 0, 0, 0, 0, 0, 0, 0])
    return np.zeros(9)


def test_paper_mission_schedule_gains_and_initial_positions(paper: Mission):
    assert paper.end_s == 20.0
    assert [p.name for p in paper.phases] == ["A", "B", "C"]
    np.testing.assert_array_equal(paper.phase_start_times, [0.0, 5.0, 15.0])
    assert paper.lambda1.shape == (6,) and paper.lambda2.shape == (3,)
    assert (paper.lambda1 > 0).all() and (paper.lambda2 > 0).all()
    assert paper.max_speed_m_s is not None and paper.max_speed_m_s > 2.3  # the figure-eight needs 2.24 m/s
    np.testing.assert_array_equal(paper.initial_positions_enu, [[0, 0, 0], [3, 0, 0], [0, 3, 0]])
    assert paper.phases[2].centroid_feedforward is False
    assert paper.takeoff_altitude_m == 2.0 and paper.min_altitude_m == 1.0
    # The flight's speed limit is [flight]'s 3 m/s; [limits]' 10 m/s is the simulation's.
    assert paper.flight_max_speed_m_s == 3.0 < paper.max_speed_m_s == 10.0


@pytest.mark.parametrize("t", [0.0, 1.3, 4.999, 5.0, 7.25, 12.0, 14.999, 15.0, 17.5, 20.0])
def test_paper_reference_matches_spec(paper: Mission, t: float):
    r = paper.reference(t)
    assert isinstance(r, Reference)
    np.testing.assert_allclose(r.q_d, spec_q_d(t), rtol=0, atol=1e-14)
    np.testing.assert_allclose(r.qdot_d, spec_qdot_d(t), rtol=0, atol=1e-14)
    assert r.phase_name == "ABC"[r.phase_index]


@pytest.mark.parametrize(("switch", "before", "after"), [(5.0, "A", "B"), (15.0, "B", "C")])
def test_phase_switch_is_right_continuous(paper: Mission, switch: float, before: str, after: str):
    assert paper.reference(math.nextafter(switch, 0.0)).phase_name == before
    assert paper.reference(switch).phase_name == after


def test_shape_and_orientation_are_piecewise_constant_and_centroid_derivatives_exact(paper: Mission):
    h = 1e-5
    for t in np.linspace(0.01, 19.99, 157):
        if any(abs(t - s) < 2 * h for s in (5.0, 15.0)):
            continue
        lo, mid, hi = paper.reference(t - h), paper.reference(t), paper.reference(t + h)
        np.testing.assert_allclose(mid.qdot_d, (hi.q_d - lo.q_d) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(mid.qddot_d, (hi.qdot_d - lo.qdot_d) / (2 * h), atol=1e-8)
        np.testing.assert_array_equal(mid.qdot_d[3:], 0.0)
        np.testing.assert_array_equal(mid.qddot_d[3:], 0.0)


@settings(max_examples=60, deadline=None)
@given(
    constant=st.floats(-10, 10),
    terms=st.lists(
        st.tuples(st.floats(-5, 5), st.floats(-3, 3), st.floats(-PI, PI), st.sampled_from(["sin", "cos"])),
        max_size=4,
    ),
    t=st.floats(0, 100),
)
def test_sum_of_sinusoids_derivatives_match_finite_differences(constant, terms, t):
    sig = AxisSignal(constant, tuple(SinusoidTerm(a, w, p, k) for a, w, p, k in terms))
    h = 1e-5
    v, dv, ddv = sig.evaluate(t)
    vp, dvp, _ = sig.evaluate(t + h)
    vm, dvm, _ = sig.evaluate(t - h)
    scale = 1 + sum(abs(a) * (1 + w * w) for a, w, _, _ in terms)
    assert abs(dv - (vp - vm) / (2 * h)) <= 1e-7 * scale
    assert abs(ddv - (dvp - dvm) / (2 * h)) <= 1e-7 * scale
    expected = constant + sum(a * (math.sin if k == "sin" else math.cos)(w * t + p) for a, w, p, k in terms)
    assert abs(v - expected) <= 1e-12 * scale


def test_cos_term_equals_sin_term_shifted_by_90_deg():
    t = np.linspace(0, 30, 301)
    c = SinusoidTerm(4.0, 0.25, 0.0, "cos").evaluate(t)
    s = SinusoidTerm(4.0, 0.25, PI / 2, "sin").evaluate(t)
    for a, b in zip(c, s, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-13)


def test_phase_without_centroid_or_shape_keeps_the_previous_ones(paper: Mission):
    a, b = paper.phases[0], paper.phases[1]
    assert b.centroid == a.centroid and b.shape == a.shape
    assert b.orientation != a.orientation


def test_the_floor_keeps_the_lowest_robot_of_a_tilted_formation_above_it(tmp_path):
    # Phase A of the paper mission rolled 60 deg and pitched 45 deg, its centroid at z = 0.
    text = PAPER.read_text(encoding="utf-8").replace("z = 2.0", "z = 0.0", 1)
    text = text.replace("phi_deg = 0.0", "phi_deg = 60.0", 1).replace(
        "theta_deg = 0.0", "theta_deg = 45.0", 1
    )
    path = tmp_path / "tilted.toml"
    path.write_text(text, encoding="utf-8")
    m = load_mission(path)
    depth = m.phases[0].depth_below_centroid_m
    assert depth > 0.5  # a level floor on the centroid would put a robot into the ground
    r = m.reference(1.0, min_altitude_m=1.0)
    robots_z = inverse(np.array(r.q_d)).reshape(3, 3)[:, 2]
    assert robots_z.min() == pytest.approx(1.0, abs=1e-9) and r.q_d[2] == pytest.approx(1.0 + depth)
    assert r.qdot_d[2] == 0.0 and r.qddot_d[2] == 0.0


def test_flight_floor_clamps_only_the_centroid_altitude(paper: Mission):
    r = paper.reference(16.0, min_altitude_m=paper.min_altitude_m)
    assert r.q_d[2] == paper.min_altitude_m and r.qdot_d[2] == 0.0 and r.qddot_d[2] == 0.0
    others = [0, 1, *range(3, 9)]
    np.testing.assert_array_equal(r.q_d[others], paper.reference(16.0).q_d[others])
    assert paper.reference(3.0, min_altitude_m=1.0).q_d[2] == 2.0  # above the floor: untouched
    assert paper.reference(16.0).q_d[2] == 0.0  # the simulation reproduces the paper: no floor


def test_reference_after_end_holds_last_phase_and_rejects_negative_time(paper: Mission):
    assert paper.reference(25.0).phase_name == "C"
    for bad in (-0.01, math.nan, math.inf):
        with pytest.raises(ValueError):
            paper.reference(bad)


def test_mission_and_its_arrays_are_immutable(paper: Mission):
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper.end_s = 3.0  # type: ignore[misc]
    for arr in (paper.lambda1, paper.lambda2, paper.initial_positions_enu, paper.phase_start_times):
        with pytest.raises(ValueError):
            arr[0] = 1.0
    r = paper.reference(1.0)
    with pytest.raises(ValueError):
        r.q_d[0] = 0.0


def test_reference_arrays_are_fresh_per_call(paper: Mission):
    # The clamp edits a working copy: a clamped call must not change a later unclamped one.
    paper.reference(16.0, min_altitude_m=5.0)
    assert paper.reference(16.0).q_d[2] == 0.0


def test_optional_sections_default(tmp_path: Path):
    text = PAPER.read_text(encoding="utf-8")
    for section in ("[limits]", "[initial_positions]", "[flight]", "[geofence]"):
        start = text.index(section)
        end = text.index("\n\n", start)
        text = text[:start] + text[end:]
    p = tmp_path / "m.toml"
    p.write_text(text, encoding="utf-8")
    m = load_mission(p)
    assert m.max_speed_m_s is None and m.initial_positions_enu is None and m.geofence is None
    assert m.flight_max_speed_m_s is None
    assert m.origin is None and m.takeoff_altitude_m == 2.0 and m.min_altitude_m == 1.0


def test_angles_in_rad_scalar_and_vector_gains_and_wrapped_yaw(tmp_path: Path):
    p = tmp_path / "m.toml"
    p.write_text(
        """
[mission]
end_s = 4
[gains]
lambda1 = [1, 2, 3, 4, 5, 6]
lambda2 = 1.5
[origin]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 488.0
[[phases]]
start_s = 0
centroid.x = { constant_m = 1.0, terms = [{ amplitude_m = 2, omega_rad_s = 1, phase_deg = 30 }] }
centroid.y = 0
centroid.z = 3
shape = { d1_m = 1.5, d2_m = 2.5, beta_rad = 1.0 }
orientation = { phi_rad = 0.1, theta_deg = -30, psi_deg = 270 }
""",
        encoding="utf-8",
    )
    m = load_mission(p)
    np.testing.assert_array_equal(m.lambda1, [1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(m.lambda2, [1.5, 1.5, 1.5])
    assert m.origin is not None and m.origin.lat_deg == 47.397742
    r = m.reference(2.0)
    assert r.phase_name == "phase 0"
    np.testing.assert_allclose(
        r.q_d, [1 + 2 * math.sin(2 + PI / 6), 0, 3, 1.5, 2.5, 1.0, 0.1, -PI / 6, -PI / 2], atol=1e-14
    )


def _paper_variant(tmp_path, old: str, new: str, name: str) -> Path:
    text = PAPER.read_text(encoding="utf-8")
    assert text.count(old) == 1
    path = tmp_path / name
    path.write_text(text.replace(old, new), encoding="utf-8")
    return path


def test_a_simulation_only_file_is_not_held_to_flight_limits_but_cannot_be_flown(tmp_path):
    # omega 1.0 instead of 0.5: 4 m/s^2, over the flight default of 3. Without [flight] the file
    # is for simulation, where no acceleration limit applies; a flight checks it anyway.
    text = PAPER.read_text(encoding="utf-8")
    start = text.index("[flight]")
    text = text[:start] + text[text.index("[geofence]") :]
    path = tmp_path / "sim-only.toml"
    path.write_text(
        text.replace("amplitude_m = 4.0, omega_rad_s = 0.5", "amplitude_m = 4.0, omega_rad_s = 1.0")
    )
    m = load_mission(path)
    with pytest.raises(MissionError, match=r"phases\[0\]\.centroid: reference asks for an acceleration of 4"):
        check_flyable(m)
    check_flyable(load_mission(PAPER))  # the paper mission is flyable


@pytest.mark.parametrize(
    ("omega", "fragment"),
    [
        ("314.159", "asks for an acceleration of 9.87e+04 m/s^2 at t = "),  # zero at every 10 ms sample
        ("1e7", "asks for an acceleration of up to 1e+14 m/s^2 (bound from its terms, too fast to sample)"),
    ],
)
def test_a_fast_term_cannot_hide_between_the_check_samples(tmp_path, omega, fragment):
    path = _paper_variant(
        tmp_path, "{ amplitude_m = 4.0, omega_rad_s = 0.5 }",
        f"{{ amplitude_m = 4.0, omega_rad_s = 0.5 }}, {{ amplitude_m = 1.0, omega_rad_s = {omega} }}",
        "fast.toml",
    )  # fmt: skip
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert "phases[0].centroid" in str(info.value) and fragment in str(info.value), str(info.value)
