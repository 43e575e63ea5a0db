"""Strict-priority null-space solver with a damped least-squares inverse, and speed saturation (eqs. 6, 21).

Form used (the paper's eq. 6 applied recursively, with augmented projectors):

    xdot = sum_i N_{i-1} J_i^# v_i,      v_i = qdot_{i,d} + L_i q~_i,
    N_0 = I,   N_i = N_{i-1} - (J_i N_{i-1})^+ (J_i N_{i-1}),

so N_i is the orthogonal projector onto null([J_1; ...; J_i]) (the recursion holds because N_{i-1} is a
symmetric idempotent), and no task disturbs a task of higher priority: J_k N_{i-1} = 0 for k < i.
J_i^# is the damped least-squares inverse of SPEC §3 item 2; the projectors use the exact
pseudo-inverse, so they stay projectors (norm <= 1) however close to singular J_i is. For the paper's two
tasks this is exactly eq. 21: xdot = J1^# v1 + (I - J1^+ J1) J2^+ v2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .state import FormationState
from .tasks import Task

DLS_EPS = 0.1
"""sigma_min(J) below which damping starts (SPEC §3 item 2)."""
DLS_LAMBDA_MAX = 0.1
"""Damping at sigma_min = 0 (SPEC §3 item 2)."""
_PINV_RTOL = 1e-10


def dls_inverse(
    J: np.ndarray, eps: float = DLS_EPS, lambda_max: float = DLS_LAMBDA_MAX
) -> tuple[np.ndarray, float, bool]:
    """(J^#, sigma_min, damped): J^T (J J^T + lambda^2 I)^-1 with variable damping (SPEC §3 item 2).

    lambda^2 = 0 if sigma_min >= eps, else lambda_max^2 (1 - (sigma_min/eps)^2). With eps = lambda_max
    this gives ||J^#|| <= 1/eps for every J. Computed from the SVD, so a rank-deficient J is fine.
    """
    U, sig, Vt = np.linalg.svd(J, full_matrices=False)
    sigma_min = float(sig[-1]) if sig.size else 0.0
    lam2 = 0.0 if sigma_min >= eps else lambda_max**2 * (1.0 - (sigma_min / eps) ** 2)
    if lam2 == 0.0:
        inv = np.divide(1.0, sig, out=np.zeros_like(sig), where=sig > 0.0)
    else:
        inv = sig / (sig * sig + lam2)
    return (Vt.T * inv) @ U.T, sigma_min, lam2 > 0.0


def solve_priority(
    jacobians: Sequence[np.ndarray],
    commands: Sequence[np.ndarray],
    eps: float = DLS_EPS,
    lambda_max: float = DLS_LAMBDA_MAX,
) -> tuple[np.ndarray, bool]:
    """(xdot, damped): strict-priority composition of tasks given as Jacobians (m_i, n) and task
    velocities v_i (m_i,), highest priority first (module docstring). damped: some J_i^# was damped."""
    if len(jacobians) != len(commands) or not jacobians:
        raise ValueError(f"need one command per Jacobian, got {len(jacobians)} and {len(commands)}")
    n = jacobians[0].shape[1]
    N = np.eye(n)
    xdot = np.zeros(n)
    damped = False
    for J, v in zip(jacobians, commands, strict=True):
        J_inv, _, d = dls_inverse(J, eps, lambda_max)
        damped |= d
        xdot += N @ (J_inv @ v)
        JN = J @ N
        N = N - np.linalg.pinv(JN, rcond=_PINV_RTOL) @ JN
    return xdot, damped


def solve_tasks(
    tasks: Sequence[Task], state: FormationState, eps: float = DLS_EPS, lambda_max: float = DLS_LAMBDA_MAX
) -> tuple[np.ndarray, bool]:
    """(xdot (9,) world ENU m/s, damped) for `tasks` in priority order at `state`."""
    return solve_priority(
        [t.jacobian(state) for t in tasks], [t.command(state) for t in tasks], eps, lambda_max
    )


def saturate(xdot, max_speed_m_s: float | None) -> tuple[np.ndarray, bool]:
    """(xdot, saturated): scale the whole xdot (9,) m/s by one factor so that the fastest vehicle's 3D
    speed is at most max_speed_m_s. One factor keeps the direction, hence the priority structure and the
    task decoupling (only the speed along the path changes). None means no limit."""
    xdot = np.asarray(xdot, dtype=float).reshape(9)
    if max_speed_m_s is None:
        return xdot, False
    v = xdot.tolist()
    fastest = math.sqrt(max(sum(c * c for c in v[i : i + 3]) for i in (0, 3, 6)))
    if fastest <= max_speed_m_s:
        return xdot, False
    return xdot * (max_speed_m_s / fastest), True


def solve_priority_augmented(
    jacobians: Sequence[np.ndarray],
    commands: Sequence[np.ndarray],
    eps: float = DLS_EPS,
    lambda_max: float = DLS_LAMBDA_MAX,
) -> tuple[np.ndarray, tuple[bool, ...], tuple[np.ndarray, ...]]:
    """(xdot, damped per level, projectors N_1..N_L): strict priority in the projected-Jacobian form
    (Siciliano & Slotine 1991; the recursive form of eq. 6 with augmented projectors, as eq. 21):

        xdot_0 = 0,  N_0 = I,
        xdot_i = xdot_{i-1} + (J_i N_{i-1})^# (v_i - J_i xdot_{i-1}),
        N_i    = N_{i-1} - (J_i N_{i-1})^+ (J_i N_{i-1})      (projector onto null([J_1; ...; J_i])).

    Unlike `solve_priority` (each task inverted alone, then projected), level i is solved for what
    the higher levels left of it, on the directions they left free: it is the lexicographic
    least-squares solution, so adding a task that the solution already meets changes nothing
    (what makes the switching-on of an inequality task continuous, see `avoidance`). For tasks with
    J_i J_k^T = 0 (the paper's two) both forms agree, up to rounding.

    ^# damps each singular value on its own (Maciejewski & Klein 1988; SPEC §3 item 2's profile per
    singular value): sigma / (sigma^2 + lambda_k^2), lambda_k^2 = lambda_max^2 (1 - (sigma/eps)^2) for
    sigma < eps, else 0. Directions a higher level has taken (sigma = 0 up to rounding) get ~0;
    well-conditioned ones stay exact even when J_i N_{i-1} has lost rank. damped[i]: some singular value
    of J_i N_{i-1} lay in (1e-10 max|J_i|, eps). Levels with no rows (shape (0, n)) are skipped.
    """
    if len(jacobians) != len(commands) or not jacobians:
        raise ValueError(f"need one command per Jacobian, got {len(jacobians)} and {len(commands)}")
    n = np.asarray(jacobians[0]).shape[1]
    N = np.eye(n)
    identity = True  # N is still I (no rows yet): J N = J
    xdot = np.zeros(n)
    damped: list[bool] = []
    projectors: list[np.ndarray] = []
    for J, v in zip(jacobians, commands, strict=True):
        J = np.asarray(J, dtype=float)
        if J.shape[0] == 0:
            damped.append(False)
            projectors.append(N.copy())
            continue
        JN = J if identity else J @ N
        U, sig, Vt = np.linalg.svd(JN, full_matrices=False)
        floor = _PINV_RTOL * float(np.abs(J).max())  # relative to J: J N ~ 1e-16 J is rank 0
        small = sig < eps
        lam2 = np.where(small, lambda_max**2 * (1.0 - (sig / eps) ** 2), 0.0)
        inv = np.divide(sig, sig * sig + lam2, out=np.zeros_like(sig), where=sig > floor)  # 0: absent
        damped.append(bool(np.any(small & (sig > floor) & (lam2 > 0.0))))
        residual = np.asarray(v, dtype=float) - J @ xdot
        xdot = xdot + (Vt.T * inv) @ (U.T @ residual)
        # The row space of J N, put back inside range(N): a singular vector of a small singular value is
        # accurate only to ~1e-16 / sigma, and a leak out of range(N) would let lower levels disturb
        # this one's superiors (measured 1e-7 m/s on level 1 with 16 rows before).
        keep = Vt[sig > floor] @ N
        N = N - keep.T @ keep
        identity = False
        projectors.append(N)
    return xdot, tuple(damped), tuple(projectors)
