"""NullSpaceController (eq. 21): what the simulation and the ground station see from one step."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_formation_geometry import SETTINGS, formation_q, qdiff

from gcs_formation.formation import (
    CentroidTask,
    ControlOutput,
    NullSpaceController,
    ShapeOrientationTask,
    direct,
    formation_state,
    inverse,
    saturate,
    solve_tasks,
)

LAMBDA1 = np.array([1.0, 1.5, 2.0, 0.8, 1.2, 0.6])  # 1/s, distinct so a mixed-up component shows
LAMBDA2 = np.array([0.5, 0.7, 0.9])
PAPER_X0 = np.array([0, 0, 0, 3, 0, 0, 0, 3, 0], dtype=float)  # SPEC §6


def _generic_step(x, q_d, qdot_d, max_speed=None):
    """Eq. 21 through the general N-task solver, for comparison with the controller's fast path."""
    state = formation_state(x)
    t1, t2 = ShapeOrientationTask(LAMBDA1), CentroidTask(LAMBDA2)
    t1.set_target(q_d[3:9], qdot_d[3:9])
    t2.set_target(q_d[0:3], qdot_d[0:3])
    xdot, _ = solve_tasks([t1, t2], state)
    return saturate(xdot, max_speed)


@SETTINGS
@given(formation_q(size=(0.5, 4.0)), st.integers(0, 2**32 - 1), st.sampled_from([None, 0.5, 3.0]))
def test_fast_path_equals_the_generic_two_task_solver(q, seed, max_speed):
    rng = np.random.default_rng(seed)
    q_d, qdot_d = q + rng.normal(size=9), rng.normal(size=9)
    x = inverse(q)
    out = NullSpaceController(LAMBDA1, LAMBDA2, max_speed_m_s=max_speed).step(x, q_d, qdot_d)
    expected, saturated = _generic_step(x, q_d, qdot_d, max_speed)
    assert np.allclose(out.xdot_d, expected, atol=1e-9 * (1 + np.abs(expected).max()))
    assert out.saturated == saturated
    assert not out.degenerate
    assert np.abs(qdiff(out.q, direct(x))).max() < 1e-12
    assert np.abs(qdiff(out.error, qdiff(q_d, direct(x)))).max() < 1e-12
    assert np.all(np.abs(out.error[6:9]) <= math.pi)


def test_mission_sized_formations_take_the_fast_path(monkeypatch):
    def no_general_step(*args):
        raise AssertionError("general solver used")

    ctrl = NullSpaceController(LAMBDA1, LAMBDA2)
    monkeypatch.setattr(ctrl, "_general_step", no_general_step)
    for q in (
        [1, 1, 0, 3, 3, math.pi / 2, 0, 0, -3 * math.pi / 4],
        [0, 4, 2, 2, 2, math.pi / 2, 0.39, 0.2, 0.8],
    ):
        out = ctrl.step(inverse(q), np.zeros(9), np.zeros(9))
        assert isinstance(out, ControlOutput)


def _rk4_closed_loop(ctrl, x0, q_d, t_end, dt):
    """Integrate xdot = ctrl(x) with RK4; returns the list of (t, error)."""
    zero = np.zeros(9)
    x, t, out = x0.copy(), 0.0, [(0.0, ctrl.step(x0, q_d, zero).error)]
    while t < t_end - 1e-12:
        k1 = ctrl.step(x, q_d, zero).xdot_d
        k2 = ctrl.step(x + 0.5 * dt * k1, q_d, zero).xdot_d
        k3 = ctrl.step(x + 0.5 * dt * k2, q_d, zero).xdot_d
        k4 = ctrl.step(x + dt * k3, q_d, zero).xdot_d
        x, t = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + dt
        out.append((t, ctrl.step(x, q_d, zero).error))
    return out


