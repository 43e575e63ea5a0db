"""Collision avoidance as the highest-priority task (issue 11): the distance tasks and their Jacobians,
the three-level solver (null-space identities, eq. 21 when the avoidance level is off) and kinematic
encounters (xdot = command integrated with a small dt, pure numpy): two formations head-on, one past a
vertical cylinder or a sphere, four converging, random crossings. World ENU, m, s, m/s throughout."""

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from test_formation_geometry import SETTINGS, formation_q

from gcs_formation.formation import (
    CentroidTask,
    NullSpaceController,
    ShapeOrientationTask,
    formation_state,
    inverse,
    solve_tasks,
)
from gcs_formation.formation.avoidance import (
    AvoidanceController,
    AvoidanceParams,
    SeparationTask,
    Sphere,
    VerticalCylinder,
    damper_bound,
    obstacle_distance,
    pair_distance,
    separation_status,
)
from gcs_formation.formation.priority import solve_priority_augmented

LAMBDA1 = np.full(6, 2.0)  # 1/s
LAMBDA2 = np.full(3, 1.0)
PARAMS = AvoidanceParams()  # d_safe 1.0 m, d_act 2.5 m, xi 1.0 m/s
TRIANGLE = (2.0, 2.0, math.pi / 3)  # d1, d2 (m), beta (rad): equilateral, 2 m sides
MAX_SPEED = 3.0  # m/s
seeds = st.integers(0, 2**32 - 1)
coord = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)


