"""Formation geometry: angle wrap, ZYX rotation, formation frame, direct and inverse maps (SPEC §0-2).

x = [h1, h2, h3] are the robot positions, world ENU, m (9-vector).
q = [xf, yf, zf, d1, d2, beta, phi, theta, psi] are the formation variables, m and rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi

# Degeneracy thresholds (SPEC §3 "Recommended treatment" item 3). Below them the formation frame is
# not computed from x (it is held). sin(beta) is relative, so the test does not depend on the triangle's
# size; at sin(beta) = 0.01 one centimetre of position noise already turns a 2 m triangle's normal by
# ~0.5 rad, so a smaller threshold would only hold on to noise.
MIN_SIDE_M = 1e-3
"""d1 or d2 below this (m): two robots coincide, a_hat or b_hat is undefined."""
MIN_SIN_BETA = 1e-2
"""|a x b| / (d1 d2) below this: the robots are collinear (includes R1 at the midpoint of R2R3, l -> 0)."""
MIN_COS_THETA = 1e-2
"""|cos theta| below this: gimbal lock, phi and psi individually undefined (E_b singular)."""


def wrap_scalar(a: float) -> float:
    """`wrap_angle` for one float (rad), without the type dispatch (the controller's fast path)."""
    if -math.pi < a <= math.pi:
        return a
    r = math.pi - (math.pi - a) % TWO_PI
    # Floating-point mod can return exactly 2 pi for a tiny negative argument; keep (-pi, pi].
    return r + TWO_PI if r <= -math.pi else r


def wrap_angle(a):
    """Wrap an angle or an array of angles (rad) into (-pi, pi]: pi - mod(pi - a, 2 pi) (SPEC §0).

    Angles already in (-pi, pi] are returned unchanged: the formula would round them to multiples of
    ulp(pi) ~ 4e-16 (wrap(1e-10) would be off by 8e-8 relative).
    """
    if isinstance(a, (float, int)):
        return wrap_scalar(float(a))
    arr = np.asarray(a, dtype=float)
    r = np.pi - np.mod(np.pi - arr, TWO_PI)
    r = np.where(r <= -np.pi, r + TWO_PI, r)
    r = np.where((arr > -np.pi) & (arr <= np.pi), arr, r)
    return float(r) if r.ndim == 0 else r


def cross3(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u x v for two 3-vectors (np.cross costs ~15 us on 3-vectors; this ~1 us)."""
    u0, u1, u2 = u.tolist()
    v0, v1, v2 = v.tolist()
    return np.array([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0])


def rot_zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi) (3x3), angles in rad; columns are the body axes in world (SPEC §0)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    )


def euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    """(phi, theta, psi) in rad of R = Rz(psi) Ry(theta) Rx(phi), from its columns X, Y, Z (SPEC §1)."""
    return (
        math.atan2(R[2, 1], R[2, 2]),
        math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0])),
        math.atan2(R[1, 0], R[0, 0]),
    )


@dataclass(frozen=True)
class Frame:
    """A formation frame, world ENU: R = [X Y Z] (3x3, columns) and the unit sides a_hat, b_hat.

    `ok` is False when it was not computed from the current positions (held or default).
    """

    R: np.ndarray
    a_hat: np.ndarray
    b_hat: np.ndarray
    ok: bool = True


DEFAULT_FRAME = Frame(
    R=np.eye(3),
    a_hat=np.array([-1.0, 1.0, 0.0]) / math.sqrt(2.0),
    b_hat=np.array([-1.0, -1.0, 0.0]) / math.sqrt(2.0),
    ok=False,
)
"""Used when no valid frame was ever seen: world axes, and a right-angled triangle in the x-y plane."""


def _sides(x) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(h1, h2, h3, Pf): the three positions and their centroid, world ENU m."""
    x = np.asarray(x, dtype=float).reshape(9)
    h1, h2, h3 = x[0:3], x[3:6], x[6:9]
    return h1, h2, h3, (h1 + h2 + h3) / 3.0


def frame_is_defined(d1: float, d2: float, nu: float, s: float) -> bool:
    """True when sides d1, d2 (m), |a x b| = nu (m^2) and |a + b| = s (m) define the frame (SPEC §3.3)."""
    return d1 >= MIN_SIDE_M and d2 >= MIN_SIDE_M and nu >= MIN_SIN_BETA * d1 * d2 and s > 0.0


def measure_frame(x, held: Frame | None = None) -> Frame:
    """The formation frame of positions x (9,) world ENU m, or `held` (with ok=False) where undefined.

    X = (h1 - Pf)/|h1 - Pf|, Z = (a x b)/|a x b|, Y = Z x X (SPEC §0). a_hat and b_hat fall back to the
    held ones individually, so that a shape Jacobian stays defined when two robots coincide.
    """
    held = DEFAULT_FRAME if held is None else held
    h1, h2, h3, pf = _sides(x)
    a, b = h2 - h1, h3 - h1
    d1, d2 = math.sqrt(a @ a), math.sqrt(b @ b)
    n = cross3(a, b)
    nu = math.sqrt(n @ n)
    u = h1 - pf
    s3 = math.sqrt(u @ u)
    a_hat = a / d1 if d1 >= MIN_SIDE_M else held.a_hat
    b_hat = b / d2 if d2 >= MIN_SIDE_M else held.b_hat
    if not frame_is_defined(d1, d2, nu, s3):
        return Frame(R=held.R, a_hat=a_hat, b_hat=b_hat, ok=False)
    X = u / s3
    Z = n / nu
    Y = cross3(Z, X)
    return Frame(R=np.column_stack((X, Y, Z)), a_hat=a_hat, b_hat=b_hat, ok=True)


def formation_frame(x) -> tuple[np.ndarray, np.ndarray, bool]:
    """(Pf (3,), R (3,3), ok): centroid and formation axes [X Y Z] of x (9,), world ENU m (SPEC §0).

    ok is False for a degenerate triangle (coincident or collinear robots); R is then the identity.
    """
    _, _, _, pf = _sides(x)
    frame = measure_frame(x)
    return pf, frame.R, frame.ok


def direct_with_frame(x, frame: Frame) -> np.ndarray:
    """q = f(x) (9,) with the orientation taken from `frame` instead of from x (SPEC §1, §3.3)."""
    h1, h2, h3, pf = _sides(x)
    a, b = h2 - h1, h3 - h1
    n = cross3(a, b)
    beta = math.atan2(math.sqrt(n @ n), a @ b)
    phi, theta, psi = euler_zyx(frame.R)
    return np.array([pf[0], pf[1], pf[2], math.sqrt(a @ a), math.sqrt(b @ b), beta, phi, theta, psi])


def direct(x) -> np.ndarray:
    """Direct map q = f(x) (SPEC §1, corrects eqs. 7, 8, 12).

    x (9,) world ENU m -> q = [xf, yf, zf, d1, d2, beta, phi, theta, psi] (m, rad). For a degenerate
    triangle the orientation is that of the identity frame (0, 0, 0) and the result stays finite.
    """
    return direct_with_frame(x, measure_frame(x))


def inverse(q) -> np.ndarray:
    """Inverse map x = f^-1(q) (SPEC §2, corrects eq. 13): q (9,) m, rad -> x = [h1, h2, h3] world ENU m."""
    xf, yf, zf, d1, d2, beta, phi, theta, psi = (float(v) for v in np.asarray(q, dtype=float).reshape(9))
    cb, sb = math.cos(beta), math.sin(beta)
    two_l = math.sqrt(max(d1 * d1 + d2 * d2 + 2.0 * d1 * d2 * cb, 0.0))
    alpha = math.atan2(d2 * sb, d1 + d2 * cb)
    gamma = beta - alpha
    p1x = two_l / 3.0
    p = np.array(
        [
            [p1x, 0.0, 0.0],
            [p1x - d1 * math.cos(alpha), d1 * math.sin(alpha), 0.0],
            [p1x - d2 * math.cos(gamma), -d2 * math.sin(gamma), 0.0],
        ]
    )
    h = p @ rot_zyx(phi, theta, psi).T + np.array([xf, yf, zf])
    return h.reshape(9)
