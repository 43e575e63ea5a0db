"""The paper's null-space formation controller (eq. 21): task 1 shape+orientation, task 2 centroid.

    xdot_d = J1^# (qdot_1d + L1 q~1) + (I9 - J1^# J1) J2^+ (qdot_2d + L2 q~2)          (SPEC §4)

Fast path (used whenever the triangle is non-degenerate and J1 is far enough from singular that the
damping is off): SPEC §4 gives J1 J2^T = 0, so J2^+ = [I3; I3; I3] and the projection leaves the centroid
command unchanged; and J1^+ is the last six columns of J^-1 = d(f^-1)/dq, because those columns sum to
zero over the robots (they lie in the row space of J1) and J1 times them is I6. So J1^+ v1 is the
directional derivative of the inverse map (SPEC §2) along v1: each robot moves by
R (dp_i + omega_b x p_i), with p_i its position in the formation frame, dp_i the change of p_i with the
shape rates and omega_b = E_b [phidot, thetadot, psidot] the body angular velocity. It is evaluated with
scalar maths, no matrices. The damping is off when sigma_min(J1) >= eps, which the fast path proves with
sigma_min(J1) = 1/||J1^+||_2 >= 1/||J1^+||_F; where that bound is not enough, or the frame is
degenerate, the step goes through the general solver of `priority` (exactly the same formula).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import MIN_COS_THETA, MIN_SIDE_M, MIN_SIN_BETA, Frame, wrap_angle, wrap_scalar
from .priority import DLS_EPS, DLS_LAMBDA_MAX, saturate, solve_tasks
from .state import formation_state
from .tasks import CentroidTask, ShapeOrientationTask, ShapeRotationTask

ORIENTATION_ERRORS = ("euler", "rotation")
"""Task 1's orientation error: wrapped ZYX Euler angles (eq. 21 as printed, SPEC §4) or the rotation
vector vee(log(R_d R_f^T)) with the angular velocity Jacobian (SPEC §3 item 4, no gimbal lock)."""


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One controller step.

    xdot_d: (9,) commanded velocities [v1, v2, v3], world ENU m/s, after saturation.
    q: (9,) measured formation variables f(x) (m, rad); orientation from the held frame if degenerate.
    error: (9,) q_d - q in q order, phi/theta/psi wrapped into (-pi, pi].
    degenerate: the triangle is degenerate (coincident or collinear robots, R1 at the midpoint of R2R3)
        so the last valid frame was held, or theta is within MIN_COS_THETA of +-pi/2 (gimbal lock).
    saturated: xdot_d was scaled down to the speed limit.
    damped: the damped least-squares inverse was active (sigma_min(J1) < eps).
    speed_scale: the factor the saturation applied (1.0 when not saturated).
    """

    xdot_d: np.ndarray
    q: np.ndarray
    error: np.ndarray
    degenerate: bool
    saturated: bool
    damped: bool = False
    speed_scale: float = 1.0


def _vector9(v, name: str) -> list[float]:
    """v as a list of 9 floats, or ValueError naming the argument."""
    out = v.tolist() if isinstance(v, np.ndarray) else list(v)
    if len(out) != 9:
        raise ValueError(f"{name} must have 9 entries, got shape {np.shape(v)}")
    return out


