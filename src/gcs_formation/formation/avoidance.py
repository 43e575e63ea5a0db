"""Collision avoidance as the highest-priority task (issue 11; maths only, not wired into the station).

N = 3k vehicles, k formations of three; positions world ENU, m; vehicle v = 3 f + r is robot r of
formation f. Three strict-priority levels (docs/notes-avoidance.md):

    level 1  avoidance: one row per distance that must not shrink any faster (inequality tasks)
    level 2  every formation's shape + orientation task q1 = q[3:9] (SPEC §4), block-diagonal
    level 3  every formation's centroid task q2 = q[0:3], block-diagonal

Distance tasks (each a scalar sigma(x) with gradient rows, convex in x):

    pair (i, j)     sigma = |x_j - x_i|,     J = [.. -u^T (at i) .. u^T (at j) ..], u = (x_j - x_i)/sigma
    sphere (c, r)   sigma = |x_i - c| - r,   J = [.. n^T (at i) ..], n = (x_i - c)/|x_i - c|
    cylinder        sigma = signed distance to the vertical (finite or infinite) cylinder, J = gradient

Each one wants sigma >= s (s = d_safe for pairs, the obstacle's margin for obstacles) and is a
candidate only while sigma < a (d_act, or the obstacle's activation clearance). A candidate is an
inequality, the velocity damper (Faverjon & Tournassoud 1987; Kanoun et al. 2011), and becomes a
level-1 row only where the command would otherwise violate it:

    sigma_dot >= b(sigma) = xi (s - sigma) / (a - sigma)                                      (A1)

i.e. the row's error is e = s - sigma with the distance-dependent gain xi / (a - sigma) (1/s), and its
command is b. b -> -inf as sigma -> a (the damper switches on continuously), b = 0 at sigma = s, and
(A1) keeps sigma - s from reaching zero: near s it decays at most like exp(-xi t / (a - s)).

The avoidance level is engaged when eq. 21's command (each formation alone, `NullSpaceController`)
violates (A1) for some candidate; if it does not, the command IS eq. 21, bit for bit. Engaged, the
three levels are solved with `priority.solve_priority_augmented` (lexicographic form: a row the command
already meets changes nothing, so rows switch on without a jump), and the rows of level 1 are chosen by
a primal active-set iteration over the candidates (`AvoidanceController._active_set`): every iterate
meets every (A1), rows the lower levels pull away from are dropped.

Symmetric encounters (head-on, a formation aimed at a cylinder's axis) have no sideways component in
that solution: the vehicles would stop nose to nose, safe but stuck. Engaged, each formation's centroid
command (level 3, so it never disturbs levels 1 and 2) gets a "circulation" term to the right of its
line of sight to the other formation or obstacle, as fast as the blocked approach (capped): a rule of
the road, every encounter passed leaving the other on the left.

Equation tags: (A1) here; eq. 21 and SPEC §3 item 2 (damping), §4 (J1 J2^T = 0) of the paper/SPEC.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .batch import body_shape_jacobians, shape_jacobians, task_blocks
from .controller import ControlOutput, NullSpaceController
from .priority import DLS_EPS, DLS_LAMBDA_MAX, solve_priority_augmented
from .state import formation_state

_TINY_M = 1e-9
"""Below this distance (m) a unit direction is undefined; a fixed fallback axis is used."""
_VIOLATION_TOL_M_S = 1e-9
"""A candidate is violated when sigma_dot < b - tol (m/s): rounding never switches a row on."""
STATUS_TOL_M_S = 1e-3
"""`SeparationStatus.satisfied` allows sigma_dot this far below b (m/s). Undamped, level 1 is met to
~1e-10 m/s (measured with up to 18 rows); damped rows (nearly dependent, sigma < eps) miss by more; a
conflict misses by the speeds it cannot reconcile (0.0625 m/s in the tests' squeeze). 1 mm/s is far
below what an autopilot tracks."""
MAX_SOLVES: int | None = 16
"""`AvoidanceController`'s default bound on the working sets its active set solves in one step (its
real-time bound): the structured solve takes 1 (the ring, warm; 11 cold) to 8 (random piles) at
~0.1 ms each; the general recursion (something damped) 1-2 ms each on 10 formations, and its damped
working sets wandered for hundreds (docs/notes-avoidance.md, The worst steps): 16 of those stay
near 50 ms. At the bound the step returns the active set's last iterate, which meets every (A1)
after a feasible start (`AvoidanceOutput.complete`)."""


@dataclass(frozen=True)
class AvoidanceParams:
    """Pair separation and the avoidance level's tuning (SI: m, m/s).

    safe_distance_m: d_safe, the separation every pair of vehicles keeps (m).
    activation_distance_m: d_act > d_safe, pairs closer than this are candidates (m).
    approach_speed_m_s: xi of (A1); at sigma = (s + a)/2 two vehicles may still close at xi m/s.
    circulation_gain: sideways speed (m/s) per m/s of approach that the rows block (dimensionless).
    max_circulation_m_s: cap on one formation's sideways circulation speed (m/s).
    """

    safe_distance_m: float = 1.0
    activation_distance_m: float = 2.5
    approach_speed_m_s: float = 1.0
    circulation_gain: float = 1.0
    max_circulation_m_s: float = 1.5

    def __post_init__(self) -> None:
        if not (0.0 <= self.safe_distance_m < self.activation_distance_m < math.inf):
            raise ValueError(
                f"need 0 <= safe_distance_m < activation_distance_m < inf, got "
                f"{self.safe_distance_m!r} and {self.activation_distance_m!r}"
            )
        for name in ("approach_speed_m_s",):
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("circulation_gain", "max_circulation_m_s"):
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


def _check_clearances(name: str, margin_m: float, activation_m: float) -> None:
    if not (0.0 <= margin_m < activation_m < math.inf):
        raise ValueError(
            f"{name}: need 0 <= margin_m < activation_m < inf, got {margin_m!r} and {activation_m!r}"
        )


@dataclass(frozen=True)
class Sphere:
    """A spherical obstacle: centre world ENU (m), radius (m). Vehicles keep a clearance to its
    surface of margin_m; the task is a candidate below activation_m of clearance (m)."""

    centre_enu_m: tuple[float, float, float]
    radius_m: float
    margin_m: float = 1.0
    activation_m: float = 2.5

    def __post_init__(self) -> None:
        c = tuple(float(v) for v in self.centre_enu_m)
        if len(c) != 3 or not all(math.isfinite(v) for v in c):
            raise ValueError(f"sphere centre must be 3 finite numbers (m), got {self.centre_enu_m!r}")
        if not (self.radius_m >= 0.0 and math.isfinite(self.radius_m)):
            raise ValueError(f"sphere radius must be finite and >= 0 (m), got {self.radius_m!r}")
        _check_clearances("sphere", self.margin_m, self.activation_m)
        object.__setattr__(self, "centre_enu_m", c)

    def clearance(self, p_enu_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(clearance (M,) m, gradient (M, 3)) of points p (M, 3) world ENU m: |p - c| - r and the
        outward unit normal (e_z at the centre). Negative inside."""
        p = np.asarray(p_enu_m, dtype=float).reshape(-1, 3)
        d = p - np.asarray(self.centre_enu_m)
        rho = np.sqrt((d * d).sum(axis=1))
        ok = rho > _TINY_M
        n = np.where(ok[:, None], d / np.where(ok, rho, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
        return rho - self.radius_m, n

    def centre_near(self, p_enu_m: np.ndarray) -> np.ndarray:
        """The obstacle's centre (3,), world ENU m (the line of sight of the circulation)."""
        return np.asarray(self.centre_enu_m, dtype=float)


@dataclass(frozen=True)
class VerticalCylinder:
    """A vertical cylinder (mast, building): axis at (x_m, y_m) world ENU, radius (m), from z_min_m to
    z_max_m (m; +-inf for an infinite one). Clearance is the signed distance to the capped cylinder."""

    x_m: float
    y_m: float
    radius_m: float
    z_min_m: float = -math.inf
    z_max_m: float = math.inf
    margin_m: float = 1.0
    activation_m: float = 2.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.x_m) and math.isfinite(self.y_m)):
            raise ValueError(f"cylinder axis must be finite (m), got {self.x_m!r}, {self.y_m!r}")
        if not (self.radius_m >= 0.0 and math.isfinite(self.radius_m)):
            raise ValueError(f"cylinder radius must be finite and >= 0 (m), got {self.radius_m!r}")
        if not (self.z_min_m < self.z_max_m) or math.isnan(self.z_min_m) or math.isnan(self.z_max_m):
            raise ValueError(f"cylinder needs z_min_m < z_max_m, got {self.z_min_m!r}, {self.z_max_m!r}")
        _check_clearances("cylinder", self.margin_m, self.activation_m)

    def clearance(self, p_enu_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(clearance (M,) m, gradient (M, 3)) of points p (M, 3) world ENU m.

        With dr = rho - r (rho the horizontal distance to the axis) and dz = max(z_min - z, z - z_max):
        outside both, hypot(dr, dz) (nearest point on a rim); else max(dr, dz) (side, cap, or inside).
        This is the signed distance of a convex set: convex, C1 outside, gradient of unit norm.
        """
        p = np.asarray(p_enu_m, dtype=float).reshape(-1, 3)
        hx, hy = p[:, 0] - self.x_m, p[:, 1] - self.y_m
        rho = np.hypot(hx, hy)
        ok = rho > _TINY_M
        safe_rho = np.where(ok, rho, 1.0)
        nx, ny = np.where(ok, hx / safe_rho, 1.0), np.where(ok, hy / safe_rho, 0.0)
        dr = rho - self.radius_m
        below, above = self.z_min_m - p[:, 2], p[:, 2] - self.z_max_m
        dz = np.maximum(below, above)  # -inf for an infinite cylinder
        sz = np.where(above >= below, 1.0, -1.0)
        rim = (dr > 0.0) & (dz > 0.0)
        dz_f = np.where(np.isfinite(dz), dz, 0.0)
        d_rim = np.hypot(dr, dz_f)
        safe_rim = np.where(rim, d_rim, 1.0)
        side = ~rim & (dr >= dz)
        d = np.where(rim, d_rim, np.where(side, dr, dz_f))
        gr = np.where(rim, dr / safe_rim, np.where(side, 1.0, 0.0))  # radial component
        gz = np.where(rim, dz_f / safe_rim, np.where(side, 0.0, 1.0)) * sz
        return d, np.stack((gr * nx, gr * ny, gz), axis=1)

    def centre_near(self, p_enu_m: np.ndarray) -> np.ndarray:
        """The axis point (3,) at the height of p (clamped to the cylinder), world ENU m."""
        z = min(max(float(np.asarray(p_enu_m, dtype=float).reshape(3)[2]), self.z_min_m), self.z_max_m)
        return np.array([self.x_m, self.y_m, z])


Obstacle = Sphere | VerticalCylinder


def damper_bound(sigma_m: float, safe_m: float, activation_m: float, xi_m_s: float) -> float:
    """b(sigma) of (A1), m/s: the slowest allowed sigma_dot, xi (s - sigma)/(a - sigma) for sigma < a,
    -inf at and beyond a (no constraint)."""
    if sigma_m >= activation_m:
        return -math.inf
    return xi_m_s * (safe_m - sigma_m) / (activation_m - sigma_m)


@dataclass(frozen=True, eq=False)
class DistanceRow:
    """One candidate distance task at one instant.

    vehicles: (i, j) for a pair (i < j), (i,) for a vehicle and an obstacle.
    obstacle: index into the obstacle list, None for a pair.
    sigma_m: separation (pair) or clearance (obstacle), m. safe_m, activation_m: s and a of (A1), m.
    gradients: (len(vehicles), 3), d sigma / d x_v (unit vectors), world ENU.
    bound_m_s: b(sigma) of (A1), m/s.
    """

    vehicles: tuple[int, ...]
    obstacle: int | None
    sigma_m: float
    safe_m: float
    activation_m: float
    gradients: np.ndarray
    bound_m_s: float

    @property
    def key(self) -> tuple[tuple[int, ...], int | None]:
        """(vehicles, obstacle): the same distance task from one step to the next."""
        return self.vehicles, self.obstacle

    @property
    def error_m(self) -> float:
        """e = s - sigma (m): positive when the distance is already below the safe one."""
        return self.safe_m - self.sigma_m

    def jacobian(self, n_vehicles: int) -> np.ndarray:
        """d sigma / dx, (3 N,) over all N vehicles' world ENU positions."""
        J = np.zeros(3 * n_vehicles)
        for v, g in zip(self.vehicles, self.gradients, strict=True):
            J[3 * v : 3 * v + 3] = g
        return J

    def rate(self, xdot_vehicles: np.ndarray) -> float:
        """sigma_dot (m/s) for velocities xdot (N, 3) world ENU m/s."""
        return float(sum(g @ xdot_vehicles[v] for v, g in zip(self.vehicles, self.gradients, strict=True)))


def _as_vehicles(x_enu) -> np.ndarray:
    """x as (N, 3) floats, world ENU m."""
    x = np.asarray(x_enu, dtype=float)
    if x.size % 3 or x.size == 0:
        raise ValueError(f"positions must be (N, 3) or (3N,), got shape {x.shape}")
    x = x.reshape(-1, 3)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"non-finite positions: {x.tolist()}")
    return x


