"""Read a mission TOML file into a validated `Mission`; every problem is one `MissionError` line.

The schema is documented in docs/notes-mission.md and demonstrated by configs/paper.toml.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from gcs_formation.formation import wrap_angle
from gcs_formation.formation.controller import ORIENTATION_ERRORS
from gcs_formation.mission.errors import MissionError
from gcs_formation.mission.model import (
    AxisSignal,
    CentroidReference,
    Geofence,
    Mission,
    Orientation,
    Origin,
    Phase,
    Shape,
    SinusoidTerm,
)
from gcs_formation.mission.tables import Table

_ROOT_KEYS = ("mission", "gains", "limits", "initial_positions", "flight", "geofence", "origin", "phases")
_PHASE_KEYS = ("name", "start_s", "centroid", "shape", "orientation", "centroid_feedforward")
_TERM_KEYS = ("amplitude_m", "omega_rad_s", "phase_deg", "phase_rad", "kind")
_ORIENTATION_KEYS = ("phi_deg", "phi_rad", "theta_deg", "theta_rad", "psi_deg", "psi_rad")

_CHECK_DT_S = 0.01  # s, the preflight sampling of the centroid reference
_CHECK_CHUNK = 100_000  # samples per evaluation (~7 MB of arrays)
MAX_SAMPLES = 20_000_000  # per phase (~3 s of checking); beyond it the analytic bound decides
DEFAULT_MAX_ACCEL_M_S2 = 3.0
"""[flight] max_accel_m_s2 when not given: about what a multirotor's position controller allows
(ArduCopter's WPNAV_ACCEL is 2.5 m/s^2); the paper mission needs 1.0."""


def read_toml(path: Path) -> dict:
    """Parse `path` as TOML; missing, unreadable, non-UTF-8 or malformed files raise MissionError."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise MissionError(path, None, "mission file not found") from None
    except IsADirectoryError:
        raise MissionError(path, None, "is a directory, not a mission file") from None
    except OSError as e:
        raise MissionError(path, None, f"cannot read mission file: {e.strerror}") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise MissionError(path, None, f"not UTF-8 text (bad byte at offset {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise MissionError(path, None, f"not valid TOML: {e}") from None


MAX_END_S = 86_400.0
"""Longest mission, s: a day is far beyond any multirotor's endurance, and the preflight checks
sample the whole reference."""


def load_mission(path: Path | str) -> Mission:
    """Load and validate a mission file (TOML). Raises MissionError naming file, key path and value."""
    path = Path(path)
    root = Table(path, "", read_toml(path), _ROOT_KEYS)

    head = root.table("mission", ("name", "end_s"))
    name = head.string("name", default=path.stem)
    end_s = head.number("end_s", positive=True)
    if end_s > MAX_END_S:
        raise head.bad("end_s", f"must be at most {MAX_END_S:g} s (24 h)", end_s)

    gains = root.table("gains", ("lambda1", "lambda2", "orientation_error"))
    lambda1 = gains.scalar_or_vector("lambda1", 6, positive=True)
    lambda2 = gains.scalar_or_vector("lambda2", 3, positive=True)
    orientation_error = gains.string("orientation_error", "euler", choices=ORIENTATION_ERRORS)
    if orientation_error == "rotation" and not np.all(lambda1[3:] == lambda1[3]):
        raise gains.fail(
            "lambda1",
            "with orientation_error = 'rotation' the orientation gains (entries 4-6) must be equal, "
            f"got {lambda1[3:].tolist()}",
        )

    limits = root.table("limits", ("max_speed_m_s",), required=False)
    max_speed = limits.number("max_speed_m_s", None, positive=True) if limits else None

    init = root.table("initial_positions", ("r1_enu_m", "r2_enu_m", "r3_enu_m"), required=False)
    initial = np.stack([init.vector(f"r{i}_enu_m", 3) for i in (1, 2, 3)]) if init else None

    flight = root.table(
        "flight", ("takeoff_altitude_m", "min_altitude_m", "max_speed_m_s", "max_accel_m_s2"), required=False
    )
    flight_given = flight is not None  # a mission for flights: its reference must be flyable
    flight = flight or Table(path, "flight", {}, ())
    takeoff = flight.number("takeoff_altitude_m", 2.0, positive=True)
    floor = flight.number("min_altitude_m", 1.0, nonnegative=True)
    flight_speed = flight.number("max_speed_m_s", None, positive=True)
    flight_accel = flight.number("max_accel_m_s2", DEFAULT_MAX_ACCEL_M_S2, positive=True)
    if floor > takeoff:
        raise flight.fail(
            "min_altitude_m", f"must not exceed flight.takeoff_altitude_m = {takeoff:g}, got {floor:g}"
        )

    geofence = _geofence(root, takeoff)
    origin = _origin(root)

    phases = _phases(root, end_s)
    mission = Mission(
        source=path,
        name=name,
        end_s=end_s,
        phases=phases,
        lambda1=lambda1,
        lambda2=lambda2,
        max_speed_m_s=max_speed,
        flight_max_speed_m_s=flight_speed,
        flight_max_accel_m_s2=flight_accel,
        initial_positions_enu=initial,
        takeoff_altitude_m=takeoff,
        min_altitude_m=floor,
        geofence=geofence,
        origin=origin,
        orientation_error=orientation_error,
    )
    _check_centroid_reference(mission, acceleration=flight_given)
    return mission


def _geofence(root: Table, takeoff_m: float) -> Geofence | None:
    t = root.table("geofence", ("max_horizontal_m", "max_altitude_m"), required=False)
    if t is None:
        return None
    if not t.data:
        raise MissionError(root.file, "geofence", "empty table: give max_horizontal_m and/or max_altitude_m")
    fence = Geofence(
        max_horizontal_m=t.number("max_horizontal_m", None, positive=True),
        max_altitude_m=t.number("max_altitude_m", None, positive=True),
    )
    if fence.max_altitude_m is not None and fence.max_altitude_m <= takeoff_m:
        raise t.fail(
            "max_altitude_m",
            f"must be above flight.takeoff_altitude_m = {takeoff_m:g}, got {fence.max_altitude_m:g}",
        )
    return fence


def _origin(root: Table) -> Origin | None:
    t = root.table("origin", ("lat_deg", "lon_deg", "alt_m"), required=False)
    if t is None:
        return None
    lat, lon = t.number("lat_deg"), t.number("lon_deg")
    if not -90.0 <= lat <= 90.0:
        raise t.bad("lat_deg", "must be in [-90, 90] deg", lat)
    if not -180.0 <= lon <= 180.0:
        raise t.bad("lon_deg", "must be in [-180, 180] deg", lon)
    return Origin(lat_deg=lat, lon_deg=lon, alt_m=t.number("alt_m"))


def _phases(root: Table, end_s: float) -> tuple[Phase, ...]:
    phases: list[Phase] = []
    for i, t in enumerate(root.tables("phases", _PHASE_KEYS)):
        prev = phases[-1] if phases else None
        start = t.number("start_s", nonnegative=True)
        if prev is None and start != 0.0:
            raise t.bad("start_s", "the first phase must start at 0 s", start)
        if prev is not None and not start > prev.start_s:
            raise t.bad("start_s", f"must be greater than phases[{i - 1}].start_s = {prev.start_s:g}", start)
        if not start < end_s:
            raise t.bad("start_s", f"must be before mission.end_s = {end_s:g}", start)
        # A phase without a centroid/shape/orientation table keeps the previous phase's.
        required = prev is None
        c = t.table("centroid", ("x", "y", "z"), required=required)
        s = t.table("shape", ("d1_m", "d2_m", "beta_deg", "beta_rad"), required=required)
        o = t.table("orientation", _ORIENTATION_KEYS, required=required)
        phases.append(
            Phase(
                name=t.string("name", default=f"phase {i}"),
                start_s=start,
                centroid=_centroid(c) if c else prev.centroid,  # type: ignore[union-attr]
                shape=_shape(s) if s else prev.shape,  # type: ignore[union-attr]
                orientation=_orientation(o) if o else prev.orientation,  # type: ignore[union-attr]
                centroid_feedforward=t.boolean("centroid_feedforward", default=True),
            )
        )
    return tuple(phases)


def _centroid(t: Table) -> CentroidReference:
    return CentroidReference(*(_axis(t, k) for k in ("x", "y", "z")))


def _axis(t: Table, key: str) -> AxisSignal:
    """A centroid axis: a number (constant, m) or {constant_m = .., terms = [{..}, ..]}."""
    if key not in t.data:
        raise t.fail(key, "missing (required): a number or a table {constant_m = ..., terms = [...]}")
    value = t.data[key]
    if not isinstance(value, dict):
        if isinstance(value, list):
            raise t.bad(key, "must be a number or a table {constant_m = ..., terms = [...]}", value)
        return AxisSignal(constant_m=t.check_number(key, value))
    a = Table(t.file, t.key(key), value, ("constant_m", "terms"))
    terms_raw = a.data.get("terms", [])
    if not isinstance(terms_raw, list):
        raise a.bad(
            "terms", "must be an array of tables [{amplitude_m = ..., omega_rad_s = ...}, ...]", terms_raw
        )
    terms = []
    for j, raw in enumerate(terms_raw):
        term = Table(t.file, a.key(f"terms[{j}]"), raw, _TERM_KEYS)
        terms.append(
            SinusoidTerm(
                amplitude_m=term.number("amplitude_m"),
                omega_rad_s=term.number("omega_rad_s"),
                phase_rad=term.angle("phase", default=0.0).rad,
                kind=term.string("kind", default="sin", choices=("sin", "cos")),  # type: ignore[arg-type]
            )
        )
    return AxisSignal(constant_m=a.number("constant_m", 0.0), terms=tuple(terms))


def _shape(t: Table) -> Shape:
    d1 = t.number("d1_m", positive=True)
    d2 = t.number("d2_m", positive=True)
    beta = t.angle("beta")
    if not 0.0 < beta.rad < math.pi:
        unit = "deg" if beta.key.endswith("_deg") else "rad"
        bounds = "0 and 180 deg" if unit == "deg" else "0 and pi rad"
        raise MissionError(t.file, beta.key, f"must be strictly between {bounds}, got {beta.raw!r}")
    return Shape(d1_m=d1, d2_m=d2, beta_rad=beta.rad)


def _orientation(t: Table) -> Orientation:
    phi, theta, psi = (t.angle(k) for k in ("phi", "theta", "psi"))
    if not abs(theta.rad) < math.pi / 2:
        unit = "90 deg" if theta.key.endswith("_deg") else "pi/2 rad"
        # Euler gimbal lock (SPEC §3): phi and psi are undefined at |theta| = 90 deg.
        raise MissionError(t.file, theta.key, f"|theta| must be below {unit}, got {theta.raw!r}")
    return Orientation(phi_rad=wrap_angle(phi.rad), theta_rad=theta.rad, psi_rad=wrap_angle(psi.rad))


def check_flyable(m: Mission) -> None:
    """MissionError unless ``m``'s centroid reference can be flown: inside the geofence and no
    more acceleration than ``[flight] max_accel_m_s2`` (its default when the file has no
    ``[flight]`` table, which ``load_mission`` then checks for the geofence only)."""
    _check_centroid_reference(m, acceleration=True)


def _check_centroid_reference(m: Mission, *, acceleration: bool) -> None:
    """The centroid reference stays inside the geofence (its altitude as a flight floors it) and,
    with ``acceleration`` (a flight), asks for no more than ``[flight] max_accel_m_s2`` where it
    is fed forward. Only the centroid: the robots' own positions are the station's live check.

    Sampled every 10 ms, or 20 samples per period of the phase's fastest sinusoid if that is
    finer (10 ms would alias a fast term to zero), in chunks (a day-long mission is 8.6 million
    samples). A phase that would need more than MAX_SAMPLES is judged by the analytic bound of
    its terms instead (|c| + sum |A| per axis for positions, sum |A| w^2 for acceleration).
    """
    fence = m.geofence or Geofence()
    bounds = [*m.phase_start_times.tolist(), m.end_s]
    for i, phase in enumerate(m.phases):
        accel_limit = m.flight_max_accel_m_s2 if acceleration and phase.centroid_feedforward else None
        limits = {  # quantity -> (what, limit key, limit, unit)
            "horizontal": ("leaves the geofence: horizontal distance", "geofence.max_horizontal_m",
                           fence.max_horizontal_m, "m"),
            "altitude": ("leaves the geofence: altitude", "geofence.max_altitude_m",
                         fence.max_altitude_m, "m"),
            "accel": ("asks for an acceleration of", "flight.max_accel_m_s2", accel_limit, "m/s^2"),
        }  # fmt: skip
        limits = {q: lim for q, lim in limits.items() if lim[2] is not None}
        if not limits:
            continue
        floor = m.min_altitude_m + phase.depth_below_centroid_m
        key = f"phases[{i}].centroid"
        axes = (phase.centroid.x, phase.centroid.y, phase.centroid.z)
        w_max = max((abs(term.omega_rad_s) for ax in axes for term in ax.terms), default=0.0)
        dt = min(_CHECK_DT_S, 2.0 * math.pi / (20.0 * w_max)) if w_max > 0 else _CHECK_DT_S
        if (bounds[i + 1] - bounds[i]) / dt > MAX_SAMPLES:
            peak = _analytic_peaks(axes, floor)
            for q, (what, limit_key, limit, unit) in limits.items():
                if peak[q] > limit:
                    raise MissionError(
                        m.source, key, f"reference {what} up to {peak[q]:.3g} {unit} (bound from its "
                        f"terms, too fast to sample) > {limit_key} = {limit:g}",
                    )  # fmt: skip
            continue
        for t0 in np.arange(bounds[i], bounds[i + 1], dt * _CHECK_CHUNK):
            t = np.arange(t0, min(t0 + dt * _CHECK_CHUNK, bounds[i + 1]), dt)
            p, _, a = phase.centroid.evaluate(t)
            values = {
                "horizontal": np.hypot(p[0], p[1]),
                "altitude": np.maximum(p[2], floor),
                "accel": np.sqrt((a * a).sum(axis=0)),
            }
            for q, (what, limit_key, limit, unit) in limits.items():
                k = int(np.argmax(values[q]))
                if values[q][k] > limit:
                    raise MissionError(
                        m.source,
                        key,
                        f"reference {what} {values[q][k]:.3g} {unit} at t = {t[k]:.3g} s "
                        f"> {limit_key} = {limit:g}",
                    )


def _analytic_peaks(axes, floor: float) -> dict[str, float]:
    """Upper bounds of the horizontal distance, altitude (floored) and acceleration of a centroid
    signal (constant + sinusoids per axis), m and m/s^2."""
    reach = [abs(ax.constant_m) + sum(abs(term.amplitude_m) for term in ax.terms) for ax in axes]
    accel = [sum(abs(term.amplitude_m) * term.omega_rad_s**2 for term in ax.terms) for ax in axes]
    return {
        "horizontal": math.hypot(reach[0], reach[1]),
        "altitude": max(reach[2], floor),
        "accel": math.hypot(*accel),
    }
