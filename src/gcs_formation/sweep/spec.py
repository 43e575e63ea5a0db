"""The sweep spec: a TOML file -> a validated `SweepSpec`, and each run's parameter values.

```toml
[sweep]
mission = "paper.toml"      # the base mission, relative to this file (a plan file works too)
dt_s = 0.01                 # the simulation step, s (default 0.01)
draws = 20                  # random draws per grid point (required with a random parameter)
seed = 1                    # the draws' seed (required with a random parameter)
out = "runs/sweep-gains"    # default runs/sweep-<this file's stem>; relative to the working directory

[[parameters]]              # a grid: every value in turn (the grid is the product of all grids)
key = "gains.lambda1"       # a dotted key path into the mission TOML, or a shortcut (SHORTCUTS)
values = [1.5, 2.0, 2.5]

[[parameters]]              # a random draw per run
key = "initial_positions.r1_enu_m"
normal = [0.0, 0.3]         # mean, std (or uniform = [low, high]); numbers or arrays of the key's shape
bounds = [-1.0, 1.0]        # normal only, optional: truncated to [low, high]
relative = true             # add the draw to the mission's value instead of replacing it
name = "r1_offset"          # the column's name (default: the key)
```

Runs are numbered 0.. in grid order (the first parameter slowest), ``draws`` runs per grid point;
run i's draws come from ``numpy.random.default_rng([seed, i])``, parameter by parameter, so a run's
values do not depend on which runs ran before, where, or in which order (resume, chunks, Dask).
Every problem of the spec is one `MissionError` line (file, key path, value), exit 2, before any
run; a value the mission loader refuses is that run's failure, not the spec's.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs_formation.mission import MissionError, load_mission, load_plan
from gcs_formation.mission.errors import show_value
from gcs_formation.mission.loader import read_toml
from gcs_formation.mission.tables import Table, is_number

MAX_RUNS = 1_000_000
"""Most runs one sweep may hold (a results row each)."""
MAX_PARAMETERS = 32
_SPEC_KEYS = ("sweep", "parameters")
_SWEEP_KEYS = ("mission", "dt_s", "draws", "seed", "out")
_PARAMETER_KEYS = ("key", "name", "values", "uniform", "normal", "bounds", "relative")
_PART = re.compile(r"([A-Za-z0-9_-]+)((?:\[[0-9]{1,6}\])*)")
_MIN_TRUNCATED_MASS = 1e-6  # a truncated normal whose bounds hold less of it than this is refused

Path_ = tuple[str | int, ...]  # a key path into the parsed TOML: table keys and array indices

SHORTCUTS = {
    "lambda": "gains.lambda1 and gains.lambda2: one number for both",
    "max_speed": "limits.max_speed_m_s",
    "start_positions": "every vehicle's initial position, an array of 3k [x, y, z] (R1, R2, R3 of each "
    "formation in the file's order)",
}


def parse_key(text: str) -> Path_ | None:
    """``phases[1].centroid.x`` -> ("phases", 1, "centroid", "x"); None if it is not such a path."""
    parts: list[str | int] = []
    for piece in text.split("."):
        m = _PART.fullmatch(piece)
        if m is None:
            return None
        parts.append(m.group(1))
        parts += [int(i) for i in re.findall(r"[0-9]+", m.group(2))]
    return tuple(parts)


def show_path(path: Path_) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def get_path(data: object, path: Path_) -> object:
    """The value at ``path``; KeyError / IndexError / TypeError if it is not there."""
    for p in path:
        if isinstance(p, int):
            if not isinstance(data, list):
                raise TypeError(p)
            data = data[p]
        else:
            if not isinstance(data, dict):
                raise TypeError(p)
            data = data[p]
    return data


def set_path(data: object, path: Path_, value: object) -> None:
    """Put ``value`` at ``path`` (its parent must exist; a table's key may be new)."""
    parent = get_path(data, path[:-1])
    parent[path[-1]] = value  # type: ignore[index]


def _missing_part(data: object, path: Path_) -> str | None:
    """Why ``path`` cannot be set in ``data`` (the part that is not there), or None if it can: every
    part up to the last must exist; the last may be a new key of an existing table."""
    for n, p in enumerate(path):
        here = show_path(path[:n]) or "the file's top level"
        last = n == len(path) - 1
        if isinstance(p, int):
            if not isinstance(data, list):
                return f"{here} is not an array"
            if p >= len(data):
                return f"{here} has {len(data)} entries, no [{p}]"
        else:
            if not isinstance(data, dict):
                return f"{here} is not a table"
            if p not in data:
                if last:
                    return None
                return f"no {p!r} in {here}"
        data = data[p]  # type: ignore[index]
    return None


@dataclass(frozen=True)
class Parameter:
    """One swept parameter. ``targets``: the key paths it sets; ``split``: value i goes to target i
    (start_positions), else every target gets the whole value. A grid has ``values``; a random
    draw has ``dist`` ("uniform" / "normal") with ``a``, ``b`` (low, high or mean, std) and optional
    ``bounds``, in ``shape``; ``relative`` adds the draw to ``base``, the mission's value."""

    index: int
    key: str
    name: str
    targets: tuple[Path_, ...]
    split: bool
    values: tuple | None
    dist: str | None
    a: np.ndarray | None
    b: np.ndarray | None
    bounds: tuple[np.ndarray, np.ndarray] | None
    relative: bool
    base: object
    shape: tuple[int, ...]

    @property
    def random(self) -> bool:
        return self.dist is not None

    @property
    def offset_column(self) -> str | None:
        """A relative draw of more than one number also records its norm (one number to plot)."""
        return f"{self.name}.offset_norm" if self.relative and math.prod(self.shape) > 1 else None

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        if self.dist == "uniform":
            return rng.uniform(self.a, self.b, self.shape)
        z = rng.normal(self.a, self.b, self.shape) if self.bounds is None else self._truncated(rng)
        return np.asarray(z, dtype=float)

    def _truncated(self, rng: np.random.Generator) -> np.ndarray:
        """Inverse-CDF draws of the normal truncated to ``bounds`` (exact; no rejection loop)."""
        lo, hi = self.bounds  # type: ignore[misc]
        u = rng.uniform(0.0, 1.0, self.shape)
        out = np.empty(self.shape)
        mean, std = (np.broadcast_to(v, self.shape) for v in (self.a, self.b))
        for i in np.ndindex(*self.shape):
            d = statistics.NormalDist(float(mean[i]), float(std[i]))
            c_lo, c_hi = d.cdf(float(lo[i])), d.cdf(float(hi[i]))
            p = min(max(c_lo + u[i] * (c_hi - c_lo), 1e-300), 1.0 - 1e-16)
            out[i] = min(max(d.inv_cdf(p), float(lo[i])), float(hi[i]))
        return out

    def value(self, rng: np.random.Generator, grid_value: object) -> tuple[object, float | None]:
        """This parameter's value in one run (a grid value, or a fresh draw) and, for a relative
        draw of several numbers, the draw's norm."""
        if not self.random:
            return grid_value, None
        d = self.draw(rng)
        v = np.asarray(self.base, dtype=float) + d if self.relative else d
        norm = float(np.linalg.norm(d)) if self.offset_column else None
        return v.tolist(), norm

    def overrides(self, value: object) -> list[tuple[Path_, object]]:
        if self.split:
            return list(zip(self.targets, value, strict=True))  # type: ignore[call-overload]
        return [(t, copy.deepcopy(value)) for t in self.targets]


@dataclass(frozen=True)
class Run:
    """Run ``index``: each parameter's value (in spec order), the relative draws' norms and the
    mission overrides they make."""

    index: int
    values: tuple
    offset_norms: dict[str, float]
    overrides: tuple[tuple[Path_, object], ...]


@dataclass(frozen=True)
class SweepSpec:
    source: Path
    mission_path: Path
    base: dict
    plan: bool
    dt_s: float
    draws: int
    seed: int
    out: Path
    parameters: tuple[Parameter, ...]
    phase_layout: tuple[tuple[str | None, tuple[str, ...]], ...]
    """Per formation (None: a one-formation file) the phases' column names (`phase_slugs`)."""

    @property
    def grid(self) -> tuple[Parameter, ...]:
        return tuple(p for p in self.parameters if not p.random)

    @property
    def n_runs(self) -> int:
        return math.prod(len(p.values or ()) for p in self.grid) * self.draws

    def run(self, index: int) -> Run:
        """Run ``index``'s values: its grid point (mixed radix, the first grid parameter slowest)
        and, for the random parameters, draws from default_rng([seed, index])."""
        point, rest = [], index // self.draws
        for p in reversed(self.grid):
            n = len(p.values or ())
            point.append(p.values[rest % n])  # type: ignore[index]
            rest //= n
        grid_values = iter(reversed(point))
        rng = np.random.default_rng([self.seed, index])
        values, norms, overrides = [], {}, []
        for p in self.parameters:
            v, norm = p.value(rng, None) if p.random else (next(grid_values), None)  # type: ignore[arg-type]
            values.append(v)
            if norm is not None:
                norms[p.offset_column] = norm
            overrides += p.overrides(v)
        return Run(index, tuple(values), norms, tuple(overrides))

    def fingerprint(self) -> str:
        """What makes the sweep's rows what they are (base mission, parameters, seed, draws, dt):
        a resumed sweep must have the same."""
        blob = {
            "mission": self.base,
            "plan": self.plan,
            "parameters": [_describe(p) for p in self.parameters],
            "seed": self.seed,
            "draws": self.draws,
            "dt_s": self.dt_s,
        }
        text = json.dumps(blob, sort_keys=True, default=str, separators=(",", ":"))
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def describe(self) -> list[dict]:
        return [_describe(p) for p in self.parameters]


def _describe(p: Parameter) -> dict:
    out: dict = {"name": p.name, "key": p.key}
    if p.random:
        out[p.dist] = [np.asarray(p.a).tolist(), np.asarray(p.b).tolist()]  # type: ignore[index]
        if p.bounds is not None:
            out["bounds"] = [np.asarray(v).tolist() for v in p.bounds]
        out["relative"] = p.relative
    else:
        out["values"] = list(p.values or ())
    return out


def phase_slugs(names: tuple[str, ...]) -> tuple[str, ...]:
    """Column-safe phase names: "A" -> "a", "take off" -> "take_off"; empty or repeated -> p<i>."""
    out: list[str] = []
    for i, name in enumerate(names):
        s = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")
        out.append(s if s and s not in out else f"p{i}")
    return tuple(out)


def load_spec(path: Path | str, out: Path | str | None = None) -> SweepSpec:
    """Read and validate a sweep spec (and its base mission); MissionError (one line) if anything
    is wrong. ``out`` (``--out``) overrides ``[sweep] out``."""
    path = Path(path)
    root = Table(path, "", read_toml(path), _SPEC_KEYS)
    sweep = root.table("sweep", _SWEEP_KEYS)
    assert sweep is not None
    mission_text = sweep.string("mission")
    mission_path = Path(mission_text) if Path(mission_text).is_absolute() else path.parent / mission_text
    base = read_toml(mission_path)
    from gcs_formation.simulate_plan import is_plan_file

    plan = is_plan_file(base)
    layout = _base_layout(mission_path, base, plan)
    dt_s = sweep.number("dt_s", 0.01, positive=True)
    assert dt_s is not None
    params = _parameters(root, mission_path, base, plan)
    random = [p for p in params if p.random]
    draws = _integer(sweep, "draws", 1 if not random else None, minimum=1)
    seed = _integer(sweep, "seed", None if random else 0, minimum=0)
    if draws > 1 and not random:
        raise sweep.bad(
            "draws", "must be 1 without a random parameter (every draw would be the same run)", draws
        )
    if out is None:
        out = sweep.string("out", f"runs/sweep-{path.stem}")
    spec = SweepSpec(path, mission_path, base, plan, dt_s, draws, seed, Path(out), tuple(params), layout)
    grid_runs = math.prod(len(p.values or ()) for p in spec.grid)
    if grid_runs * draws > MAX_RUNS:
        raise root.fail(
            "parameters", f"at most {MAX_RUNS:,} runs, got {grid_runs:,} grid points x {draws:,} draws"
        )
    return spec


def _integer(t: Table, key: str, default: int | None, *, minimum: int) -> int:
    if not t.has(key):
        if default is None:
            raise t.fail(key, "missing (required with a random parameter)")
        return default
    v = t.data[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum or v > 2**63 - 1:
        raise t.bad(key, f"must be an integer >= {minimum}", v)
    return v


def _base_layout(
    mission_path: Path, base: dict, plan: bool
) -> tuple[tuple[str | None, tuple[str, ...]], ...]:
    """Validate the base mission as `simulate` would (exit 2 on its own error) and return its
    formations' phase column names."""
    from gcs_formation.simulate import require_initial_positions

    if plan:
        p = load_plan(mission_path, data=copy.deepcopy(base))
        missions, names = p.formations, (p.formation_names if len(p.formations) > 1 else (None,))
    else:
        missions, names = (load_mission(mission_path, data=copy.deepcopy(base)),), (None,)
    for m in missions:
        require_initial_positions(m)
    return tuple(
        (n, phase_slugs(tuple(ph.name for ph in m.phases))) for n, m in zip(names, missions, strict=True)
    )


def _shortcut_targets(name: str, base: dict) -> tuple[tuple[Path_, ...], bool]:
    if name == "lambda":
        return (("gains", "lambda1"), ("gains", "lambda2")), False
    if name == "max_speed":
        return (("limits", "max_speed_m_s"),), False
    formations = base.get("formations")
    if isinstance(formations, list):
        return tuple(
            ("formations", f, "initial_positions", f"r{r}_enu_m")
            for f in range(len(formations))
            for r in (1, 2, 3)
        ), True
    return tuple(("initial_positions", f"r{r}_enu_m") for r in (1, 2, 3)), True


def _numeric_shape(v: object) -> tuple[int, ...] | None:
    """The shape of a number or a rectangular array of numbers; None for anything else."""
    if is_number(v):
        return ()
    if isinstance(v, list) and v:
        shapes = {_numeric_shape(x) for x in v}
        if len(shapes) == 1 and (s := shapes.pop()) is not None:
            return (len(v), *s)
    return None


def _parameters(root: Table, mission_path: Path, base: dict, plan: bool) -> list[Parameter]:
    tables = root.tables("parameters", _PARAMETER_KEYS)
    if len(tables) > MAX_PARAMETERS:
        raise root.fail("parameters", f"at most {MAX_PARAMETERS} parameters, got {len(tables)}")
    params: list[Parameter] = []
    names: dict[str, int] = {}
    claimed: dict[Path_, int] = {}
    for i, t in enumerate(tables):
        p = _parameter(i, t, mission_path, base, plan)
        if p.name in names or p.name in ("run", "error"):
            raise t.bad(
                "name", f"must differ from parameters[{names.get(p.name, i)}]'s and from run / error", p.name
            )
        names[p.name] = i
        for target in p.targets:
            for other, j in claimed.items():
                n = min(len(other), len(target))
                if other[:n] == target[:n]:
                    raise t.bad(
                        "key",
                        f"sets {show_path(target)}, which parameters[{j}] sets too ({show_path(other)})",
                        p.key,
                    )
            claimed[target] = i
        params.append(p)
    return params


def _parameter(i: int, t: Table, mission_path: Path, base: dict, plan: bool) -> Parameter:
    key = t.string("key")
    if key in SHORTCUTS:
        targets, split = _shortcut_targets(key, base)
    else:
        path = parse_key(key)
        if path is None:
            raise t.bad(
                "key",
                "must be a key path such as gains.lambda1 or phases[1].shape.d1_m, or one of "
                + ", ".join(SHORTCUTS),
                key,
            )
        targets, split = (path,), False
    for target in targets:
        if why := _missing_part(base, target):
            raise t.bad("key", f"{show_path(target)} cannot be set in {mission_path}: {why}", key)
    _check_key_is_read(t, mission_path, base, plan, targets)
    name = t.string("name", key)
    if not name or len(name) > 64 or any(c in name for c in "\r\n\"'"):
        raise t.bad("name", "must be 1 to 64 characters, no quotes or line breaks", name)
    bases = [_get_or_none(base, p) for p in targets]
    kinds = [k for k in ("values", "uniform", "normal") if t.has(k)]
    if len(kinds) != 1:
        raise t.fail(
            "values", "give exactly one of values (a grid), uniform = [low, high] or normal = [mean, std]"
        )
    relative = t.boolean("relative", False)
    if kinds[0] == "values":
        for k in ("bounds", "relative"):
            if t.has(k):
                raise t.bad(k, "goes with a random draw (uniform or normal), not with values", t.data[k])
        values = t.data["values"]
        if not isinstance(values, list) or not values:
            raise t.bad("values", "must be a non-empty array of the values to run", values)
        for j, v in enumerate(values):
            _check_grid_value(t, key, j, v, len(targets), split)
        return Parameter(
            i, key, name, targets, split, tuple(values), None, None, None, None, False, bases, ()
        )
    base_value = bases if split else bases[0]
    shape = _draw_shape(t, key, base_value, relative, split, len(targets))
    dist = kinds[0]
    a, b = _pair(t, dist, shape, ("low", "high") if dist == "uniform" else ("mean", "std"))
    if dist == "uniform" and not np.all(a < b):
        raise t.bad("uniform", "must be [low, high] with low < high", t.data["uniform"])
    if dist == "normal" and not np.all(b > 0):
        raise t.bad("normal", "must be [mean, std] with std > 0", t.data["normal"])
    bounds = None
    if t.has("bounds"):
        if dist != "normal":
            raise t.bad(
                "bounds", "goes with normal only (uniform's [low, high] are its bounds)", t.data["bounds"]
            )
        lo, hi = _pair(t, "bounds", shape, ("low", "high"))
        bounds = (np.broadcast_to(lo, shape).copy(), np.broadcast_to(hi, shape).copy())
        if not np.all(bounds[0] < bounds[1]):
            raise t.bad("bounds", "must be [low, high] with low < high", t.data["bounds"])
        mean, std = np.broadcast_to(a, shape), np.broadcast_to(b, shape)
        for ix in np.ndindex(*shape):
            d = statistics.NormalDist(float(mean[ix]), float(std[ix]))
            if d.cdf(float(bounds[1][ix])) - d.cdf(float(bounds[0][ix])) < _MIN_TRUNCATED_MASS:
                raise t.bad(
                    "bounds",
                    f"hold less than {_MIN_TRUNCATED_MASS:g} of normal = [mean, std]",
                    t.data["bounds"],
                )
    return Parameter(i, key, name, targets, split, None, dist, a, b, bounds, relative, base_value, shape)


def _get_or_none(base: dict, path: Path_) -> object:
    try:
        return get_path(base, path)
    except (KeyError, IndexError, TypeError):
        return None


def _check_key_is_read(
    t: Table, mission_path: Path, base: dict, plan: bool, targets: tuple[Path_, ...]
) -> None:
    """A key the base mission does not have yet must be one the mission loader reads: the base with
    the key set to the value it would be refused for as unknown tells (the loader's "did you mean")."""
    for target in targets:
        if _get_or_none(base, target) is not None:
            continue
        trial = copy.deepcopy(base)
        set_path(trial, target, 0)
        try:
            (load_plan if plan else load_mission)(mission_path, data=trial)
        except MissionError as e:
            if e.key == show_path(target) and e.problem.startswith("unknown key"):
                raise t.bad(
                    "key", f"{show_path(target)} is not a key of a mission file ({e.problem})", t.data["key"]
                ) from None


def _check_grid_value(t: Table, key: str, j: int, v: object, n_targets: int, split: bool) -> None:
    if key == "lambda" and not is_number(v):
        raise t.bad(f"values[{j}]", "lambda takes a number (set gains.lambda1 / lambda2 for arrays)", v)
    if split and not (isinstance(v, list) and len(v) == n_targets):
        raise t.bad(f"values[{j}]", f"{key} takes an array of {n_targets} [x, y, z] (one per vehicle)", v)


def _draw_shape(
    t: Table, key: str, base_value: object, relative: bool, split: bool, n: int
) -> tuple[int, ...]:
    shape = _numeric_shape(base_value)
    if key == "lambda":
        if relative and shape != ():
            raise t.bad(
                "relative", "a relative lambda needs the mission's gains.lambda1 to be a number", True
            )
        return ()
    if shape is None:
        if relative:
            raise t.bad(
                "relative",
                f"needs a number or an array of numbers at {key}, got {show_value(base_value)}",
                True,
            )
        return ()  # a new key, or one that is not numeric: a number replaces it
    if split and shape[0] != n:
        raise t.bad("key", f"needs {n} start positions in the mission", key)
    return shape


def _pair(
    t: Table, key: str, shape: tuple[int, ...], names: tuple[str, str]
) -> tuple[np.ndarray, np.ndarray]:
    """``key = [first, second]``, each a number or an array broadcastable to ``shape``."""
    raw = t.data[key]
    if not (isinstance(raw, list) and len(raw) == 2):
        raise t.bad(key, f"must be [{names[0]}, {names[1]}]", raw)
    out = []
    for k, v in enumerate(raw):
        s = _numeric_shape(v)
        if s is None:
            raise t.bad(f"{key}[{k}]", f"{names[k]} must be a number or an array of numbers", v)
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise t.bad(f"{key}[{k}]", f"{names[k]} must be finite", v)
        try:
            np.broadcast_to(a, shape)
        except ValueError:
            raise t.bad(
                f"{key}[{k}]", f"{names[k]} must be a number or of the key's shape {list(shape)}", v
            ) from None
        out.append(a)
    return out[0], out[1]