def pair_distance(x_enu, i: int, j: int) -> tuple[float, np.ndarray]:
    """(sigma_ij m, J_ij (3N,)): |x_j - x_i| and [.. -u^T .. u^T ..], u = (x_j - x_i)/sigma (e_x if the
    two coincide). x_enu (N, 3) or (3N,), world ENU m."""
    x = _as_vehicles(x_enu)
    d = x[j] - x[i]
    sigma = float(np.linalg.norm(d))
    u = d / sigma if sigma > _TINY_M else np.array([1.0, 0.0, 0.0])
    J = np.zeros(x.size)
    J[3 * i : 3 * i + 3] -= u
    J[3 * j : 3 * j + 3] += u
    return sigma, J


def obstacle_distance(x_enu, i: int, obstacle: Obstacle) -> tuple[float, np.ndarray]:
    """(clearance m, J (3N,)) of vehicle i to `obstacle`; x_enu (N, 3) or (3N,), world ENU m."""
    x = _as_vehicles(x_enu)
    d, g = obstacle.clearance(x[i])
    J = np.zeros(x.size)
    J[3 * i : 3 * i + 3] = g[0]
    return float(d[0]), J


@dataclass(frozen=True)
class Closest:
    """The smallest pair separation and obstacle clearance at one instant (m; inf if none)."""

    separation_m: float
    pair: tuple[int, int] | None
    clearance_m: float
    vehicle_obstacle: tuple[int, int] | None
    breached: bool
    """Some pair is closer than d_safe or some vehicle nearer an obstacle than its margin."""


