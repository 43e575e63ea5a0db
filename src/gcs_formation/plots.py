"""Figures of a run directory: errors.png (paper Fig. 4) and formation3d.png (paper Fig. 5).

Reads only DIR/formation.csv, so a simulated and a flown run plot the same way whatever their
length or sample period. matplotlib is imported on first use (the CLI's other commands skip it),
and only its object-oriented API is used (no pyplot, no global backend state): PNGs via Agg.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gcs_formation.formation import wrap_angle
from gcs_formation.logs import FormationLog, formation_csv_path, read_formation_csv

ERRORS_PNG = "errors.png"
FORMATION3D_PNG = "formation3d.png"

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


def plot_errors(log: FormationLog, path: Path) -> Path:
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
    fig.suptitle(f"Control errors $\\tilde q = q_d - q$ ({_run_name(log)})", fontsize=11)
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
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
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


def _run_name(log: FormationLog) -> str:
    return log.path.parent.name or str(log.path.parent)


def plot_run_dir(run_dir: Path | str) -> list[Path]:
    """Read DIR/formation.csv and write DIR/errors.png and DIR/formation3d.png; returns their paths.

    Raises UserError (naming the file) if the CSV is missing or garbled.
    """
    run_dir = Path(run_dir)
    log = read_formation_csv(formation_csv_path(run_dir))
    return [plot_errors(log, run_dir / ERRORS_PNG), plot_formation3d(log, run_dir / FORMATION3D_PNG)]
