"""The measured formation at one instant: positions, frame (measured or held), q = f(x) and J(x)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .geometry import MIN_COS_THETA, Frame, direct_with_frame, measure_frame
from .jacobian import jacobian


@dataclass(frozen=True)
class FormationState:
    """Positions x (9,) world ENU m, their frame, q = f(x) (9,) m/rad; J (9x9) computed on first use."""

    x: np.ndarray
    frame: Frame
    q: np.ndarray

    @property
    def gimbal_lock(self) -> bool:
        """|cos theta| below MIN_COS_THETA: phi and psi individually undefined (SPEC §3 singularities)."""
        return math.cos(self.q[7]) < MIN_COS_THETA

    @property
    def degenerate(self) -> bool:
        """Frame held (coincident or collinear robots, l -> 0) or gimbal lock."""
        return (not self.frame.ok) or self.gimbal_lock

    @cached_property
    def J(self) -> np.ndarray:
        """Analytic J(x) = dq/dx (9x9), bounded on the singular set (see `jacobian.jacobian`)."""
        return jacobian(self.x, self.frame)


def formation_state(x, held: Frame | None = None) -> FormationState:
    """Measure x (9,) world ENU m; where the frame is undefined use `held` (SPEC §3 item 3)."""
    x = np.asarray(x, dtype=float).reshape(9)
    frame = measure_frame(x, held)
    return FormationState(x=x, frame=frame, q=direct_with_frame(x, frame))