@functools.cache
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) index arrays of the n (n - 1)/2 pairs i < j."""
    return np.triu_indices(n, 1)


@functools.cache
def _pair_index(n: int) -> np.ndarray:
    """i n + j for the pairs of `_pairs` (their places in an (n, n) array, flattened)."""
    iu, ju = _pairs(n)
    return iu * n + ju


def _filled(n: int, value: float) -> np.ndarray:
    """np.full(n, value) (float, or int for an int value) in two C calls (np.full is Python)."""
    a = np.empty(n, dtype=type(value))
    a.fill(value)
    return a


class _Candidates:
    """The candidate distance tasks of one instant as arrays, m rows: pairs (i < j, in `_pairs`
    order), then each obstacle's vehicles in order. vi, vj (m,) the vehicles (vj = -1 for an
    obstacle row), obstacle (m,) its index (-1 for a pair), sigma, safe, activation, bound (m,) as in
    `DistanceRow`, gradients (m, 2, 3) (the second zero for an obstacle), J (m, 3N) the rows,
    code (m,) an integer per distance task (the same task from one step to the next). A row's
    `DistanceRow` is made on first use."""

    __slots__ = ("J", "_rows", "activation", "bound", "code", "gradients", "obstacle", "safe", "sigma", "vi",
                 "vj")  # fmt: skip

    def __init__(self, n, vi, vj, obstacle, sigma, safe, activation, gradients, bound, pairs_only=False):
        self.vi, self.vj, self.obstacle = vi, vj, obstacle
        self.sigma, self.safe, self.activation = sigma, safe, activation
        self.gradients, self.bound = gradients, bound
        m = len(vi)
        J = np.zeros((m, n, 3))
        r = np.arange(m)
        J[r, vi] = gradients[:, 0]
        if pairs_only:
            J[r, vj] = gradients[:, 1]
            self.code = vi * n + vj
        else:
            is_pair = vj >= 0
            J[r[is_pair], vj[is_pair]] = gradients[is_pair, 1]
            self.code = np.where(is_pair, vi * n + vj, n * n + obstacle * n + vi)
        self.J = J.reshape(m, 3 * n)
        self._rows: dict[int, DistanceRow] = {}

    def __len__(self) -> int:
        return len(self.vi)

    def row(self, i: int) -> DistanceRow:
        r = self._rows.get(i)
        if r is None:
            vj, o = int(self.vj[i]), int(self.obstacle[i])
            vehicles = (int(self.vi[i]), vj) if vj >= 0 else (int(self.vi[i]),)
            r = object.__new__(DistanceRow)  # the frozen dataclass's fields, without its __init__
            r.__dict__.update(
                vehicles=vehicles, obstacle=None if o < 0 else o, sigma_m=float(self.sigma[i]),
                safe_m=float(self.safe[i]), activation_m=float(self.activation[i]),
                gradients=self.gradients[i, : len(vehicles)], bound_m_s=float(self.bound[i]),
            )  # fmt: skip
            self._rows[i] = r
        return r

    def rows(self, idx) -> tuple[DistanceRow, ...]:
        return tuple(self.row(int(i)) for i in idx)


class SeparationTask:
    """Level 1 in the style of `tasks`: the candidate distance tasks of N vehicles, their Jacobian
    rows, errors e = s - sigma and commands b(sigma) of (A1). Stateless; x is (N, 3) world ENU m."""

    def __init__(self, obstacles: Sequence[Obstacle] = (), params: AvoidanceParams | None = None) -> None:
        self.obstacles = tuple(obstacles)
        self.params = params or AvoidanceParams()

    def measure(self, x_enu) -> tuple[list[DistanceRow], Closest]:
        """(candidate rows, closest distances): every pair closer than d_act and every vehicle-obstacle
        clearance below the obstacle's activation_m."""
        return self._measure(_as_vehicles(x_enu))

    def _measure(self, x: np.ndarray) -> tuple[list[DistanceRow], Closest]:
        cand, closest = self._candidates(x)
        return list(cand.rows(range(len(cand)))), closest

    def _candidates(self, x: np.ndarray) -> tuple[_Candidates, Closest]:
        """(the candidate rows as arrays, closest distances) at x (N, 3) world ENU m: every pair
        closer than d_act, then every vehicle-obstacle clearance below the obstacle's activation_m
        (obstacle by obstacle, vehicles in order), in one numpy pass per kind."""
        p = self.params
        n = len(x)
        parts = []  # (vi, vj, obstacle, sigma, safe, activation, gradients (m, 2, 3), bound)
        sep, pair = math.inf, None
        breached = False
        if n >= 2:
            iu, ju = _pairs(n)
            flat = _pair_index(n)
            diff = (x[None, :, :] - x[:, None, :]).reshape(-1, 3)  # x_j - x_i at i n + j: no gathers
            du = np.sqrt(np.add.reduce(diff * diff, axis=1)).take(flat)  # every pair i < j
            k = int(du.argmin())
            sep, pair = float(du[k]), (int(iu[k]), int(ju[k]))
            breached = sep < p.safe_distance_m
            sel = np.flatnonzero(du < p.activation_distance_m)
            if sel.size:
                s = du[sel]
                tiny = s <= _TINY_M
                g = np.empty((sel.size, 2, 3))
                g[:, 1] = diff[flat[sel]] / np.where(tiny, 1.0, s)[:, None]
                if tiny.any():
                    g[tiny, 1] = (1.0, 0.0, 0.0)
                g[:, 0] = -g[:, 1]
                sf, a, xi = float(p.safe_distance_m), float(p.activation_distance_m), p.approach_speed_m_s
                parts.append((iu[sel], ju[sel], _filled(sel.size, -1), s, _filled(sel.size, sf),
                              _filled(sel.size, a), g, xi * (sf - s) / (a - s)))  # fmt: skip
        clr, vo = math.inf, None
        for k_obs, obs in enumerate(self.obstacles):
            d, g1 = obs.clearance(x)
            v = int(np.argmin(d))
            if d[v] < clr:
                clr, vo = float(d[v]), (v, k_obs)
            breached |= bool(np.any(d < obs.margin_m))
            sel = np.flatnonzero(d < obs.activation_m)
            if sel.size:
                s = d[sel]
                g = np.zeros((sel.size, 2, 3))
                g[:, 0] = g1[sel]
                sf, a, xi = float(obs.margin_m), float(obs.activation_m), p.approach_speed_m_s
                parts.append((sel, _filled(sel.size, -1), _filled(sel.size, k_obs), s, _filled(sel.size, sf),
                              _filled(sel.size, a), g, xi * (sf - s) / (a - s)))  # fmt: skip
        pairs_only = not self.obstacles
        if len(parts) == 1:
            cols = parts[0]
        elif parts:
            cols = tuple(np.concatenate(c) for c in zip(*parts, strict=True))
        else:
            e = np.zeros(0)
            cols = (e.astype(int), e.astype(int), e.astype(int), e, e, e, np.zeros((0, 2, 3)), e)
        return _Candidates(n, *cols, pairs_only=pairs_only), Closest(sep, pair, clr, vo, breached)

    def rows(self, x_enu) -> list[DistanceRow]:
        """The candidate rows at x (N, 3) world ENU m."""
        return self.measure(x_enu)[0]

    def jacobian(self, x_enu) -> np.ndarray:
        """(m, 3N) stacked candidate rows."""
        x = _as_vehicles(x_enu)
        rows = self.rows(x)
        return np.array([r.jacobian(len(x)) for r in rows]).reshape(len(rows), x.size)

    def error(self, x_enu) -> np.ndarray:
        """(m,) e = s - sigma, m."""
        return np.array([r.error_m for r in self.rows(x_enu)])

    def command(self, x_enu) -> np.ndarray:
        """(m,) b(sigma) of (A1), m/s."""
        return np.array([r.bound_m_s for r in self.rows(x_enu)])


@dataclass(frozen=True)
class SeparationStatus:
    """What a caller must check before sending a command (hold and land when not `ok`).

    min_separation_m, closest_pair: the closest two vehicles (m; inf, None with one vehicle).
    min_clearance_m, closest_obstacle: (vehicle, obstacle index) nearest an obstacle surface (m).
    breached: some pair below d_safe or some clearance below its obstacle's margin, now.
    worst_margin_m_s: min over the candidate rows of sigma_dot - b(sigma) (m/s; inf without any):
        negative means the command closes a distance faster than (A1) allows.
    satisfied: worst_margin_m_s >= -tol, the avoidance level is met by this command.
    """

    min_separation_m: float
    closest_pair: tuple[int, int] | None
    min_clearance_m: float
    closest_obstacle: tuple[int, int] | None
    breached: bool
    worst_margin_m_s: float
    satisfied: bool

    @property
    def ok(self) -> bool:
        """Safe to fly on: nothing breached and the command meets every distance inequality."""
        return self.satisfied and not self.breached


def _status(closest: Closest, worst: float, tol_m_s: float) -> SeparationStatus:
    return SeparationStatus(
        closest.separation_m, closest.pair, closest.clearance_m, closest.vehicle_obstacle,
        closest.breached, worst, worst >= -tol_m_s,
    )  # fmt: skip


