"""A sweep's summary plots, from its table (matplotlib's object API and Agg, as `plots`).

* ``sweep-<parameter>.png`` for each parameter (and each relative draw's ``.offset_norm``): six
  panels against its value, one point per run that ran, one colour per phase: the RMS centroid,
  phase-end centroid, phase-end shape and phase-end orientation errors, the time saturated (a
  plan: avoidance engaged) and the minimum separation; a grid parameter's medians joined by a line.
  A grid parameter whose values are not numbers (arrays, tables) gets one column per distinct value;
  a random draw of several numbers is plotted against its ``.offset_norm`` only.
* ``histograms.png``: the same six figures over all runs (log-spaced bins for the errors).

A plan's per-formation figures are taken at their worst (largest error) over its formations.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from gcs_formation.sweep.spec import SweepSpec

HISTOGRAMS_PNG = "histograms.png"
_PANELS = (
    ("rms_centroid_m", "RMS centroid error (m)", True),
    ("end_centroid_m", "phase-end centroid error (m)", True),
    ("end_shape", "phase-end shape error", True),
    ("end_orientation_rad", "phase-end orientation error (rad)", True),
    (None, "", False),  # saturated_s or engaged_s
    ("min_separation_m", "minimum separation (m)", False),
)
_PHASE_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
_MAX_CATEGORIES = 40


def parameter_png_name(name: str) -> str:
    return "sweep-" + (re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "parameter") + ".png"


def _float(cell: str) -> float:
    try:
        return float(cell) if cell else math.nan
    except ValueError:
        return math.nan


def _phase_series(rows: list[dict[str, str]], spec: SweepSpec, figure: str) -> list[tuple[str, np.ndarray]]:
    """[(phase, values per row)] for a per-phase figure, worst over a plan's formations."""
    phases: list[str] = []
    for _, slugs in spec.phase_layout:
        phases += [s for s in slugs if s not in phases]
    out = []
    for phase in phases:
        cols = [
            f"{'' if f is None else f + '.'}{phase}_{figure}"
            for f, slugs in spec.phase_layout
            if phase in slugs
        ]
        v = np.array([[_float(r.get(c, "")) for c in cols] for r in rows]).reshape(len(rows), len(cols))
        with np.errstate(all="ignore"):
            worst = np.where(
                np.isnan(v).all(axis=1), np.nan, np.nanmax(np.where(np.isnan(v), -np.inf, v), axis=1)
            )
        out.append((phase.upper() if len(phase) == 1 else phase, worst))
    return out


def _panel_series(rows, spec: SweepSpec, k: int) -> tuple[str, list[tuple[str, np.ndarray]], bool]:
    figure, label, log = _PANELS[k]
    if figure is None:
        key, label = (
            ("engaged_s", "avoidance engaged (s)") if spec.plan else ("saturated_s", "speed limit active (s)")
        )
        return label, [("", np.array([_float(r.get(key, "")) for r in rows]))], False
    if figure == "min_separation_m":
        return label, [("", np.array([_float(r.get(figure, "")) for r in rows]))], False
    return label, _phase_series(rows, spec, figure), log


def _x_values(rows, column: str) -> tuple[np.ndarray, list[str] | None]:
    """A column as numbers, or (category positions, labels) when its cells are not all numbers."""
    cells = [r.get(column, "") for r in rows]
    numbers = np.array([_float(c) for c in cells])
    if not np.isnan(numbers).any():
        return numbers, None
    labels: list[str] = []
    pos = []
    for c in cells:
        if c not in labels:
            labels.append(c)
        pos.append(labels.index(c))
    return np.array(pos, dtype=float), [_short(c) for c in labels]


def _short(cell: str) -> str:
    return cell if len(cell) <= 24 else cell[:21] + "..."


def plot_sweep(out_dir: Path, spec: SweepSpec, rows: list[dict[str, str]], n_failed: int) -> list[Path]:
    """Write the summary plots of ``rows`` (the runs that ran) into ``out_dir``; their paths."""
    if not rows:
        return []
    written = []
    columns = [p.name for p in spec.parameters] + [
        p.offset_column for p in spec.parameters if p.offset_column
    ]
    grid_names = {p.name for p in spec.grid}
    title = f"{spec.mission_path.name}: {len(rows)} runs" + (
        f", {n_failed} failed (not shown)" if n_failed else ""
    )
    for column in columns:
        x, labels = _x_values(rows, column)
        if labels is not None and (column not in grid_names or len(labels) > _MAX_CATEGORIES):
            continue  # a random draw of several numbers is plotted by its offset_norm
        written.append(
            _plot_parameter(
                out_dir / parameter_png_name(column),
                spec,
                rows,
                column,
                x,
                labels,
                column in grid_names,
                title,
            )
        )
    written.append(_plot_histograms(out_dir / HISTOGRAMS_PNG, spec, rows, title))
    return written


