"""Read a mission TOML file into a validated `Mission`; every problem is one `MissionError` line.

The schema is documented in docs/notes-mission.md and demonstrated by configs/paper.toml.
"""

from __future__ import annotations

import math
import os
import re
import stat
import sys
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from gcs_formation.formation import wrap_angle
from gcs_formation.formation.controller import ORIENTATION_ERRORS
from gcs_formation.mission.errors import MissionError, show_value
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
    Shape,
    SinusoidTerm,
    SphereObstacle,
)
from gcs_formation.mission.tables import Table

_ROOT_KEYS = ("mission", "gains", "limits", "initial_positions", "flight", "geofence", "origin", "phases")
_PLAN_ROOT_KEYS = ("formations", "obstacles")  # read by load_plan only
_FLIGHT_KEYS = ("takeoff_altitude_m", "min_altitude_m", "max_speed_m_s", "max_accel_m_s2")
_PLAN_FLIGHT_KEYS = ("min_separation_m", "obstacle_margin_m")  # read by load_plan only
_FORMATION_KEYS = ("name", "initial_positions", "phases")
_OBSTACLE_KEYS = {
    "sphere": ("kind", "name", "centre_enu_m", "radius_m", "margin_m"),
    "cylinder": ("kind", "name", "x_m", "y_m", "radius_m", "z_min_m", "z_max_m", "margin_m"),
}
_PHASE_KEYS = ("name", "start_s", "centroid", "shape", "orientation", "centroid_feedforward")
_TERM_KEYS = ("amplitude_m", "omega_rad_s", "phase_deg", "phase_rad", "kind")
_ORIENTATION_KEYS = ("phi_deg", "phi_rad", "theta_deg", "theta_rad", "psi_deg", "psi_rad")

_CHECK_DT_S = 0.01  # s, the preflight sampling of the centroid reference
_CHECK_CHUNK = 100_000  # samples per evaluation (~7 MB of arrays)
MAX_SAMPLES = 20_000_000  # per phase (~3 s of checking); beyond it the analytic bound decides
MAX_CHECK_WORK = 100_000_000
"""Samples x (terms + 2) over the whole mission, each evaluation counting _CALL_WORK samples
more and each phase _PHASE_WORK (~3.5 s of checking at ~35 ns each; a day-long mission with 9
terms is 95 million). Beyond it the analytic bound decides the remaining phases: a 1 MiB file
of 30 000 terms over a day, or of 15 000 short phases sharing 15 000 terms, would otherwise
take hours."""
_CALL_WORK = 350  # one evaluation of a term costs as much as ~350 samples (numpy's per-call overhead)
_PHASE_WORK = 4_000  # and the checks of one sampled phase ~4000 (~150 us)
_OBSTACLE_WORK = 4  # one robot's clearance to one obstacle costs ~4 samples' work (load_plan)
DEFAULT_MAX_ACCEL_M_S2 = 3.0
"""[flight] max_accel_m_s2 when not given: about what a multirotor's position controller allows
(ArduCopter's WPNAV_ACCEL is 2.5 m/s^2); the paper mission needs 1.0."""
DEFAULT_MIN_SEPARATION_M = 1.0
"""[flight] min_separation_m when not given: the smallest vehicle-vehicle distance (m), as
formation.avoidance's default d_safe; the paper's formations keep at least 2 m."""
DEFAULT_OBSTACLE_MARGIN_M = 1.0
"""[flight] obstacle_margin_m when not given: the clearance (m) kept from an obstacle's surface by
default, as formation.avoidance's default obstacle margin."""
MAX_FORMATIONS = 64
"""Most formations in one file (192 vehicles): the cross-formation report compares every pair."""
MAX_OBSTACLES = 256
"""Most obstacles in one file: each is checked against every robot of every phase."""


MAX_FILE_BYTES = 1 << 20
"""Largest mission file read, bytes (1 MiB; configs/paper.toml is 5 kB): a bigger file is refused
before it is read. The slowest TOML found parses at about 3 s per MiB."""
MAX_NESTING = 32
"""Deepest TOML nesting accepted: arrays and inline tables inside each other, or parts of one
dotted key (a mission needs 3 and 3). tomllib recurses per level (a few thousand levels exhaust
the interpreter's stack: RecursionError) and takes time quadratic in a key's parts (a key of
100 000 parts takes minutes), so deeper files are refused before tomllib sees them."""

_FILE_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)
_O_FLAGS = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)


def _check_stat(path: Path, st: os.stat_result, too_big: str) -> None:
    if not stat.S_ISREG(st.st_mode):
        kind = next((name for test, name in _FILE_KINDS if test(st.st_mode)), "not a regular file")
        raise MissionError(path, None, f"is {kind}, not a mission file")
    if st.st_size > MAX_FILE_BYTES:
        raise MissionError(path, None, f"is {st.st_size} bytes, {too_big}")


