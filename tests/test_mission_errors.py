"""Every kind of bad mission file gives one clear line: the file, the key path and the bad value."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from gcs_formation.errors import UserError
from gcs_formation.mission import MissionError, load_mission

GOOD = """\
[mission]
end_s = 20.0

[gains]
lambda1 = 2.5
lambda2 = [2.5, 2.5, 2.5]

[limits]
max_speed_m_s = 10.0

[initial_positions]
r1_enu_m = [0.0, 0.0, 0.0]
r2_enu_m = [3.0, 0.0, 0.0]
r3_enu_m = [0.0, 3.0, 0.0]

[flight]
takeoff_altitude_m = 2.0
min_altitude_m = 1.0
max_speed_m_s = 3.0

[geofence]
max_horizontal_m = 15.0
max_altitude_m = 10.0

[origin]
lat_deg = 47.0
lon_deg = 8.0
alt_m = 500.0

[[phases]]
name = "A"
start_s = 0.0
[phases.centroid]
x = { terms = [{ amplitude_m = 4.0, omega_rad_s = 0.5 }] }
y = { terms = [{ amplitude_m = 4.0, omega_rad_s = 0.25, kind = "cos" }] }
z = 2.0
[phases.shape]
d1_m = 2.0
d2_m = 2.0
beta_deg = 90.0
[phases.orientation]
phi_deg = 0.0
theta_deg = 0.0
psi_deg = 0.0

[[phases]]
name = "B"
start_s = 5.0
[phases.orientation]
phi_rad = 0.39269908169872414
theta_rad = 0.19634954084936207
psi_deg = 45.0

