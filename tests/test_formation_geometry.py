"""Formation variables: the direct and inverse maps are each other's inverse and match SPEC §0-2 and §6.

Also the home of the hypothesis strategies for non-degenerate formations used by the other
test_formation_* modules (SPEC §2: every side >= 0.1 m, sin of every triangle angle >= 0.05,
|cos theta| >= 0.01).
"""

import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from gcs_formation.formation import direct, formation_frame, inverse, rot_zyx, wrap_angle

SETTINGS = settings(max_examples=300, deadline=None)


def triangle_ok(x) -> bool:
    """SPEC §2 non-degenerate: sides >= 0.1 m, sin of each angle >= 0.05, |cos theta| >= 0.01."""
    h = np.asarray(x, dtype=float).reshape(3, 3)
    for i in range(3):
        u, v = h[(i + 1) % 3] - h[i], h[(i + 2) % 3] - h[i]
        nu, nv = np.linalg.norm(u), np.linalg.norm(v)
        if nu < 0.1 or nv < 0.1 or np.linalg.norm(np.cross(u, v)) < 0.05 * nu * nv:
            return False
    X = h[0] - h.mean(axis=0)
    return math.hypot(X[0], X[1]) >= 0.01 * np.linalg.norm(X)


def _angle(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def formation_q(draw, size=(0.1, 20.0)):
    """A non-degenerate q = [xf, yf, zf, d1, d2, beta, phi, theta, psi] (m, rad) in SPEC §0 ranges."""
    q = np.array(
        [draw(_angle(-20.0, 20.0)) for _ in range(3)]
        + [draw(_angle(*size)), draw(_angle(*size)), draw(_angle(0.05, math.pi - 0.05))]
        + [draw(_angle(-math.pi, math.pi)), draw(_angle(-1.56, 1.56)), draw(_angle(-math.pi, math.pi))]
    )
    assume(triangle_ok(inverse(q)))
    return q


@st.composite
def formation_x(draw):
    """Non-degenerate robot positions x (9,) world ENU m, each coordinate in [-20, 20]."""
    x = np.array([draw(_angle(-20.0, 20.0)) for _ in range(9)])
    assume(triangle_ok(x))
    return x


def qdiff(a, b) -> np.ndarray:
    """a - b in q order with phi, theta, psi wrapped."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., 6:9] = wrap_angle(d[..., 6:9])
    return d


@SETTINGS
@given(formation_x())
def test_inverse_of_direct_returns_the_positions(x):
    assert np.abs(inverse(direct(x)) - x).max() < 1e-9


@SETTINGS
@given(formation_q())
def test_direct_of_inverse_returns_the_formation_variables(q):
    assert np.abs(qdiff(direct(inverse(q)), q)).max() < 1e-9


@SETTINGS
@given(formation_q())
def test_formation_frame_is_the_zyx_rotation_of_the_angles(q):
    x = inverse(q)
    pf, R, ok = formation_frame(x)
    assert ok
    assert np.allclose(pf, q[0:3], atol=1e-9)
    assert np.allclose(R, rot_zyx(*q[6:9]), atol=1e-9)
    h = x.reshape(3, 3)
    # SPEC §2 facts: R2 on the +Y side, R3 on the -Y side, Z along (R2-R1)x(R3-R1), |h1 - Pf| = 2l/3.
    assert (h[1] - pf) @ R[:, 1] > 0 > (h[2] - pf) @ R[:, 1]
    assert np.cross(h[1] - h[0], h[2] - h[0]) @ R[:, 2] > 0
    l_median = 0.5 * math.sqrt(q[3] ** 2 + q[4] ** 2 + 2 * q[3] * q[4] * math.cos(q[5]))
    assert math.isclose(np.linalg.norm(h[0] - pf), 2 * l_median / 3, rel_tol=1e-9, abs_tol=1e-12)


@given(_angle(-1e3, 1e3))
def test_wrap_angle_lands_in_half_open_interval_and_keeps_the_angle(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9


def test_wrap_angle_edges_and_arrays():
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == math.pi
    assert wrap_angle(-1e-300) == -1e-300
    assert wrap_angle(0.5) == 0.5
    out = wrap_angle(np.array([-math.pi, 0.0, 7.0, -7.0]))
    assert np.allclose(out, [math.pi, 0.0, 7.0 - 2 * math.pi, -7.0 + 2 * math.pi])
    assert np.all(out > -math.pi) and np.all(out <= math.pi)


def test_rot_zyx_is_yaw_pitch_roll_counter_clockwise_about_z():
    R = rot_zyx(0.0, 0.0, math.pi / 2)
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])  # yaw +90 deg turns +x into +y
    R = rot_zyx(0.3, -0.2, 1.1)
    assert np.allclose(R.T @ R, np.eye(3)) and math.isclose(np.linalg.det(R), 1.0)
    # Positive theta tilts the body x axis down (-asin(X_z), SPEC §1).
    assert rot_zyx(0.0, 0.4, 0.0)[2, 0] < 0


def test_paper_initial_formation_is_yawed_minus_135_degrees():
    x = np.array([0, 0, 0, 3, 0, 0, 0, 3, 0], dtype=float)  # SPEC §6
    q0 = [1, 1, 0, 3, 3, math.pi / 2, 0, 0, -3 * math.pi / 4]
    assert np.abs(qdiff(direct(x), q0)).max() < 1e-12


def test_paper_final_formation_positions():
    c, s = math.cos(math.pi / 8), math.sin(math.pi / 8)
    expected = [2 * c, 0, 0, -c, 3 * s, 0, -c, -3 * s, 0]  # SPEC §6
    assert np.abs(inverse([0, 0, 0, 3, 3, math.pi / 4, 0, 0, 0]) - expected).max() < 1e-14


def test_degenerate_triangles_give_finite_variables_and_no_frame():
    collinear = [0, 0, 0, 1, 0, 0, 2, 0, 0]
    same_point = [1.0, 2.0, 3.0] * 3
    midpoint = [0, 0, 0, 1, 1, 0, -1, -1, 0]
    for x in (collinear, same_point, midpoint):
        _, R, ok = formation_frame(x)
        assert not ok
        assert np.array_equal(R, np.eye(3))
        assert np.all(np.isfinite(direct(x)))
    assert math.isclose(direct(midpoint)[5], math.pi)  # beta of R1 between R2 and R3
