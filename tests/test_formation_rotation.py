"""Rotation-error orientation task (SPEC §3 item 4): the angular velocity Jacobian, the rotation
vector, and a controller that turns the formation through gimbal lock with exp(-lambda t) decay."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_formation.formation import NullSpaceController, ShapeRotationTask, inverse
from gcs_formation.formation.geometry import measure_frame, rot_zyx
from gcs_formation.formation.rotation import (
    angular_velocity_jacobian,
    rotation_vector,
    skew,
    world_angular_velocity,
)
from gcs_formation.mission import load_mission
from gcs_formation.simulate import run_simulation

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"


def expm_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: exp([w]x), an independent way back from a rotation vector."""
    a = float(np.linalg.norm(w))
    if a == 0.0:
        return np.eye(3)
    K = skew(w / a)
    return np.eye(3) + math.sin(a) * K + (1.0 - math.cos(a)) * K @ K


def rotation_angle(R_d: np.ndarray, x: np.ndarray) -> float:
    return float(np.linalg.norm(rotation_vector(R_d @ measure_frame(x).R.T)))


triangles = st.tuples(
    st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5),  # centroid, m
    st.floats(0.5, 5), st.floats(0.5, 5), st.floats(0.3, math.pi - 0.3),  # d1, d2 m, beta rad
    st.floats(-math.pi, math.pi), st.floats(-1.55, 1.55), st.floats(-math.pi, math.pi),  # phi theta psi
)  # fmt: skip


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-3, 1.0, 3.0, math.pi - 1e-7, math.pi])
def test_rotation_vector_inverts_rodrigues_at_every_angle(angle):
    axis = np.array([0.3, -0.8, 0.52])
    axis /= np.linalg.norm(axis)
    w = rotation_vector(expm_so3(angle * axis))
    assert np.linalg.norm(w) == pytest.approx(angle, abs=1e-9)
    np.testing.assert_allclose(expm_so3(w), expm_so3(angle * axis), atol=1e-9)  # same rotation (+-axis at pi)


@settings(max_examples=60)
@given(triangles)
def test_angular_velocity_jacobian_matches_finite_differences_and_ignores_translation(q):
    x = inverse(np.array(q))
    frame = measure_frame(x)
    Jw = angular_velocity_jacobian(x, frame)
    h = 1e-6
    Jn = np.empty((3, 9))
    for k in range(9):
        e = np.zeros(9)
        e[k] = h
        up, down = measure_frame(x + e).R, measure_frame(x - e).R
        Jn[:, k] = (rotation_vector(up @ frame.R.T) - rotation_vector(down @ frame.R.T)) / (2 * h)
    scale = max(1.0, float(np.abs(Jw).max()))
    assert np.abs(Jw - Jn).max() <= 1e-6 * scale
    # A common translation does not turn the frame: J_w J2^T = 0 (the tasks stay decoupled).
    assert np.abs(Jw[:, 0:3] + Jw[:, 3:6] + Jw[:, 6:9]).max() <= 1e-12 * scale


def test_world_angular_velocity_of_euler_rates_matches_the_turning_frame():
    eta = np.array([0.4, -1.2, 2.0])
    rates = np.array([0.3, -0.5, 0.7])
    h = 1e-6
    dR = (rot_zyx(*(eta + h * rates)) - rot_zyx(*(eta - h * rates))) / (2 * h)
    W = dR @ rot_zyx(*eta).T  # = [omega]x
    np.testing.assert_allclose(world_angular_velocity(eta, rates), [W[2, 1], W[0, 2], W[1, 0]], atol=1e-8)


def test_the_rotation_gain_is_one_number():
    with pytest.raises(ValueError, match="orientation gains must be equal"):
        ShapeRotationTask([1, 1, 1, 1, 2, 1])
    with pytest.raises(ValueError, match="orientation_error must be one of"):
        NullSpaceController(1.0, 1.0, orientation_error="quaternion")


def test_the_formation_turns_through_gimbal_lock_along_the_geodesic_with_exponential_decay():
    # From theta = 0.5 rad to the same pitch seen from behind: R_d R0^T is 2.14 rad about world y,
    # whose geodesic points X straight down (theta = pi/2) halfway. Euler errors cannot take it.
    lam, dt = 1.0, 1e-3
    q_d = np.array([1.0, 2.0, 5.0, 2.0, 2.0, 1.2, math.pi, 0.5, math.pi])
    R_d = rot_zyx(*q_d[6:9])
    x = inverse([0.0, 0.0, 5.0, 2.5, 1.5, 1.0, 0.0, 0.5, 0.0])
    angle0 = rotation_angle(R_d, x)
    assert angle0 == pytest.approx(math.pi - 1.0, abs=1e-9)
    ctrl = NullSpaceController(lam, lam, orientation_error="rotation")
    min_cos_theta, worst = 1.0, 0.0
    for k in range(1, 5001):
        out = ctrl.step(x, q_d, np.zeros(9))
        assert np.all(np.isfinite(out.xdot_d)) and not out.damped
        x = x + dt * out.xdot_d
        min_cos_theta = min(min_cos_theta, math.cos(out.q[7]))
        if k % 500 == 0:
            worst = max(worst, abs(rotation_angle(R_d, x) / (angle0 * math.exp(-lam * k * dt)) - 1.0))
    assert min_cos_theta < 0.01  # it went through gimbal lock
    assert worst < 0.01  # |e_R|(t) = |e_R|(0) exp(-lambda t) within the Euler integration error
    final = ctrl.step(x, q_d, np.zeros(9))
    assert np.abs(final.error[0:6]).max() < 0.01 * 2.0  # centroid and shape decayed with it


def test_the_paper_mission_with_the_rotation_error_ends_on_the_same_formation(tmp_path):
    text = PAPER.read_text().replace("[gains]\n", '[gains]\norientation_error = "rotation"\n', 1)
    path = tmp_path / "paper-rotation.toml"
    path.write_text(text)
    mission = load_mission(path)
    assert mission.orientation_error == "rotation"
    rot = run_simulation(mission, 0.01)
    euler = run_simulation(load_mission(PAPER), 0.01)
    assert np.abs(rot.final_positions_enu - euler.final_positions_enu).max() < 1e-3