class NullSpaceController:
    """Eq. 21 with gains lambda1 (6,) for [d1, d2, beta, phi, theta, psi] and lambda2 (3,) for the
    centroid, in 1/s, and an optional speed limit max_speed_m_s for the fastest vehicle (m/s).
    orientation_error "rotation" runs task 1 on the rotation error instead (SPEC §3 item 4; its
    three orientation gains must be equal), always through the general solver.

    The object keeps the last valid formation frame, held while the triangle is degenerate (SPEC §3
    item 3). eps and lambda_max are the variable-damping parameters of SPEC §3 item 2.
    """

    def __init__(
        self,
        lambda1,
        lambda2,
        max_speed_m_s: float | None = None,
        eps: float = DLS_EPS,
        lambda_max: float = DLS_LAMBDA_MAX,
        orientation_error: str = "euler",
    ) -> None:
        if orientation_error not in ORIENTATION_ERRORS:
            raise ValueError(
                f"orientation_error must be one of {ORIENTATION_ERRORS}, got {orientation_error!r}"
            )
        self.orientation_error = orientation_error
        self.task1 = (ShapeRotationTask if orientation_error == "rotation" else ShapeOrientationTask)(lambda1)
        self.task2 = CentroidTask(lambda2)
        if max_speed_m_s is not None and not (max_speed_m_s > 0 and math.isfinite(max_speed_m_s)):
            raise ValueError(f"max_speed_m_s must be a positive number of m/s, got {max_speed_m_s!r}")
        self.max_speed_m_s = None if max_speed_m_s is None else float(max_speed_m_s)
        self._eps = float(eps)
        self._lambda_max = float(lambda_max)
        # The fast path reads the gains as floats, so the arrays are frozen to keep the two in step.
        self.task1.gain.flags.writeable = False
        self.task2.gain.flags.writeable = False
        self._l1 = self.task1.gain.tolist()
        self._l2 = self.task2.gain.tolist()
        self._fro2_max = 1.0 / (self._eps * self._eps) if self._eps > 0 else math.inf
        self._held: tuple[float, ...] | None = None  # X, Y, Z, a_hat, b_hat of the last valid frame

    @property
    def eps(self) -> float:
        """sigma_min(J1) below which the damping starts (SPEC §3 item 2); fixed at construction."""
        return self._eps

    @property
    def lambda_max(self) -> float:
        """Damping at sigma_min = 0 (SPEC §3 item 2); fixed at construction."""
        return self._lambda_max

    @property
    def held_frame(self) -> Frame | None:
        """The last valid formation frame (world ENU), or None if none was seen yet."""
        if self._held is None:
            return None
        h = self._held
        R = np.array([h[0:3], h[3:6], h[6:9]]).T
        return Frame(R=R, a_hat=np.array(h[9:12]), b_hat=np.array(h[12:15]), ok=False)

    def reset(self) -> None:
        """Forget the held frame."""
        self._held = None

    def step(self, x_enu, q_d, qdot_d) -> ControlOutput:
        """One step of eq. 21: positions x_enu (9,) world ENU m, references q_d (9,) m/rad and
        qdot_d (9,) m/s, rad/s in q order -> ControlOutput (velocities world ENU m/s)."""
        x = _vector9(x_enu, "x_enu")
        qd = _vector9(q_d, "q_d")
        qdd = _vector9(qdot_d, "qdot_d")
        if not math.isfinite(sum(x) + sum(qd) + sum(qdd)):
            raise ValueError(f"non-finite input: x_enu={x}, q_d={qd}, qdot_d={qdd}")
        out = self._fast_step(x, qd, qdd) if self.orientation_error == "euler" else None
        return out if out is not None else self._general_step(x, qd, qdd)

    def _general_step(self, x: list[float], qd: list[float], qdd: list[float]) -> ControlOutput:
        """Eq. 21 through the general priority solver, with the held frame where degenerate."""
        state = formation_state(np.array(x), self.held_frame)
        if state.frame.ok:
            f = state.frame
            self._held = (*f.R.T.reshape(9).tolist(), *f.a_hat.tolist(), *f.b_hat.tolist())
        self.task1.set_target(qd[3:9], qdd[3:9])
        self.task2.set_target(qd[0:3], qdd[0:3])
        xdot_free, damped = solve_tasks([self.task1, self.task2], state, self._eps, self._lambda_max)
        xdot, saturated = saturate(xdot_free, self.max_speed_m_s)
        scale = float(np.linalg.norm(xdot) / np.linalg.norm(xdot_free)) if saturated else 1.0
        error = np.array(qd) - state.q  # reported in q order whichever orientation error drives task 1
        error[6:9] = wrap_angle(error[6:9])
        return ControlOutput(xdot, state.q, error, state.degenerate, saturated, damped, scale)

    def _fast_step(self, x: list[float], qd: list[float], qdd: list[float]) -> ControlOutput | None:
        """Eq. 21 in closed form (module docstring), or None when the general solver must decide."""
        x1, y1, z1, x2, y2, z2, x3, y3, z3 = x
        ax, ay, az = x2 - x1, y2 - y1, z2 - z1
        bx, by, bz = x3 - x1, y3 - y1, z3 - z1
        d1 = math.sqrt(ax * ax + ay * ay + az * az)
        d2 = math.sqrt(bx * bx + by * by + bz * bz)
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        nu = math.sqrt(nx * nx + ny * ny + nz * nz)
        pfx, pfy, pfz = (x1 + x2 + x3) / 3.0, (y1 + y2 + y3) / 3.0, (z1 + z2 + z3) / 3.0
        ux, uy, uz = x1 - pfx, y1 - pfy, z1 - pfz
        r1 = math.sqrt(ux * ux + uy * uy + uz * uz)  # |h1 - Pf| = 2l/3
        if d1 < MIN_SIDE_M or d2 < MIN_SIDE_M or nu < MIN_SIN_BETA * d1 * d2 or r1 <= 0.0:
            return None
        Xx, Xy, Xz = ux / r1, uy / r1, uz / r1
        Zx, Zy, Zz = nx / nu, ny / nu, nz / nu
        Yx, Yy, Yz = Zy * Xz - Zz * Xy, Zz * Xx - Zx * Xz, Zx * Xy - Zy * Xx
        ct = math.sqrt(Xx * Xx + Xy * Xy)  # cos(theta) >= 0 since theta is in [-pi/2, pi/2]
        if ct < MIN_COS_THETA:
            return None
        st = -Xz
        ab = ax * bx + ay * by + az * bz
        beta = math.atan2(nu, ab)
        phi = math.atan2(Yz, Zz)
        theta = math.atan2(st, ct)
        psi = math.atan2(Xy, Xx)
        cf, sf = math.cos(phi), math.sin(phi)
        q = [pfx, pfy, pfz, d1, d2, beta, phi, theta, psi]

        # Errors (SPEC §0) and task velocities v = qdot_d + L q~.
        e = [qd[0] - pfx, qd[1] - pfy, qd[2] - pfz, qd[3] - d1, qd[4] - d2, qd[5] - beta,
             wrap_scalar(qd[6] - phi), wrap_scalar(qd[7] - theta), wrap_scalar(qd[8] - psi)]  # fmt: skip
        l1, l2 = self._l1, self._l2
        vcx, vcy, vcz = qdd[0] + l2[0] * e[0], qdd[1] + l2[1] * e[1], qdd[2] + l2[2] * e[2]
        vd1, vd2, vb = qdd[3] + l1[0] * e[3], qdd[4] + l1[1] * e[4], qdd[5] + l1[2] * e[5]
        vf, vt, vp = qdd[6] + l1[3] * e[6], qdd[7] + l1[4] * e[7], qdd[8] + l1[5] * e[8]

        # Formation-frame (body) coordinates: p1 = (r1, 0), p2 = p1 + d1(-ca, sa), p3 = p1 + d2(-cg, -sg).
        ca, sa = -(Xx * ax + Xy * ay + Xz * az) / d1, (Yx * ax + Yy * ay + Yz * az) / d1
        cg, sg = -(Xx * bx + Xy * by + Xz * bz) / d2, -(Yx * bx + Yy * by + Yz * bz) / d2
        p2x, p2y = r1 - d1 * ca, d1 * sa
        p3x, p3y = r1 - d2 * cg, -d2 * sg
        # Partial derivatives of s = |a + b| = 2l and alpha (SPEC §2) w.r.t. (d1, d2, beta).
        s = 3.0 * r1
        cb, sb = ab / (d1 * d2), nu / (d1 * d2)
        ss = s * s
        S1, S2, Sb = (d1 + d2 * cb) / s, (d2 + d1 * cb) / s, -d1 * d2 * sb / s
        A1, A2, Ab = -d2 * sb / ss, d1 * sb / ss, d2 * (d1 * cb + d2) / ss

        # Frobenius bound: sum over the 6 columns of J1^+ of the squared column norms (R is a rotation).
        fro2 = 0.0
        for t1, t2, tb in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
            dsx = (S1 * t1 + S2 * t2 + Sb * tb) / 3.0
            da = A1 * t1 + A2 * t2 + Ab * tb
            dg = tb - da
            q2x, q2y = dsx - t1 * ca + d1 * da * sa, t1 * sa + d1 * da * ca
            q3x, q3y = dsx - t2 * cg + d2 * dg * sg, -t2 * sg - d2 * dg * cg
            fro2 += dsx * dsx + q2x * q2x + q2y * q2y + q3x * q3x + q3y * q3y
        # Rotation columns: sum_i |E_b v x p_i|^2 = v' E_b' I E_b v with I the planar inertia of the p_i,
        # whose largest eigenvalue is sum |p_i|^2, and ||E_b||^2 = 1 + |sin theta|.
        fro2 += (1.0 + abs(st)) * (r1 * r1 + p2x * p2x + p3x * p3x + p2y * p2y + p3y * p3y)
        if fro2 > self._fro2_max:
            return None

        self._held = (
            Xx,
            Xy,
            Xz,
            Yx,
            Yy,
            Yz,
            Zx,
            Zy,
            Zz,
            ax / d1,
            ay / d1,
            az / d1,
            bx / d2,
            by / d2,
            bz / d2,
        )

        # J1^+ v1: shape part dp_i, rotation part omega_b x p_i, in body coordinates.
        dsx = (S1 * vd1 + S2 * vd2 + Sb * vb) / 3.0
        da = A1 * vd1 + A2 * vd2 + Ab * vb
        dg = vb - da
        wx = vf - st * vp
        wy = cf * vt + sf * ct * vp
        wz = -sf * vt + cf * ct * vp
        u1x, u1y, u1z = dsx, wz * r1, -wy * r1
        u2x = dsx - vd1 * ca + d1 * da * sa - wz * p2y
        u2y = vd1 * sa + d1 * da * ca + wz * p2x
        u2z = wx * p2y - wy * p2x
        u3x = dsx - vd2 * cg + d2 * dg * sg - wz * p3y
        u3y = -vd2 * sg - d2 * dg * cg + wz * p3x
        u3z = wx * p3y - wy * p3x
        xdot = [
            Xx * u1x + Yx * u1y + Zx * u1z + vcx,
            Xy * u1x + Yy * u1y + Zy * u1z + vcy,
            Xz * u1x + Yz * u1y + Zz * u1z + vcz,
            Xx * u2x + Yx * u2y + Zx * u2z + vcx,
            Xy * u2x + Yy * u2y + Zy * u2z + vcy,
            Xz * u2x + Yz * u2y + Zz * u2z + vcz,
            Xx * u3x + Yx * u3y + Zx * u3z + vcx,
            Xy * u3x + Yy * u3y + Zy * u3z + vcy,
            Xz * u3x + Yz * u3y + Zz * u3z + vcz,
        ]
        saturated, k = False, 1.0
        vmax = self.max_speed_m_s
        if vmax is not None:
            fastest2 = max(
                xdot[0] * xdot[0] + xdot[1] * xdot[1] + xdot[2] * xdot[2],
                xdot[3] * xdot[3] + xdot[4] * xdot[4] + xdot[5] * xdot[5],
                xdot[6] * xdot[6] + xdot[7] * xdot[7] + xdot[8] * xdot[8],
            )
            if fastest2 > vmax * vmax:
                k = vmax / math.sqrt(fastest2)
                xdot = [k * c for c in xdot]
                saturated = True
        return ControlOutput(np.array(xdot), np.array(q), np.array(e), False, saturated, False, k)