def separation_status(
    x_enu,
    xdot_enu,
    obstacles: Sequence[Obstacle] = (),
    params: AvoidanceParams | None = None,
    tol_m_s: float = STATUS_TOL_M_S,
) -> SeparationStatus:
    """Minimum separation and clearance at positions x (N, 3) world ENU m, and whether the velocities
    xdot (N, 3) world ENU m/s meet every distance inequality (A1) within tol_m_s (m/s)."""
    x = _as_vehicles(x_enu)
    xdot = np.asarray(xdot_enu, dtype=float).reshape(x.shape)
    cand, closest = SeparationTask(obstacles, params)._candidates(x)
    worst = float((cand.J @ xdot.reshape(-1) - cand.bound).min()) if len(cand) else math.inf
    return _status(closest, worst, tol_m_s)


@dataclass(frozen=True)
class AvoidanceOutput:
    """One step of the three-level solver.

    xdot_d: (3N,) commanded velocities [v_0, ..., v_{N-1}], world ENU m/s, after saturation.
    error: (k, 9) each formation's q_d - q (q order, angles wrapped), as `ControlOutput.error`.
    status: `SeparationStatus` of the command before saturation (what level 1 achieved).
    damped: (level 1, level 2, level 3) some damped least-squares inverse was active; with no active
        row, levels 2 and 3 report eq. 21's flag (`ControlOutput.damped`).
    speed_scale: (k,) the saturation factor of each formation (1.0 when not saturated).
    circulation_m_s: (k, 3) the sideways term added to each centroid command, world ENU m/s (zero
        unless engaged).
    formations: each formation's eq. 21 output without avoidance and saturation.
    active: the level-1 rows (the working set the active-set iteration ended with).
    engaged: the candidates eq. 21's command violates; empty: the avoidance level is off and xdot_d
        is eq. 21 per formation, bit for bit (then `active` is empty too).
    candidates: every distance task inside its activation distance.
    (The three row tuples are made on first use from the step's arrays; a row is the same object in
    each.)
    """

    xdot_d: np.ndarray
    error: np.ndarray
    status: SeparationStatus
    damped: tuple[bool, bool, bool]
    speed_scale: np.ndarray
    circulation_m_s: np.ndarray
    formations: tuple[ControlOutput, ...] = field(repr=False)
    rows_: _Candidates = field(repr=False, default=None)  # type: ignore[assignment]
    active_index: tuple[int, ...] = ()
    """Indices of `active` in `candidates`."""
    engaged_index: tuple[int, ...] = ()
    """Indices of `engaged` in `candidates`."""
    complete: bool = True
    """The active set ran to its end. False: it stopped at the controller's `max_solves` working
    sets; xdot_d is then its last iterate, which meets every (A1) wherever a feasible start existed
    (every iterate does: `status.satisfied` says whether it was), with `active`'s rows met with
    equality, but levels 2 and 3 are not the optimum (the next step starts from `active`)."""
    solves: int = 0
    """Working sets solved in this step (the active set's trials; 0 when not engaged)."""

    @functools.cached_property
    def active(self) -> tuple[DistanceRow, ...]:
        return self.rows_.rows(self.active_index)

    @functools.cached_property
    def engaged(self) -> tuple[DistanceRow, ...]:
        return self.rows_.rows(self.engaged_index)

    @functools.cached_property
    def candidates(self) -> tuple[DistanceRow, ...]:
        return self.rows_.rows(range(len(self.rows_)))

    @property
    def saturated(self) -> bool:
        """Some formation's command was scaled down to the speed limit."""
        return bool(np.any(self.speed_scale < 1.0))


class _Union:
    """Union-find over formation indices."""

    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, a: int) -> int:
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def join(self, a: int, b: int) -> None:
        self.parent[self.find(a)] = self.find(b)


