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
    _starts: tuple[float, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.phases:
            raise MissionError(self.source, "phases", "a mission needs at least one phase")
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
