"""simulate.reference_table (the sweep's speed-up of run_simulation): Mission.reference's numbers
bit for bit, at every step of a grid and on phase boundaries, for the paper's mission, each
formation of the showcase and seeded random missions (sin / cos terms with phases, constants,
positioning phases, many phases)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_formation.mission import Mission, load_mission, load_plan
from gcs_formation.simulate import reference_table, time_grid

ROOT = Path(__file__).resolve().parents[1]


def _assert_same(m: Mission, t: np.ndarray) -> None:
    q_d, qdot_d, phase = reference_table(m, t)
    for k, tk in enumerate(t):
        ref = m.reference(float(tk))
        assert phase[k] == ref.phase_index, tk
        np.testing.assert_array_equal(q_d[k], ref.q_d, err_msg=f"q_d at t = {tk!r}")
        np.testing.assert_array_equal(qdot_d[k], ref.qdot_d, err_msg=f"qdot_d at t = {tk!r}")


def _boundaries(m: Mission) -> np.ndarray:
    s = m.phase_start_times
    return np.concatenate([s, np.nextafter(s[1:], -np.inf), [m.end_s, m.end_s + 1.0]])


def test_paper_mission_every_step_and_boundary():
    m = load_mission(ROOT / "configs" / "paper.toml")
    _assert_same(m, np.concatenate([time_grid(m.end_s, 0.01), time_grid(m.end_s, 0.0137), _boundaries(m)]))


def test_showcase_formations():
    for m in load_plan(ROOT / "configs" / "showcase.toml").formations:
        _assert_same(m, np.concatenate([time_grid(m.end_s, 0.02), _boundaries(m)]))


def _random_mission(tmp_path: Path, rng: np.random.Generator, i: int) -> Mission:
    n_phases = int(rng.integers(1, 6))
    starts = np.sort(rng.uniform(0.5, 29.0, n_phases - 1))
    lines = ["[mission]", f'name = "r{i}"', "end_s = 30.0", "[gains]", "lambda1 = 2.0", "lambda2 = 2.0"]
    lines += ["[initial_positions]", "r1_enu_m = [0, 0, 0]", "r2_enu_m = [3, 0, 0]", "r3_enu_m = [0, 3, 0]"]
    for j, start in enumerate([0.0, *starts]):
        lines += ["[[phases]]", f'name = "P{j}"', f"start_s = {float(start)!r}"]
        if j and rng.random() < 0.3:
            lines.append("centroid_feedforward = false")
        if j == 0 or rng.random() < 0.7:
            lines.append("[phases.centroid]")
            for axis in "xyz":
                terms = []
                for _ in range(int(rng.integers(0, 3))):
                    a, w, p = (float(v) for v in rng.uniform([0.1, 0.05, -3.0], [1.5, 0.4, 3.0]))
                    kind = rng.choice(["sin", "cos"])
                    term = f'amplitude_m = {a!r}, omega_rad_s = {w!r}, phase_rad = {p!r}, kind = "{kind}"'
                    terms.append("{ " + term + " }")
                const = float(rng.uniform(-2, 2)) + (4.0 if axis == "z" else 0.0)
                lines.append(f"{axis} = {{ constant_m = {const!r}, terms = [{', '.join(terms)}] }}")
        if j == 0:
            lines += ["[phases.shape]", "d1_m = 2.0", "d2_m = 2.5", "beta_deg = 70.0"]
            lines += ["[phases.orientation]", "phi_deg = 0.0", "theta_deg = 0.0", "psi_deg = 0.0"]
    p = tmp_path / f"r{i}.toml"
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return load_mission(p)


@pytest.mark.parametrize("seed", range(6))
def test_random_missions(tmp_path: Path, seed: int):
    rng = np.random.default_rng(seed)
    m = _random_mission(tmp_path, rng, seed)
    _assert_same(m, np.concatenate([time_grid(m.end_s, 0.01), rng.uniform(0, 31, 200), _boundaries(m)]))