@pytest.mark.parametrize(
    "q0, q_d",
    [
        # The paper's start towards phase C's final formation (SPEC §6).
        (direct(PAPER_X0), np.array([0, 0, 0, 3, 3, math.pi / 4, 0, 0, 0])),
        # Yaw across the +-pi seam: the error is the short way round, 2 pi - 6 = 0.283 rad.
        (
            np.array([1, -2, 3, 2, 2.5, 1.2, 0.3, -0.2, 3.0]),
            np.array([-1, 1, 2, 2.5, 2, 1.6, -0.2, 0.3, -3.0]),
        ),
    ],
)
def test_each_task_error_decays_like_exp_minus_lambda_t(q0, q_d):
    ctrl = NullSpaceController(LAMBDA1, LAMBDA2)
    history = _rk4_closed_loop(ctrl, inverse(q0), q_d, t_end=3.0, dt=0.01)
    e0 = history[0][1]
    assert abs(e0[8]) < 2.5  # the yaw error is wrapped
    lam = np.concatenate([LAMBDA2, LAMBDA1])
    for t, e in history:
        assert np.abs(e - e0 * np.exp(-lam * t)).max() < 1e-7, t


def _bound(out, qdot_d):
    """||J1#|| <= 1/eps = 10 and ||[I;I;I]|| = sqrt(3): a bound on |xdot_d| for gains LAMBDA."""
    v = qdot_d + np.concatenate([LAMBDA2, LAMBDA1]) * out.error
    return 10 * np.linalg.norm(v[3:9]) + math.sqrt(3) * np.linalg.norm(v[0:3])


SINGULAR = {
    "collinear": [0, 0, 0, 1, 0, 0, 2, 0, 0],
    "R2 = R3 (collinear, d1 = d2)": [0, 0, 0, 2, 1, 0, 2, 1, 0],
    "coincident R1 = R2": [0, 0, 0, 0, 0, 0, 0, 2, 0],
    "R1 at the midpoint of R2R3": [0, 0, 0, 1, 1, 0, -1, -1, 0],
    "R1 near the midpoint": list(inverse([0, 0, 0, 2, 2, math.pi - 1e-4, 0, 0, 0])),
    "all robots at one point": [1.0, -2.0, 3.0] * 3,
    "theta near +pi/2": list(inverse([0, 0, 1, 2, 2, math.pi / 2, 0.3, math.pi / 2 - 1e-3, 0.5])),
    "theta near -pi/2": list(inverse([0, 0, 1, 2, 2, math.pi / 2, 0.3, -math.pi / 2 + 1e-9, 0.5])),
    "theta = pi/2 exactly": list(inverse([0, 0, 1, 2, 2, math.pi / 2, 0.0, math.pi / 2, 0.0])),
}


@pytest.mark.parametrize("name", list(SINGULAR))
@pytest.mark.parametrize("max_speed", [None, 2.0])
def test_singular_formations_give_finite_bounded_commands_and_the_flag(name, max_speed):
    x = np.array(SINGULAR[name], dtype=float)
    rng = np.random.default_rng(7)
    for _ in range(5):
        q_d = np.array([1, 2, 3, 2, 2, math.pi / 2, 0.1, 0.2, 0.3]) + rng.normal(size=9) * 0.5
        qdot_d = rng.normal(size=9)
        out = NullSpaceController(LAMBDA1, LAMBDA2, max_speed_m_s=max_speed).step(x, q_d, qdot_d)
        for a in (out.xdot_d, out.q, out.error):
            assert a.shape == (9,) and np.all(np.isfinite(a))
        assert np.linalg.norm(out.xdot_d) <= _bound(out, qdot_d) * (1 + 1e-9)
        if max_speed is not None:
            assert np.linalg.norm(out.xdot_d.reshape(3, 3), axis=1).max() <= max_speed * (1 + 1e-12)
        if name == "R1 near the midpoint":
            assert out.damped  # sigma_min(J1) ~ (pi - beta)/2 = 5e-5 < eps
        else:
            assert out.degenerate


# Coordinates on a coarse grid, so that coincident and collinear robots come up often.
grid_x = st.lists(st.integers(-2, 2).map(float), min_size=9, max_size=9).map(np.array)


