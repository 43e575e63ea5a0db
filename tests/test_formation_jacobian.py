"""The analytic Jacobian is the derivative of f, and has the structure eq. 21 relies on (SPEC §3, §4)."""

import math

import numpy as np
from hypothesis import given
from test_formation_geometry import SETTINGS, formation_q, formation_x, qdiff

from gcs_formation.formation import direct, inverse, jacobian

H = 1e-6
I3x3 = np.vstack([np.eye(3)] * 3)  # [I3; I3; I3]


def fd_jacobian(x: np.ndarray) -> np.ndarray:
    """Central differences of f with wrapped angle differences, h = 1e-6 m."""
    J = np.empty((9, 9))
    for k in range(9):
        dx = np.zeros(9)
        dx[k] = H
        J[:, k] = qdiff(direct(x + dx), direct(x - dx)) / (2 * H)
    return J


def fd_inverse_jacobian(q: np.ndarray) -> np.ndarray:
    """Central differences of f^-1 (9x9, columns in q order)."""
    M = np.empty((9, 9))
    for k in range(9):
        dq = np.zeros(9)
        dq[k] = H
        M[:, k] = (inverse(q + dq) - inverse(q - dq)) / (2 * H)
    return M


@SETTINGS
@given(formation_x())
def test_analytic_jacobian_matches_central_differences(x):
    J, J_fd = jacobian(x), fd_jacobian(x)
    assert np.linalg.norm(J - J_fd) / np.linalg.norm(J_fd) < 1e-6


@SETTINGS
@given(formation_q(size=(0.5, 10.0)))
def test_jacobian_inverts_the_derivative_of_the_inverse_map(q):
    assert np.abs(jacobian(inverse(q)) @ fd_inverse_jacobian(q) - np.eye(9)).max() < 1e-5


@SETTINGS
@given(formation_x())
def test_task_jacobians_have_the_structure_of_spec_section_4(x):
    J = jacobian(x)
    J1, J2 = J[3:9], J[0:3]
    J1p = np.linalg.pinv(J1)
    scale = np.linalg.norm(J1) * np.linalg.norm(J1p)
    assert np.abs(J1 @ J2.T).max() < 1e-12 * np.linalg.norm(J1)  # shape/orientation ignore translation
    assert np.abs(J2 @ J1p).max() < 1e-12 * scale  # J2 J1^+ = 0: the tasks do not conflict
    assert np.abs(J1 @ (np.eye(9) - J1p @ J1)).max() < 1e-10 * scale
    assert np.abs(J1 @ J1p - np.eye(6)).max() < 1e-10 * scale
    assert np.abs(np.linalg.pinv(J2) - I3x3).max() < 1e-12  # J2^+ = [I3; I3; I3]
    assert np.abs((np.eye(9) - J1p @ J1) @ I3x3 - I3x3).max() < 1e-10 * scale
    # The fast path's identity: J1^+ = the last six columns of J^-1 = d(f^-1)/dq1.
    assert np.abs(np.linalg.inv(J)[:, 3:9] - J1p).max() < 1e-9 * scale


def test_centroid_rows_are_one_third_identity():
    J = jacobian([0.3, -1, 2, 4, 0.5, 1, -2, 3, 0])
    assert np.array_equal(J[0:3], np.hstack([np.eye(3)] * 3) / 3)


def test_singular_set_gives_finite_bounded_jacobian():
    theta = math.pi / 2 - 1e-12
    cases = {
        "collinear": [0, 0, 0, 1, 0, 0, 2, 0, 0],
        "coincident": [0, 0, 0, 0, 0, 0, 0, 2, 0],
        "R1 at midpoint": [0, 0, 0, 1, 1, 0, -1, -1, 0],
        "all at one point": [1.0, 1.0, 1.0] * 3,
        "gimbal lock": inverse([0, 0, 0, 2, 2, math.pi / 2, 0.2, theta, 0.3]),
    }
    for name, x in cases.items():
        J = jacobian(x)
        assert np.all(np.isfinite(J)), name
        assert np.abs(J).max() < 1e5, name
