"""Analytic formation Jacobian J(x) = dq/dx (9x9, rows in q order, columns in x order; SPEC §3, eq. 17)."""

from __future__ import annotations

import math

import numpy as np

from .geometry import MIN_COS_THETA, MIN_SIDE_M, MIN_SIN_BETA, Frame, cross3, euler_zyx, measure_frame


def _norm(v: np.ndarray) -> float:
    return math.sqrt(v @ v)


def jacobian(x, frame: Frame | None = None) -> np.ndarray:
    """J(x) = dq/dx (9x9) for positions x (9,) world ENU m; rows [xf..psi], units 1 and rad/m.

    `frame` is the formation frame to use (default: measured from x). On the singular set of SPEC §3 the
    entries are kept finite: the frame (and a_hat, b_hat) are the held ones carried by `frame`, and
    |a x b|, |a + b| and cos(theta) are floored at the degeneracy thresholds of `geometry`, so J is
    bounded and the damped inverse of `priority` decides what to do with it.
    """
    x = np.asarray(x, dtype=float).reshape(9)
    if frame is None:
        frame = measure_frame(x)
    h1, h2, h3 = x[0:3], x[3:6], x[6:9]
    a, b = h2 - h1, h3 - h1
    d1 = max(math.sqrt(a @ a), MIN_SIDE_M)
    d2 = max(math.sqrt(b @ b), MIN_SIDE_M)
    nu = max(_norm(cross3(a, b)), MIN_SIN_BETA * d1 * d2)
    s = max(_norm(a + b), MIN_SIDE_M)
    X, Y, Z = frame.R[:, 0], frame.R[:, 1], frame.R[:, 2]
    a_hat, b_hat = frame.a_hat, frame.b_hat
    zero = np.zeros(3)

    J = np.empty((9, 9))
    J[0:3] = np.hstack([np.eye(3), np.eye(3), np.eye(3)]) / 3.0
    J[3] = np.concatenate([-a_hat, a_hat, zero])
    J[4] = np.concatenate([-b_hat, zero, b_hat])
    g_a = -cross3(Z, a_hat) / d1
    g_b = cross3(Z, b_hat) / d2
    J[5] = np.concatenate([-(g_a + g_b), g_a, g_b])

    # Body angular velocity of the frame, omega_b = W xdot, from omega_x = -Y.Zdot, omega_y = X.Zdot,
    # omega_z = Y.Xdot (SPEC §3).
    bY, Ya = cross3(b, Y), cross3(Y, a)
    bX, Xa = cross3(b, X), cross3(X, a)
    W = np.array(
        [
            np.concatenate([bY + Ya, -bY, -Ya]) / nu,
            np.concatenate([-(bX + Xa), bX, Xa]) / nu,
            np.concatenate([2.0 * Y, -Y, -Y]) / s,
        ]
    )
    phi, theta, _ = euler_zyx(frame.R)
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    ct = math.copysign(max(abs(ct), MIN_COS_THETA), ct)
    E_inv = np.array([[1.0, sf * st / ct, cf * st / ct], [0.0, cf, -sf], [0.0, sf / ct, cf / ct]])
    J[6:9] = E_inv @ W
    return J
