"""Rotation-error orientation (SPEC §3 item 4): the formation frame's angular velocity Jacobian,
the rotation vector of a rotation matrix, and world angular velocity from ZYX Euler rates.

Why: the Euler-angle rows of J(x) grow like 1/cos(theta) (gimbal lock at theta = +-pi/2, SPEC §3
singularities). Controlling the orientation by e_R = vee(log(R_d R_f^T)) with the world angular
velocity Jacobian J_w (omega = J_w xdot) has no such singularity: J_w is built from the frame
vectors alone. Pure numpy, world ENU, rad, rad/s.
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import Frame

# (2 h1 - h2 - h3) / 3 = d(h1 - Pf)/dx, and the selectors of a = h2 - h1, b = h3 - h1.
_I3 = np.eye(3)
_DU = np.hstack((2.0 * _I3, -_I3, -_I3)) / 3.0
_NEAR_PI_SIN = 1e-6


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x (3x3): skew(v) @ w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """vee(log(R)) (3,), rad: axis times angle in [0, pi] of the rotation matrix R (3x3).

    Accurate at both ends: for small angles from the skew part, near pi from the symmetric part
    (where the skew part vanishes and the axis is the dominant column of the symmetric part).
    """
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # sin(angle) axis
    s = math.sqrt(float(w @ w))
    c = max(-1.0, min(1.0, 0.5 * (float(np.trace(R)) - 1.0)))
    angle = math.atan2(s, c)
    if s >= _NEAR_PI_SIN:
        return (angle / s) * w
    if c > 0.0:
        return w  # angle ~ s <= 1e-6: angle / s = 1 + O(1e-12)
    # Symmetric part only: (R + R^T)/4 + I/2 = axis axis^T + O((pi - angle)^2) I; the skew part
    # would add an O(pi - angle) error.
    B = 0.25 * (R + R.T) + 0.5 * _I3
    k = int(np.argmax(np.diag(B)))
    axis = B[:, k] / math.sqrt(B[k, k])
    if float(axis @ w) < 0.0:
        axis = -axis
    return angle * axis


def angular_velocity_jacobian(x, frame: Frame) -> np.ndarray:
    """J_w (3x9): the formation frame's angular velocity omega = J_w xdot, world ENU rad/s per m/s.

    With R = [X Y Z], X = u/|u| (u = h1 - Pf), Z = n/|n| (n = a x b) and omega = X (Ydot.Z) +
    Y (Zdot.X) + Z (Xdot.Y): omega = (Y X^T - X Y^T) ndot / |n| + Z Y^T udot / |u|. Zero where the
    frame is not defined (held), so the rotation rows then ask for nothing.
    """
    if not frame.ok:
        return np.zeros((3, 9))
    x = np.asarray(x, dtype=float).reshape(9)
    h1, h2, h3 = x[0:3], x[3:6], x[6:9]
    a, b = h2 - h1, h3 - h1
    u = h1 - (h1 + h2 + h3) / 3.0
    n = np.cross(a, b)
    Sa, Sb = skew(a), skew(b)
    dn = np.hstack((Sb - Sa, -Sb, Sa))  # ndot = (a x b)dot = -[b]x adot + [a]x bdot
    X, Y, Z = frame.R[:, 0], frame.R[:, 1], frame.R[:, 2]
    spin_in_plane = (np.outer(Y, X) - np.outer(X, Y)) @ dn / np.linalg.norm(n)  # Z turning
    spin_about_z = np.outer(Z, Y) @ _DU / np.linalg.norm(u)  # X turning inside the plane
    return spin_in_plane + spin_about_z


def world_angular_velocity(euler_rad, euler_rates_rad_s) -> np.ndarray:
    """omega (3,) world rad/s of R = Rz(psi) Ry(theta) Rx(phi) turning at (phidot, thetadot, psidot):
    psidot e_z + thetadot Rz e_y + phidot Rz Ry e_x (SPEC §0 convention)."""
    _, theta, psi = (float(v) for v in euler_rad)
    dphi, dtheta, dpsi = (float(v) for v in euler_rates_rad_s)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array([cp * ct * dphi - sp * dtheta, sp * ct * dphi + cp * dtheta, dpsi - st * dphi])
