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


_R1, _R2 = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross_last(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u x v over the last axis (length 3) of broadcastable arrays."""
    return u[..., _R1] * v[..., _R2] - u[..., _R2] * v[..., _R1]


# J1's rows as combinations of nine vectors per formation (`shape_jacobians`): row r, vehicle i is
# sum_j _MIX[3 r + i, j] vec_j with vec = [a_hat, b_hat, g_a, g_b, bY, Ya, bX, Xa, Y / s], where
# g_a = -(Z x a_hat) / d1, g_b = (Z x b_hat) / d2 and bY = b x Y / nu etc. (rows 3-5: the body
# angular velocity W, SPEC §3, before E^-1).
_MIX = np.zeros((18, 9))
for (_r, _i, _j), _c in {
    (0, 0, 0): -1, (0, 1, 0): 1,  # d1: [-a_hat, a_hat, 0]
    (1, 0, 1): -1, (1, 2, 1): 1,  # d2: [-b_hat, 0, b_hat]
    (2, 0, 2): -1, (2, 0, 3): -1, (2, 1, 2): 1, (2, 2, 3): 1,  # beta: [-(g_a + g_b), g_a, g_b]
    (3, 0, 4): 1, (3, 0, 5): 1, (3, 1, 4): -1, (3, 2, 5): -1,  # [bY + Ya, -bY, -Ya] / nu
    (4, 0, 6): -1, (4, 0, 7): -1, (4, 1, 6): 1, (4, 2, 7): 1,  # [-(bX + Xa), bX, Xa] / nu
    (5, 0, 8): 2, (5, 1, 8): -1, (5, 2, 8): -1,  # [2 Y, -Y, -Y] / s
}.items():  # fmt: skip
    _MIX[3 * _r + _i, _j] = _c


def shape_jacobians(x_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J1 (k, 6, 9), ok (k,)): `task_blocks`' J1 alone (the shape + orientation rows of eq. 17 for
    the Euler-angle error, d [d1, d2, beta, phi, theta, psi] / dx), in fewer numpy calls (the
    avoidance controller's engaged steps need the rows only; the commands are eq. 21's own).
    x_enu (k, 9) world ENU m; ok as in `task_blocks` (where False, J1 is not the held frame's)."""
    h = np.asarray(x_enu, dtype=float).reshape(-1, 3, 3)
    k = len(h)
    ab = h[:, 1:] - h[:, :1]  # (k, 2, 3): a = h2 - h1, b = h3 - h1
    dd = np.sqrt(np.add.reduce(ab * ab, axis=2))  # (k, 2): d1, d2
    a, b = ab[:, 0], ab[:, 1]
    u = (a + b) / -3.0  # h1 - Pf
    nX = np.stack((_cross_last(a, b), u), axis=1)  # (k, 2, 3): the normal n = a x b, and u
    nn = np.sqrt(np.add.reduce(nX * nX, axis=2))  # (k, 2): nu = |n|, |u| = s / 3
    ZX = nX / np.where(nn > 0.0, nn, 1.0)[:, :, None]  # Z, X
    Z, X = ZX[:, 0], ZX[:, 1]
    Y = _cross_last(Z, X)
    d1, d2, nu, s3 = dd[:, 0], dd[:, 1], nn[:, 0], nn[:, 1]
    s = 3.0 * s3  # |a + b|
    ct = np.hypot(X[:, 0], X[:, 1])
    ok = (
        (d1 >= MIN_SIDE_M) & (d2 >= MIN_SIDE_M) & (nu >= MIN_SIN_BETA * d1 * d2) & (s3 > 0.0)
        & (s >= MIN_SIDE_M) & (ct >= MIN_COS_THETA)
    )  # fmt: skip
    dd_s = np.where(dd > 0.0, dd, 1.0)
    hat = ab / dd_s[:, :, None]  # a_hat, b_hat
    g = _cross_last(Z[:, None, :], hat) * (np.array([-1.0, 1.0]) / dd_s)[:, :, None]  # g_a, g_b
    c4 = _cross_last(np.stack((b, Y, b, X), axis=1), np.stack((Y, a, X, a), axis=1))  # bY, Ya, bX, Xa
    c4 /= np.where(nu > 0.0, nu, 1.0)[:, None, None]
    Ys = (Y / np.where(s > 0.0, s, 1.0)[:, None])[:, None, :]
    rows = _MIX @ np.concatenate((hat, g, c4, Ys), axis=1)  # (k, 18, 3): row, vehicle
    phi = np.arctan2(Y[:, 2], Z[:, 2])
    cf, sf = np.cos(phi), np.sin(phi)
    st = -X[:, 2]
    ct_s = np.where(ct > 0.0, ct, 1.0)
    zero = np.zeros(k)
    E_inv = np.stack(
        (zero + 1.0, sf * st / ct_s, cf * st / ct_s, zero, cf, -sf, zero, sf / ct_s, cf / ct_s), axis=1
    ).reshape(k, 3, 3)
    J1 = rows.reshape(k, 6, 9)
    J1[:, 3:6] = E_inv @ J1[:, 3:6]
    return J1, ok


def body_shape_jacobians(q: np.ndarray) -> np.ndarray:
    """J1 (k, 6, 9) of `shape_jacobians` in each formation's own frame (every vehicle's columns
    rotated by R^T, R = [X Y Z]), from the formation variables q (k, 9) alone (SPEC §0-2; only d1,
    d2, beta, phi, theta enter). J1 J1^T, the Gram matrix whose smallest eigenvalue decides the
    damping (SPEC §3 item 2), is the same in either frame.

    In the frame, a = d1 (-ca, sa, 0) and b = d2 (-cg, -sg, 0) with s = |a + b|, ca = (d1 + d2 cos
    beta) / s, sa = d2 sin beta / s, cg = (d2 + d1 cos beta) / s, sg = d1 sin beta / s (R1 on the X
    axis, SPEC §0); Z x v = (-v_y, v_x, 0) for in-plane v, and b x Y, Y x a, b x X, X x a are
    multiples of Z: the rows of `shape_jacobians` written out."""
    q = np.asarray(q, dtype=float).reshape(-1, 9)
    k = len(q)
    d1, d2 = q[:, 3], q[:, 4]
    (cb, cf, ct), (sb, sf, st) = np.cos(q[:, 5:8]).T, np.sin(q[:, 5:8]).T  # beta, phi, theta
    s = np.sqrt(d1 * d1 + d2 * d2 + 2.0 * d1 * d2 * cb)
    inv_s, inv_d1, inv_d2 = 1.0 / s, 1.0 / d1, 1.0 / d2
    ca, sa = (d1 + d2 * cb) * inv_s, d2 * sb * inv_s
    cg, sg = (d2 + d1 * cb) * inv_s, d1 * sb * inv_s
    inv_sb = 1.0 / sb  # nu = d1 d2 sin(beta): d2 cg / nu = cg / (d1 sb), d2 sg / nu = d1 sa / nu = 1 / s
    zero = np.zeros(k)
    vec = np.array(  # (27, k): np.array builds it in one call, np.stack would expand each of the 27 first
        (
            -ca, sa, zero,  # a_hat
            -cg, -sg, zero,  # b_hat
            sa * inv_d1, ca * inv_d1, zero,  # g_a = -(Z x a_hat) / d1
            sg * inv_d2, -cg * inv_d2, zero,  # g_b = (Z x b_hat) / d2
            zero, zero, -cg * inv_d1 * inv_sb,  # b x Y / nu
            zero, zero, ca * inv_d2 * inv_sb,  # Y x a / nu
            zero, zero, inv_s,  # b x X / nu
            zero, zero, inv_s,  # X x a / nu
            zero, inv_s, zero,  # Y / s
        )
    ).T.reshape(k, 9, 3)  # fmt: skip
    J1 = (_MIX @ vec).reshape(k, 6, 9)
    inv_ct = 1.0 / ct
    t = st * inv_ct
    E_inv = np.array((zero + 1.0, sf * t, cf * t, zero, cf, -sf, zero, sf * inv_ct, cf * inv_ct))
    E_inv = E_inv.T.reshape(k, 3, 3)
    J1[:, 3:6] = E_inv @ J1[:, 3:6]
    return J1
