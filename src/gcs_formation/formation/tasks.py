"""Formation tasks as small objects (mink/pink style): a target, an error, a Jacobian, a command.

A task is anything with `dim`, `jacobian(state) -> (dim, 9)` and `command(state) -> (dim,)`, where the
command is the task-space velocity qdot_d + L * error of eq. 4/5 (L = diag(gain), 1/s).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .geometry import rot_zyx, wrap_angle
from .rotation import angular_velocity_jacobian, rotation_vector, world_angular_velocity
from .state import FormationState


class Task(Protocol):
    """What the priority solver needs from a task."""

    dim: int

    def jacobian(self, state: FormationState) -> np.ndarray: ...

    def command(self, state: FormationState) -> np.ndarray: ...


class FormationTask:
    """A task on a contiguous block q[rows] of the formation variables, with some entries wrapped angles.

    gain: per-component gain (1/s), scalar or (dim,). Targets: set_target(q_d, qdot_d) with the block's
    values (m, rad and m/s, rad/s); they default to "hold still at zero".
    """

    rows: slice = slice(0, 0)
    angle_mask: tuple[bool, ...] = ()
    name = "task"

    def __init__(self, gain) -> None:
        self.dim = self.rows.stop - self.rows.start
        g = np.asarray(gain, dtype=float)
        if g.shape not in ((), (1,), (self.dim,)):
            raise ValueError(
                f"{self.name} gain must be a number or {self.dim} numbers (1/s), got shape {g.shape}"
            )
        self.gain = np.broadcast_to(g, (self.dim,)).copy()
        if np.any(self.gain < 0) or not np.all(np.isfinite(self.gain)):
            raise ValueError(f"{self.name} gain must be finite and >= 0 (1/s), got {self.gain.tolist()}")
        self._angles = np.array(self.angle_mask, dtype=bool)
        self.q_d = np.zeros(self.dim)
        self.qdot_d = np.zeros(self.dim)

    def set_target(self, q_d, qdot_d=None) -> None:
        """Desired block value (m, rad) and its feed-forward rate (m/s, rad/s; default 0)."""
        self.q_d = np.asarray(q_d, dtype=float).reshape(self.dim)
        self.qdot_d = np.zeros(self.dim) if qdot_d is None else np.asarray(qdot_d, float).reshape(self.dim)

    def error(self, state: FormationState) -> np.ndarray:
        """q_d - q on this block, angle entries wrapped into (-pi, pi] (SPEC §0)."""
        e = self.q_d - state.q[self.rows]
        if self._angles.any():
            e[self._angles] = wrap_angle(e[self._angles])
        return e

    def jacobian(self, state: FormationState) -> np.ndarray:
        """The block's rows of J(x), (dim, 9)."""
        return state.J[self.rows]

    def command(self, state: FormationState) -> np.ndarray:
        """Task-space velocity qdot_d + L * (q_d - q) (eq. 21)."""
        return self.qdot_d + self.gain * self.error(state)


class ShapeOrientationTask(FormationTask):
    """Task 1: q1 = [d1, d2, beta, phi, theta, psi] = q[3:9]; phi, theta, psi wrapped (SPEC §0, §4)."""

    rows = slice(3, 9)
    angle_mask = (False, False, False, True, True, True)
    name = "shape/orientation task"


class CentroidTask(FormationTask):
    """Task 2: q2 = [xf, yf, zf] = q[0:3], world ENU m (SPEC §0, §4)."""

    rows = slice(0, 3)
    angle_mask = (False, False, False)
    name = "centroid task"


class ShapeRotationTask(FormationTask):
    """Task 1 with the orientation as a rotation error (SPEC §3 item 4), no gimbal lock.

    Rows: [d1, d2, beta] of J(x), then the frame's world angular velocity Jacobian J_w (3x9).
    Error: [d1_d - d1, d2_d - d2, beta_d - beta, vee(log(R_d R_f^T))] (m, m, rad, world rad);
    command: [shape rates + L e_shape, omega_d + lambda e_R]. Targets are given as for
    ShapeOrientationTask (Euler angles and rates, rad, rad/s). The rotation gain is one number
    (the last three gains must be equal): a rotation error has no Euler components to weight.
    """

    rows = slice(3, 9)
    angle_mask = (False, False, False, True, True, True)
    name = "shape/rotation task"

    def __init__(self, gain) -> None:
        super().__init__(gain)
        if not np.all(self.gain[3:] == self.gain[3]):
            raise ValueError(
                f"{self.name}: the orientation gains must be equal (one rotation gain, 1/s), "
                f"got {self.gain[3:].tolist()}"
            )
        self._R_d = np.eye(3)
        self._omega_d = np.zeros(3)

    def set_target(self, q_d, qdot_d=None) -> None:
        """[d1, d2, beta, phi, theta, psi] (m, rad) and their rates (m/s, rad/s; default 0)."""
        super().set_target(q_d, qdot_d)
        self._R_d = rot_zyx(*self.q_d[3:6])
        self._omega_d = world_angular_velocity(self.q_d[3:6], self.qdot_d[3:6])

    def error(self, state: FormationState) -> np.ndarray:
        """[shape error (m, m, rad), rotation vector of R_d R_f^T (world, rad)]."""
        e_shape = self.q_d[0:3] - state.q[3:6]
        return np.concatenate((e_shape, rotation_vector(self._R_d @ state.frame.R.T)))

    def jacobian(self, state: FormationState) -> np.ndarray:
        """[J rows d1, d2, beta; J_w] (6x9)."""
        return np.vstack((state.J[3:6], angular_velocity_jacobian(state.x, state.frame)))

    def command(self, state: FormationState) -> np.ndarray:
        """[shape rates, omega_d] + L * error (1/s)."""
        rates = np.concatenate((self.qdot_d[0:3], self._omega_d))
        return rates + self.gain * self.error(state)
