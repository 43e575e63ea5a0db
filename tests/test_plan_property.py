"""Property: randomly drawn crossings of two or three formations, flown by `simulate_plan` with the
avoidance task on top, never bring two vehicles closer than the plan's min_separation_m nor a
vehicle nearer an obstacle than its margin, and every formation ends on its reference.

Each draw is a mission file written as TOML text and read by `load_plan` (so every check of the
loader applies): equilateral formations on straight or gently bent paths through a common point,
at random headings, lateral offsets, speeds, start times and altitudes, sometimes with a pillar or
a sphere near the crossing. Draws come from numpy Generators with fixed seeds: the same draws on
every run. Figures measured with these seeds: docs/notes-avoidance.md (the property test).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs_formation.formation import inverse
from gcs_formation.mission import MissionError, MissionPlan, load_plan
from gcs_formation.simulate_plan import obstacle_clearances, simulate_plan
from gcs_formation.station.status import error_norms

SHOWCASE = Path(__file__).resolve().parents[1] / "configs" / "showcase.toml"

DT_S = 0.05
"""(2 v_max + xi) dt = (2 x 3 + 1) x 0.05 = 0.35 m <= d_act - d_safe = 1.5 m: the discrete-time
condition of docs/notes-avoidance.md holds with [limits] max_speed_m_s = 3."""
SEEDS = tuple(range(30))  # ~0.4 s each; 50 were flown once (docs/notes-avoidance.md), 30 keep the suite short
TOL_M = 1e-6
# Final error norms (error_norms: |[d1, d2, beta]| m and rad mixed, |[phi, theta, psi]| rad,
# |[x, y, z]| m) after RECOVERY_S of hold; measured over the 50 draws: at most 6e-14, 1.2e-13 and
# 1.7e-8 (the bounds leave room for other rounding, not for a formation stuck off its reference).
FINAL_SHAPE = 1e-3
FINAL_ORIENTATION_RAD = 1e-3
FINAL_CENTROID_M = 1e-3
MAX_REDRAWS = 20
ACTIVATION_M = 2.5  # formation.avoidance's default d_act: pairs closer than this are candidates
RECOVERY_S = 6.0  # every formation holds its end point this long after its crossing phase


@dataclass(frozen=True)
class Draw:
    seed: int
    toml: str
    n_formations: int
    obstacle: str  # "", "cylinder" or "sphere"
    refused: tuple[str, ...]  # the loader's messages for formations drawn again before these
    too_close_at_rest: int  # formations drawn again because `_apart_at_rest` failed


def _f(v: float) -> str:
    """A number as TOML text (repr of a Python float: exact)."""
    return repr(float(v))


def _axis(constant: float, terms: list[tuple[float, float, float]]) -> str:
    """A centroid axis: constant + sum of A cos(w t + p), as the schema's inline table."""
    parts = ", ".join(
        f'{{ amplitude_m = {_f(a)}, omega_rad_s = {_f(w)}, phase_rad = {_f(p)}, kind = "cos" }}'
        for a, w, p in terms
    )
    return f"{{ constant_m = {_f(constant)}, terms = [{parts}] }}"


def _formation(rng: np.random.Generator, f: int, heading: float, crossing: np.ndarray) -> tuple[str, float]:
    """One formation's [[formations]] table and the end of its crossing phase (s).

    The centroid runs along a path of half-length h through a point near ``crossing``: position
    m - h cos(theta) u + b (1 - cos 2 theta)/2 n with theta = w (t - t0) from 0 to pi (at rest at
    both ends), u the heading, n its left normal, b the bend (0 for a straight path).
    """
    u = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-u[1], u[0]])
    h = rng.uniform(5.0, 7.5)  # m
    speed = rng.uniform(0.6, 1.6)  # m/s, the peak along the path
    w = speed / h  # rad/s
    t0 = 3.0 + rng.uniform(0.0, 2.0)  # the crossing phase starts, s
    t1 = t0 + math.pi / w
    bend = rng.choice([0.0, rng.uniform(-1.5, 1.5)])
    mid = crossing + rng.uniform(-1.5, 1.5) * n + rng.uniform(-1.5, 1.5) * u
    z = rng.uniform(2.5, 3.5)
    side = rng.uniform(1.8, 2.4)
    start, end = mid - h * u, mid + h * u
    psi = math.degrees(heading)
    ground = inverse([start[0], start[1], 0.0, side, side, math.pi / 3, 0.0, 0.0, heading]).reshape(3, 3)
    x_terms = [(-h * u[0], w, -w * t0), (-bend / 2 * n[0], 2 * w, -2 * w * t0)]
    y_terms = [(-h * u[1], w, -w * t0), (-bend / 2 * n[1], 2 * w, -2 * w * t0)]
    starts = "\n".join(f"r{r + 1}_enu_m = [{_f(ground[r, 0])}, {_f(ground[r, 1])}, 0.0]" for r in range(3))
    text = f"""
[[formations]]
name = "f{f}"
[formations.initial_positions]
{starts}
[[formations.phases]]
name = "gather"
start_s = 0.0
centroid_feedforward = false
[formations.phases.centroid]
x = {_f(start[0])}
y = {_f(start[1])}
z = {_f(z)}
[formations.phases.shape]
d1_m = {_f(side)}
d2_m = {_f(side)}
beta_deg = 60.0
[formations.phases.orientation]
phi_deg = 0.0
theta_deg = 0.0
psi_deg = {_f(psi)}
[[formations.phases]]
name = "cross"
start_s = {_f(t0)}
[formations.phases.centroid]
x = {_axis(mid[0] + bend / 2 * n[0], x_terms)}
y = {_axis(mid[1] + bend / 2 * n[1], y_terms)}
z = {_f(z)}
[[formations.phases]]
name = "hold"
start_s = {_f(t1)}
centroid_feedforward = false
[formations.phases.centroid]
x = {_f(end[0])}
y = {_f(end[1])}
z = {_f(z)}
"""
    return text, t1