@SETTINGS
@given(st.one_of(grid_x, grid_x.map(lambda x: x * 1e-4)), st.integers(0, 2**32 - 1))
def test_any_positions_give_finite_bounded_commands(x, seed):
    rng = np.random.default_rng(seed)
    q_d = np.concatenate([rng.normal(size=3), rng.uniform(0.5, 3, 2), rng.uniform(-4, 4, 4)])
    qdot_d = rng.normal(size=9)
    ctrl = NullSpaceController(LAMBDA1, LAMBDA2)
    for _ in range(2):  # the second step may use the frame held by the first
        out = ctrl.step(x, q_d, qdot_d)
        assert np.all(np.isfinite(out.xdot_d)) and np.all(np.isfinite(out.q))
        assert np.all(np.abs(out.error[6:9]) <= math.pi)
        assert np.linalg.norm(out.xdot_d) <= _bound(out, qdot_d) * (1 + 1e-9)
        x = x + 0.01 * out.xdot_d


def test_degenerate_triangle_holds_the_last_valid_frame():
    ctrl = NullSpaceController(LAMBDA1, LAMBDA2)
    q_valid = np.array([0, 0, 1, 2, 2, math.pi / 2, 0.2, -0.1, 1.0])
    out = ctrl.step(inverse(q_valid), q_valid, np.zeros(9))
    assert not out.degenerate and np.allclose(out.xdot_d, 0, atol=1e-12)
    collinear = np.array([0, 0, 1, 1, 1, 1, 2, 2, 1], dtype=float)
    out = ctrl.step(collinear, q_valid, np.zeros(9))
    assert out.degenerate
    assert np.allclose(out.q[6:9], q_valid[6:9])  # orientation of the held frame, not of f(x)
    assert np.allclose(ctrl.held_frame.R, formation_state(inverse(q_valid)).frame.R)


def test_a_collinear_start_opens_into_the_commanded_triangle():
    ctrl = NullSpaceController(np.full(6, 2.0), np.full(3, 2.0), max_speed_m_s=3.0)
    x = np.array([0, 0, 0, 2, 0, 0, -2, 0, 0], dtype=float)  # R1 between R2 and R3: beta = pi, l = 0
    q_d = np.array([0, 0, 1, 2, 2, math.pi / 2, 0, 0, 0.5])
    flags = []
    for _ in range(1000):  # 10 s at 100 Hz, forward Euler as in the offline simulation
        out = ctrl.step(x, q_d, np.zeros(9))
        flags.append(out.degenerate)
        x = x + 0.01 * out.xdot_d
    assert flags[0] and not flags[-1]
    assert np.abs(qdiff(q_d, direct(x))).max() < 1e-3


def test_saturated_command_points_the_same_way():
    q_d = np.array([0, 4, 2, 2, 2, math.pi / 2, 0, 0, 0])
    free = NullSpaceController(LAMBDA1, LAMBDA2).step(PAPER_X0, q_d, np.zeros(9))
    limited = NullSpaceController(LAMBDA1, LAMBDA2, max_speed_m_s=1.0).step(PAPER_X0, q_d, np.zeros(9))
    assert limited.saturated and not free.saturated
    assert math.isclose(np.linalg.norm(limited.xdot_d.reshape(3, 3), axis=1).max(), 1.0)
    k = np.linalg.norm(limited.xdot_d) / np.linalg.norm(free.xdot_d)
    assert np.allclose(limited.xdot_d, k * free.xdot_d)


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.zeros(8), np.zeros(9), np.zeros(9)), "x_enu must have 9 entries"),
        ((PAPER_X0, np.zeros(3), np.zeros(9)), "q_d must have 9 entries"),
        ((np.full(9, np.nan), np.zeros(9), np.zeros(9)), "non-finite"),
        ((PAPER_X0, np.zeros(9), [0, 0, math.inf, 0, 0, 0, 0, 0, 0]), "non-finite"),
    ],
)
def test_bad_inputs_are_refused_with_one_clear_line(args, match):
    with pytest.raises(ValueError, match=match):
        NullSpaceController(LAMBDA1, LAMBDA2).step(*args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"lambda1": -np.ones(6), "lambda2": np.ones(3)}, "shape/orientation task gain"),
        ({"lambda1": np.ones(6), "lambda2": np.ones(3), "max_speed_m_s": 0.0}, "max_speed_m_s"),
        ({"lambda1": np.ones(5), "lambda2": np.ones(3)}, "gain must be a number or 6 numbers"),
    ],
)
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NullSpaceController(**kwargs)