def read_bytes(path: Path) -> bytes:
    """The bytes of a regular file of at most MAX_FILE_BYTES; MissionError otherwise.

    Anything but a regular file is refused from its `stat`, without opening it: opening a FIFO
    blocks until a writer comes, reading a device may never end, and opening a serial port may
    reset what is on it. The open is non-blocking in case the path changes in between.
    """
    too_big = f"over the {MAX_FILE_BYTES}-byte (1 MiB) limit of a mission file"
    try:
        _check_stat(path, os.stat(path), too_big)
        fd = os.open(path, _O_FLAGS)
        with open(fd, "rb") as f:
            _check_stat(path, os.fstat(fd), too_big)  # what was opened
            raw = f.read(MAX_FILE_BYTES + 1)  # never more, whatever st_size said
    except FileNotFoundError:
        raise MissionError(path, None, "mission file not found") from None
    except OSError as e:
        raise MissionError(path, None, f"cannot read mission file: {e.strerror or e}") from None
    except ValueError:  # os.stat("a\0b")
        raise MissionError(path, None, "cannot read mission file: its name holds a NUL character") from None
    if len(raw) > MAX_FILE_BYTES:
        raise MissionError(path, None, f"is more than {MAX_FILE_BYTES} bytes, {too_big}")
    return raw


_SCAN = re.compile(r"""["'#\[\]{}.=,\n]""")
_STRING = {  # TOML's four strings, from their opening quote(s); possessive: no backtracking
    '"""': re.compile(r'"""(?:[^"\\]|\\[\s\S]|""?(?!"))*+"""(?:""?)?'),
    "'''": re.compile(r"'''(?:[^']|''?(?!'))*+'''(?:''?)?"),
    '"': re.compile(r'"(?:[^"\\\n]|\\.)*+"'),
    "'": re.compile(r"'[^'\n]*+'"),
}


def nesting_too_deep(text: str) -> str | None:
    """Where `text` nests deeper than MAX_NESTING, in words ("line 3: ..."), or None.

    A linear scan that knows TOML's strings and comments: it counts open brackets (arrays,
    inline tables, table headers) and the dots of a key. At an unterminated string it stops;
    tomllib then reports the string (the text before it has been checked).
    """
    depth = dots = 0
    pos = 0
    while m := _SCAN.search(text, pos):
        c = m.group()
        pos = m.end()
        if c == "#":
            pos = text.find("\n", pos)
            if pos < 0:
                break
        elif c in "\"'":
            quote = c * 3 if text.startswith(c * 3, m.start()) else c
            string = _STRING[quote].match(text, m.start())
            if string is None:
                break
            pos = string.end()
        elif c in "[{":
            depth += 1
            dots = 0
            if depth > MAX_NESTING:
                line = text.count("\n", 0, m.start()) + 1
                return f"line {line}: arrays, inline tables or table headers in each other"
        elif c in "]}":
            depth = max(depth - 1, 0)
            dots = 0
        elif c == ".":
            dots += 1
            if dots >= MAX_NESTING:
                line = text.count("\n", 0, m.start()) + 1
                return f"line {line}: a dotted key of more than {MAX_NESTING} parts"
        else:  # "=", "," or a newline: the end of a key
            dots = 0
    return None


