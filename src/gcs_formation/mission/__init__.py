"""Mission files: TOML -> a validated, immutable `Mission` giving q_d(t), q̇_d(t), q̈_d(t) (SPEC §6);
several formations, obstacles and the minimum separation: `load_plan` -> `MissionPlan`."""

from gcs_formation.mission.errors import MissionError
from gcs_formation.mission.loader import check_flyable, load_flight_plan, load_mission, load_plan, plan_of
from gcs_formation.mission.model import (
    AxisSignal,
    CentroidReference,
    CrossApproach,
    CylinderObstacle,
    Geofence,
    Mission,
    MissionPlan,
    Obstacle,
    Orientation,
    Origin,
    Phase,
    Reference,
    Shape,
    SinusoidTerm,
    SphereObstacle,
)

__all__ = [
    "AxisSignal",
    "CentroidReference",
    "CrossApproach",
    "CylinderObstacle",
    "Geofence",
    "Mission",
    "MissionError",
    "MissionPlan",
    "Obstacle",
    "Orientation",
    "Origin",
    "Phase",
    "Reference",
    "Shape",
    "SinusoidTerm",
    "SphereObstacle",
    "check_flyable",
    "load_flight_plan",
    "load_mission",
    "load_plan",
    "plan_of",
]