def _figure(rows_n: int, cols_n: int):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * cols_n, 3.2 * rows_n), dpi=100)  # fixed margins: a layout engine costs 40 %
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.11, top=0.92, wspace=0.32, hspace=0.34)
    return fig


def _plot_parameter(path: Path, spec, rows, column, x, labels, grid: bool, title: str) -> Path:
    fig = _figure(2, 3)
    axes = fig.subplots(2, 3).ravel()
    for k, ax in enumerate(axes):
        label, series, log = _panel_series(rows, spec, k)
        for j, (phase, y) in enumerate(series):
            ok = np.isfinite(y) & np.isfinite(x) & ((y > 0) if log else True)
            colour = _PHASE_COLOURS[j % len(_PHASE_COLOURS)]
            ax.scatter(x[ok], y[ok], s=9, alpha=0.55, color=colour, label=phase or None, linewidths=0)
            if grid and ok.any():
                xs = np.unique(x[ok])
                med = [np.median(y[ok][x[ok] == v]) for v in xs]
                ax.plot(xs, med, color=colour, linewidth=1.2)
        if log and any(np.any(np.isfinite(y) & (y > 0)) for _, y in series):
            ax.set_yscale("log")
        else:
            _linear_axis(ax.yaxis, series, ax.set_ylim)
        ax.set_ylabel(label, fontsize=9)
        ax.set_xlabel(column, fontsize=9)
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right", fontsize=7)
        ax.grid(True, alpha=0.3)
        if len(series) > 1:
            ax.legend(title="phase", fontsize=7, title_fontsize=7)
    fig.suptitle(f"{title}; against {column}", fontsize=10)
    fig.savefig(path)
    return path


def _linear_axis(axis, series, set_lim) -> None:
    """Plain tick labels (no offset), and a range of +-1 % around values that hardly vary
    (a minimum separation of 2.0000000000001 m is 2 m)."""
    from matplotlib.ticker import FormatStrFormatter

    axis.set_major_formatter(FormatStrFormatter("%.4g"))
    y = np.concatenate([v[np.isfinite(v)] for _, v in series]) if series else np.empty(0)
    if y.size and y.max() - y.min() < 1e-5 * max(abs(y.max()), 1.0):
        pad = 0.01 * max(abs(float(y.mean())), 1.0)
        set_lim(float(y.mean()) - pad, float(y.mean()) + pad)


def _plot_histograms(path: Path, spec, rows, title: str) -> Path:
    fig = _figure(2, 3)
    axes = fig.subplots(2, 3).ravel()
    for k, ax in enumerate(axes):
        label, series, log = _panel_series(rows, spec, k)
        finite = [y[np.isfinite(y) & ((y > 0) if log else True)] for _, y in series]
        every = np.concatenate(finite) if finite else np.empty(0)
        if every.size == 0:
            ax.set_xlabel(label + " (no data)", fontsize=9)
            continue
        lo, hi = every.min(), every.max()
        if log and hi > lo:
            bins = np.logspace(math.log10(lo), math.log10(hi), 30)
            ax.set_xscale("log")
        else:
            bins = 30
            _linear_axis(ax.xaxis, series, ax.set_xlim)
            if hi - lo < 1e-5 * max(abs(hi), 1.0):
                bins = np.linspace(lo - 0.01 * max(abs(lo), 1.0), hi + 0.01 * max(abs(hi), 1.0), 31)
        for j, ((phase, _), y) in enumerate(zip(series, finite, strict=True)):
            if y.size:
                colour = _PHASE_COLOURS[j % len(_PHASE_COLOURS)]
                ax.hist(y, bins=bins, histtype="step", color=colour, label=phase or None, linewidth=1.3)
        ax.set_xlabel(label, fontsize=9)
        ax.set_ylabel("runs", fontsize=9)
        ax.grid(True, alpha=0.3)
        if len(series) > 1:
            ax.legend(title="phase", fontsize=7, title_fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    return path