def read_toml(path: Path) -> dict:
    """Parse `path` as TOML; missing, unreadable, oversized, non-UTF-8, too deeply nested or
    malformed files raise MissionError."""
    raw = read_bytes(path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise MissionError(path, None, f"not UTF-8 text (bad byte at offset {e.start})") from None
    if (nul := text.find("\0")) >= 0:  # never valid in TOML, even in a comment or string
        raise MissionError(path, None, f"not a text file (a NUL byte at offset {nul})")
    if text.startswith("\ufeff"):
        raise MissionError(path, None, "starts with a byte order mark (U+FEFF): save it as UTF-8 without one")
    if where := nesting_too_deep(text):
        raise MissionError(path, None, f"TOML nested deeper than {MAX_NESTING} levels ({where})")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise MissionError(path, None, f"not valid TOML: {e}") from None
    except RecursionError:  # not after nesting_too_deep, unless called with little stack left
        raise MissionError(path, None, "TOML nested too deeply to parse") from None
    except ValueError as e:  # int("1" * 5000): Python reads at most sys.get_int_max_str_digits() digits
        limit = sys.get_int_max_str_digits()
        if long := re.search(rf"[0-9_]{{{limit + 1},}}", text):
            line = text.count("\n", 0, long.start()) + 1
            raise MissionError(path, None, f"line {line}: an integer of more than {limit} digits") from None
        raise MissionError(path, None, f"not valid TOML: {e}") from None


MAX_END_S = 86_400.0
"""Longest mission, s: a day is far beyond any multirotor's endurance, and the preflight checks
sample the whole reference."""


def load_mission(path: Path | str, *, data: dict | None = None) -> Mission:
    """Load and validate a mission file (TOML). Raises MissionError naming file, key path and value.

    A one-formation file only: a file with ``[[formations]]`` or ``[[obstacles]]`` (or the
    ``[flight]`` keys that only a plan uses) is refused, since a `Mission` cannot carry them; read
    those with `load_plan`. ``data``: the file's parsed TOML (`read_toml`), already read or changed
    (a sweep's run); ``path`` then only names it in messages."""
    path = Path(path)
    root = Table(path, "", read_toml(path) if data is None else data, (*_ROOT_KEYS, *_PLAN_ROOT_KEYS))
    _refuse_plan_keys(root)
    mission, shared = _one_formation(root, plan=False)
    _check_centroid_reference(mission, acceleration=shared.flight_given)
    return mission


@dataclass(frozen=True)
class _Shared:
    """What every formation of a file shares: [mission], [gains], [limits], [flight], [geofence],
    [origin]."""

    name: str
    end_s: float
    lambda1: np.ndarray
    lambda2: np.ndarray
    orientation_error: str
    max_speed: float | None
    flight_given: bool
    takeoff: float
    floor: float
    flight_speed: float | None
    flight_accel: float
    min_separation_m: float
    obstacle_margin_m: float
    geofence: Geofence | None
    origin: Origin | None

    def mission(self, path: Path, name: str, phases: tuple[Phase, ...], initial, prefix: str) -> Mission:
        return Mission(
            source=path,
            name=name,
            end_s=self.end_s,
            phases=phases,
            lambda1=self.lambda1,
            lambda2=self.lambda2,
            max_speed_m_s=self.max_speed,
            flight_max_speed_m_s=self.flight_speed,
            flight_max_accel_m_s2=self.flight_accel,
            initial_positions_enu=initial,
            takeoff_altitude_m=self.takeoff,
            min_altitude_m=self.floor,
            geofence=self.geofence,
            origin=self.origin,
            orientation_error=self.orientation_error,
            key_prefix=prefix,
        )


def _head(root: Table) -> dict:
    """[mission], [gains] and [limits]."""
    head = root.table("mission", ("name", "end_s"))
    name = head.string("name", default=root.file.stem)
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
    return {
        "name": name,
        "end_s": end_s,
        "lambda1": lambda1,
        "lambda2": lambda2,
        "orientation_error": orientation_error,
        "max_speed": max_speed,
    }


def _initial_positions(t: Table, *, required: bool) -> np.ndarray | None:
    init = t.table("initial_positions", ("r1_enu_m", "r2_enu_m", "r3_enu_m"), required=required)
    return np.stack([init.vector(f"r{i}_enu_m", 3) for i in (1, 2, 3)]) if init else None


def _shared(root: Table, head: dict, *, plan: bool) -> _Shared:
    """[flight], [geofence] and [origin], after `_head`'s tables. With ``plan`` False (load_mission)
    the keys only a plan reads are refused."""
    flight = root.table("flight", (*_FLIGHT_KEYS, *_PLAN_FLIGHT_KEYS), required=False)
    flight_given = flight is not None  # a mission for flights: its reference must be flyable
    flight = flight or Table(root.file, "flight", {}, ())
    if not plan:
        for key in _PLAN_FLIGHT_KEYS:
            if flight.has(key):
                raise flight.bad(
                    key, "is read by load_plan only (a Mission has no such limit)", flight.data[key]
                )
    takeoff = flight.number("takeoff_altitude_m", 2.0, positive=True)
    floor = flight.number("min_altitude_m", 1.0, nonnegative=True)
    flight_speed = flight.number("max_speed_m_s", None, positive=True)
    flight_accel = flight.number("max_accel_m_s2", DEFAULT_MAX_ACCEL_M_S2, positive=True)
    if floor > takeoff:
        raise flight.fail(
            "min_altitude_m", f"must not exceed flight.takeoff_altitude_m = {takeoff:g}, got {floor:g}"
        )
    min_separation = flight.number("min_separation_m", DEFAULT_MIN_SEPARATION_M, positive=True)
    margin = flight.number("obstacle_margin_m", DEFAULT_OBSTACLE_MARGIN_M, nonnegative=True)
    return _Shared(
        **head,
        flight_given=flight_given,
        takeoff=takeoff,
        floor=floor,
        flight_speed=flight_speed,
        flight_accel=flight_accel,
        min_separation_m=min_separation,
        obstacle_margin_m=margin,
        geofence=_geofence(root, takeoff),
        origin=_origin(root),
    )


def _one_formation(root: Table, *, plan: bool) -> tuple[Mission, _Shared]:
    """A one-formation file's Mission (unchecked reference), read in load_mission's order."""
    head = _head(root)
    initial = _initial_positions(root, required=False)
    shared = _shared(root, head, plan=plan)
    phases = _phases(root, shared.end_s)
    return shared.mission(root.file, shared.name, phases, initial, ""), shared


def _refuse_plan_keys(root: Table) -> None:
    """load_mission: a file with what only a plan can carry is refused, naming load_plan."""
    for key, what in (("formations", "formation"), ("obstacles", "obstacle")):
        if not root.has(key):
            continue
        value = root.data[key]
        if isinstance(value, list):
            n = len(value)
            problem = f"the file holds {n} {what}{'' if n == 1 else 's'} ([[{key}]])"
        else:
            problem = f"a multi-formation key ([[{key}]]), got {show_value(value)}"
        raise root.fail(
            key, f"{problem}: load_mission reads a one-formation file without obstacles, use load_plan"
        )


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
                centroid=_centroid(c, end_s) if c else prev.centroid,  # type: ignore[union-attr]
                shape=_shape(s) if s else prev.shape,  # type: ignore[union-attr]
                orientation=_orientation(o) if o else prev.orientation,  # type: ignore[union-attr]
                centroid_feedforward=t.boolean("centroid_feedforward", default=True),
            )
        )
        with np.errstate(all="ignore"):
            depth = phases[-1].depth_below_centroid_m
        if not math.isfinite(depth):  # distances near the largest float: inf - inf
            shape = phases[-1].shape
            raise MissionError(
                t.file,
                t.key("shape") if s else t.path,
                f"too large: the formation of d1_m = {shape.d1_m:g}, d2_m = {shape.d2_m:g} overflows a float",
            )
    return tuple(phases)


def _centroid(t: Table, end_s: float) -> CentroidReference:
    return CentroidReference(*(_axis(t, k, end_s) for k in ("x", "y", "z")))