class AvoidanceController:
    """k formations of three under eq. 21 each, with collision avoidance above them (module docstring).

    lambda1 (6,) and lambda2 (3,) are eq. 21's gains (1/s), the same for every formation;
    max_speed_m_s caps the fastest vehicle (m/s) with one factor per group of formations that have a
    candidate pair between them (scaling sigma_dot by k <= 1 keeps every (A1) with b <= 0, i.e. above
    the safe distance; two different factors could not); eps, lambda_max are the damping parameters
    (SPEC §3 item 2) for eq. 21 and for the three levels (there per singular value).
    State: each formation's held frame (one `NullSpaceController` each) and the last step's level-1
    rows (the warm start of the active set).
    """

    def __init__(
        self,
        lambda1,
        lambda2,
        n_formations: int = 1,
        obstacles: Sequence[Obstacle] = (),
        params: AvoidanceParams | None = None,
        max_speed_m_s: float | None = None,
        eps: float = DLS_EPS,
        lambda_max: float = DLS_LAMBDA_MAX,
        orientation_error: str = "euler",
        max_solves: int | None = MAX_SOLVES,
    ) -> None:
        if not (isinstance(n_formations, int) and n_formations >= 1):
            raise ValueError(f"n_formations must be an integer >= 1, got {n_formations!r}")
        if max_solves is not None and not (isinstance(max_solves, int) and max_solves >= 2):
            raise ValueError(f"max_solves must be an integer >= 2 or None, got {max_solves!r}")
        if max_speed_m_s is not None and not (max_speed_m_s > 0 and math.isfinite(max_speed_m_s)):
            raise ValueError(f"max_speed_m_s must be a positive number of m/s, got {max_speed_m_s!r}")
        self.k = n_formations
        self.n_vehicles = 3 * n_formations
        self.max_speed_m_s = None if max_speed_m_s is None else float(max_speed_m_s)
        self.eps, self.lambda_max = float(eps), float(lambda_max)
        self.separation = SeparationTask(obstacles, params)
        self.params = self.separation.params
        self.controllers = [
            NullSpaceController(lambda1, lambda2, None, eps, lambda_max, orientation_error)
            for _ in range(n_formations)
        ]
        self._last_codes: frozenset[int] = frozenset()  # `_Candidates.code` of the last level-1 rows
        self._d_hint: float | None = None  # a guess at the next step's min eig(S_f S_f^T) (`_StepBlocks`)
        self.structured = True  # `_solve_structured` where it is exact; False: the general solver only
        self.max_solves = max_solves
        self._euler = orientation_error == "euler"
        self._lambda1 = np.broadcast_to(np.asarray(lambda1, dtype=float), (6,)).copy()
        self._lambda2 = np.broadcast_to(np.asarray(lambda2, dtype=float), (3,)).copy()

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        return self.separation.obstacles

    def reset(self) -> None:
        """Forget every formation's held frame and the last step's level-1 rows."""
        for c in self.controllers:
            c.reset()
        self._last_codes = frozenset()
        self._d_hint = None

    def _eq21(self, x: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> tuple[ControlOutput, ...]:
        """Each formation's `NullSpaceController.step` (the same calls it makes, on one list of x)."""
        if not (np.isfinite(qd).all() and np.isfinite(qdd).all()):
            raise ValueError(f"non-finite input: q_d={qd.tolist()}, qdot_d={qdd.tolist()}")
        xl, ql, qdl = x.ravel().tolist(), qd.tolist(), qdd.tolist()
        outs = []
        for f, c in enumerate(self.controllers):
            xf = xl[9 * f : 9 * f + 9]
            o = c._fast_step(xf, ql[f], qdl[f]) if self._euler else None
            outs.append(o if o is not None else c._general_step(xf, ql[f], qdl[f]))
        return tuple(outs)

    def step(self, x_enu, q_d, qdot_d) -> AvoidanceOutput:
        """One step: positions x (N, 3) or (3N,) world ENU m; references q_d, qdot_d (k, 9) in q order
        (m, rad; m/s, rad/s) -> AvoidanceOutput (velocities world ENU m/s)."""
        x = _as_vehicles(x_enu)
        if len(x) != self.n_vehicles:
            raise ValueError(f"expected {self.n_vehicles} vehicles for {self.k} formations, got {len(x)}")
        qd = np.asarray(q_d, dtype=float).reshape(self.k, 9)
        qdd = np.asarray(qdot_d, dtype=float).reshape(self.k, 9)
        outs = self._eq21(x, qd, qdd)
        free = np.concatenate([o.xdot_d for o in outs])  # eq. 21 per formation, unsaturated, (3N,)
        cand, closest = self.separation._candidates(x)
        Jc, bc = cand.J, cand.bound  # the candidates' rows (m, 3N) and bounds (m,)

        def slack(xdot: np.ndarray) -> np.ndarray:
            return Jc @ xdot - bc  # sigma_dot - b per candidate, m/s

        m = len(cand)
        slack_free = slack(free) if m else np.zeros(0)
        engaged = np.flatnonzero(slack_free < -_VIOLATION_TOL_M_S)
        circulation = np.zeros((self.k, 3))
        damped = (False, any(o.damped for o in outs), False)
        W: tuple[int, ...] = ()
        xdot = free
        complete, n_solves, resume = True, 0, W
        if engaged.size:
            circulation = self._circulation(x, cand, engaged, -slack_free[engaged])
            target = free + np.repeat(circulation, 3, axis=0).reshape(-1)  # eq. 21, centroid + circulation
            blocks = _StepBlocks(self, x, qd, qdd, circulation, target, outs)
            solved: dict[tuple[int, ...], tuple] = {(): (target, damped, None)}

            def solve(W: tuple[int, ...]) -> np.ndarray:
                if W not in solved:
                    solved[W] = self._solve(cand, W, blocks)
                return solved[W][0]

            budget = self.max_solves

            def spent(W: tuple[int, ...]) -> bool:  # solving W would exceed max_solves (() is free)
                return budget is not None and W not in solved and len(solved) > budget

            def needed(W: tuple[int, ...]) -> set[int]:
                # The rows of W whose multipliers say the lower levels press against them (the
                # structured solution's; none known from the general solver, NaN in a group it
                # solved): no re-solve needed.
                mult = solved[W][2]
                if mult is None:
                    return set()
                lam, mu = mult
                top_l, top_m = float(np.abs(lam).max()), float(np.abs(mu).max())
                if math.isnan(top_l):
                    top_l, top_m = float(np.nanmax(np.abs(lam))), float(np.nanmax(np.abs(mu)))
                tol_l, tol_m = 1e-9 * (1.0 + top_l), 1e-9 * (1.0 + top_m)
                return {
                    i
                    for i, li, mi in zip(W, lam.tolist(), mu.tolist(), strict=True)
                    if li > tol_l or (abs(li) <= tol_l and mi > tol_m)
                }

            W, xdot, complete, resume = self._active_set(
                self._start(cand, solve, slack), solve, slack, Jc, needed, spent
            )
            n_solves = len(solved) - 1
            if complete:
                damped = solved[W][1]
            else:  # xdot is not solve(W) itself (perhaps on a step towards it): every solve's flags
                flags = [d for _, d, _ in solved.values()]
                damped = (any(d[0] for d in flags), any(d[1] for d in flags), any(d[2] for d in flags))
        codes = cand.code.tolist()
        self._last_codes = frozenset(codes[i] for i in resume)
        status = _status(closest, float(slack(xdot).min()) if m else math.inf, STATUS_TOL_M_S)
        xdot_sat, scale = self._saturate(xdot.reshape(-1, 3), cand)
        return AvoidanceOutput(
            xdot_d=xdot_sat.reshape(-1),
            error=np.array([o.error for o in outs]),
            status=status,
            damped=damped,
            speed_scale=scale,
            circulation_m_s=circulation,
            formations=outs,
            rows_=cand,
            active_index=W,
            engaged_index=tuple(engaged.tolist()),
            complete=complete,
            solves=n_solves,
        )

    def _start(
        self,
        cand: _Candidates,
        solve: Callable[[tuple[int, ...]], np.ndarray],
        slack: Callable[[np.ndarray], np.ndarray],
    ) -> tuple[tuple[int, ...], np.ndarray]:
        """A feasible start (W, xdot) for `_active_set`, W's rows met with equality: the last step's set,
        else standing still (feasible unless some distance is below its safe one), else the breached
        rows. If none is feasible, the breached rows all the same: `_active_set` then adds the most
        violated candidates one by one (a conflict if that ends infeasible: level 1 cannot be met,
        `SeparationStatus.satisfied` will say so). (Every candidate as the start, tried before the
        breached rows' infeasible start until issue 12's worst-step work, was feasible where the
        breached rows were not, but left the drop checks of up to 37 rows: ~300 solves of the general
        recursion in one step.)"""
        last = self._last_codes
        warm = tuple(i for i, c in enumerate(cand.code.tolist()) if c in last) if last else ()
        if warm:
            v = solve(warm)
            if slack(v).min() >= -_VIOLATION_TOL_M_S:
                return warm, v
        breached = tuple(np.flatnonzero(cand.bound > 0.0).tolist())
        zero = np.zeros(3 * self.n_vehicles)
        if not breached:
            return (), zero
        return breached, solve(breached)

    @staticmethod
    def _active_set(
        start: tuple[tuple[int, ...], np.ndarray],
        solve: Callable[[tuple[int, ...]], np.ndarray],
        slack: Callable[[np.ndarray], np.ndarray],
        Jc: np.ndarray,
        needed: Callable[[tuple[int, ...]], set[int]] = lambda W: set(),
        spent: Callable[[tuple[int, ...]], bool] = lambda W: False,
    ) -> tuple[tuple[int, ...], np.ndarray, bool, tuple[int, ...]]:
        """(W, xdot, complete, resume): a primal active-set iteration on the inequalities (A1) (Nocedal &
        Wright, Alg. 16.3), with the three levels as the objective: solve(W) is their lexicographic
        optimum with W's rows as equalities.

        From a feasible xdot, step towards p = solve(W) as far as every candidate stays met; a
        candidate that blocks the step joins W. At p, drop a row of W that solve(W without it) meets
        anyway (its multiplier has the wrong sign: the lower levels pull away from the bound); if
        there is none, stop (``needed(W)``: rows whose Lagrange multipliers already say they must stay,
        so that only the others are re-solved without them). Every iterate is feasible, so the result
        is, whenever the start was. From an infeasible start (a conflict) the most violated candidate
        joins W until none outside W is.

        The drop checks try first the rows no re-solve of this step has found needed (one found
        needed usually stays so when another row goes), in W's order, and never a drop back to a
        working set whose solution was an iterate before (exact solves never come back to one: the
        objective decreases; the damped ones of the general recursion cycled, up to the iteration
        limit). Coming back to one all the same (through the blocking rows), the iteration limit, or
        ``spent(W)`` (solving W would exceed the step's budget) end it with (W, the iterate, False):
        after a feasible start that iterate meets every candidate and W's rows with equality, and it
        is the best one found (the objective never increases), not the optimum. ``resume``: the
        working set the next step should start from: W when complete, else the last one whose
        solution was an iterate (feasible here, so most likely at the next step's positions too:
        W's own solution, not reached, may not be), else W.
        """
        W, v = tuple(sorted(start[0])), start[1]
        m = Jc.shape[0]
        found_needed: set[int] = set()
        stood: set[tuple[int, ...]] = set()  # the working sets whose solution was an iterate
        last_stood: tuple[int, ...] | None = None
        for _ in range(8 * m + 8):
            out = np.ones(m, dtype=bool)
            out[list(W)] = False
            sl = slack(v)
            if (sl[out] < -_VIOLATION_TOL_M_S).any():  # infeasible start (a conflict): add the worst
                W2 = tuple(sorted((*W, int(np.argmin(np.where(out, sl, np.inf))))))
                if spent(W2):
                    return W, v, False, last_stood or W
                W = W2
                v = solve(W)
                continue
            if spent(W):
                return W, v, False, last_stood or W
            p = solve(W)
            if p is not v:  # (v is solve(W) itself after a feasible start or a drop: no step to take)
                d = p - v
                rate = Jc @ d
                sl = np.maximum(sl, 0.0)
                block = np.flatnonzero(out & (rate < -1e-12))
                if block.size:
                    steps = sl[block] / -rate[block]
                    k = int(np.argmin(steps))
                    if steps[k] < 1.0:
                        v = v + steps[k] * d
                        W = tuple(sorted((*W, int(block[k]))))
                        continue
            v = p
            if W in stood:  # back at a solution it left: a cycle (damped solves; exact ones never)
                return W, v, False, W
            stood.add(W)
            last_stood = W
            keep = needed(W)
            trial = [i for i in W if i not in keep and i not in found_needed]
            for i in trial + [i for i in W if i not in keep and i in found_needed]:
                W2 = tuple(j for j in W if j != i)
                if W2 in stood:
                    continue  # been there: back to it is a cycle (damped solves; exact ones never)
                if spent(W2):
                    return W, v, False, last_stood or W
                if slack(solve(W2))[i] > _VIOLATION_TOL_M_S:
                    W = W2  # not needed: drop it
                    break
                found_needed.add(i)
            else:
                return W, v, True, W
        return W, v, False, last_stood or W

    def _circulation(
        self, x: np.ndarray, cand: _Candidates, engaged: np.ndarray, blocked_m_s: np.ndarray
    ) -> np.ndarray:
        """(k, 3) sideways centroid terms, world ENU m/s, for the rows eq. 21 violates (module docstring).

        An encounter is a formation f and another formation g or an obstacle, with engaged rows
        between them; viol = max over those rows of b - sigma_dot_free (m/s), how fast the eq. 21
        command would close in beyond (A1). f veers at s = min(c_max, kappa viol) to the right of the
        horizontal line of sight from its centroid to g's centroid (or to the sphere's centre, the
        cylinder's axis): t = l x e_z. The sum over f's encounters is capped at c_max. A rule of the
        road: every encounter is passed leaving the other on the left; for two formations the two
        terms are opposite. Intra-formation rows and vertical lines of sight ask nothing.
        ``engaged``: indices of the engaged rows in ``cand``; ``blocked_m_s``: b - sigma_dot_free of
        each (m/s).
        """
        p, k = self.params, self.k
        out = np.zeros((k, 3))
        on = blocked_m_s > 0.0
        e = engaged[on]
        if not e.size:
            return out
        viol: dict[tuple[int, int], float] = {}  # (f, other) -> blocked speed; other >= k: obstacle other - k
        rows = zip(cand.vi[e].tolist(), cand.vj[e].tolist(), cand.obstacle[e].tolist(),
                   blocked_m_s[on].tolist(), strict=True)  # fmt: skip
        for vi, vj, o, blocked in rows:
            f = vi // 3
            if o >= 0:
                keys: tuple[tuple[int, int], ...] = ((f, k + o),)
            else:
                g = vj // 3
                if f == g:
                    continue
                keys = ((f, g), (g, f))
            for key in keys:
                if blocked > viol.get(key, 0.0):
                    viol[key] = blocked
        if not viol:
            return out
        centroids = np.add.reduce(x.reshape(k, 3, 3), axis=1) / 3.0  # = mean(axis=1), bit for bit
        cen = centroids.tolist()
        cmax, gain = p.max_circulation_m_s, p.circulation_gain
        acc: dict[int, list[float]] = {}
        for (f, other), v in viol.items():
            cx, cy, _ = cen[f]
            if other < k:
                tx, ty, _ = cen[other]
            else:
                t = self.obstacles[other - k].centre_near(centroids[f])
                tx, ty = float(t[0]), float(t[1])
            lx, ly = tx - cx, ty - cy
            h = math.hypot(lx, ly)
            if h > _TINY_M:
                s = min(cmax, gain * v)
                a = acc.setdefault(f, [0.0, 0.0])
                a[0] += (s / h) * ly  # s l x e_z
                a[1] += (s / h) * -lx
        for f, (ax, ay) in acc.items():
            norm = math.sqrt(ax * ax + ay * ay)
            if norm > cmax:
                ax, ay = ax * (cmax / norm), ay * (cmax / norm)
            out[f, 0], out[f, 1] = ax, ay
        return out

    def _solve(
        self, cand: _Candidates, W: tuple[int, ...], blocks: _StepBlocks
    ) -> tuple[np.ndarray, tuple[bool, bool, bool], tuple[np.ndarray, np.ndarray] | None]:
        """(xdot (3N,), damped per level, level 1's multipliers at levels 2 and 3 or None): the three
        levels with the rows W of ``cand`` as level 1, on the formations the rows touch (centroid
        commands plus the circulation); the others keep the step's target. The structured solution
        where it is exact (no damping), else `solve_priority_augmented` on the stacked levels.

        Where the structured solution of the whole of W is not exact and W's rows link the formations
        in more than one group (`_components`), each group is solved on its own, structured where
        that is exact, and kept for the step (`_StepBlocks.parts`): the levels are block-diagonal
        over the groups (every row, S_f and C_f touch one group's columns), so the recursion's
        SVDs, damped per singular value, are the groups' (the same solution, up to rounding), and a
        working set that differs from another in one row re-solves one group. The multipliers of a
        group solved the general way are NaN (unknown)."""
        if not self.structured or len(W) < 2:
            return self._assemble(blocks, W, [(W, self._part(cand, W, blocks))])
        groups = None
        if blocks.general_groups:  # some group of this step needed the general way
            groups = _components(W, *blocks.row_formations(cand))
        if groups is None or not any(g in blocks.general_groups for g in groups):
            whole = self._part(cand, W, blocks, general=False)
            if whole is not None:
                return self._assemble(blocks, W, [(W, whole)])
            if groups is None:
                groups = _components(W, *blocks.row_formations(cand))
        parts = []
        for g in groups:
            part = blocks.parts.get(g)
            if part is None:
                # (one group: the whole of W, which the structured solve has just refused)
                part = blocks.parts[g] = self._part(cand, g, blocks, structured=len(groups) > 1)
                if part[3] is None:
                    blocks.general_groups.add(g)
            parts.append((g, part))
        return self._assemble(blocks, W, parts)

    @staticmethod
    def _assemble(
        blocks: _StepBlocks, W: tuple[int, ...], parts: list[tuple[tuple[int, ...], tuple]]
    ) -> tuple[np.ndarray, tuple[bool, bool, bool], tuple[np.ndarray, np.ndarray] | None]:
        """`_solve`'s answer from the parts (rows, (cols, sol, damped, mult)) of W."""
        if len(parts) == 1:
            cols, sol, damped, mult = parts[0][1]
            if isinstance(cols, slice):
                return sol, damped, mult
            xdot = blocks.target.copy()
            xdot[cols] = sol
            return xdot, damped, mult
        xdot = blocks.target.copy()
        flags = [False, False, False]
        lam, mu = np.full(len(W), np.nan), np.full(len(W), np.nan)
        place = {r: i for i, r in enumerate(W)}
        known = False
        for rows, (cols, sol, damped, mult) in parts:
            xdot[cols] = sol
            flags = [a or b for a, b in zip(flags, damped, strict=True)]
            if mult is not None:
                at = [place[r] for r in rows]
                lam[at], mu[at] = mult
                known = True
        return xdot, (flags[0], flags[1], flags[2]), ((lam, mu) if known else None)

    def _part(
        self,
        cand: _Candidates,
        W: tuple[int, ...],
        blocks: _StepBlocks,
        general: bool = True,
        structured: bool = True,
    ) -> tuple[slice | np.ndarray, np.ndarray, tuple[bool, bool, bool], tuple | None] | None:
        """(cols, xdot on cols, damped per level, multipliers or None) of the rows W alone, on the
        formations they touch (cols: those formations' columns, a slice for all of them): the
        structured solution where it is exact (tried if ``structured`` and the controller's
        ``structured``), else (``general``) `solve_priority_augmented`'s, else None."""
        fi, fj = blocks.row_formations(cand)
        involved = sorted({fi[i] for i in W} | {fj[i] for i in W if fj[i] >= 0})
        target = blocks.target
        if len(involved) == self.k:  # every formation: no columns to pick
            cols: slice | np.ndarray = slice(None)
            A, free = cand.J[list(W)], target
        else:
            cols = (9 * np.array(involved)[:, None] + np.arange(9)).reshape(-1)
            A, free = cand.J[np.array(W)[:, None], cols], target[cols]
        b = cand.bound[list(W)]
        if self.structured and structured:
            parts = blocks.structured(involved)
            if parts is not None:
                found = _solve_structured(A, b, parts[1], free, self.eps, parts[0])
                if found is None and not blocks.exact:  # perhaps only the hint was too low
                    parts = blocks.structured(involved, exact=True)
                    found = (
                        None if parts is None else _solve_structured(A, b, parts[1], free, self.eps, parts[0])
                    )
                if found is not None:
                    return cols, found[0], (False, False, False), found[1]
        if not general:
            return None
        ki = len(involved)
        n = 9 * ki
        S, C = np.zeros((6 * ki, n)), np.zeros((3 * ki, n))
        vs, vc = np.zeros(6 * ki), np.zeros(3 * ki)
        for m, f in enumerate(involved):
            Sf, Cf, vsf, vcf = blocks.general(f)
            S[6 * m : 6 * m + 6, 9 * m : 9 * m + 9] = Sf
            C[3 * m : 3 * m + 3, 9 * m : 9 * m + 9] = Cf
            vs[6 * m : 6 * m + 6] = vsf
            vc[3 * m : 3 * m + 3] = vcf
        sol, damped, _ = solve_priority_augmented([A, S, C], [b, vs, vc], self.eps, self.lambda_max)
        return cols, sol, (damped[0], damped[1], damped[2]), None

    def _saturate(self, xdot: np.ndarray, cand: _Candidates) -> tuple[np.ndarray, np.ndarray]:
        """One factor per group of formations linked by candidate pairs (as `priority.saturate`)."""
        scale = np.ones(self.k)
        vmax = self.max_speed_m_s
        if vmax is None:
            return xdot, scale
        sp2 = np.add.reduce(xdot * xdot, axis=1)  # each vehicle's speed squared, (N,)
        if float(sp2.max()) < vmax * vmax * (1.0 - 1e-9):
            return xdot, scale  # nobody near the limit (the exact test below decides near it)
        groups = _Union(self.k)
        pair = cand.vj >= 0
        for f, g in zip((cand.vi[pair] // 3).tolist(), (cand.vj[pair] // 3).tolist(), strict=True):
            if f != g:
                groups.join(f, g)
        fastest = sp2.reshape(self.k, 3).max(axis=1).tolist()
        fastest2: dict[int, float] = {}
        for f in range(self.k):
            g = groups.find(f)
            fastest2[g] = max(fastest2.get(g, 0.0), fastest[f])
        out = xdot.copy()
        for f in range(self.k):
            f2 = fastest2[groups.find(f)]
            if f2 > vmax * vmax:
                scale[f] = vmax / math.sqrt(f2)
                out[3 * f : 3 * f + 3] = xdot[3 * f : 3 * f + 3] * scale[f]
        return out, scale


def _components(W: tuple[int, ...], fi: list[int], fj: list[int]) -> list[tuple[int, ...]]:
    """The rows W (sorted) in groups that share no formation: rows i and j are in one group when a
    chain of rows, each touching a formation of the next (fi, fj: each row's formations, -1 none),
    links them. Each group's rows in W's order, the groups by their first row."""
    parent: dict[int, int] = {}

    def find(a: int) -> int:
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i in W:
        if fj[i] >= 0:
            parent[find(fi[i])] = find(fj[i])
    groups: dict[int, list[int]] = {}
    for i in W:
        groups.setdefault(find(fi[i]), []).append(i)
    return [tuple(g) for g in groups.values()]


class _StepBlocks:
    """One engaged step's per-formation blocks, each made on first use: for the structured solve
    min eig(S_f S_f^T) of every formation (from its eq. 21 output's q, `batch.body_shape_jacobians`,
    all formations at once) and, where that does not decide, J1 = S_f (6, 9) itself
    (`batch.shape_jacobians`); a formation whose frame is held, or with the rotation error, from its
    own task. For the general solver (S_f, C_f, v_s, v_c + circulation) (`batch.task_blocks`, or the
    formation's own tasks)."""

    def __init__(self, ctl: AvoidanceController, x, qd, qdd, circulation, target, outs) -> None:
        self.ctl, self.x, self.qd, self.qdd, self.circulation = ctl, x, qd, qdd, circulation
        self.target, self.outs = target, outs
        self._J1: np.ndarray | None = None
        self._d_min: np.ndarray | None = None
        self._D: np.ndarray | None = None
        self._exact = False
        self._general: dict[int, tuple] | None = None
        self._rf: tuple[list[int], list[int]] | None = None
        self.parts: dict[tuple[int, ...], tuple] = {}  # `AvoidanceController._part` of a group of rows
        self.general_groups: set[tuple[int, ...]] = set()  # the groups of `parts` solved the general way

    def row_formations(self, cand: _Candidates) -> tuple[list[int], list[int]]:
        """Each candidate row's formation(s): (formation of vi, formation of vj or -1)."""
        if self._rf is None:
            self._rf = ((cand.vi // 3).tolist(), (cand.vj // 3).tolist())  # -1 // 3 = -1
        return self._rf

    def _own(self, f: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Formation f's tasks at its state (held frame where degenerate), one at a time."""
        ctrl = self.ctl.controllers[f]
        st = formation_state(self.x[3 * f : 3 * f + 3].reshape(9), ctrl.held_frame)
        ctrl.task1.set_target(self.qd[f, 3:9], self.qdd[f, 3:9])
        ctrl.task2.set_target(self.qd[f, 0:3], self.qdd[f, 0:3])
        return (ctrl.task1.jacobian(st), ctrl.task2.jacobian(st), ctrl.task1.command(st),
                ctrl.task2.command(st) + self.circulation[f])  # fmt: skip

    def J1(self, involved: list[int]) -> np.ndarray:
        """(ki, 6, 9): the involved formations' S_f, world ENU."""
        ctl = self.ctl
        if self._J1 is None:
            k = ctl.k
            if ctl._euler:
                J1, ok = shape_jacobians(self.x.reshape(k, 9))
            else:
                J1, ok = np.empty((k, 6, 9)), np.zeros(k, dtype=bool)
            for f in np.flatnonzero(~ok).tolist():
                J1[f] = self._own(f)[0]
            self._J1 = J1
        return self._J1 if len(involved) == ctl.k else self._J1[involved]

    def structured(
        self, involved: list[int], exact: bool = False
    ) -> tuple[Callable[[], np.ndarray], np.ndarray] | None:
        """(a function giving the involved formations' J1 (ki, 6, 9), a lower bound of their d_min =
        min eig(S_f S_f^T) (ki,)), None if eq. 21 would damp one's shape and orientation task
        (d_min <= eps^2, a near-collinear triangle). The bound is the exact d_min, or (``exact``
        False) the controller's ``_d_hint`` where one Cholesky factorisation shows every d_f above
        it (the shapes change little from step to step; an eigenvalue solve costs several)."""
        ctl = self.ctl
        eps2 = ctl.eps * ctl.eps
        if self._D is None:
            Jb = body_shape_jacobians(np.array([o.q for o in self.outs]))
            for f, o in enumerate(self.outs):
                if o.degenerate or not ctl._euler:  # q is not the measured frame's, or another task
                    Jb[f] = self._own(f)[0]
            self._D = Jb @ Jb.transpose(0, 2, 1)
            t = ctl._d_hint
            if t is not None and t > eps2:
                shifted = self._D.copy()
                shifted.reshape(-1, 36)[:, ::7] -= t  # D_f - t I
                if _positive_definite(shifted):
                    self._d_min = np.full(ctl.k, t)
        if self._d_min is None or (exact and not self._exact):
            self._d_min = np.linalg.eigvalsh(self._D)[:, 0]
            self._exact = True
            ctl._d_hint = 0.9 * float(self._d_min.min())
        d_min = self._d_min if len(involved) == ctl.k else self._d_min[involved]
        if not float(d_min.min()) > eps2:
            return None if self._exact else self.structured(involved, exact=True)
        return functools.partial(self.J1, involved), d_min

    @property
    def exact(self) -> bool:
        """`structured`'s d_min are the eigenvalues themselves (not the hint)."""
        return self._exact

    def general(self, f: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(S_f, C_f, v_s, v_c + circulation) for the general solver."""
        if self._general is None:
            self._general = {}
            ctl = self.ctl
            if ctl._euler:
                J1, J2, v1, v2, ok = task_blocks(
                    self.x.reshape(ctl.k, 9), self.qd, self.qdd, ctl._lambda1, ctl._lambda2
                )
                v2 = v2 + self.circulation
                for g in np.flatnonzero(ok).tolist():
                    self._general[g] = (J1[g], J2[g], v1[g], v2[g])
        if f not in self._general:
            self._general[f] = self._own(f)
        return self._general[f]


_NU_ZERO = 1e-12
"""`_solve_structured`: an eigenvalue of V_1^T P_C V_1 below this is a direction level 1 has taken
whole from the shape (an exact zero of J2 N1's spectrum, up to rounding)."""


def _psd_pinv(G: np.ndarray, scale: float, rtol: float = 1e-10) -> np.ndarray:
    """The pseudo-inverse of a symmetric positive semi-definite G, eigenvalues below rtol x scale
    counted as zero (scale: the size of what G was projected from, so that a projection that
    leaves ~1e-16 of it is rank 0, not a huge inverse)."""
    w, U = np.linalg.eigh(G)
    keep = w > rtol * scale
    return (U[:, keep] / w[keep]) @ U[:, keep].T


try:  # numpy's own gufuncs behind np.linalg.cholesky and solve, without their checks (a third of the cost)
    from numpy.linalg import _umath_linalg

    _cholesky_lo, _solve1 = _umath_linalg.cholesky_lo, _umath_linalg.solve1
except (ImportError, AttributeError):  # pragma: no cover - another numpy
    _cholesky_lo = _solve1 = None


def _solve_pd(G: np.ndarray, r: np.ndarray) -> np.ndarray:
    """G^-1 r for a positive definite G (m, m)."""
    return np.linalg.solve(G, r) if _solve1 is None else _solve1(G, r)


def _positive_definite(G: np.ndarray) -> bool:
    """Every matrix of G (..., m, m) (symmetric) is positive definite: its Cholesky factor exists."""
    if _cholesky_lo is not None:
        with np.errstate(invalid="ignore"):
            L = _cholesky_lo(G)
        return bool(np.isfinite(L).all())
    try:
        np.linalg.cholesky(G)
    except np.linalg.LinAlgError:
        return False
    return True


def _solve_structured(
    A: np.ndarray,
    b: np.ndarray,
    d_min: np.ndarray,
    free: np.ndarray,
    eps: float,
    J1: np.ndarray | Callable[[], np.ndarray],
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None:
    """(xdot, (lambda, mu)): the three levels' lexicographic solution by the formations' structure, and
    level 1's Lagrange multipliers at level 2 (lambda) and level 3 (mu), for L = f - lambda^T (A xdot
    - b): a row with lambda > 0, or lambda = 0 and mu > 0, is pressed against; None where the
    solution would differ from `solve_priority_augmented` (then the caller solves the general way).

    A (m, 9k), b (m,): level 1 over k formations' columns; d_min (k,): min eig(S_f S_f^T); free
    (9k,): K^-1 v, each formation's undamped eq. 21 velocity with its centroid command (plus
    circulation); J1 (k, 6, 9) (or a function giving it, called only if needed): each formation's
    shape + orientation rows S_f. C_f = [I I I] / 3 (the
    centroid) and the shape and orientation are translation invariant, so S_f C_f^T = 0 and
    K_f = [S_f; C_f] has the inverse [S_f^+, 3 C_f^T]; P_S = S^+ S and P_C = 3 C^T C are
    complementary projectors. In y = K xdot the levels read: A K^-1 y = [B_s B_c] y = b, then y_s as
    near v_s as it allows, then y_c as near v_c. With r = b - A K^-1 v, B_c = A [I; I; I] per formation
    (the sum of a row's gradients on its formation's vehicles), G_c = B_c B_c^T, P_c the projector
    off range(B_c) and H = B_s B_s^T = sum_f A_f (S_f^T S_f)^+ A_f^T:

        lambda = (P_c H P_c)^+ P_c r,    mu = G_c^+ (r - H P_c lambda),
        xdot = free + (S^T S)^+ A^T P_c lambda + [I; I; I] B_c^T mu,

    m x m algebra instead of the SVDs of (6k, 9k) and (3k, 9k) matrices. That is the exact
    (undamped) lexicographic least-squares solution, which `solve_priority_augmented` also returns
    when it damps nothing, so it is used only when no singular value falls in the damping band
    (sigma < eps): A's (eig(A A^T) > eps^2), each S_f's (d_min > eps^2, the caller's) and those of
    S N_1, bounded below through S N_1 (S N_1)^T = D^(1/2) (I - W~ W~^T) D^(1/2) (D = S S^T,
    W~ = D^(-1/2) S V_1, V_1 an orthonormal basis of A's rows; Ostrowski: each eigenvalue is at least
    min eig(D) times the matching eigenvalue of I - W~ W~^T, whose non-unit ones are
    nu = eig(V_1^T P_C V_1) = eig of G_c / 3 relative to A A^T, an m x m problem). C N_2 has only 0
    and 1/sqrt(3) as singular values (S_f C_f^T = 0, C_f C_f^T = I / 3): level 3 is never damped.

    Usually (every nu above eps^2 / d_min, so that G_c is invertible and P_c = 0) two Cholesky tests
    decide it: A A^T - eps^2 I > 0 and G_c / 3 - (eps^2 / d_min) A A^T > 0; then lambda = 0 and
    mu = G_c^-1 r, and S never enters. Otherwise the eigenvalues are computed.
    """
    m, n = A.shape
    k = n // 9
    eps2 = eps * eps
    AAT = A @ A.T
    Bc = np.add.reduce(A.reshape(m, k, 3, 3), axis=2).reshape(m, 3 * k)
    Gc = Bc @ Bc.T
    r = b - A @ free
    size = float(AAT.trace())  # |A|_F^2: zero is judged against A's size
    c = eps2 / float(d_min.min())
    if 3.0 * c * eps2 > 1e-10 * size:  # then G_c >= 3 c eps^2 I below is full rank for _psd_pinv too
        tests = np.empty((2, m, m))
        tests[0] = AAT
        tests[0].flat[:: m + 1] -= eps2  # A A^T - eps^2 I
        np.subtract(Gc, (3.0 * c) * AAT, out=tests[1])  # 3 (G_c / 3 - c A A^T)
        if _positive_definite(tests):
            mu = _solve_pd(Gc, r)
            d_c = (Bc.T @ mu).reshape(k, 1, 3)
            return free + np.broadcast_to(d_c, (k, 3, 3)).reshape(n), (np.zeros(m), mu)
    w, U = np.linalg.eigh(AAT)
    if not w[0] > eps2:
        return None  # level 1 damped (or rank deficient): the general solver decides
    T = U / np.sqrt(w)
    nu = np.linalg.eigvalsh(T.T @ Gc @ T) / 3.0
    if np.any((nu > _NU_ZERO) & (float(d_min.min()) * nu <= eps2)):
        return None  # level 2 damped in the general solver
    Gc_pinv = _psd_pinv(Gc, size)
    Pc = np.eye(m) - Gc @ Gc_pinv
    S = J1() if callable(J1) else J1
    DS = np.linalg.solve(S @ S.transpose(0, 2, 1), S)  # (k, 6, 9): D^-1 S = (S^+)^T
    Bs = A.reshape(m, k, 9).transpose(1, 0, 2) @ DS.transpose(0, 2, 1)  # (k, m, 6): A_f S_f^+
    H = (Bs @ Bs.transpose(0, 2, 1)).sum(axis=0)
    lam = _psd_pinv(Pc @ H @ Pc, size + float(H.trace())) @ (Pc @ r)
    z = Pc @ lam
    mu = Gc_pinv @ (r - H @ z)
    d_s = DS.transpose(0, 2, 1) @ (Bs.transpose(0, 2, 1) @ z)[:, :, None]  # (k, 9, 1): S^+ B_s^T P_c lambda
    d_c = (Bc.T @ mu).reshape(k, 1, 3)
    return free + d_s.reshape(n) + np.broadcast_to(d_c, (k, 3, 3)).reshape(n), (lam, mu)