def draw(seed: int, workdir: Path) -> Draw:
    """Seeded: 2 or 3 formations crossing near one point at random angles (at least 40 deg apart);
    half of the draws with a pillar or a sphere placed 0.15-0.6 m outside its margin from the
    references (so that a formation pushed aside by avoidance may be pushed towards it).

    Formations that the loader refuses, or whose references at rest (the gather and hold
    positions, where each formation waits) put vehicles of two formations within the activation
    distance, are drawn again (counted): a reference parked on another one is a
    conflict no controller can end on (docs/notes-avoidance.md, deadlocks), not a crossing.
    """
    rng = np.random.default_rng([11, seed])
    k = int(rng.choice([2, 3]))
    refused: list[str] = []
    too_close = 0
    for _ in range(MAX_REDRAWS):
        headings = [rng.uniform(-math.pi, math.pi)]
        while len(headings) < k:
            a = rng.uniform(-math.pi, math.pi)
            if all(abs(math.remainder(a - b, 2 * math.pi)) > math.radians(40) for b in headings):
                headings.append(a)
        crossing = rng.uniform(-2.0, 2.0, 2)
        tables, ends = zip(*(_formation(rng, f, a, crossing) for f, a in enumerate(headings)), strict=True)
        head = f"""
[mission]
name = "crossing-{seed}"
end_s = {_f(max(ends) + RECOVERY_S)}
[gains]
lambda1 = 2.0
lambda2 = 2.0
[limits]
max_speed_m_s = 3.0
[flight]
min_separation_m = 1.0
obstacle_margin_m = 1.0
"""
        bare = _load_text(workdir, f"bare-{seed}", head + "".join(tables))
        if isinstance(bare, MissionError):
            refused.append(str(bare))
        elif _apart_at_rest(bare):
            break
        else:
            too_close += 1
    else:
        raise AssertionError(f"seed {seed}: no acceptable draw in {MAX_REDRAWS}")
    kind = str(rng.choice(["", "cylinder", "sphere"], p=[0.5, 0.25, 0.25]))
    obstacle = _obstacle(rng, kind, crossing, bare) if kind else ""
    kind = kind if obstacle else ""
    return Draw(seed, head + obstacle + "".join(tables), k, kind, tuple(refused), too_close)


def _apart_at_rest(plan: MissionPlan) -> bool:
    """The vehicles of different formations are ACTIVATION_M apart in the references at 0 s and
    at the end (each formation waits there)."""
    f = np.repeat(np.arange(len(plan.formations)), 3)
    other = f[:, None] != f[None, :]
    for t in (0.0, plan.end_s):
        x = plan.reference_positions_enu(t)
        d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
        if d[other].min() < ACTIVATION_M:
            return False
    return True


def _obstacle(rng: np.random.Generator, kind: str, crossing: np.ndarray, bare: MissionPlan) -> str:
    """An [[obstacles]] table near the crossing whose clearance to every reference vehicle (and
    start position) is 0.15-0.6 m more than its margin, sampled every 0.05 s (a reference vehicle
    moves at most 0.08 m in between); "" if none is found."""
    times = np.arange(0.0, bare.end_s, 0.05)
    ref = np.concatenate(
        [*(bare.reference_positions_enu(float(t)) for t in times), bare.initial_positions_enu]
    )
    radius = rng.uniform(0.3, 0.8)
    margin = 1.0 if kind == "cylinder" else rng.uniform(0.5, 1.0)
    for _ in range(200):
        c = np.array([*(crossing + rng.uniform(-5.0, 5.0, 2)), rng.uniform(2.5, 3.5)])
        d = ref - c
        dist = np.hypot(d[:, 0], d[:, 1]) if kind == "cylinder" else np.linalg.norm(d, axis=1)
        if margin + 0.15 <= dist.min() - radius <= margin + 0.6:
            break
    else:
        return ""
    if kind == "cylinder":
        return (
            f'[[obstacles]]\nname = "pillar"\nkind = "cylinder"\nx_m = {_f(c[0])}\ny_m = {_f(c[1])}\n'
            f"radius_m = {_f(radius)}\nz_min_m = 0.0\nz_max_m = 10.0\n"
        )
    return (
        f'[[obstacles]]\nname = "balloon"\nkind = "sphere"\n'
        f"centre_enu_m = [{_f(c[0])}, {_f(c[1])}, {_f(c[2])}]\n"
        f"radius_m = {_f(radius)}\nmargin_m = {_f(margin)}\n"
    )