def _axis(t: Table, key: str, end_s: float) -> AxisSignal:
    """A centroid axis: a number (constant, m) or {constant_m = .., terms = [{..}, ..]}.

    Its value and derivatives stay finite floats up to `end_s` (a reference of inf or nan is
    refused here, whatever the checks of the flight)."""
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
        sinusoid = SinusoidTerm(
            amplitude_m=term.number("amplitude_m"),
            omega_rad_s=term.number("omega_rad_s"),
            phase_rad=term.angle("phase", default=0.0).rad,
            kind=term.string("kind", default="sin", choices=("sin", "cos")),  # type: ignore[arg-type]
        )
        amp, w = abs(sinusoid.amplitude_m), abs(sinusoid.omega_rad_s)
        if not math.isfinite(w * end_s + abs(sinusoid.phase_rad)):
            raise term.bad(
                "omega_rad_s",
                "too large: omega_rad_s * mission.end_s overflows a float",
                sinusoid.omega_rad_s,
            )
        if not math.isfinite(amp * w * w):  # hence amp * w too
            raise term.fail(
                "amplitude_m",
                f"too large: the term's acceleration amplitude_m * omega_rad_s^2 overflows a float "
                f"(amplitude_m = {amp:g}, omega_rad_s = {w:g})",
            )
        terms.append(sinusoid)
    signal = AxisSignal(constant_m=a.number("constant_m", 0.0), terms=tuple(terms))
    sums = (
        abs(signal.constant_m) + sum(abs(s.amplitude_m) for s in terms),
        sum(abs(s.amplitude_m * s.omega_rad_s) for s in terms),
        sum(abs(s.amplitude_m) * s.omega_rad_s * s.omega_rad_s for s in terms),
    )
    if not all(math.isfinite(x) for x in sums):
        raise a.fail(
            "terms", "too large: the sum of the terms' amplitudes (or their derivatives') overflows a float"
        )
    return signal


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


class _Budget:
    """The sampling work left (MAX_CHECK_WORK's units) for one file: load_plan shares it over
    every formation's checks and the cross-formation report."""

    def __init__(self, work: float) -> None:
        self.left = work


