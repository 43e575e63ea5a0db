"""Figures of a run directory: errors.png (paper Fig. 4) and formation3d.png (paper Fig. 5).

Reads only DIR/formation.csv, so a simulated and a flown run plot the same way whatever their
length or sample period. matplotlib is imported on first use (the CLI's other commands skip it),
and only its object-oriented API is used (no pyplot, no global backend state): PNGs via Agg.

A run of several formations (DIR/formation-<name>.csv each, DIR/separation.csv, DIR/summary.json's
"plan"): errors-<name>.png per formation, formation3d.png with every formation, topview.png (x-y
paths, obstacles, reference triangles) and separation.png (closest pair and obstacle against the
mission's minimum). A one-formation run with separation.csv (obstacles) gets the last two as well.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from gcs_formation.formation import inverse, wrap_angle
from gcs_formation.logs import (
    SEPARATION_CSV_NAME,
    FormationLog,
    SeparationLog,
    formation_csv_paths,
    read_formation_csv,
    read_run_plan,
    read_separation_csv,
)

ERRORS_PNG = "errors.png"
FORMATION3D_PNG = "formation3d.png"
TOPVIEW_PNG = "topview.png"
SEPARATION_PNG = "separation.png"

_ROBOT_COLOURS = ("tab:red", "tab:green", "tab:blue")
_TRIANGLE_EVERY_S = 1.0  # one drawn formation per second of mission time (plus start and end)
_SHAPE_TOL = 1e-6  # a change of a shape/orientation reference larger than this (m, rad) is a step
_CENTROID_JUMP_M = 0.25  # a centroid reference move larger than this in one sample is a step...
_CENTROID_JUMP_FACTOR = 20.0  # ...and larger than this times the median move per sample


def task_errors(log: FormationLog) -> np.ndarray:
    """q_d - q (N, 9), phi/theta/psi wrapped into (-pi, pi]."""
    e = log.q_d - log.q
    e[:, 6:9] = np.asarray(wrap_angle(e[:, 6:9]))
    return e


def reference_changes(log: FormationLog) -> np.ndarray:
    """Times (s) where the reference steps: any shape/orientation change, or a centroid jump."""
    if len(log.t) < 2:
        return np.empty(0)
    dq = np.diff(log.q_d, axis=0)
    dq[:, 6:9] = np.asarray(wrap_angle(dq[:, 6:9]))
    with np.errstate(invalid="ignore"):
        step = (np.abs(dq[:, 3:9]) > _SHAPE_TOL).any(axis=1)
        move = np.linalg.norm(dq[:, 0:3], axis=1)
        typical = np.nanmedian(move) if np.isfinite(move).any() else 0.0
        step |= (move > _CENTROID_JUMP_M) & (move > _CENTROID_JUMP_FACTOR * typical)
    times = log.t[1:][step]
    # One line per change even if a flown log shows it over a few consecutive samples.
    keep = np.concatenate([[True], np.diff(times) > 0.2]) if times.size else np.empty(0, dtype=bool)
    return times[keep]


def _new_figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")


def errors_png_name(formation: str | None) -> str:
    """errors.png for a one-formation run (None), errors-<name>.png for formation <name>."""
    return ERRORS_PNG if formation is None else f"errors-{formation}.png"


def plot_errors(log: FormationLog, path: Path, formation: str | None = None) -> Path:
    """Fig. 4: shape, orientation and centroid errors against time, reference changes marked."""
    e = task_errors(log)
    changes = reference_changes(log)
    fig = _new_figure(9.5, 8.5)
    axes = fig.subplots(3, 1, sharex=True)
    panels = [
        ("(a) shape errors", "error (m, rad)", [(3, r"$\tilde d_1$ (m)"), (4, r"$\tilde d_2$ (m)"),
                                                 (5, r"$\tilde\beta$ (rad)")]),
        ("(b) orientation errors", "error (rad)", [(6, r"$\tilde\phi$"), (7, r"$\tilde\theta$"),
                                                   (8, r"$\tilde\psi$")]),
        ("(c) centroid errors", "error (m)", [(0, r"$\tilde x_f$"), (1, r"$\tilde y_f$"),
                                              (2, r"$\tilde z_f$")]),
    ]  # fmt: skip
    for ax, (title, ylabel, series) in zip(axes, panels, strict=True):
        for (col, label), colour in zip(series, ("tab:blue", "tab:orange", "tab:green"), strict=True):
            ax.plot(log.t, e[:, col], color=colour, lw=1.4, label=label)
        ax.axhline(0.0, color="0.6", lw=0.6)
        for i, tc in enumerate(changes):
            ax.axvline(tc, color="0.35", ls="--", lw=0.9, label="reference change" if i == 0 else None)
        ax.set_title(title, loc="left", fontsize=10, pad=12 if ax is axes[0] else 6)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, frameon=False)
    axes[-1].set_xlabel("time t (s)")
    if log.t[-1] > log.t[0]:
        axes[-1].set_xlim(log.t[0], log.t[-1])
    for tc in changes:
        axes[0].annotate(
            f"{tc:.3g} s", (tc, 1.0), xycoords=("data", "axes fraction"), xytext=(0, 2),
            textcoords="offset points", fontsize=8, color="0.3", ha="center", va="bottom",
        )  # fmt: skip
    what = _run_name(log) if formation is None else f"formation {formation}, {_run_name(log)}"
    fig.suptitle(f"Control errors $\\tilde q = q_d - q$ ({what})", fontsize=11)
    fig.savefig(path)
    return path


def _triangle_rows(t: np.ndarray) -> np.ndarray:
    """Row indices to draw the formation at: every _TRIANGLE_EVERY_S of time, first and last row."""
    marks = np.arange(t[0], t[-1], _TRIANGLE_EVERY_S)
    rows = np.searchsorted(t, marks)
    return np.unique(np.concatenate([[0], rows, [len(t) - 1]]))


def plot_formation3d(log: FormationLog, path: Path) -> Path:
    """Fig. 5: the three robot trajectories in 3D, with the triangle drawn at intervals."""
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    p = log.positions_enu  # (N, robot, axis)
    fig = _new_figure(8.5, 7.0)
    ax = fig.add_subplot(projection="3d")
    for i, colour in enumerate(_ROBOT_COLOURS):
        ax.plot(p[:, i, 0], p[:, i, 1], p[:, i, 2], color=colour, lw=1.3, label=f"R{i + 1}")
    ax.plot(log.q[:, 0], log.q[:, 1], log.q[:, 2], color="0.25", lw=0.9, ls="--", label="centroid")

    rows = _triangle_rows(log.t)
    tris = [p[k] for k in rows if np.isfinite(p[k]).all()]
    if tris:
        ax.add_collection3d(
            Poly3DCollection(tris, facecolors=(0.5, 0.5, 0.5, 0.12), edgecolors=(0.2, 0.2, 0.2, 0.6), lw=0.7)
        )
    for k, style, name, ls in ((0, "o", "start", "--"), (len(log.t) - 1, "s", "end", "-")):
        if not np.isfinite(p[k]).all():
            continue
        ax.add_collection3d(
            Poly3DCollection([p[k]], facecolors=(0, 0, 0, 0.0), edgecolors="k", lw=1.6, linestyles=ls)
        )
        for i, colour in enumerate(_ROBOT_COLOURS):
            ax.scatter(*p[k, i], color=colour, marker=style, s=36, depthshade=False,
                       label=f"{name}" if i == 0 else None, edgecolors="k")  # fmt: skip
    _equal_xy(ax, p)
    _world_labels(ax)
    ax.view_init(elev=24, azim=-60)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(
        f"Formation trajectories, world ENU ({_run_name(log)}); triangle every {_TRIANGLE_EVERY_S:g} s",
        fontsize=10,
    )
    fig.savefig(path)
    return path


def _equal_xy(ax, p: np.ndarray) -> None:
    """Same scale on x and y (so angles of the triangles look right); z keeps a readable height."""
    lo = np.nanmin(p.reshape(-1, 3), axis=0)
    hi = np.nanmax(p.reshape(-1, 3), axis=0)
    centre = (lo + hi) / 2
    half = max(float(np.max(hi[:2] - lo[:2])) / 2, 0.5) * 1.05
    zhalf = max(float(hi[2] - lo[2]) / 2, 0.5) * 1.1
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - zhalf, centre[2] + zhalf)
    ax.set_box_aspect((1.0, 1.0, max(min(zhalf / half, 1.0), 0.45)))


def _world_labels(ax) -> None:
    """World ENU axis labels (z too on a 3D axes)."""
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    if hasattr(ax, "set_zlabel"):
        ax.set_zlabel("z up (m)")


def _run_name(log: FormationLog) -> str:
    return log.path.parent.name or str(log.path.parent)


def plot_run_dir(run_dir: Path | str) -> list[Path]:
    """Write the figures of a run directory; returns their paths.

    One formation (DIR/formation.csv): errors.png and formation3d.png, plus topview.png and
    separation.png when DIR/separation.csv is there. Several (DIR/formation-<name>.csv, in
    summary.json's order): errors-<name>.png each, formation3d.png, topview.png and, with
    DIR/separation.csv, separation.png. Raises UserError (naming the file) if a CSV is missing or
    garbled.
    """
    run_dir = Path(run_dir)
    logs = [(name, read_formation_csv(path)) for name, path in formation_csv_paths(run_dir)]
    sep_path = run_dir / SEPARATION_CSV_NAME
    separation = read_separation_csv(sep_path) if sep_path.exists() else None
    plan = read_run_plan(run_dir) or {}
    if logs[0][0] is None:
        log = logs[0][1]
        written = [plot_errors(log, run_dir / ERRORS_PNG), plot_formation3d(log, run_dir / FORMATION3D_PNG)]
        if separation is None:
            return written
    else:
        written = [plot_errors(log, run_dir / errors_png_name(name), name) for name, log in logs]
        written.append(plot_plan3d(logs, plan, run_dir / FORMATION3D_PNG))
    written.append(plot_topview(logs, plan, separation, run_dir / TOPVIEW_PNG))
    if separation is not None:
        written.append(plot_separation(separation, plan, run_dir / SEPARATION_PNG))
    return written


# -- several formations ---------------------------------------------------------------------------------
_FORMATION_COLOURS = (
    "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple",
    "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray",
)  # fmt: skip
_VEHICLE_STYLES = ("-", "--", ":")  # R1, R2, R3 of a formation, in its colour
_PLAN_TRIANGLE_EVERY_S = 2.0  # formation3d.png of a plan: a triangle per formation every 2 s
_TOPVIEW_INSTANTS = 5  # topview.png: the reference triangles at this many instants
_OBSTACLE_FACE = (0.35, 0.35, 0.35, 0.35)


def _colour(f: int) -> str:
    return _FORMATION_COLOURS[f % len(_FORMATION_COLOURS)]


def _label(name: str | None) -> str:
    return "formation" if name is None else name


def _finish(ax, legend_loc: str, title: str, path: Path) -> Path:
    """Legend, title, and the figure saved to ``path``."""
    ax.legend(loc=legend_loc, fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.figure.savefig(path)
    return path


def _plan_title(logs: list[tuple[str | None, FormationLog]]) -> str:
    k = len(logs)
    return f"{_run_name(logs[0][1])}, {k} formation{'s' if k > 1 else ''}"


def plot_plan3d(logs: list[tuple[str | None, FormationLog]], plan: dict, path: Path) -> Path:
    """Every formation's vehicle paths in 3D, each formation in its colour, its triangle every
    few seconds, start (dashed) and end (solid) triangles; obstacles from summary.json's plan."""
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = _new_figure(9.0, 7.5)
    ax = fig.add_subplot(projection="3d")
    everything = []
    for f, (name, log) in enumerate(logs):
        p, c = log.positions_enu, _colour(f)
        everything.append(p.reshape(-1, 3))
        for i, ls in enumerate(_VEHICLE_STYLES):
            ax.plot(p[:, i, 0], p[:, i, 1], p[:, i, 2], color=c, ls=ls, lw=1.1,
                    label=f"{_label(name)} R1 (solid), R2, R3" if i == 0 else None)  # fmt: skip
        marks = np.arange(log.t[0], log.t[-1], _PLAN_TRIANGLE_EVERY_S)
        rows = np.unique(np.searchsorted(log.t, marks).clip(0, len(log.t) - 1))
        tris = [p[k] for k in rows if np.isfinite(p[k]).all()]
        if tris:
            ax.add_collection3d(Poly3DCollection(tris, facecolors=c, edgecolors=c, alpha=0.12, lw=0.6))
        for k, ls in ((0, "--"), (len(log.t) - 1, "-")):
            if np.isfinite(p[k]).all():
                ax.add_collection3d(
                    Poly3DCollection([p[k]], facecolors=(0, 0, 0, 0), edgecolors=c, lw=1.6, linestyles=ls)
                )
    points = np.concatenate(everything)
    _equal_xy(ax, np.concatenate([points, _draw_obstacles_3d(ax, plan.get("obstacles", ()), points)]))
    _world_labels(ax)
    ax.view_init(elev=30, azim=-60)
    title = (
        f"Trajectories, world ENU ({_plan_title(logs)}); triangles every {_PLAN_TRIANGLE_EVERY_S:g} s, "
        "start dashed, end solid"
    )
    return _finish(ax, "upper left", title, path)


def _draw_obstacles_3d(ax, obstacles, points: np.ndarray) -> np.ndarray:
    """Cylinders as translucent surfaces (cut 0.5 m beyond the paths' heights), spheres as
    wireframes; returns the corners of what was drawn (M, 3), for the axis limits."""
    finite = points[np.isfinite(points).all(axis=1)]
    z_lo, z_hi = (finite[:, 2].min() - 0.5, finite[:, 2].max() + 0.5) if len(finite) else (0.0, 1.0)
    a = np.linspace(0.0, 2.0 * np.pi, 40)
    corners = [np.empty((0, 3))]
    for o in obstacles:
        geometry = _obstacle_circle(o)
        if geometry is None:
            continue
        (cx, cy), r = geometry
        if o.get("kind") == "cylinder":
            z0, z1 = o.get("z_min_m"), o.get("z_max_m")
            z = np.array([z_lo if z0 is None else max(z0, z_lo), z_hi if z1 is None else min(z1, z_hi)])
            if z[0] >= z[1]:
                continue  # entirely above or below the flight
            aa, zz = np.meshgrid(a, z)
            ax.plot_surface(cx + r * np.cos(aa), cy + r * np.sin(aa), zz, color=_OBSTACLE_FACE, lw=0)
        else:
            cz = float(o["centre_enu_m"][2])
            u, v = np.meshgrid(a, np.linspace(0.0, np.pi, 16))
            x, y, z = cx + r * np.cos(u) * np.sin(v), cy + r * np.sin(u) * np.sin(v), cz + r * np.cos(v)
            ax.plot_wireframe(x, y, z, color="0.4", lw=0.4)
            z = np.array([cz - r, cz + r])
        corners.append(np.array([[cx - r, cy - r, z[0]], [cx + r, cy + r, z[1]]]))
    return np.concatenate(corners)


def _obstacle_circle(o) -> tuple[tuple[float, float], float] | None:
    """An obstacle of summary.json's plan as ((x, y) world ENU m, radius m) seen from above; None
    if it is not one this version knows."""
    try:
        if o["kind"] == "cylinder":
            return (float(o["x_m"]), float(o["y_m"])), float(o["radius_m"])
        if o["kind"] == "sphere":
            c = o["centre_enu_m"]
            return (float(c[0]), float(c[1])), float(o["radius_m"])
    except (KeyError, TypeError, ValueError, IndexError):
        pass
    return None


def _reference_triangle(q_d: np.ndarray) -> np.ndarray | None:
    """(3, 3) the reference formation f^-1(q_d) (world ENU m), None where q_d is not finite."""
    return inverse(q_d).reshape(3, 3) if np.isfinite(q_d).all() else None


def plot_topview(
    logs: list[tuple[str | None, FormationLog]], plan: dict, separation: SeparationLog | None, path: Path
) -> Path:
    """x-y paths of every vehicle (each formation its colour), obstacles as circles with their
    margins (summary.json's plan), the reference triangles (dashed) and the flown ones (filled) at
    a few instants, and the closest approach of the run (separation.csv)."""
    from matplotlib.patches import Circle, Polygon

    fig = _new_figure(8.5, 8.0)
    ax = fig.add_subplot()
    t0 = min(log.t[0] for _, log in logs)
    t1 = max(log.t[-1] for _, log in logs)
    instants = np.linspace(t0, t1, _TOPVIEW_INSTANTS)
    for f, (name, log) in enumerate(logs):
        p, c = log.positions_enu, _colour(f)
        for i in range(3):
            ax.plot(p[:, i, 0], p[:, i, 1], color=c, lw=1.5 if i == 0 else 0.8, alpha=1.0 if i == 0 else 0.6,
                    label=_label(name) if i == 0 else None)  # fmt: skip
        if np.isfinite(p[0]).all():
            ax.scatter(p[0, :, 0], p[0, :, 1], color=c, marker="o", s=14, zorder=3)
        for tk in instants:
            k = min(int(np.searchsorted(log.t, tk)), len(log.t) - 1)
            ref = _reference_triangle(log.q_d[k])
            if ref is not None:
                ax.add_patch(Polygon(ref[:, :2], closed=True, fill=False, ec=c, ls="--", lw=0.9))
            if np.isfinite(p[k]).all():
                ax.add_patch(Polygon(p[k, :, :2], closed=True, fc=c, ec=c, alpha=0.25, lw=0.6))
                ax.plot(*p[k, 0, :2], marker=">", color=c, ms=4)  # R1
            if f == 0:
                ax.annotate(f"{log.t[k]:.3g} s", p[k, 0, :2], xytext=(4, 4), textcoords="offset points",
                            fontsize=7, color="0.3")  # fmt: skip
    for o in plan.get("obstacles", ()):
        geometry = _obstacle_circle(o)
        if geometry is None:
            continue
        centre, r = geometry
        ax.add_patch(Circle(centre, r, fc=_OBSTACLE_FACE, ec="0.2", lw=1.0))
        margin = o.get("margin_m")
        if isinstance(margin, int | float) and margin > 0:
            ax.add_patch(Circle(centre, r + margin, fill=False, ec="0.3", ls=":", lw=0.9))
        ax.annotate(f"{o.get('name') or o['kind']} ({o['kind']})", centre, ha="center", va="center",
                    fontsize=7, color="0.1")  # fmt: skip
    if separation is not None and np.isfinite(separation.min_separation_m).any():
        _mark_closest_pair(ax, logs, separation)
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    _world_labels(ax)
    ax.grid(True, alpha=0.3)
    title = (
        f"Top view ({_plan_title(logs)}): vehicle paths (R1 bold, > its heading)\nat {_TOPVIEW_INSTANTS} "
        "instants the reference (dashed) and flown (filled) triangles; obstacles, margins dotted"
    )
    return _finish(ax, "best", title, path)


def _vehicle_xy(logs: list[tuple[str | None, FormationLog]], name: str, t_s: float) -> np.ndarray | None:
    """Where vehicle ``name`` (R1 or <formation>.R1, as separation.csv names it) was at t_s."""
    formation, _, robot = name.rpartition(".")
    for f_name, log in logs:
        if (f_name or "") == formation and robot in ("R1", "R2", "R3"):
            k = min(int(np.searchsorted(log.t, t_s)), len(log.t) - 1)
            return log.positions_enu[k, int(robot[1]) - 1, :2]
    return None


def _mark_closest_pair(ax, logs, separation: SeparationLog) -> None:
    k = int(np.nanargmin(separation.min_separation_m))
    a, b = separation.pair_a[k], separation.pair_b[k]
    if a is None or b is None:
        return
    pa, pb = _vehicle_xy(logs, a, separation.t[k]), _vehicle_xy(logs, b, separation.t[k])
    if pa is None or pb is None:
        return
    label = f"closest: {a}-{b} {separation.min_separation_m[k]:.2f} m at {separation.t[k]:.2f} s"
    ax.plot([pa[0], pb[0]], [pa[1], pb[1]], color="k", lw=1.6, marker="x", ms=6, zorder=4, label=label)


def plot_separation(separation: SeparationLog, plan: dict, path: Path) -> Path:
    """(a) the smallest vehicle-vehicle distance against time with the mission's minimum, (b) the
    smallest obstacle clearance with each obstacle's margin; steps where avoidance acted shaded."""
    fig = _new_figure(9.5, 6.5)
    has_obstacles = bool(np.isfinite(separation.min_clearance_m).any())
    axes = fig.subplots(2 if has_obstacles else 1, 1, sharex=True, squeeze=False)[:, 0]
    t = separation.t
    required = plan.get("min_separation_m")
    panels = [(axes[0], separation.min_separation_m, "(a) closest two vehicles", "separation (m)")]
    if has_obstacles:
        panels.append((axes[1], separation.min_clearance_m, "(b) closest obstacle approach", "clearance (m)"))
    for ax, d, title, ylabel in panels:
        ax.plot(t, d, color="tab:blue", lw=1.3, label="smallest over all" if ax is axes[0] else "smallest")
        _shade_engaged(ax, t, separation.engaged)
        ax.set_title(title, loc="left", fontsize=10)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    if isinstance(required, int | float):
        axes[0].axhline(required, color="tab:red", ls="--", lw=1.2, label=f"mission minimum {required:g} m")
    margins: dict[float, list[str]] = {}
    if has_obstacles:
        for o in plan.get("obstacles", ()):
            if isinstance(o.get("margin_m"), int | float):
                margins.setdefault(float(o["margin_m"]), []).append(o.get("name") or o.get("kind", "?"))
        for (m, names), ls in zip(sorted(margins.items()), itertools.cycle(("--", "-.", ":")), strict=False):
            axes[1].axhline(m, color="tab:red", ls=ls, lw=1.0, label=f"margin {m:g} m ({', '.join(names)})")
    for ax, d, _, _ in panels:
        finite = d[np.isfinite(d)]
        if finite.size:
            floor = required if ax is axes[0] and isinstance(required, int | float) else min(margins or [0.0])
            top = min(float(finite.max()), max(3.0 * float(floor), 2.0 * float(finite.min()), 1.0))
            ax.set_ylim(0.0, top * 1.08)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    axes[-1].set_xlabel("time t (s)")
    if t[-1] > t[0]:
        axes[-1].set_xlim(t[0], t[-1])
    finite = separation.min_separation_m[np.isfinite(separation.min_separation_m)]
    lowest = float(finite.min()) if finite.size else math.nan
    fig.suptitle(
        f"Separation ({separation.path.parent.name}): smallest {lowest:.3f} m; shaded: avoidance engaged",
        fontsize=11,
    )
    fig.savefig(path)
    return path


def _shade_engaged(ax, t: np.ndarray, engaged: np.ndarray) -> None:
    """Shade each run of consecutive engaged steps (once labelled)."""
    if not engaged.any():
        return
    edges = np.diff(np.concatenate([[0], engaged.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    for n, (a, b) in enumerate(zip(starts, ends, strict=True)):
        ax.axvspan(t[a], t[min(b + 1, len(t) - 1)], color="tab:orange", alpha=0.18, lw=0,
                   label="avoidance engaged" if n == 0 else None)  # fmt: skip