def _load_text(workdir: Path, name: str, toml: str) -> MissionPlan | MissionError:
    path = workdir / f"{name}.toml"
    path.write_text(toml, encoding="utf-8")
    try:
        return load_plan(path)
    except MissionError as e:
        return e


def _check_run(plan: MissionPlan, dt_s: float, centroid_recovers: bool = True) -> dict:
    """Fly the plan; assert the separation, the clearances and the recovery (of the centroid too
    unless told not to); return the figures."""
    r = simulate_plan(plan, dt_s)
    assert np.all(np.isfinite(r.x))
    sep = float(r.min_separation_m.min())
    assert sep >= plan.min_separation_m - TOL_M, (plan.name, sep, r.t[np.argmin(r.min_separation_m)])
    slack = obstacle_clearances(plan, r).min(axis=0) - [o.margin_m for o in plan.obstacles]  # (n_obstacles,)
    assert (slack >= -TOL_M).all(), (plan.name, slack)
    assert r.satisfied.all(), (plan.name, "the avoidance level was not met on some step")
    norms = np.array([error_norms(e) for e in r.final_error])
    assert (norms[:, 0] < FINAL_SHAPE).all(), (plan.name, norms)
    assert (norms[:, 1] < FINAL_ORIENTATION_RAD).all(), (plan.name, norms)
    if centroid_recovers:
        assert (norms[:, 2] < FINAL_CENTROID_M).all(), (plan.name, norms)
    return {
        "separation": sep,
        "engaged": bool(r.engaged.any()),
        "engaged_s": float(r.engaged.sum() * dt_s),
        "clearance_slack": float(slack.min()) if slack.size else math.inf,
        "final": norms.max(axis=0),
    }


def test_random_crossings_keep_the_minimum_separation_and_every_formation_recovers(tmp_path: Path):
    draws = [draw(seed, tmp_path) for seed in SEEDS]
    refused = [m for d in draws for m in d.refused]
    too_close = sum(d.too_close_at_rest for d in draws)
    # The formations' own shapes (equilateral, sides >= 1.8 m) are never refused; most first
    # draws are flown as they are.
    assert not [m for m in refused if ".shape" in m], refused
    assert len(SEEDS) >= 2 / 3 * (len(SEEDS) + len(refused) + too_close), (refused, too_close)
    figures = []
    for d in draws:
        plan = _load_text(tmp_path, f"crossing-{d.seed}", d.toml)
        assert not isinstance(plan, MissionError), plan  # the obstacle keeps its margin from the references
        assert len(plan.formations) == d.n_formations and len(plan.obstacles) == bool(d.obstacle)
        out = _check_run(plan, DT_S)
        closest = plan.closest_approach.distance_m
        if closest < plan.min_separation_m:  # the references alone would break the minimum
            assert out["engaged"], (d.seed, closest, "avoidance never acted on a squeezed crossing")
        figures.append((d, closest, out))
    squeezed = [o for _, c, o in figures if c < 1.0]
    assert len(squeezed) >= 0.5 * len(figures), len(squeezed)  # most draws make avoidance act
    with_obstacle = [o for d, _, o in figures if d.obstacle]
    assert len(with_obstacle) >= 0.3 * len(figures), len(with_obstacle)
    seps = np.array([o["separation"] for _, _, o in figures])
    print(
        f"\n{len(figures)} draws flown ({len(refused)} formations refused at load and {too_close} too close "
        f"at rest, drawn again); {len(squeezed)} with references closer than the minimum (all engaged), "
        f"{sum(o['engaged'] for _, _, o in figures)} engaged in all; min separation {seps.min():.4f} m, "
        f"median {np.median(seps):.3f} m; {len(with_obstacle)} with an obstacle, min slack to its margin "
        f"{min(o['clearance_slack'] for o in with_obstacle):.3f} m; worst final (shape, orientation, "
        f"centroid) {np.max([o['final'] for _, _, o in figures], axis=0)}"
    )


def test_draws_are_the_same_on_every_run(tmp_path: Path):
    assert draw(3, tmp_path).toml == draw(3, tmp_path).toml
    assert draw(3, tmp_path).toml != draw(4, tmp_path).toml


def test_the_showcase_at_the_coarser_step_keeps_its_minimum_separation_and_its_shapes():
    """test_simulate_plan flies it at 0.02 s; here at the property's 0.05 s, each obstacle's
    clearance against its own margin. Not the centroid's recovery: where "west" and "south" cross,
    the command passes a saddle (differences of 1e-8 m grow sevenfold every 0.1 s), and this
    noise-free run leaves it on the side that wedges "south" against the pillar, its shape and
    orientation recovered, its centroid 11 m short (docs/notes-avoidance.md, "A wedge")."""
    plan = load_plan(SHOWCASE)
    out = _check_run(plan, DT_S, centroid_recovers=False)
    assert out["engaged"] and plan.closest_approach.distance_m < 0.1