@dataclass(frozen=True)
class _Obstacles:
    """A file's obstacles with what messages name: `label(j)` and the key of each one's margin."""

    items: tuple[Obstacle, ...] = ()
    margin_keys: tuple[str, ...] = ()

    def label(self, j: int) -> str:
        o = self.items[j]
        name = f"{show_value(o.name)}, " if o.name else ""
        return f"obstacles[{j}] ({name}{o.describe()})"

    def margin(self, j: int) -> str:
        return f"{self.margin_keys[j]} = {self.items[j].margin_m:g}"

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, ...]:
        """(sphere?, centre or axis (n, 3), radius, z_min, z_max, margin), one row per obstacle."""
        sphere = np.array([isinstance(o, SphereObstacle) for o in self.items], dtype=bool)
        centre = np.array(
            [o.centre_enu_m if isinstance(o, SphereObstacle) else (o.x_m, o.y_m, 0.0) for o in self.items]
        ).reshape(-1, 3)
        z_min = np.array([getattr(o, "z_min_m", -math.inf) for o in self.items])
        z_max = np.array([getattr(o, "z_max_m", math.inf) for o in self.items])
        radius = np.array([o.radius_m for o in self.items])
        return sphere, centre, radius, z_min, z_max, np.array([o.margin_m for o in self.items])

    @property
    def margins(self) -> np.ndarray:
        return self._arrays[5]

    def box_clearances(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(n,) each obstacle's `box_clearance_m(lo, hi)`, in one pass over all of them (a phase
        judged by its bound checks 3 boxes against up to MAX_OBSTACLES obstacles)."""
        sphere, centre, radius, z_min, z_max, _ = self._arrays
        gap = np.maximum(np.maximum(lo - centre, centre - hi), 0.0)
        ball = np.sqrt((gap * gap).sum(axis=1)) - radius
        dr = np.hypot(gap[:, 0], gap[:, 1]) - radius
        dz = np.maximum(z_min - hi[2], lo[2] - z_max)
        rim = (dr > 0.0) & (dz > 0.0)
        cylinder = np.where(rim, np.hypot(dr, np.where(rim, dz, 0.0)), np.maximum(dr, dz))
        return np.where(sphere, ball, cylinder)


def _check_centroid_reference(
    m: Mission, *, acceleration: bool, budget: _Budget | None = None, obstacles: _Obstacles = _Obstacles()
) -> None:
    """The centroid reference stays inside the geofence (its altitude as a flight floors it) and,
    with ``acceleration`` (a flight), asks for no more than ``[flight] max_accel_m_s2`` where it
    is fed forward. Only the centroid: the robots' own positions are the station's live check,
    except against `obstacles` (load_plan): there each robot of the reference formation (centroid
    floored as a flight floors it, plus the phase's f^-1 offsets) keeps its obstacle's margin.

    Sampled every 10 ms, or 20 samples per period of the phase's fastest sinusoid if that is
    finer (10 ms would alias a fast term to zero), in chunks (a day-long mission is 8.6 million
    samples). A phase that would need more than MAX_SAMPLES, or more than what is left of
    MAX_CHECK_WORK (`budget`, a new one per call if None), is judged by the analytic bound of its
    terms instead (|c| + sum |A| per axis for positions, sum |A| w^2 for acceleration, the box
    c +- sum |A| for obstacles). A value that is not a number (nan) fails.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # inf > limit fails as it should, silently
        _check_phases(
            m, acceleration=acceleration, budget=budget or _Budget(MAX_CHECK_WORK), obstacles=obstacles
        )


def _check_phases(m: Mission, *, acceleration: bool, budget: _Budget, obstacles: _Obstacles) -> None:
    fence = m.geofence or Geofence()
    bounds = [*m.phase_start_times.tolist(), m.end_s]
    facts: dict[int, _Facts] = {}  # by id: phases without a centroid table share the previous one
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
        if not limits and not obstacles.items:
            continue
        floor = m.min_altitude_m + phase.depth_below_centroid_m
        key = f"{m.key_prefix}phases[{i}].centroid"
        f = facts.get(id(phase.centroid))
        if f is None:
            f = facts[id(phase.centroid)] = _Facts(phase.centroid)
        dt = min(_CHECK_DT_S, 2.0 * math.pi / (20.0 * f.w_max)) if f.w_max > 0 else _CHECK_DT_S
        samples = (bounds[i + 1] - bounds[i]) / dt if dt > 0.0 else math.inf
        calls = math.ceil(samples / _CHECK_CHUNK) if samples < math.inf else math.inf
        per_sample = 2 + f.n_terms + 3 * _OBSTACLE_WORK * len(obstacles.items)
        work = (samples + _CALL_WORK * calls) * per_sample + _PHASE_WORK
        if samples > MAX_SAMPLES or work > budget.left:
            peak = f.peaks(floor)
            why = "too fast to sample" if samples > MAX_SAMPLES else "too much to sample in one mission"
            for q, (what, limit_key, limit, unit) in limits.items():
                if not peak[q] <= limit:
                    raise MissionError(
                        m.source, key, f"reference {what} up to {peak[q]:.3g} {unit} (bound from its "
                        f"terms, {why}) > {limit_key} = {limit:g}",
                    )  # fmt: skip
            if obstacles.items:
                _obstacles_bound(m, i, f, floor, obstacles, why)
            continue
        budget.left -= work
        for t0 in np.arange(bounds[i], bounds[i + 1], dt * _CHECK_CHUNK):
            t = np.arange(t0, min(t0 + dt * _CHECK_CHUNK, bounds[i + 1]), dt)
            p, _, a = phase.centroid.evaluate(t)
            values = {
                "horizontal": np.hypot(p[0], p[1]),
                "altitude": np.maximum(p[2], floor),
                "accel": np.sqrt((a * a).sum(axis=0)),
            }
            for q, (what, limit_key, limit, unit) in limits.items():
                v = values[q]
                nan = np.isnan(v)
                k = int(np.argmax(nan) if nan.any() else np.argmax(v))  # the peak, or a nan
                if not v[k] <= limit:
                    raise MissionError(
                        m.source,
                        key,
                        f"reference {what} {v[k]:.3g} {unit} at t = {t[k]:.3g} s > {limit_key} = {limit:g}",
                    )
            if obstacles.items:
                _obstacles_sampled(m, i, t, p, floor, obstacles)


def _obstacles_sampled(
    m: Mission, i: int, t: np.ndarray, p: np.ndarray, floor: float, obs: _Obstacles
) -> None:
    """Each robot of phase i's reference formation, at the sampled centroid p (3, N) floored as a
    flight floors it, keeps each obstacle's margin."""
    base = p.T.copy()
    base[:, 2] = np.maximum(base[:, 2], floor)
    offsets = m.phases[i].robot_offsets_m
    for r in range(3):
        robot = base + offsets[r]
        for j, o in enumerate(obs.items):
            c = o.clearance_m(robot)
            nan = np.isnan(c)
            k = int(np.argmax(nan) if nan.any() else np.argmin(c))  # the closest, or a nan
            if not c[k] >= o.margin_m:
                if c[k] < 0:
                    what = f"{-c[k]:.3g} m into {obs.label(j)} at t = {t[k]:.3g} s, needs {obs.margin(j)}"
                else:
                    what = f"to {c[k]:.3g} m of {obs.label(j)} at t = {t[k]:.3g} s < {obs.margin(j)}"
                raise MissionError(m.source, f"{m.key_prefix}phases[{i}]", f"reference takes R{r + 1} {what}")


def _obstacles_bound(m: Mission, i: int, f: _Facts, floor: float, obs: _Obstacles, why: str) -> None:
    """As `_obstacles_sampled`, for a phase too costly to sample: each robot's box (the centroid's
    c +- sum |A| per axis, floored, plus the robot's offset) keeps each obstacle's margin."""
    lo, hi = f.lo.copy(), f.hi.copy()
    lo[2], hi[2] = max(lo[2], floor), max(hi[2], floor)
    offsets = m.phases[i].robot_offsets_m
    for r in range(3):
        clearances = obs.box_clearances(lo + offsets[r], hi + offsets[r])
        bad = ~(clearances >= obs.margins)
        if bad.any():
            j = int(np.argmax(bad))
            c = float(clearances[j])
            near = f"into {obs.label(j)}" if c < 0 else f"to {c:.3g} m of {obs.label(j)}"
            need = f", needs {obs.margin(j)}" if c < 0 else f" < {obs.margin(j)}"
            raise MissionError(
                m.source,
                f"{m.key_prefix}phases[{i}]",
                f"reference may take R{r + 1} {near} (bound from its terms, {why}){need}",
            )


class _Facts:
    """What the check needs of one centroid signal, computed once however many phases share it:
    its fastest term, its number of terms and the analytic bounds of its reach and acceleration."""

    def __init__(self, c: CentroidReference) -> None:
        axes = (c.x, c.y, c.z)
        self.w_max = max((abs(term.omega_rad_s) for ax in axes for term in ax.terms), default=0.0)
        self.n_terms = sum(len(ax.terms) for ax in axes)
        self.reach = [abs(ax.constant_m) + sum(abs(term.amplitude_m) for term in ax.terms) for ax in axes]
        spread = np.array([sum(abs(term.amplitude_m) for term in ax.terms) for ax in axes])
        self.lo = np.array([ax.constant_m for ax in axes]) - spread  # the box the centroid stays in, m
        self.hi = np.array([ax.constant_m for ax in axes]) + spread
        self.accel = [
            sum(abs(term.amplitude_m) * term.omega_rad_s * term.omega_rad_s for term in ax.terms)
            for ax in axes
        ]

    def peaks(self, floor: float) -> dict[str, float]:
        """Upper bounds of the horizontal distance, altitude (floored) and acceleration, m and
        m/s^2: |c| + sum |A| per axis for positions, sum |A| w^2 for acceleration."""
        return {
            "horizontal": math.hypot(self.reach[0], self.reach[1]),
            "altitude": max(self.reach[2], floor),
            "accel": math.hypot(*self.accel),
        }


# -- several formations (issue 11): load_plan -----------------------------------------------------------
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}")
_CROSS_MIN_SAMPLES = 1_000  # the report samples at least this often over the mission, whatever the budget
_CROSS_CHUNK_BYTES = 16_000_000  # of pairwise-distance arrays per evaluation


