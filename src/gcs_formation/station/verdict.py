"""Did a landed flight end in formation? The verdict behind `fly`'s exit code 0 or 5.

A flight can complete every step, heartbeat to disarm, and still end off its formation: a
vehicle cut off for seconds flew on at its last velocity and the triangle came back mirrored
(orientation error 2.5 rad), phase C did not recover it, and the vehicles landed 3.6 m from
their final positions (issue 9). Exit 0 there would lie. Two checks, world ENU:

- the formation when the landing began (after the settle, or at the start of a controlled
  descent) against the mission's final reference: shape |[d1, d2, beta]|, orientation
  |[phi, theta, psi]| (wrapped, rad), centroid |[x, y, z]| (m);
- each vehicle's landed x-y (where it disarmed) against its final reference x-y, m.

The default tolerances sit well above what good flights measure (emulator and ArduCopter SITL:
shape <= 0.07, orientation <= 0.01 rad, landed <= 0.02 m; PX4 SIH: shape <= 0.2, landed <=
0.3 m, docs/notes-px4.md) and far below the failures they catch (2.5 rad, 3.6 m).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from gcs_formation.station.status import error_norms

EXIT_OFF_FORMATION = 5


@dataclass(frozen=True)
class FormationTolerance:
    """What counts as "in formation" at the end: shape (m, rad mixed, as SPEC's norm),
    orientation (rad), centroid (m), and each landed x-y (m)."""

    shape: float = 0.3
    orientation_rad: float = 0.2
    centroid_m: float = 0.3
    landed_xy_m: float = 0.5


@dataclass(frozen=True)
class Verdict:
    """``in_formation`` and, if not, ``reasons`` (one line each); the figures it was judged on."""

    in_formation: bool
    reasons: list[str] = field(default_factory=list)
    final_shape: float | None = None
    final_orientation_rad: float | None = None
    final_centroid_m: float | None = None
    landed_xy_m: list[float] | None = None  # per vehicle, from its final reference x-y
    tolerance: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def judge(
    final_error: ArrayLike | None,
    landed_enu_m: ArrayLike | None,
    final_reference_enu_m: ArrayLike,
    tolerance: FormationTolerance = FormationTolerance(),  # frozen: one shared default is safe
    names: tuple[str, ...] = ("R1", "R2", "R3"),
) -> Verdict:
    """The verdict from ``final_error`` (9,) = q_d - q when the landing began (angles wrapped;
    None: the mission never reached its end), ``landed_enu_m`` (3, 3) where each disarmed and
    ``final_reference_enu_m`` (3, 3), the mission's final formation, world ENU m."""
    reasons: list[str] = []
    shape = orient = centroid = None
    if final_error is None:
        reasons.append("the formation never reached the end of the mission")
    else:
        shape, orient, centroid = error_norms(np.asarray(final_error, dtype=float))
        for what, got, tol, unit in (
            ("shape", shape, tolerance.shape, ""),
            ("orientation", orient, tolerance.orientation_rad, " rad"),
            ("centroid", centroid, tolerance.centroid_m, " m"),
        ):
            if not got <= tol:
                reasons.append(f"{what} error {got:.3f}{unit} at the end (tolerance {tol:g}{unit})")
    landed = None
    if landed_enu_m is None:
        reasons.append("no landed positions")
    else:
        d = (
            np.asarray(landed_enu_m, dtype=float)[:, :2]
            - np.asarray(final_reference_enu_m, dtype=float)[:, :2]
        )
        landed = [round(float(x), 4) for x in np.linalg.norm(d, axis=1)]
        for name, x in zip(names, landed, strict=False):
            if not x <= tolerance.landed_xy_m:
                reasons.append(
                    f"{name} landed {x:.2f} m from its final position (tolerance {tolerance.landed_xy_m:g} m)"
                )
    return Verdict(
        not reasons,
        reasons,
        None if shape is None else round(shape, 4),
        None if orient is None else round(orient, 4),
        None if centroid is None else round(centroid, 4),
        landed,
        asdict(tolerance),
    )
