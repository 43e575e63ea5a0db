"""The validated, immutable mission: phases and the reference q_d(t), q̇_d(t), q̈_d(t) (SPEC §6).

q order is SPEC §0's `[xf, yf, zf, d1, d2, beta, phi, theta, psi]` (m, rad); world frame ENU.
Time `t_s` is mission time in seconds from the start of phase 0, for every phase.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np

from gcs_formation.formation import inverse
from gcs_formation.mission.errors import MissionError


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class SinusoidTerm:
    """`amplitude_m * sin(omega_rad_s * t + phase_rad)` (or `cos` when kind == "cos"), t in mission s."""

    amplitude_m: float
    omega_rad_s: float
    phase_rad: float = 0.0
    kind: Literal["sin", "cos"] = "sin"

    def evaluate(self, t_s: float | np.ndarray) -> tuple:
        """Value (m), first (m/s) and second (m/s²) time derivatives, exact."""
        a, w = self.amplitude_m, self.omega_rad_s
        arg = w * np.asarray(t_s, dtype=float) + self.phase_rad
        s, c = np.sin(arg), np.cos(arg)
        if self.kind == "sin":
            return a * s, a * w * c, -a * w * w * s
        return a * c, -a * w * s, -a * w * w * c


@dataclass(frozen=True)
class AxisSignal:
    """One centroid axis: a constant plus a sum of sinusoids of mission time."""

    constant_m: float
    terms: tuple[SinusoidTerm, ...] = ()

    def evaluate(self, t_s: float | np.ndarray) -> tuple:
        """Value (m), first (m/s) and second (m/s²) derivatives at mission time t_s (scalar or array)."""
        t = np.asarray(t_s, dtype=float)
        v = np.full(t.shape, self.constant_m)
        dv = np.zeros(t.shape)
        ddv = np.zeros(t.shape)
        for term in self.terms:
            tv, tdv, tddv = term.evaluate(t)
            v = v + tv
            dv = dv + tdv
            ddv = ddv + tddv
        return v, dv, ddv


@dataclass(frozen=True)
class CentroidReference:
    """Centroid reference P_f,d(t) in world ENU, one signal per axis."""

    x: AxisSignal
    y: AxisSignal
    z: AxisSignal

    def evaluate(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (m), velocity (m/s), acceleration (m/s²); each (3,) for scalar t, (3, N) for arrays."""
        ax = [s.evaluate(t_s) for s in (self.x, self.y, self.z)]
        return tuple(np.array([a[k] for a in ax]) for k in range(3))  # type: ignore[return-value]


@dataclass(frozen=True)
class Shape:
    """Shape task reference S_f = [d1, d2, beta]: |R1R2| (m), |R1R3| (m), angle R2R1R3 (rad)."""

    d1_m: float
    d2_m: float
    beta_rad: float


@dataclass(frozen=True)
class Orientation:
    """Orientation reference: ZYX roll phi, pitch theta, yaw psi of R_f = Rz(psi)Ry(theta)Rx(phi), rad."""

    phi_rad: float
    theta_rad: float
    psi_rad: float


@dataclass(frozen=True)
class Phase:
    """One mission phase, active on [start_s, next phase's start_s) (right-continuous switch)."""

    name: str
    start_s: float
    centroid: CentroidReference
    shape: Shape
    orientation: Orientation
    centroid_feedforward: bool = True
    """False: a positioning phase, q̇2d = q̈2d = 0 whatever the centroid signal does (paper's phase C)."""

    @property
    def q1_d(self) -> np.ndarray:
        """Task-1 reference [d1, d2, beta, phi, theta, psi] (m, rad)."""
        s, o = self.shape, self.orientation
        return _frozen([s.d1_m, s.d2_m, s.beta_rad, o.phi_rad, o.theta_rad, o.psi_rad])

    @cached_property
    def robot_offsets_m(self) -> np.ndarray:
        """(3, 3) read-only: rows are R1, R2, R3 of this phase's reference formation relative to its
        centroid, world ENU m: f^-1 (SPEC §2) of the shape and orientation at a zero centroid. The
        reference puts robot r at ``centroid(t) + robot_offsets_m[r]`` throughout the phase."""
        return _frozen(inverse(np.concatenate([np.zeros(3), self.q1_d])).reshape(3, 3))

    @cached_property
    def depth_below_centroid_m(self) -> float:
        """How far the lowest robot of this phase's reference formation sits below its centroid,
        m (>= 0; 0 for a level triangle): f^-1 (SPEC §2) of the shape and orientation."""
        x = inverse(np.concatenate([np.zeros(3), self.q1_d])).reshape(3, 3)
        return max(0.0, -float(x[:, 2].min()))