def load_plan(path: Path | str, *, data: dict | None = None) -> MissionPlan:
    """Load and validate a mission file of one formation or several (``[[formations]]``).

    A one-formation file gives a plan of one formation whose Mission is load_mission's; a
    ``[[formations]]`` file gives one Mission per formation, each sharing the file's [mission],
    [gains], [limits], [flight], [geofence] and [origin]. Both may have ``[[obstacles]]``.
    Beyond load_mission's checks, refused (MissionError, one line: file, key path, value): a phase
    whose reference formation puts two of its vehicles closer than ``[flight] min_separation_m``; a
    reference that brings a vehicle nearer an obstacle than its margin (sampled as the geofence is,
    within the same work budget); start positions closer than the minimum separation to each
    other (all 3k vehicles) or nearer an obstacle than its margin. Crossings between formations
    are not refused: `MissionPlan.approaches` reports how close each pair's references come.
    ``data``: the parsed TOML instead of reading ``path``, as `load_mission`'s.
    """
    path = Path(path)
    root = Table(path, "", read_toml(path) if data is None else data, (*_ROOT_KEYS, *_PLAN_ROOT_KEYS))
    multi = root.has("formations")
    if multi:
        shared, missions = _formations(root)
    else:
        mission, shared = _one_formation(root, plan=True)
        missions = (mission,)
    obstacles = _read_obstacles(root, shared.obstacle_margin_m)
    for m in missions:
        _check_shapes(m, shared.min_separation_m)
    _check_starts(path, missions, obstacles, shared.min_separation_m)
    budget = _Budget(MAX_CHECK_WORK)
    with np.errstate(over="ignore", invalid="ignore"):
        for m in missions:
            _check_phases(m, acceleration=shared.flight_given, budget=budget, obstacles=obstacles)
        approaches = _cross_approaches(missions, shared.min_separation_m, budget)
    return MissionPlan(
        source=path,
        name=shared.name,
        end_s=shared.end_s,
        formations=missions,
        obstacles=obstacles.items,
        min_separation_m=shared.min_separation_m,
        obstacle_margin_m=shared.obstacle_margin_m,
        approaches=approaches,
        multi_formation_file=multi,
    )


def load_flight_plan(path: Path | str) -> MissionPlan:
    """What `fly` and `demo` fly from a file: a plan. A one-formation file without anything only a
    plan carries ([[formations]], [[obstacles]], ``[flight] min_separation_m`` /
    ``obstacle_margin_m``) is read as `load_mission` reads it, its checks only, into a plan of one
    (`plan_of`); any other file as `load_plan`."""
    path = Path(path)
    root = Table(path, "", read_toml(path), (*_ROOT_KEYS, *_PLAN_ROOT_KEYS))
    flight = root.data.get("flight")
    plan_keys = any(root.has(k) for k in ("formations", "obstacles")) or (
        isinstance(flight, dict) and any(k in flight for k in _PLAN_FLIGHT_KEYS)
    )
    return load_plan(path) if plan_keys else plan_of(load_mission(path))


def plan_of(mission: Mission) -> MissionPlan:
    """A plan of the one formation ``mission``, without obstacles (the default minimum separation)."""
    return MissionPlan(
        source=mission.source,
        name=mission.name,
        end_s=mission.end_s,
        formations=(mission,),
        obstacles=(),
        min_separation_m=DEFAULT_MIN_SEPARATION_M,
        obstacle_margin_m=DEFAULT_OBSTACLE_MARGIN_M,
    )


