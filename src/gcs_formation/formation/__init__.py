"""Null-space formation control of three robots: pure numpy, no I/O (SPEC §0-4).

from gcs_formation.formation import NullSpaceController, ControlOutput, direct, inverse, jacobian, wrap_angle
"""

from .controller import ControlOutput, NullSpaceController
from .geometry import Frame, direct, formation_frame, inverse, rot_zyx, wrap_angle
from .jacobian import jacobian
from .priority import dls_inverse, saturate, solve_priority, solve_tasks
from .state import FormationState, formation_state
from .tasks import CentroidTask, ShapeOrientationTask, ShapeRotationTask, Task

__all__ = [
    "CentroidTask",
    "ControlOutput",
    "FormationState",
    "Frame",
    "NullSpaceController",
    "ShapeOrientationTask",
    "ShapeRotationTask",
    "Task",
    "direct",
    "dls_inverse",
    "formation_frame",
    "formation_state",
    "inverse",
    "jacobian",
    "rot_zyx",
    "saturate",
    "solve_priority",
    "solve_tasks",
    "wrap_angle",
]
