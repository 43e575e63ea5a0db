"""Eq. 21's two tasks for k formations at once (numpy over the formations; no I/O).

`task_blocks` gives, per formation, what `ShapeOrientationTask` and `CentroidTask` give one at a
time: the rows of J(x) (SPEC §3, eq. 17; `jacobian.jacobian`) and the commands qdot_d + L (q_d - q)
(eq. 21, angles wrapped, SPEC §0), for the Euler-angle orientation error. Only where the frame is
measured from the positions (no degenerate triangle, no gimbal lock): elsewhere ``ok`` is False and
the caller uses the per-formation path, which holds the last valid frame.
"""

from __future__ import annotations

import numpy as np

from .geometry import MIN_COS_THETA, MIN_SIDE_M, MIN_SIN_BETA, wrap_angle


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise u x v of (k, 3) arrays (np.cross costs several times more on small arrays)."""
    u0, u1, u2 = u[:, 0], u[:, 1], u[:, 2]
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    return np.column_stack((u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0))


def _unit(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    return v / np.where(n > 0.0, n, 1.0)[..., None]


def task_blocks(
    x_enu: np.ndarray, q_d: np.ndarray, qdot_d: np.ndarray, lambda1: np.ndarray, lambda2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(J1 (k, 6, 9), J2 (k, 3, 9), v1 (k, 6), v2 (k, 3), ok (k,)) for positions x_enu (k, 9) world
    ENU m and references q_d, qdot_d (k, 9) in q order; lambda1 (6,), lambda2 (3,) in 1/s."""
    x = np.asarray(x_enu, dtype=float).reshape(-1, 9)
    k = len(x)
    h1, h2, h3 = x[:, 0:3], x[:, 3:6], x[:, 6:9]
    pf = (h1 + h2 + h3) / 3.0
    a, b = h2 - h1, h3 - h1
    d1 = np.sqrt((a * a).sum(axis=1))
    d2 = np.sqrt((b * b).sum(axis=1))
    n = _cross(a, b)
    nu = np.sqrt((n * n).sum(axis=1))
    u = h1 - pf
    s3 = np.sqrt((u * u).sum(axis=1))
    s = np.sqrt(((a + b) ** 2).sum(axis=1))
    X = _unit(u, s3)
    Z = _unit(n, nu)
    Y = _cross(Z, X)
    a_hat, b_hat = _unit(a, d1), _unit(b, d2)
    phi = np.arctan2(Y[:, 2], Z[:, 2])
    theta = np.arctan2(-X[:, 2], np.hypot(X[:, 0], X[:, 1]))
    psi = np.arctan2(X[:, 1], X[:, 0])
    ct, st = np.cos(theta), np.sin(theta)
    ok = (
        (d1 >= MIN_SIDE_M) & (d2 >= MIN_SIDE_M) & (nu >= MIN_SIN_BETA * d1 * d2) & (s3 > 0.0)
        & (s >= MIN_SIDE_M) & (ct >= MIN_COS_THETA)
    )  # fmt: skip
    beta = np.arctan2(nu, (a * b).sum(axis=1))
    q = np.column_stack([pf, d1, d2, beta, phi, theta, psi])

    J1 = np.zeros((k, 6, 9))
    J1[:, 0, 0:3], J1[:, 0, 3:6] = -a_hat, a_hat
    J1[:, 1, 0:3], J1[:, 1, 6:9] = -b_hat, b_hat
    g_a = -_cross(Z, a_hat) / np.where(d1 > 0, d1, 1.0)[:, None]
    g_b = _cross(Z, b_hat) / np.where(d2 > 0, d2, 1.0)[:, None]
    J1[:, 2, 0:3], J1[:, 2, 3:6], J1[:, 2, 6:9] = -(g_a + g_b), g_a, g_b
    # Body angular velocity omega_b = W xdot (SPEC §3), then the Euler rates E^-1 omega_b.
    nu_s = np.where(nu > 0, nu, 1.0)[:, None]
    s_s = np.where(s > 0, s, 1.0)[:, None]
    bY, Ya = _cross(b, Y), _cross(Y, a)
    bX, Xa = _cross(b, X), _cross(X, a)
    W = np.empty((k, 3, 9))
    W[:, 0] = np.concatenate([bY + Ya, -bY, -Ya], axis=1) / nu_s
    W[:, 1] = np.concatenate([-(bX + Xa), bX, Xa], axis=1) / nu_s
    W[:, 2] = np.concatenate([2.0 * Y, -Y, -Y], axis=1) / s_s
    cf, sf = np.cos(phi), np.sin(phi)
    ct_s = np.where(ct > 0, ct, 1.0)
    E_inv = np.zeros((k, 3, 3))
    E_inv[:, 0, 0] = 1.0
    E_inv[:, 0, 1], E_inv[:, 0, 2] = sf * st / ct_s, cf * st / ct_s
    E_inv[:, 1, 1], E_inv[:, 1, 2] = cf, -sf
    E_inv[:, 2, 1], E_inv[:, 2, 2] = sf / ct_s, cf / ct_s
    J1[:, 3:6] = E_inv @ W

    J2 = np.zeros((k, 3, 9))
    for i in range(3):
        J2[:, i, i::3] = 1.0 / 3.0

    e = np.asarray(q_d, dtype=float).reshape(k, 9) - q
    e[:, 6:9] = wrap_angle(e[:, 6:9])
    qdd = np.asarray(qdot_d, dtype=float).reshape(k, 9)
    v1 = qdd[:, 3:9] + np.asarray(lambda1, dtype=float) * e[:, 3:9]
    v2 = qdd[:, 0:3] + np.asarray(lambda2, dtype=float) * e[:, 0:3]
    return J1, J2, v1, v2, ok