def _formations(root: Table) -> tuple[_Shared, tuple[Mission, ...]]:
    """A ``[[formations]]`` file: the shared tables, then each formation's name, start positions and
    phases (as a one-formation file's, under ``formations[i].``)."""
    for key in ("initial_positions", "phases"):
        if root.has(key):
            raise root.bad(
                key,
                f"not allowed beside [[formations]]: each formation gives its own (formations[i].{key})",
                root.data[key],
            )
    head = _head(root)
    shared = _shared(root, head, plan=True)
    value = root.data["formations"]
    if isinstance(value, list) and len(value) > MAX_FORMATIONS:
        raise root.fail("formations", f"at most {MAX_FORMATIONS} formations, got {len(value)}")
    missions: list[Mission] = []
    seen: dict[str, int] = {}
    for i, t in enumerate(root.tables("formations", _FORMATION_KEYS)):
        name = t.string("name")
        if not _NAME.fullmatch(name):
            raise t.bad(
                "name", "must be 1 to 32 letters, digits, '_' or '-', starting with a letter or digit", name
            )
        if name in seen:
            raise t.bad("name", f"duplicate: formations[{seen[name]}].name is the same", name)
        seen[name] = i
        initial = _initial_positions(t, required=True)
        phases = _phases(t, shared.end_s)
        missions.append(shared.mission(root.file, name, phases, initial, f"{t.path}."))
    return shared, tuple(missions)


def _read_obstacles(root: Table, default_margin: float) -> _Obstacles:
    """``[[obstacles]]``: spheres and vertical cylinders (an empty array is no obstacle)."""
    if not root.has("obstacles"):
        return _Obstacles()
    value = root.data["obstacles"]
    if not isinstance(value, list):
        raise root.bad("obstacles", "must be an array of tables ([[obstacles]])", value)
    if len(value) > MAX_OBSTACLES:
        raise root.fail("obstacles", f"at most {MAX_OBSTACLES} obstacles, got {len(value)}")
    items: list[Obstacle] = []
    margin_keys: list[str] = []
    all_keys = sorted({k for keys in _OBSTACLE_KEYS.values() for k in keys})
    for j, raw in enumerate(value):
        t = Table(root.file, f"obstacles[{j}]", raw, all_keys)
        kind = t.string("kind", choices=tuple(_OBSTACLE_KEYS))
        allowed = _OBSTACLE_KEYS[kind]
        for key in t.data:
            if key not in allowed:
                raise t.fail(
                    key,
                    f"not a key of a {kind} (value {show_value(t.data[key])}); a {kind} has "
                    f"{', '.join(k for k in allowed if k != 'kind')}",
                )
        name = t.string("name", "")
        margin = t.number("margin_m", None, nonnegative=True)
        margin_keys.append(t.key("margin_m") if margin is not None else "flight.obstacle_margin_m")
        margin = default_margin if margin is None else margin
        radius = t.number("radius_m", positive=True)
        if kind == "sphere":
            centre = t.vector("centre_enu_m", 3)
            items.append(SphereObstacle(tuple(float(v) for v in centre), radius, margin, name))  # type: ignore[arg-type]
            continue
        x, y = t.number("x_m"), t.number("y_m")
        z_min = t.number("z_min_m", None)  # absent: the cylinder has no bottom (top) cap
        z_max = t.number("z_max_m", None)
        z_min = -math.inf if z_min is None else z_min
        z_max = math.inf if z_max is None else z_max
        if not z_min < z_max:
            raise t.bad("z_max_m", f"must be above {t.key('z_min_m')} = {z_min:g}", z_max)
        items.append(CylinderObstacle(x, y, radius, margin, z_min, z_max, name))
    return _Obstacles(tuple(items), tuple(margin_keys))


def _check_shapes(m: Mission, min_separation_m: float) -> None:
    """Each phase's reference formation keeps its three vehicles min_separation_m apart. The
    centroid translates and the orientation rotates the whole triangle, so its pairwise distances
    are those of f^-1 at any one instant of the phase: exact, and the same at every sample."""
    previous = None
    for i, phase in enumerate(m.phases):
        if phase.shape is previous:  # kept from the previous phase: already checked
            continue
        previous = phase.shape
        x = phase.robot_offsets_m
        for a, b in ((0, 1), (0, 2), (1, 2)):
            d = float(np.linalg.norm(x[a] - x[b]))
            if not d >= min_separation_m:
                s = phase.shape
                raise MissionError(
                    m.source,
                    f"{m.key_prefix}phases[{i}].shape",
                    f"reference formation puts R{a + 1} and R{b + 1} {d:.3g} m apart < "
                    f"flight.min_separation_m = {min_separation_m:g} (d1_m = {s.d1_m:g}, d2_m = {s.d2_m:g}, "
                    f"beta_deg = {math.degrees(s.beta_rad):g})",
                )


def _check_starts(
    path: Path, missions: tuple[Mission, ...], obs: _Obstacles, min_separation_m: float
) -> None:
    """The start positions of all 3k vehicles (those given) are min_separation_m apart and keep
    each obstacle's margin."""
    keys, rows = [], []
    for m in missions:
        if m.initial_positions_enu is not None:
            keys += [f"{m.key_prefix}initial_positions.r{r + 1}_enu_m" for r in range(3)]
            rows.append(m.initial_positions_enu)
    if not rows:
        return
    x = np.concatenate(rows)
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=2))
    for b in range(len(x)):
        for a in range(b):
            if not d[a, b] >= min_separation_m:
                raise MissionError(
                    path,
                    keys[b],
                    f"starts {d[a, b]:.3g} m from {keys[a]} < "
                    f"flight.min_separation_m = {min_separation_m:g}, got {show_value(x[b].tolist())}",
                )
    for j, o in enumerate(obs.items):
        with np.errstate(over="ignore", invalid="ignore"):
            c = o.clearance_m(x)
        for v in range(len(x)):
            if not c[v] >= o.margin_m:
                if c[v] < 0:
                    where = f"{-c[v]:.3g} m inside {obs.label(j)}, needs {obs.margin(j)}"
                else:
                    where = f"{c[v]:.3g} m from {obs.label(j)} < {obs.margin(j)}"
                raise MissionError(path, keys[v], f"starts {where}, got {show_value(x[v].tolist())}")


