"""Mission files: TOML -> a validated, immutable `Mission` giving q_d(t), q̇_d(t), q̈_d(t) (SPEC §6)."""

from gcs_formation.mission.errors import MissionError
from gcs_formation.mission.loader import check_flyable, load_mission
from gcs_formation.mission.model import (
    AxisSignal,
    CentroidReference,
    Geofence,
    Mission,
    Orientation,
    Origin,
    Phase,
    Reference,
    Shape,
    SinusoidTerm,
)

__all__ = [
    "AxisSignal",
    "CentroidReference",
    "Geofence",
    "Mission",
    "MissionError",
    "Orientation",
    "Origin",
    "Phase",
    "Reference",
    "Shape",
    "SinusoidTerm",
    "check_flyable",
    "load_mission",
]