def central_difference(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d f / dx (m, n) of f: R^n -> R^m by central differences."""
    cols = []
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = h
        cols.append((np.atleast_1d(f(x + e)) - np.atleast_1d(f(x - e))) / (2 * h))
    return np.array(cols).T


# ---- distance tasks -------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(st.lists(coord, min_size=18, max_size=18), st.integers(0, 5), st.integers(0, 5))
def test_pair_jacobian_matches_central_differences(xs, i, j):
    x = np.array(xs)
    assume(i != j and np.linalg.norm(x[3 * j : 3 * j + 3] - x[3 * i : 3 * i + 3]) > 0.05)
    sigma, J = pair_distance(x, i, j)
    assert sigma == pytest.approx(np.linalg.norm(x[3 * j : 3 * j + 3] - x[3 * i : 3 * i + 3]), abs=1e-12)
    assert np.allclose(J, central_difference(lambda y: pair_distance(y, i, j)[0], x)[0], atol=1e-7)
    assert np.linalg.norm(J[3 * i : 3 * i + 3]) == pytest.approx(1.0) and J.sum() == pytest.approx(0.0)


@st.composite
def obstacles(draw):
    """A sphere, an infinite vertical cylinder or a capped one, in a 10 m box."""
    kind = draw(st.sampled_from(["sphere", "cylinder", "capped"]))
    c = [draw(st.floats(-3, 3)) for _ in range(3)]
    r = draw(st.floats(0.1, 2.0))
    if kind == "sphere":
        return Sphere(tuple(c), r)
    if kind == "cylinder":
        return VerticalCylinder(c[0], c[1], r)
    return VerticalCylinder(c[0], c[1], r, z_min_m=c[2], z_max_m=c[2] + draw(st.floats(0.2, 4.0)))


def _cylinder_parts(obs: VerticalCylinder, p: np.ndarray) -> tuple[float, float]:
    """(dr, dz) of p: radial and vertical excess over the cylinder (m)."""
    dr = math.hypot(p[0] - obs.x_m, p[1] - obs.y_m) - obs.radius_m
    return dr, max(obs.z_min_m - p[2], p[2] - obs.z_max_m)


@settings(max_examples=300, deadline=None)
@given(obstacles(), st.lists(coord, min_size=3, max_size=3))
def test_obstacle_gradients_match_central_differences(obs, p):
    p = np.array(p)
    if isinstance(obs, VerticalCylinder):
        dr, dz = _cylinder_parts(obs, p)
        assume(math.hypot(p[0] - obs.x_m, p[1] - obs.y_m) > 1e-3)  # the axis
        assume(dr > 0 or dz > 0 or abs(dr - dz) > 1e-3)  # inside, the ridge where side and cap meet
    else:
        assume(np.linalg.norm(p - np.array(obs.centre_enu_m)) > 1e-3)
    x = np.concatenate([np.zeros(3), p])  # vehicle 1 of two
    d, J = obstacle_distance(x, 1, obs)
    assume(abs(d) > 0.02)  # a central difference across a rim is off by ~h / (4 d)
    fd = central_difference(lambda y: obstacle_distance(y, 1, obs)[0], x, h=1e-7)[0]
    assert np.allclose(J, fd, atol=2e-6)
    assert np.linalg.norm(J[3:6]) == pytest.approx(1.0) and not J[0:3].any()


@settings(max_examples=100, deadline=None)
@given(obstacles(), st.lists(coord, min_size=3, max_size=3))
def test_clearance_is_the_distance_to_the_surface(obs, p):
    """Outside, p - d grad(d) is a surface point; for a cylinder no surface point is closer (sampled)."""
    p = np.array(p)
    (d,), (g,) = obs.clearance(p)
    assume(d > 1e-6)
    q = p - d * g
    if isinstance(obs, Sphere):
        assert np.linalg.norm(q - np.array(obs.centre_enu_m)) == pytest.approx(obs.radius_m, abs=1e-9)
        return
    dr, dz = _cylinder_parts(obs, q)
    assert max(dr, dz) == pytest.approx(0.0, abs=1e-9)  # on the side or on a cap
    ang = np.linspace(0, 2 * math.pi, 361)
    zs = np.linspace(max(obs.z_min_m, p[2] - 10), min(obs.z_max_m, p[2] + 10), 201)
    A, Z = np.meshgrid(ang, zs)
    side = np.stack([obs.x_m + obs.radius_m * np.cos(A), obs.y_m + obs.radius_m * np.sin(A), Z], -1)
    brute = np.linalg.norm(side.reshape(-1, 3) - p, axis=1).min()
    for z_cap in (obs.z_min_m, obs.z_max_m):
        if math.isfinite(z_cap):
            rho = math.hypot(p[0] - obs.x_m, p[1] - obs.y_m)
            brute = min(brute, math.hypot(max(rho - obs.radius_m, 0.0), p[2] - z_cap))
    assert d <= brute + 1e-9
    assert d == pytest.approx(brute, abs=0.1)  # the sample's resolution


def test_damper_bound_profile():
    s, a, xi = 1.0, 2.5, 1.0
    assert damper_bound(s, s, a, xi) == 0.0  # may not close at the safe distance
    assert damper_bound(1.75, s, a, xi) == pytest.approx(-1.0)  # halfway: close at xi
    assert damper_bound(0.5, s, a, xi) == pytest.approx(0.25)  # inside: open up
    assert damper_bound(a - 1e-9, s, a, xi) < -1e8 and damper_bound(a, s, a, xi) == -math.inf
    sig = np.linspace(0, a - 1e-3, 500)
    assert np.all(np.diff([damper_bound(v, s, a, xi) for v in sig]) < 0)  # monotone, continuous


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=18, max_size=18))
def test_separation_task_stacks_rows_with_their_jacobian(xs):
    x = np.array(xs).reshape(6, 3)
    obs = [VerticalCylinder(0.5, -0.5, 0.3), Sphere((-1.0, 1.0, 0.0), 0.5)]
    task = SeparationTask(obs, PARAMS)
    rows = task.rows(x)
    i, j = np.triu_indices(6, 1)
    dists = [*np.linalg.norm(x[j] - x[i], axis=1), *(d for o in obs for d in o.clearance(x)[0])]
    acts = [PARAMS.activation_distance_m] * len(i) + [o.activation_m for o in obs for _ in range(6)]
    assume(rows and all(abs(d - a) > 1e-3 and abs(d) > 1e-3 for d, a in zip(dists, acts, strict=True)))
    assume(all(abs(max(_cylinder_parts(obs[0], x[r.vehicles[0]]))) > 1e-3 for r in rows if r.obstacle == 0))
    J = task.jacobian(x)
    assert J.shape == (len(rows), 18)
    assert np.allclose(
        -J, central_difference(lambda y: task.error(y.reshape(6, 3)), x.reshape(-1)), atol=2e-6
    )
    assert np.allclose(
        task.command(x), [damper_bound(r.sigma_m, r.safe_m, r.activation_m, 1.0) for r in rows]
    )
    assert np.allclose(task.error(x), [r.safe_m - r.sigma_m for r in rows])


# ---- the three-level solver -----------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(seeds, st.integers(1, 6))
def test_augmented_projectors_and_strict_priority(seed, m1):
    rng = np.random.default_rng(seed)
    n = 18
    Js = [rng.normal(size=(m1, n)), rng.normal(size=(12, n)), rng.normal(size=(6, n))]  # 18+ rows: conflict
    vs = [rng.normal(size=J.shape[0]) for J in Js]
    xdot, _, (N1, N2, N3) = solve_priority_augmented(Js, vs)
    for k, N in enumerate((N1, N2, N3)):
        stack = np.vstack(Js[: k + 1])
        assert np.abs(stack @ N).max() < 1e-9  # J_1..k N_k = 0
        assert np.allclose(N, N.T, atol=1e-12) and np.allclose(N @ N, N, atol=1e-9)
        rank = np.linalg.matrix_rank(stack)
        assert np.trace(N) == pytest.approx(n - rank, abs=1e-6)  # onto null([J_1; ...; J_k])
    x1, _, _ = solve_priority_augmented(Js[:1], vs[:1])
    x12, _, _ = solve_priority_augmented(Js[:2], vs[:2])
    assert np.allclose(Js[0] @ xdot, Js[0] @ x1, atol=1e-8)  # lower levels never disturb level 1
    assert np.allclose(Js[1] @ xdot, Js[1] @ x12, atol=1e-8)  # nor level 3 level 2
    if np.linalg.svd(Js[0], compute_uv=False)[-1] >= 0.1:
        assert np.allclose(Js[0] @ xdot, vs[0], atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(seeds)
def test_adding_a_row_the_command_meets_changes_nothing(seed):
    """The lexicographic form: why a distance row switches on without a jump in the command."""
    rng = np.random.default_rng(seed)
    A, S, C = rng.normal(size=(2, 18)), rng.normal(size=(6, 18)), rng.normal(size=(3, 18))
    b, vs, vc = rng.normal(size=2), rng.normal(size=6), rng.normal(size=3)
    xdot, damped, _ = solve_priority_augmented([A, S, C], [b, vs, vc])
    assume(not any(damped))
    a = rng.normal(size=(1, 18))
    xdot2, damped2, _ = solve_priority_augmented([np.vstack((A, a)), S, C], [np.append(b, a @ xdot), vs, vc])
    assume(not any(damped2))
    assert np.allclose(xdot2, xdot, atol=1e-9 * (1 + np.abs(xdot).max()))


@SETTINGS
@given(formation_q(size=(0.5, 4.0)), seeds)
def test_augmented_form_is_eq_21_for_the_paper_tasks(q, seed):
    rng = np.random.default_rng(seed)
    state = formation_state(inverse(q))
    t1, t2 = ShapeOrientationTask(rng.uniform(0.1, 3, 6)), CentroidTask(rng.uniform(0.1, 3, 3))
    q_d, qdot_d = q + rng.normal(size=9) * 0.3, rng.normal(size=9)
    t1.set_target(q_d[3:9], qdot_d[3:9])
    t2.set_target(q_d[0:3], qdot_d[0:3])
    eq21, damped = solve_tasks([t1, t2], state)
    xdot, _, _ = solve_priority_augmented(
        [t1.jacobian(state), t2.jacobian(state)], [t1.command(state), t2.command(state)]
    )
    if not damped:
        assert np.allclose(xdot, eq21, atol=1e-9 * (1 + np.abs(eq21).max()))


def _literal_eq21(x, q_d, qdot_d):
    """xdot = J1^+ v1 + (I - J1^+ J1) J2^+ v2, the printed formula in numpy (SPEC §4)."""
    s = formation_state(x)
    t1, t2 = ShapeOrientationTask(LAMBDA1), CentroidTask(LAMBDA2)
    t1.set_target(q_d[3:9], qdot_d[3:9])
    t2.set_target(q_d[0:3], qdot_d[0:3])
    J1, J2 = s.J[3:9], s.J[0:3]
    J1p = np.linalg.pinv(J1)
    return J1p @ t1.command(s) + (np.eye(9) - J1p @ J1) @ np.linalg.pinv(J2) @ t2.command(s)


@SETTINGS
@given(formation_q(size=(0.5, 4.0)), seeds, st.sampled_from([None, 0.5, 3.0]), st.booleans())
def test_with_the_avoidance_level_off_the_command_is_eq_21(q, seed, max_speed, tiny):
    rng = np.random.default_rng(seed)
    q_d, qdot_d = q + rng.normal(size=9), rng.normal(size=9)
    x = inverse(q)
    params = AvoidanceParams(safe_distance_m=0.0, activation_distance_m=0.05) if tiny else PARAMS
    obs = [VerticalCylinder(100.0, 100.0, 1.0), Sphere((-100.0, 0.0, 0.0), 2.0)]  # far away
    out = AvoidanceController(LAMBDA1, LAMBDA2, 1, obs, params, max_speed).step(x, q_d, qdot_d)
    if tiny:
        assert not out.candidates
    if out.engaged:
        return  # the formation's own sides are closing under d_act: the avoidance level is on
    ref = NullSpaceController(LAMBDA1, LAMBDA2, max_speed_m_s=max_speed).step(x, q_d, qdot_d)
    assert np.array_equal(out.xdot_d, ref.xdot_d)  # bit for bit
    assert not out.active and not out.circulation_m_s.any()
    assert out.saturated == ref.saturated and out.speed_scale[0] == pytest.approx(ref.speed_scale, rel=1e-12)
    if max_speed is None and not ref.damped:
        lit = _literal_eq21(x, q_d, qdot_d)
        assert np.allclose(out.xdot_d, lit, atol=1e-9 * (1 + np.abs(lit).max()))


@settings(max_examples=50, deadline=None)
@given(st.lists(formation_q(size=(3.0, 4.0)), min_size=3, max_size=3), seeds)
def test_far_apart_formations_are_each_their_own_eq_21(qs, seed):
    """k formations: levels 2 and 3 are block-diagonal, so apart each one flies its own eq. 21."""
    rng = np.random.default_rng(seed)
    qs = [q.copy() for q in qs]
    for f, q in enumerate(qs):
        q[0:3] += np.array([100.0 * f, 0.0, 0.0])
    x = np.concatenate([inverse(q) for q in qs])
    q_d = np.array([q + rng.normal(size=9) * 0.1 for q in qs])
    qdot_d = rng.normal(size=(3, 9)) * 0.1
    out = AvoidanceController(LAMBDA1, LAMBDA2, 3, max_speed_m_s=2.0).step(x, q_d, qdot_d)
    assume(not out.engaged)
    for f in range(3):
        ref = NullSpaceController(LAMBDA1, LAMBDA2, max_speed_m_s=2.0).step(
            x[9 * f : 9 * f + 9], q_d[f], qdot_d[f]
        )
        assert np.array_equal(out.xdot_d[9 * f : 9 * f + 9], ref.xdot_d)


def _two_close_formations(rng):
    """Two formations a few metres apart, with references that push them into each other."""
    qa = np.array([0, 0, 5, *TRIANGLE, 0, 0, rng.uniform(-math.pi, math.pi)])
    qb = np.array([*rng.uniform(-3.5, 3.5, 2), 5 + rng.uniform(-1, 1), *TRIANGLE, 0, 0, rng.uniform(-3, 3)])
    x = np.concatenate([inverse(qa), inverse(qb)])
    q_d = np.array([qb, qa])  # swap places
    q_d[:, 3:9] = qa[3:9]
    return x, q_d, np.zeros((2, 9))


@settings(max_examples=100, deadline=None)
@given(seeds)
def test_engaged_command_meets_every_distance_inequality(seed):
    rng = np.random.default_rng(seed)
    x, q_d, qdot_d = _two_close_formations(rng)
    sep = SeparationTask((), PARAMS).measure(x)[1].separation_m
    assume(sep > PARAMS.safe_distance_m)
    ctrl = AvoidanceController(LAMBDA1, LAMBDA2, 2)
    out = ctrl.step(x, q_d, qdot_d)
    assume(out.engaged)
    v = out.xdot_d.reshape(6, 3)
    for r in out.candidates:
        assert r.rate(v) >= r.bound_m_s - 1e-9  # (A1) for every candidate
    for r in out.active:
        assert r.rate(v) == pytest.approx(r.bound_m_s, abs=1e-9)  # level-1 rows met with equality
    assert out.status.satisfied and out.status.ok
    status = separation_status(x, v, (), PARAMS)
    assert status.worst_margin_m_s == pytest.approx(out.status.worst_margin_m_s, abs=1e-12)


# ---- kinematic encounters -------------------------------------------------------------------------


@dataclass
class Flight:
    min_separation_m: float
    min_clearance_m: float
    shape_error: np.ndarray  # (steps, k) max |q_d - q| over d1, d2, beta, phi, theta, psi (m, rad)
    engaged: np.ndarray  # (steps,) the avoidance level was on
    always_satisfied: bool
    x: np.ndarray  # final positions (3N,)
    dt: float

    def recovery_s(self, tol: float = 1e-3) -> float:
        """Seconds from the last engaged step until every shape error stays below tol."""
        last = int(np.flatnonzero(self.engaged).max())
        bad = np.flatnonzero(self.shape_error.max(axis=1) >= tol)
        return max(0.0, (bad.max() + 1 - last) * self.dt) if bad.size else 0.0


def fly(ctrl: AvoidanceController, ref, T_s: float, dt_s: float) -> Flight:
    """Integrate xdot = ctrl.step(x, ref(t)) with forward Euler from the references at t = 0."""
    q0, _ = ref(0.0)
    x = np.concatenate([inverse(q) for q in q0])
    # (A1) holds in discrete time while (relative speed + xi) dt <= d_act - d_safe (docs/notes-avoidance.md).
    assert (2 * MAX_SPEED + ctrl.params.approach_speed_m_s) * dt_s <= (
        ctrl.params.activation_distance_m - ctrl.params.safe_distance_m
    )
    sep, clr, errs, eng, ok = math.inf, math.inf, [], [], True
    for n in range(round(T_s / dt_s)):
        q_d, qdot_d = ref(n * dt_s)
        out = ctrl.step(x, q_d, qdot_d)
        sep, clr = min(sep, out.status.min_separation_m), min(clr, out.status.min_clearance_m)
        errs.append(np.abs(out.error[:, 3:9]).max(axis=1))
        eng.append(bool(out.engaged))
        ok &= out.status.ok
        x = x + dt_s * out.xdot_d
    st_end = separation_status(x, np.zeros_like(x), ctrl.obstacles, ctrl.params)
    return Flight(min(sep, st_end.min_separation_m), min(clr, st_end.min_clearance_m), np.array(errs),
                  np.array(eng), ok, x, dt_s)  # fmt: skip


def straight_line(starts, velocities, yaws, shape=TRIANGLE):
    """References q_d(t) = [start + v t, shape, 0, 0, yaw] and their rates, for k formations."""
    starts, velocities = np.asarray(starts, float), np.asarray(velocities, float)

    def ref(t):
        q = [
            [*(p + v * t), *shape, 0.0, 0.0, psi] for p, v, psi in zip(starts, velocities, yaws, strict=True)
        ]
        qdot = [[*v, 0, 0, 0, 0, 0, 0] for v in velocities]
        return np.array(q), np.array(qdot)

    return ref


def centroid_errors(flight: Flight, ref, T_s: float) -> np.ndarray:
    q_end, _ = ref(T_s)
    return np.array([np.linalg.norm(flight.x[9 * f : 9 * f + 9].reshape(3, 3).mean(0) - q[:3])
                     for f, q in enumerate(q_end)])  # fmt: skip


def test_two_formations_head_on_keep_separation_and_recover():
    """Centroid references cross head-on at 1 m/s each, exactly on one line (the symmetric case)."""
    ref = straight_line([[-12, 0, 5], [12, 0, 5]], [[1, 0, 0], [-1, 0, 0]], [0.0, math.pi])
    ctrl = AvoidanceController(LAMBDA1, LAMBDA2, 2, params=PARAMS, max_speed_m_s=MAX_SPEED)
    flight = fly(ctrl, ref, 35.0, 0.02)
    assert flight.always_satisfied
    assert flight.min_separation_m >= PARAMS.safe_distance_m
    assert flight.engaged.any() and not flight.engaged[-500:].any()  # the encounter is over by 25 s
    assert flight.shape_error.max() < 0.05  # they pass (nearly) as rigid bodies
    assert flight.recovery_s() <= 3.0
    assert centroid_errors(flight, ref, 35.0).max() < 0.01  # both caught up with their references


@pytest.mark.parametrize(
    "obstacle, offset_m",
    [
        (VerticalCylinder(0.0, 0.0, 1.0), 0.0),  # aimed at the axis
        (VerticalCylinder(0.0, 0.0, 1.0), 0.5),
        (VerticalCylinder(0.0, 0.0, 1.0), -1.5),
        (VerticalCylinder(0.0, 0.0, 1.0, z_min_m=-10.0, z_max_m=10.0), 0.0),  # capped, above the path
        (Sphere((0.0, 0.0, 5.0), 1.5), 0.3),
    ],
)
def test_formation_flies_past_an_obstacle(obstacle, offset_m):
    ref = straight_line([[-10, offset_m, 5]], [[1, 0, 0]], [0.0])
    ctrl = AvoidanceController(LAMBDA1, LAMBDA2, 1, [obstacle], PARAMS, MAX_SPEED)
    flight = fly(ctrl, ref, 25.0, 0.02)
    assert flight.always_satisfied
    assert flight.min_clearance_m >= obstacle.margin_m  # measured 1.02 .. 1.07 m
    assert flight.min_separation_m >= PARAMS.safe_distance_m
    assert flight.engaged.any() and not flight.engaged[-250:].any()
    assert flight.recovery_s() <= 3.0
    assert centroid_errors(flight, ref, 25.0).max() < 0.01


def test_four_formations_converging_on_one_point():
    """Four formations 90 deg apart, all aimed at the origin at once: a near-jam that the circulation
    turns into a roundabout after ~12-16 s (how long depends on dt: the encounter is chaotic); the
    formations deform a little (shape error ~0.02) and recover."""
    dirs = [np.array([math.cos(a), math.sin(a), 0.0]) for a in np.arange(4) * math.pi / 2]
    ref = straight_line([-10 * d + [0, 0, 5] for d in dirs], dirs, [math.atan2(d[1], d[0]) for d in dirs])
    ctrl = AvoidanceController(LAMBDA1, LAMBDA2, 4, params=PARAMS, max_speed_m_s=MAX_SPEED)
    flight = fly(ctrl, ref, 45.0, 0.04)
    assert flight.always_satisfied
    assert flight.min_separation_m >= PARAMS.safe_distance_m
    assert not flight.engaged[-250:].any()  # over for the last 10 s
    assert flight.recovery_s() <= 5.0
    assert centroid_errors(flight, ref, 45.0).max() < 0.01


def test_safety_ranks_above_shape():
    """A reference side of 0.6 m under d_safe = 1 m: the side stops at 1 m, the shape task stays unmet."""
    ref = straight_line([[0, 0, 5]], [[0, 0, 0]], [0.0], shape=(0.6, 2.0, math.pi / 3))
    q0 = np.array([0, 0, 5, *TRIANGLE, 0, 0, 0])
    ctrl = AvoidanceController(LAMBDA1, LAMBDA2, 1, params=PARAMS)
    x = inverse(q0)
    for n in range(400):
        out = ctrl.step(x, *ref(n * 0.02))
        x = x + 0.02 * out.xdot_d
    d1 = np.linalg.norm(x[3:6] - x[0:3])
    assert PARAMS.safe_distance_m <= d1 < PARAMS.safe_distance_m + 0.01  # e^(-t xi/(d_act - d_safe))
    assert out.error[0, 3] == pytest.approx(0.6 - d1, abs=1e-3) and out.status.ok  # before the last step


def test_a_conflict_is_reported():
    """A vehicle between two spheres whose margins overlap: level 1 cannot be met; status says so."""
    obs = [Sphere((0.0, -1.4, 5.0), 0.5), Sphere((0.0, 1.4, 5.0), 0.5)]  # clearances 0.9 m < margin 1 m
    q = np.array([0, 0, 5, *TRIANGLE, 0, 0, 0])
    x = inverse(q)
    x = x - np.tile(x[0:3] - [0.0, 0.0, 5.0], 3)  # vehicle 0 at the midpoint
    out = AvoidanceController(LAMBDA1, LAMBDA2, 1, obs, PARAMS).step(x, q, np.zeros(9))
    assert out.status.breached and not out.status.satisfied and not out.status.ok
    assert out.status.closest_obstacle[0] == 0 and out.status.min_clearance_m == pytest.approx(0.9)
    assert np.all(np.isfinite(out.xdot_d)) and np.abs(out.xdot_d).max() < 10.0  # damped, bounded
    standing = separation_status(x, np.zeros(9), obs, PARAMS)
    assert standing.breached and not standing.satisfied  # standing still does not push out either


@settings(max_examples=20, deadline=None)
@given(
    st.floats(0, 2 * math.pi),  # heading of A (rad)
    st.floats(math.pi / 2, math.pi),  # crossing angle (rad)
    st.floats(-1.5, 1.5),  # lateral offset of B's reference (m)
    st.floats(-1.0, 1.0),  # height difference (m)
    st.floats(0.5, 2.0),
    st.floats(0.5, 2.0),  # speeds (m/s)
    st.floats(-math.pi, math.pi),
    st.floats(-math.pi, math.pi),  # yaws (rad)
)
def test_random_crossings_keep_the_safe_distance(heading, cross, offset, dz, va, vb, psia, psib):
    da = np.array([math.cos(heading), math.sin(heading), 0.0])
    db = np.array([math.cos(heading + cross), math.sin(heading + cross), 0.0])
    side = np.array([-da[1], da[0], 0.0])
    tc = 7.0  # both references reach the crossing point at 7 s
    ref = straight_line([[0, 0, 5] - va * tc * da, [0, 0, 5 + dz] + offset * side - vb * tc * db],
                        [va * da, vb * db], [psia, psib])  # fmt: skip
    ctrl = AvoidanceController(LAMBDA1, LAMBDA2, 2, params=PARAMS, max_speed_m_s=MAX_SPEED)
    flight = fly(ctrl, ref, 14.0, 0.05)
    assert flight.always_satisfied
    assert flight.min_separation_m >= PARAMS.safe_distance_m


# ---- input checks ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make",
    [
        lambda: AvoidanceParams(safe_distance_m=2.0, activation_distance_m=1.0),
        lambda: AvoidanceParams(approach_speed_m_s=0.0),
        lambda: AvoidanceParams(circulation_gain=-1.0),
        lambda: Sphere((0.0, 0.0), 1.0),
        lambda: Sphere((0.0, 0.0, 0.0), -1.0),
        lambda: VerticalCylinder(0.0, 0.0, 1.0, z_min_m=2.0, z_max_m=1.0),
        lambda: VerticalCylinder(0.0, 0.0, 1.0, margin_m=3.0, activation_m=2.0),
        lambda: AvoidanceController(LAMBDA1, LAMBDA2, 0),
        lambda: AvoidanceController(LAMBDA1, LAMBDA2, 1).step(np.zeros(12), np.zeros(9), np.zeros(9)),
        lambda: AvoidanceController(LAMBDA1, LAMBDA2, 1).step([math.nan] * 9, np.zeros(9), np.zeros(9)),
    ],
)
def test_bad_input_is_refused(make):
    with pytest.raises(ValueError):
        make()


# ---- the structured three-level solve (issue 12: speed) ------------------------------------------


def _random_formations(rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray]:
    """k random triangles near each other (positions (3k, 3) world ENU m) and references off them."""
    xs, qd = [], []
    for _ in range(k):
        c = rng.uniform(-3.0, 3.0, 3)
        c[2] = 3.0 + rng.uniform(-0.5, 0.5)
        q = np.array([*c, *rng.uniform(1.5, 3.0, 2), rng.uniform(0.6, 2.4), *rng.uniform(-0.3, 0.3, 2),
                      rng.uniform(-3.0, 3.0)])  # fmt: skip
        xs.append(np.asarray(inverse(q)).reshape(3, 3))
        qd.append(
            q + np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.2, 0.2, 3)])
        )
    return np.concatenate(xs), np.array(qd)


def test_the_structured_solve_is_the_general_solvers_and_is_the_one_taken(monkeypatch):
    import gcs_formation.formation.avoidance as av

    taken = {"structured": 0, "general": 0}
    real = av._solve_structured

    def counting(*args):
        out = real(*args)
        taken["structured" if out is not None else "general"] += 1
        return out

    monkeypatch.setattr(av, "_solve_structured", counting)
    rng = np.random.default_rng(12)
    engaged, worst = 0, 0.0
    for _ in range(150):
        k = int(rng.integers(2, 6))
        x, qd = _random_formations(rng, k)
        outs = []
        for structured in (True, False):
            ctl = AvoidanceController(LAMBDA1, LAMBDA2, k, (), PARAMS, None)
            ctl.structured = structured
            outs.append(ctl.step(x, qd, np.zeros_like(qd)))
        engaged += bool(outs[0].engaged)
        if any(outs[1].damped):
            # The general solver damped a level on its way: its damped solutions are not the exact
            # lexicographic ones the multipliers describe, so the two active-set paths may end on
            # different feasible working sets (each command meets every inequality).
            assert outs[0].status.satisfied and outs[1].status.satisfied
            continue
        worst = max(worst, float(np.abs(outs[0].xdot_d - outs[1].xdot_d).max()))
        # The working sets may differ where rows are redundant (the multipliers skip re-solves the
        # general path makes in another order); the commands may not.
    assert engaged > 100 and worst < 1e-9, (engaged, worst)
    # Both paths ran (these random piles of overlapping triangles damp often; the showcase and the
    # benchmark's ring take the structured one nearly always).
    assert taken["structured"] > 300 and taken["general"] > 0, taken


def _structured_inputs(blocks: dict, k: int, eps: float = 0.1) -> tuple:
    """`_solve_structured`'s (d_min, free, eps, J1) from each formation's (S, C, v_s, v_c)."""
    J1 = np.array([blocks[f][0] for f in range(k)])
    D = J1 @ J1.transpose(0, 2, 1)
    free = np.concatenate(
        [
            J1[f].T @ np.linalg.solve(D[f], blocks[f][2]) + 3.0 * blocks[f][1].T @ blocks[f][3]
            for f in range(k)
        ]
    )
    return np.linalg.eigvalsh(D)[:, 0], free, eps, J1


def test_the_multipliers_say_which_rows_a_resolve_would_keep():
    # Level 1's multipliers of the structured solve against the active-set's own test: a row is
    # dropped when the lexicographic solution without it meets it anyway.
    import gcs_formation.formation.avoidance as av

    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(120):
        k = int(rng.integers(1, 4))
        blocks = {}
        for f in range(k):
            q = np.array([*rng.uniform(-3, 3, 3), *rng.uniform(1.5, 3.0, 2), rng.uniform(0.6, 2.4),
                          *rng.uniform(-0.3, 0.3, 2), rng.uniform(-3, 3)])  # fmt: skip
            ctrl = NullSpaceController(LAMBDA1, LAMBDA2)
            st_ = formation_state(np.asarray(inverse(q)).reshape(9), None)
            qd = q + rng.uniform(-0.3, 0.3, 9)
            ctrl.task1.set_target(qd[3:9], np.zeros(6))
            ctrl.task2.set_target(qd[0:3], np.zeros(3))
            blocks[f] = (ctrl.task1.jacobian(st_), ctrl.task2.jacobian(st_), ctrl.task1.command(st_),
                         ctrl.task2.command(st_))  # fmt: skip
        parts = _structured_inputs(blocks, k)
        m = int(rng.integers(2, 6))
        A = np.zeros((m, 9 * k))
        for i in range(m):
            v, u = rng.integers(0, 3 * k, 2)
            g = rng.normal(size=3)
            A[i, 3 * v : 3 * v + 3] = g / np.linalg.norm(g)
            if u != v and rng.random() < 0.7:
                A[i, 3 * u : 3 * u + 3] = -g / np.linalg.norm(g)
        b = rng.normal(size=m)
        full = av._solve_structured(A, b, *parts)
        if full is None:
            continue
        _, (lam, mu) = full
        for i in range(m):
            keep = np.arange(m) != i
            without = av._solve_structured(A[keep], b[keep], *parts)
            if without is None:
                continue
            slack_i = float(A[i] @ without[0] - b[i])
            tol = 1e-9 * (1.0 + np.abs(lam).max())
            if abs(lam[i]) > tol:
                assert (lam[i] > 0) == (slack_i < 0), (lam[i], slack_i)
                checked += 1
            elif abs(mu[i]) > 1e-9 * (1.0 + np.abs(mu).max()):
                assert (mu[i] > 0) == (slack_i < 0), (mu[i], slack_i)
                checked += 1
    assert checked > 200


def test_the_batched_task_blocks_are_the_tasks_one_formation_at_a_time():
    from gcs_formation.formation.batch import task_blocks

    rng = np.random.default_rng(5)
    lam1, lam2 = np.array([2.5, 2.0, 1.5, 3.0, 2.2, 1.1]), np.array([2.5, 1.0, 0.5])
    x, qd, qdd = [], [], []
    for _ in range(12):
        q = np.array([*rng.uniform(-3, 3, 3), *rng.uniform(1.5, 3.0, 2), rng.uniform(0.6, 2.4),
                      *rng.uniform(-0.6, 0.6, 2), rng.uniform(-3, 3)])  # fmt: skip
        x.append(np.asarray(inverse(q)).reshape(9))
        qd.append(q + rng.uniform(-1, 1, 9) * [1, 1, 1, 0.3, 0.3, 0.3, 3, 3, 3])  # angles off by up to 3 rad
        qdd.append(rng.normal(size=9))
    x, qd, qdd = np.array(x), np.array(qd), np.array(qdd)
    J1, J2, v1, v2, ok = task_blocks(x, qd, qdd, lam1, lam2)
    assert ok.all()
    for f in range(len(x)):
        t1, t2 = ShapeOrientationTask(lam1), CentroidTask(lam2)
        t1.set_target(qd[f, 3:9], qdd[f, 3:9])
        t2.set_target(qd[f, 0:3], qdd[f, 0:3])
        st_ = formation_state(x[f])
        np.testing.assert_allclose(J1[f], t1.jacobian(st_), rtol=0, atol=1e-14)
        np.testing.assert_allclose(J2[f], t2.jacobian(st_), rtol=0, atol=1e-14)
        np.testing.assert_allclose(v1[f], t1.command(st_), rtol=0, atol=1e-13)
        np.testing.assert_allclose(v2[f], t2.command(st_), rtol=0, atol=1e-13)
    collinear = np.array([[0, 0, 0, 1, 0, 0, 2, 0, 0.0]])
    assert not task_blocks(collinear, qd[:1], qdd[:1], lam1, lam2)[4][0]  # the held frame decides there