def _cross_approaches(
    missions: tuple[Mission, ...], min_separation_m: float, budget: _Budget
) -> tuple[CrossApproach, ...]:
    """How close the references of each pair of formations bring their vehicles (a report).

    Every formation on one time grid: every 10 ms (or 20 samples per period of the fastest term
    of any formation), plus every phase start and the end, coarsened to fit what is left of the
    work budget (at least _CROSS_MIN_SAMPLES samples). The centroids are floored as a flight
    floors them, as in the checks."""
    k = len(missions)
    if k < 2:
        return ()
    end = missions[0].end_s
    facts = [[_Facts(p.centroid) for p in m.phases] for m in missions]
    w_max = max(f.w_max for fs in facts for f in fs)
    dt = min(_CHECK_DT_S, 2.0 * math.pi / (20.0 * w_max)) if w_max > 0 else _CHECK_DT_S
    n = 3 * k
    per_sample = sum(2 + max(f.n_terms for f in fs) for fs in facts) + 2 * n * n  # 9 k^2 / 2 pairs
    fixed = _PHASE_WORK * sum(len(m.phases) for m in missions)
    affordable = (budget.left - fixed) / per_sample
    if not end / dt <= affordable:
        dt = end / max(affordable, _CROSS_MIN_SAMPLES)
    starts = np.concatenate([m.phase_start_times for m in missions])
    t = np.unique(np.concatenate([np.arange(0.0, end, dt), starts, [end]]))
    budget.left -= len(t) * per_sample + fixed
    weight = np.append(np.diff(t), 0.0)  # the time each sample stands for, s

    best = np.full((k, k), np.inf)
    best_t = np.zeros((k, k))
    best_rs = np.zeros((k, k, 2), dtype=int)
    first = np.full((k, k), np.nan)
    below = np.zeros((k, k))
    chunk = max(1, min(_CHECK_CHUNK, _CROSS_CHUNK_BYTES // (8 * (9 * n + 3 * k * k))))
    three = np.arange(3)
    for c0 in range(0, len(t), chunk):
        tc = t[c0 : c0 + chunk]
        x = np.concatenate([_robots_at(m, tc) for m in missions], axis=1)  # (N, 3k, 3)
        pair = np.full((len(tc), k, k), np.inf)  # squared, then the distance of each f < g
        for f in range(k - 1):  # formation f's robots against those of every g > f
            diff = x[:, 3 * f : 3 * f + 3, None, :] - x[:, None, 3 * f + 3 :, :]
            d2 = (diff * diff).sum(axis=3).reshape(len(tc), 3, k - f - 1, 3)
            pair[:, f, f + 1 :] = d2.min(axis=(1, 3))
        pair = np.sqrt(np.where(np.isnan(pair), np.inf, pair))
        s = pair.argmin(axis=0)  # (k, k): the first sample of each pair's minimum in this chunk
        low = np.take_along_axis(pair, s[None], axis=0)[0]
        f, g = np.nonzero(low < best)
        if len(f):
            best[f, g], best_t[f, g] = low[f, g], tc[s[f, g]]
            a = x[s[f, g][:, None], 3 * f[:, None] + three]  # (len, 3, 3): f's robots at the minimum
            b = x[s[f, g][:, None], 3 * g[:, None] + three]
            robots = (
                ((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(axis=3).reshape(len(f), 9).argmin(axis=1)
            )
            best_rs[f, g, 0], best_rs[f, g, 1] = robots // 3, robots % 3
        close = pair < min_separation_m
        new = close.any(axis=0) & np.isnan(first)
        first[new] = tc[close.argmax(axis=0)][new]
        below += (weight[c0 : c0 + chunk, None, None] * close).sum(axis=0)
    out = []
    for f in range(k):
        for g in range(f + 1, k):
            out.append(
                CrossApproach(
                    formations=(f, g),
                    names=(missions[f].name, missions[g].name),
                    robots=(int(best_rs[f, g, 0]), int(best_rs[f, g, 1])),
                    distance_m=float(best[f, g]),
                    t_s=float(best_t[f, g]),
                    first_below_s=None if np.isnan(first[f, g]) else float(first[f, g]),
                    time_below_s=float(below[f, g]),
                    sample_dt_s=float(dt),
                )
            )
    return tuple(out)


def _robots_at(m: Mission, t: np.ndarray) -> np.ndarray:
    """(N, 3, 3): the reference positions of m's three robots at the sorted times t, world ENU m,
    the centroid floored as a flight floors it."""
    out = np.empty((len(t), 3, 3))
    starts = m.phase_start_times
    first = max(int(np.searchsorted(starts, t[0], side="right")) - 1, 0)
    last = int(np.searchsorted(starts, t[-1], side="right")) - 1
    for i in range(first, last + 1):
        lo = int(np.searchsorted(t, starts[i], side="left")) if i > first else 0
        hi = int(np.searchsorted(t, starts[i + 1], side="left")) if i + 1 < len(starts) else len(t)
        if hi <= lo:
            continue
        phase = m.phases[i]
        p = phase.centroid.evaluate(t[lo:hi])[0].T.copy()
        p[:, 2] = np.maximum(p[:, 2], m.min_altitude_m + phase.depth_below_centroid_m)
        out[lo:hi] = p[:, None, :] + phase.robot_offsets_m[None, :, :]
    return out