[[phases]]
name = "C"
start_s = 15.0
centroid_feedforward = false
[phases.centroid]
x = 0.0
y = 0.0
z = 0.0
[phases.shape]
d1_m = 3.0
d2_m = 3.0
beta_deg = 45.0
"""

# (id, text to replace in GOOD, replacement, expected key path, expected fragment of the value shown)
CASES = [
    ("unknown-top-level", "[mission]\n", "colour = 'red'\n[mission]\n", "colour", "'red'"),
    ("unknown-in-mission", "end_s = 20.0", "end_s = 20.0\nduration_s = 3", "mission.duration_s", "3"),
    ("unknown-in-shape-typo", "beta_deg = 90.0", "bta_deg = 90.0", "phases[0].shape.bta_deg", "beta_deg"),
    ("unknown-in-term", "omega_rad_s = 0.5 }", "omega = 0.5 }", "phases[0].centroid.x.terms[0].omega", "0.5"),
    ("unknown-in-phase", 'name = "B"', 'name = "B"\nduration_s = 4', "phases[1].duration_s", "4"),
    ("unknown-axis", "z = 2.0", "z = 2.0\nw = 1.0", "phases[0].centroid.w", "1.0"),
    ("string-for-number", "end_s = 20.0", 'end_s = "20"', "mission.end_s", "'20'"),
    ("bool-for-number", "d1_m = 2.0", "d1_m = true", "phases[0].shape.d1_m", "True"),
    ("number-for-bool", "centroid_feedforward = false", "centroid_feedforward = 0",
     "phases[2].centroid_feedforward", "0"),
    ("number-for-name", 'name = "A"', "name = 1", "phases[0].name", "1"),
    ("gains-wrong-length", "lambda2 = [2.5, 2.5, 2.5]", "lambda2 = [2.5, 2.5]", "gains.lambda2",
     "[2.5, 2.5]"),
    ("gains-string", "lambda1 = 2.5", 'lambda1 = "fast"', "gains.lambda1", "'fast'"),
    ("gain-negative", "lambda1 = 2.5", "lambda1 = -1.0", "gains.lambda1", "-1.0"),
    ("orientation-error-kind", "lambda1 = 2.5", 'lambda1 = 2.5\norientation_error = "quaternion"',
     "gains.orientation_error", "'quaternion'"),
    ("rotation-unequal-gains", "lambda1 = 2.5",
     'lambda1 = [2, 2, 2, 1, 2, 1]\norientation_error = "rotation"', "gains.lambda1", "[1.0, 2.0, 1.0]"),
    ("gain-entry-zero", "lambda2 = [2.5, 2.5, 2.5]", "lambda2 = [2.5, 0, 2.5]", "gains.lambda2[1]", "0"),
    ("speed-zero", "max_speed_m_s = 10.0", "max_speed_m_s = 0", "limits.max_speed_m_s", "0"),
    ("position-short", "r2_enu_m = [3.0, 0.0, 0.0]", "r2_enu_m = [3.0, 0.0]", "initial_positions.r2_enu_m",
     "[3.0, 0.0]"),
    ("position-missing", "r3_enu_m = [0.0, 3.0, 0.0]\n", "", "initial_positions.r3_enu_m", "missing"),
    ("table-is-number", "x = 0.0\ny = 0.0\nz = 0.0", "x = [0.0]\ny = 0.0\nz = 0.0", "phases[2].centroid.x",
     "[0.0]"),
    ("missing-end", "end_s = 20.0", "name = 'x'", "mission.end_s", "missing"),
    ("missing-gains", "[gains]\nlambda1 = 2.5\nlambda2 = [2.5, 2.5, 2.5]\n", "", "gains", "missing"),
    ("missing-start", "start_s = 5.0", "", "phases[1].start_s", "missing"),
    ("missing-first-shape", "[phases.shape]\nd1_m = 2.0\nd2_m = 2.0\nbeta_deg = 90.0\n", "",
     "phases[0].shape", "missing"),
    ("missing-beta", "beta_deg = 90.0", "", "phases[0].shape.beta", "beta_deg or beta_rad"),
    ("missing-axis", "z = 2.0\n", "", "phases[0].centroid.z", "missing"),
    ("missing-amplitude", "amplitude_m = 4.0, omega_rad_s = 0.5", "omega_rad_s = 0.5",
     "phases[0].centroid.x.terms[0].amplitude_m", "missing"),
    ("first-start-not-zero", "start_s = 0.0", "start_s = 1.0", "phases[0].start_s", "1.0"),
    ("start-equal", "start_s = 5.0", "start_s = 0.0", "phases[1].start_s", "0.0"),
    ("start-decreasing", "start_s = 15.0", "start_s = 4.0", "phases[2].start_s", "4.0"),
    ("start-after-end", "start_s = 15.0", "start_s = 25.0", "phases[2].start_s", "25.0"),
    ("negative-start", "start_s = 5.0", "start_s = -5.0", "phases[1].start_s", "-5.0"),
    ("distance-zero", "d1_m = 3.0", "d1_m = 0.0", "phases[2].shape.d1_m", "0.0"),
    ("distance-negative", "d2_m = 2.0", "d2_m = -2.0", "phases[0].shape.d2_m", "-2.0"),
    ("beta-zero", "beta_deg = 90.0", "beta_deg = 0.0", "phases[0].shape.beta_deg", "0.0"),
    ("beta-180", "beta_deg = 45.0", "beta_deg = 180", "phases[2].shape.beta_deg", "180"),
    ("beta-over", "beta_deg = 90.0", "beta_deg = 190.0", "phases[0].shape.beta_deg", "190.0"),
    ("beta-rad-over", "beta_deg = 90.0", "beta_rad = 3.2", "phases[0].shape.beta_rad", "3.2"),
    ("beta-negative", "beta_deg = 90.0", "beta_deg = -90.0", "phases[0].shape.beta_deg", "-90.0"),
    ("theta-90", "theta_deg = 0.0", "theta_deg = 90.0", "phases[0].orientation.theta_deg", "90.0"),
    ("theta-minus-95", "theta_deg = 0.0", "theta_deg = -95", "phases[0].orientation.theta_deg", "-95"),
    ("theta-rad", "theta_rad = 0.19634954084936207", "theta_rad = 1.5707963267948966",
     "phases[1].orientation.theta_rad", "1.5707963267948966"),
    ("both-units", "beta_deg = 90.0", "beta_deg = 90.0\nbeta_rad = 1.5707963", "phases[0].shape.beta",
     "1.5707963"),
    ("both-units-phase", "omega_rad_s = 0.5 }", "omega_rad_s = 0.5, phase_deg = 1, phase_rad = 2 }",
     "phases[0].centroid.x.terms[0].phase", "phase_rad = 2"),
    ("bad-kind", 'kind = "cos"', 'kind = "tan"', "phases[0].centroid.y.terms[0].kind", "'tan'"),
    ("inf-end", "end_s = 20.0", "end_s = inf", "mission.end_s", "inf"),
    ("end-too-long", "end_s = 20.0", "end_s = 1e12", "mission.end_s",
     "at most 86400 s (24 h), got 1000000000000.0"),
    ("huge-integer", "d1_m = 2.0", "d1_m = 1" + "0" * 400, "phases[0].shape.d1_m", "must be a finite number"),
    ("nan-amplitude", "amplitude_m = 4.0, omega_rad_s = 0.5", "amplitude_m = nan, omega_rad_s = 0.5",
     "phases[0].centroid.x.terms[0].amplitude_m", "nan"),
    ("inf-gain-entry", "lambda2 = [2.5, 2.5, 2.5]", "lambda2 = [2.5, -inf, 2.5]", "gains.lambda2[1]", "-inf"),
    ("nan-position", "r1_enu_m = [0.0, 0.0, 0.0]", "r1_enu_m = [0.0, nan, 0.0]",
     "initial_positions.r1_enu_m[1]", "nan"),
    ("inf-angle", "psi_deg = 45.0", "psi_deg = inf", "phases[1].orientation.psi_deg", "inf"),
    ("flight-speed-zero", "max_speed_m_s = 3.0", "max_speed_m_s = 0", "flight.max_speed_m_s", "0"),
    ("flight-accel-zero", "max_speed_m_s = 3.0", "max_speed_m_s = 3.0\nmax_accel_m_s2 = 0",
     "flight.max_accel_m_s2", "must be > 0, got 0"),
    ("accel-too-high", "amplitude_m = 4.0, omega_rad_s = 0.5", "amplitude_m = 1.0, omega_rad_s = 8.0",
     "phases[0].centroid", "asks for an acceleration of 64 m/s^2 at t = 2.16 s > flight.max_accel_m_s2 = 3"),
    ("flight-speed-negative", "max_speed_m_s = 3.0", "max_speed_m_s = -3.0", "flight.max_speed_m_s", "-3.0"),
    ("flight-speed-string", "max_speed_m_s = 3.0", 'max_speed_m_s = "3 m/s"', "flight.max_speed_m_s",
     "'3 m/s'"),
    ("flight-speed-bool", "max_speed_m_s = 3.0", "max_speed_m_s = true", "flight.max_speed_m_s", "True"),
    ("flight-speed-nan", "max_speed_m_s = 3.0", "max_speed_m_s = nan", "flight.max_speed_m_s", "nan"),
    ("flight-speed-inf", "max_speed_m_s = 3.0", "max_speed_m_s = inf", "flight.max_speed_m_s", "inf"),
    ("flight-speed-typo", "max_speed_m_s = 3.0", "max_speed_ms = 3.0", "flight.max_speed_ms",
     "did you mean 'max_speed_m_s'"),
    ("floor-above-takeoff", "min_altitude_m = 1.0", "min_altitude_m = 3.0", "flight.min_altitude_m", "3"),
    ("takeoff-zero", "takeoff_altitude_m = 2.0", "takeoff_altitude_m = 0", "flight.takeoff_altitude_m", "0"),
    ("fence-below-takeoff", "max_altitude_m = 10.0", "max_altitude_m = 1.5", "geofence.max_altitude_m",
     "1.5"),
    ("fence-too-small", "max_horizontal_m = 15.0", "max_horizontal_m = 3.0", "phases[0].centroid", "3"),
    ("fence-altitude", "z = 2.0", "z = 12.0", "phases[0].centroid", "altitude 12 m"),
    ("fence-empty", "max_horizontal_m = 15.0\nmax_altitude_m = 10.0\n", "", "geofence", "empty"),
    ("latitude", "lat_deg = 47.0", "lat_deg = 91.0", "origin.lat_deg", "91.0"),
    ("origin-missing-alt", "alt_m = 500.0", "", "origin.alt_m", "missing"),
]  # fmt: skip


def _write(tmp_path: Path, text: str, name: str = "mission.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_good_base_mission_loads(tmp_path: Path):
    m = load_mission(_write(tmp_path, GOOD))
    assert len(m.phases) == 3 and m.phases[1].shape == m.phases[0].shape


@pytest.mark.parametrize(("old", "new", "key", "value"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_mission_names_file_key_and_value(tmp_path: Path, old: str, new: str, key: str, value: str):
    assert GOOD.count(old) == 1, "test case does not apply to the base mission"
    path = _write(tmp_path, GOOD.replace(old, new))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    err = info.value
    msg = str(err)
    assert isinstance(err, UserError)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: {key}: "), msg
    assert err.key == key and err.file == str(path)
    assert value in msg, msg


@pytest.mark.parametrize(
    ("tail", "value"),
    [("", "missing"), ("phases = 3\n", "3"), ("phases = []\n", "[]"), ("phases = [1]\n", "1")],
    ids=["absent", "number", "empty", "not-tables"],
)
def test_phases_must_be_a_non_empty_array_of_tables(tmp_path: Path, tail: str, value: str):
    head = GOOD[: GOOD.index("[[phases]]")]
    text = tail + head if tail else head  # a top-level key must precede the tables
    path = _write(tmp_path, text)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert info.value.key in ("phases", "phases[0]")
    assert value in str(info.value), str(info.value)


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (None, "not found"),
        (b"[mission\nend_s = 1\n", "line 1"),
        (b"[mission]\nend_s = 20.0\nend_s = 21.0\n", "line 3"),
        (b"[mission]\nname = \xff\xfe\n", "UTF-8"),
        (b"", "missing"),  # empty file: valid TOML, but no [mission]
    ],
    ids=["missing", "syntax", "duplicate-key", "not-utf8", "empty"],
)
def test_unreadable_mission_file(tmp_path: Path, content: bytes | None, fragment: str):
    path = tmp_path / "m.toml"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    assert fragment in msg, msg


def test_directory_is_not_a_mission(tmp_path: Path):
    with pytest.raises(MissionError, match="is a directory"):
        load_mission(tmp_path)


def test_bad_mission_via_cli_exits_2_with_one_line(tmp_path: Path):
    path = _write(tmp_path, GOOD.replace("beta_deg = 90.0", "beta_deg = 190.0"))
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "simulate", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert str(path) in lines[0] and "phases[0].shape.beta_deg" in lines[0] and "190.0" in lines[0]
    assert not (tmp_path / "out").exists()