@dataclass(frozen=True)
class Geofence:
    """Limits relative to the world ENU origin: horizontal distance and altitude (m); None = no limit."""

    max_horizontal_m: float | None = None
    max_altitude_m: float | None = None


@dataclass(frozen=True)
class Origin:
    """Geodetic position of the common world ENU origin (WGS-84 deg, altitude m AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, eq=False)
class Reference:
    """The formation reference at one instant: q_d, q̇_d, q̈_d (9,) in q order (m, m/s, m/s², rad...)."""

    t_s: float
    phase_index: int
    phase_name: str
    q_d: np.ndarray
    qdot_d: np.ndarray
    qddot_d: np.ndarray


@dataclass(frozen=True, eq=False)
class Mission:
    """A validated mission (build it with `load_mission`). Vectors are read-only numpy arrays."""

    source: Path
    name: str
    end_s: float
    phases: tuple[Phase, ...]
    lambda1: np.ndarray
    """Task-1 gains (6,), 1/s, for [d1, d2, beta, phi, theta, psi] (SPEC §4, L1 = diag)."""
    lambda2: np.ndarray
    """Task-2 gains (3,), 1/s, for [xf, yf, zf]."""
    max_speed_m_s: float | None
    """``[limits]``: the controller's whole-vector speed limit, m/s (None: none), e.g. for
    ``simulate``; a flight uses at most ``flight_max_speed_m_s`` too."""
    flight_max_speed_m_s: float | None
    """``[flight] max_speed_m_s``: a flight's speed limit, m/s (None: the station's default)."""
    flight_max_accel_m_s2: float
    """``[flight] max_accel_m_s2``: the largest centroid acceleration the reference may ask for
    (checked at load) and the cap on the acceleration feed-forward a flight sends, m/s^2."""
    initial_positions_enu: np.ndarray | None
    """(3, 3): rows are R1, R2, R3 in world ENU m (simulation only); None if the file gives none."""
    takeoff_altitude_m: float
    min_altitude_m: float
    geofence: Geofence | None
    origin: Origin | None
    orientation_error: str = "euler"
    """``[gains] orientation_error``: task 1's orientation error, "euler" (eq. 21) or "rotation"
    (SPEC §3 item 4), see ``formation.controller.ORIENTATION_ERRORS``."""
    key_prefix: str = ""
    """Where this mission's keys sit in its file, for messages: "" for a one-formation file,
    ``"formations[i]."`` for formation i of a ``[[formations]]`` file (`load_plan`)."""
    _starts: tuple[float, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.phases:
            raise MissionError(self.source, f"{self.key_prefix}phases", "a mission needs at least one phase")
        object.__setattr__(self, "lambda1", _frozen(self.lambda1))
        object.__setattr__(self, "lambda2", _frozen(self.lambda2))
        if self.initial_positions_enu is not None:
            object.__setattr__(self, "initial_positions_enu", _frozen(self.initial_positions_enu))
        object.__setattr__(self, "_starts", tuple(p.start_s for p in self.phases))

    @property
    def phase_start_times(self) -> np.ndarray:
        """Start time of each phase, s (first is 0)."""
        return _frozen(self._starts)

    def phase_index(self, t_s: float) -> int:
        """Index of the phase active at mission time t_s; switches are right-continuous (SPEC §6)."""
        if not math.isfinite(t_s) or t_s < 0.0:
            raise ValueError(f"mission time must be finite and >= 0 s, got {t_s!r}")
        return bisect.bisect_right(self._starts, t_s) - 1

    def reference(self, t_s: float, *, min_altitude_m: float | None = None) -> Reference:
        """q_d(t), q̇_d(t), q̈_d(t) at mission time t_s (s). After end_s the last phase holds.

        Shape and orientation are piecewise constant (their derivatives are 0). The centroid
        derivatives are the exact derivatives of its sinusoids, or 0 in a positioning phase.
        With `min_altitude_m` (a flight's floor, m) the centroid altitude is clamped so that the
        lowest robot of the reference formation is at least that high (while clamped the vertical
        derivatives are 0). The offline simulation does not clamp.
        """
        i = self.phase_index(t_s)
        phase = self.phases[i]
        p, v, a = phase.centroid.evaluate(t_s)
        if not phase.centroid_feedforward:
            v = np.zeros(3)
            a = np.zeros(3)
        if min_altitude_m is not None:
            floor = min_altitude_m + phase.depth_below_centroid_m  # the lowest robot at the floor
            if p[2] < floor:
                p[2] = floor
                v[2] = 0.0
                a[2] = 0.0
        zeros6 = np.zeros(6)
        return Reference(
            t_s=float(t_s),
            phase_index=i,
            phase_name=phase.name,
            q_d=_frozen(np.concatenate([p, phase.q1_d])),
            qdot_d=_frozen(np.concatenate([v, zeros6])),
            qddot_d=_frozen(np.concatenate([a, zeros6])),
        )


# -- several formations in one airspace (issue 11) ----------------------------------------------------
@dataclass(frozen=True)
class SphereObstacle:
    """``[[obstacles]] kind = "sphere"``: centre world ENU (m), radius (m) > 0. Vehicles (and, at
    load, every formation's reference) keep at least ``margin_m`` (m) from its surface. Field names
    match ``formation.avoidance.Sphere``'s."""

    centre_enu_m: tuple[float, float, float]
    radius_m: float
    margin_m: float
    name: str = ""

    kind = "sphere"

    def clearance_m(self, p_enu_m: np.ndarray) -> np.ndarray:
        """(M,) signed distance (m) of points (M, 3) world ENU m to the surface; negative inside."""
        d = np.asarray(p_enu_m, dtype=float).reshape(-1, 3) - np.asarray(self.centre_enu_m)
        return np.sqrt((d * d).sum(axis=1)) - self.radius_m

    def box_clearance_m(self, lo: np.ndarray, hi: np.ndarray) -> float:
        """A lower bound (m) of the clearance of every point of the box [lo, hi] (3,) world ENU m."""
        c = np.asarray(self.centre_enu_m)
        gap = np.maximum(np.maximum(lo - c, c - hi), 0.0)
        return float(np.sqrt((gap * gap).sum())) - self.radius_m

    def describe(self) -> str:
        x, y, z = self.centre_enu_m
        return f"a sphere at ({x:g}, {y:g}, {z:g}) m of radius {self.radius_m:g} m"


@dataclass(frozen=True)
class CylinderObstacle:
    """``[[obstacles]] kind = "cylinder"``: a vertical cylinder (a pillar, a mast), axis at (x_m, y_m)
    world ENU, radius (m) > 0, from z_min_m to z_max_m (m; -inf / +inf when not given). The
    clearance is the signed distance to the capped cylinder. Field names match
    ``formation.avoidance.VerticalCylinder``'s."""

    x_m: float
    y_m: float
    radius_m: float
    margin_m: float
    z_min_m: float = -math.inf
    z_max_m: float = math.inf
    name: str = ""

    kind = "cylinder"

    def _distance(self, dr: np.ndarray, dz: np.ndarray) -> np.ndarray:
        """Signed distance from the radial excess dr and vertical excess dz (m): on a rim beyond
        both, hypot(dr, dz); else the larger (side, cap, or inside). Non-decreasing in each."""
        rim = (dr > 0.0) & (dz > 0.0)
        return np.where(rim, np.hypot(dr, np.where(rim, dz, 0.0)), np.maximum(dr, dz))

    def clearance_m(self, p_enu_m: np.ndarray) -> np.ndarray:
        """(M,) signed distance (m) of points (M, 3) world ENU m to the cylinder; negative inside."""
        p = np.asarray(p_enu_m, dtype=float).reshape(-1, 3)
        dr = np.hypot(p[:, 0] - self.x_m, p[:, 1] - self.y_m) - self.radius_m
        dz = np.maximum(self.z_min_m - p[:, 2], p[:, 2] - self.z_max_m)
        return self._distance(dr, dz)

    def box_clearance_m(self, lo: np.ndarray, hi: np.ndarray) -> float:
        """A lower bound (m) of the clearance of every point of the box [lo, hi] (3,) world ENU m:
        the distance is non-decreasing in the radial and the vertical excess, each bounded below
        over the box."""
        gx = max(lo[0] - self.x_m, self.x_m - hi[0], 0.0)
        gy = max(lo[1] - self.y_m, self.y_m - hi[1], 0.0)
        dr = np.array([math.hypot(gx, gy) - self.radius_m])
        dz = np.array([max(self.z_min_m - hi[2], lo[2] - self.z_max_m)])
        return float(self._distance(dr, dz)[0])

    def describe(self) -> str:
        z = ""
        if math.isfinite(self.z_min_m) or math.isfinite(self.z_max_m):
            z = f" from z = {self.z_min_m:g} to {self.z_max_m:g} m"
        return f"a cylinder at x = {self.x_m:g}, y = {self.y_m:g} m of radius {self.radius_m:g} m{z}"


Obstacle = SphereObstacle | CylinderObstacle


@dataclass(frozen=True)
class CrossApproach:
    """How close the references of two formations bring their vehicles (sampled; not an error:
    crossings between formations are the avoidance's to resolve in flight).

    Vehicle numbers are v = 3 f + r (robot r of formation f, 0-based), as in formation.avoidance.
    """

    formations: tuple[int, int]
    """(f, g), f < g: indices into `MissionPlan.formations`."""
    names: tuple[str, str]
    robots: tuple[int, int]
    """(r, s): robot R(r+1) of formation f and R(s+1) of formation g, 0-based, at the minimum."""
    distance_m: float
    """The smallest distance between a vehicle of f and one of g in the references, m."""
    t_s: float
    """Mission time of that minimum, s (the first sample where it occurs)."""
    first_below_s: float | None
    """The first sampled time at which some pair of f and g is closer than the plan's
    min_separation_m, s; None if never."""
    time_below_s: float
    """How long (s, samples x sample period) some pair of f and g is closer than min_separation_m."""
    sample_dt_s: float
    """The sampling period used, s (10 ms, finer for fast terms, coarser past the work budget)."""

    @property
    def vehicles(self) -> tuple[int, int]:
        """(3 f + r, 3 g + s): the two vehicles of the minimum in the plan's numbering."""
        return (3 * self.formations[0] + self.robots[0], 3 * self.formations[1] + self.robots[1])

    def describe(self) -> str:
        (f, g), (a, b), (r, s) = self.formations, self.names, self.robots
        return (
            f"R{r + 1} of {a!r} (formations[{f}]) and R{s + 1} of {b!r} (formations[{g}]) "
            f"{self.distance_m:.3g} m apart at t = {self.t_s:.3g} s"
        )


@dataclass(frozen=True, eq=False)
class MissionPlan:
    """One or several formations flown together (build it with `load_plan`).

    Each formation is a full `Mission` (the paper's model, one formation of three), sharing the
    mission clock, end time, gains, limits, flight settings, geofence and origin of its file;
    the plan adds the static obstacles, the minimum vehicle-vehicle separation and the report of
    how close the formations' references come to each other. Vehicle v = 3 f + r is robot r
    (0-based) of formation f.
    """

    source: Path
    name: str
    end_s: float
    formations: tuple[Mission, ...]
    obstacles: tuple[Obstacle, ...]
    min_separation_m: float
    """``[flight] min_separation_m``: the smallest vehicle-vehicle distance, m."""
    obstacle_margin_m: float
    """``[flight] obstacle_margin_m``: the default clearance to an obstacle's surface, m (each
    obstacle's own ``margin_m`` is in the obstacle)."""
    approaches: tuple[CrossApproach, ...] = ()
    """One per pair of formations (f < g, in order): how close their references come."""
    multi_formation_file: bool = False
    """True if the file has ``[[formations]]`` (`load_mission` refuses it), False for a
    one-formation file."""

    @property
    def formation_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.formations)

    @property
    def n_vehicles(self) -> int:
        return 3 * len(self.formations)

    @property
    def origin(self) -> Origin | None:
        """The file's ``[origin]``, shared by every formation (None: the first vehicle's home)."""
        return self.formations[0].origin

    @property
    def vehicle_names(self) -> tuple[str, ...]:
        """Vehicle v = 3 f + r's name in logs and messages: R1..R3 for one formation,
        ``<formation>.R1`` ... for several."""
        if len(self.formations) == 1:
            return ("R1", "R2", "R3")
        return tuple(f"{name}.R{r + 1}" for name in self.formation_names for r in range(3))

    @property
    def obstacle_names(self) -> tuple[str, ...]:
        """Each obstacle's name: its ``name``, else ``obstacles[i]``."""
        return tuple(o.name or f"obstacles[{i}]" for i, o in enumerate(self.obstacles))

    @property
    def initial_positions_enu(self) -> np.ndarray | None:
        """(3k, 3) read-only, world ENU m, vehicle v = 3 f + r in row v; None if a formation has none
        (only a one-formation file may omit them)."""
        if any(m.initial_positions_enu is None for m in self.formations):
            return None
        return _frozen(np.concatenate([m.initial_positions_enu for m in self.formations]))

    @property
    def closest_approach(self) -> CrossApproach | None:
        """The smallest of `approaches` (None with one formation)."""
        return min(self.approaches, key=lambda a: a.distance_m, default=None)

    def reference_positions_enu(self, t_s: float, *, min_altitude_m: float | None = None) -> np.ndarray:
        """(3k, 3) the vehicles' reference positions at mission time t_s, world ENU m: f^-1 of each
        formation's q_d (`Mission.reference`, floored with `min_altitude_m` as a flight does)."""
        rows = []
        for m in self.formations:
            r = m.reference(t_s, min_altitude_m=min_altitude_m)
            rows.append(r.q_d[:3] + m.phases[r.phase_index].robot_offsets_m)
        return np.concatenate(rows)
