"""One run of a sweep, where it runs (this process, a pool worker or a Dask worker): the base
mission's parsed TOML with the run's overrides, validated by the mission loader (no file), simulated
kinematically (`simulate.run_simulation`, or `simulate_plan` for a plan file), reduced to a flat
dict of figures. Any exception of the run becomes its ``error`` (one line), never the sweep's.

Figures, per formation (columns prefixed ``<formation>.`` in a plan of several) and phase ``p``
(`spec.phase_slugs`: "a", "b", "c" for the paper's):

* ``p_end_shape``, ``p_end_orientation_rad``, ``p_end_centroid_m``: `station.status.error_norms`
  of q_d - q at the phase's last sample (before the next phase starts; the last phase: the end),
  as `figures` takes the paper's A and B ends;
* ``p_rms_shape``, ``p_rms_orientation_rad``, ``p_rms_centroid_m``: the RMS of those norms over the
  phase from 3 s after its start to 0.1 s before its end (`figures.B_RMS_WINDOW_S` for the paper's B,
  8-14.9 s; empty, i.e. blank, for a phase shorter than 3.1 s);
* ``final_position_error_m``: the largest distance of a vehicle from its place in the reference
  formation (f^-1 of q_d) at the end.

And per run: ``saturated_s`` (time the speed limit scaled the command; not for a plan, whose
avoidance controller scales per formation and does not record it), ``max_command_m_s`` (the
fastest vehicle command), ``min_separation_m`` (the closest two vehicles over the run), for a plan
``min_clearance_m`` (closest obstacle approach, blank without obstacles), ``engaged_s`` (avoidance
acting) and ``unsatisfied_steps``; ``wall_s`` the run's own time.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs_formation.figures import B_RMS_WINDOW_S, PHASE_ENDS_S
from gcs_formation.mission.errors import one_line
from gcs_formation.station.status import error_norms
from gcs_formation.sweep.spec import Path_, set_path

RMS_SKIP_S = B_RMS_WINDOW_S[0] - PHASE_ENDS_S["A"]  # 3 s: the transient after a phase's steps
RMS_TAIL_S = PHASE_ENDS_S["B"] - B_RMS_WINDOW_S[1]  # 0.1 s: the last samples before the next step
_PHASE_FIGURES = (
    "end_shape",
    "end_orientation_rad",
    "end_centroid_m",
    "rms_shape",
    "rms_orientation_rad",
    "rms_centroid_m",
)
_ONE_FORMATION_RUN = ("saturated_s", "max_command_m_s", "min_separation_m")
_PLAN_RUN = ("max_command_m_s", "min_separation_m", "min_clearance_m", "engaged_s", "unsatisfied_steps")


@dataclass(frozen=True)
class RunContext:
    """What every run of a sweep shares: sent once to each worker."""

    mission_path: Path
    base: dict
    plan: bool
    dt_s: float


def figure_columns(layout: tuple[tuple[str | None, tuple[str, ...]], ...], plan: bool) -> list[str]:
    """The figure columns of a sweep of a mission with this layout (`SweepSpec.phase_layout`)."""
    cols: list[str] = []
    for formation, phases in layout:
        pre = "" if formation is None else f"{formation}."
        cols += [f"{pre}{p}_{f}" for p in phases for f in _PHASE_FIGURES]
        cols.append(f"{pre}final_position_error_m")
    return cols + list(_PLAN_RUN if plan else _ONE_FORMATION_RUN)


def run_chunk(context: RunContext, chunk: list[tuple[int, tuple[tuple[Path_, object], ...]]]) -> list:
    """[(index, figures)] for each (index, overrides) of ``chunk``; a failed run's figures are
    {"error": one line}. ``wall_s`` is always there."""
    out = []
    for index, overrides in chunk:
        started = time.perf_counter()
        try:
            data = copy.deepcopy(context.base)
            for path, value in overrides:
                set_path(data, path, copy.deepcopy(value))
            figs = simulate_figures(context, data)
        except Exception as e:  # a bad combination (MissionError, a step too coarse) or a bug: the run's row
            text = str(e) if _user_error(e) else f"{type(e).__name__}: {e}"
            figs = {"error": one_line(text or type(e).__name__)[:500]}
        figs["wall_s"] = time.perf_counter() - started
        out.append((index, figs))
    return out


def _user_error(e: Exception) -> bool:
    from gcs_formation.errors import UserError

    return isinstance(e, UserError)


def simulate_figures(context: RunContext, data: dict) -> dict:
    """Load ``data`` as the mission file would be, simulate it, return its figures."""
    from gcs_formation.mission import load_mission, load_plan

    if context.plan:
        from gcs_formation.simulate import check_step, require_initial_positions
        from gcs_formation.simulate_plan import simulate_plan

        plan = load_plan(context.mission_path, data=data)
        for f in plan.formations:
            require_initial_positions(f)
        check_step(plan.formations[0], context.dt_s)
        return plan_figures(plan, simulate_plan(plan, context.dt_s))
    from gcs_formation.simulate import run_simulation

    mission = load_mission(context.mission_path, data=data)
    return mission_figures(mission, run_simulation(mission, context.dt_s))


def mission_figures(mission, result) -> dict:
    """Figures of one formation's `SimulationResult`."""
    from gcs_formation.sweep.spec import phase_slugs

    out = formation_figures(
        result.t,
        result.x,
        result.error,
        result.q_d[-1],
        mission,
        phase_slugs(tuple(p.name for p in mission.phases)),
        "",
    )
    steps = np.diff(result.t, append=result.t[-1])  # step k lasts until t[k + 1]
    out["saturated_s"] = float(steps[result.saturated].sum())
    out["max_command_m_s"] = _max_speed(result.xdot_d.reshape(-1, 3, 3))
    out["min_separation_m"] = _min_separation(result.x.reshape(-1, 3, 3))
    return out


def plan_figures(plan, sim) -> dict:
    """Figures of a `PlanSimulation`: each formation's, then the plan's separation."""
    from gcs_formation.formation import wrap_angle
    from gcs_formation.sweep.spec import phase_slugs

    out: dict = {}
    several = len(plan.formations) > 1
    for f, m in enumerate(plan.formations):
        e = sim.q_d[:, f] - sim.q[:, f]
        e[:, 6:9] = wrap_angle(e[:, 6:9])
        pre = f"{m.name}." if several else ""
        slugs = phase_slugs(tuple(p.name for p in m.phases))
        out.update(formation_figures(sim.t, sim.formation_positions(f), e, sim.q_d[-1, f], m, slugs, pre))
    v = np.diff(sim.x, axis=0) / np.diff(sim.t)[:, None, None] if len(sim.t) > 1 else np.zeros((1, 1, 3))
    out["max_command_m_s"] = _max_speed(v)
    out["min_separation_m"] = _finite(float(np.min(sim.min_separation_m)))
    out["min_clearance_m"] = _finite(float(np.min(sim.min_clearance_m))) if plan.obstacles else None
    steps = np.diff(sim.t, append=sim.t[-1])
    out["engaged_s"] = float(steps[sim.engaged].sum())
    out["unsatisfied_steps"] = int((~sim.satisfied).sum())
    return out


def formation_figures(t, x, e, q_d_end, mission, slugs: tuple[str, ...], pre: str) -> dict:
    """Phase-end and RMS errors of one formation: ``t`` (N,), ``x`` (N, 9) positions, ``e`` (N, 9)
    q_d - q with the angles wrapped, ``q_d_end`` the last reference; keys ``<pre><phase>_<figure>``."""
    from gcs_formation.formation import inverse

    norms = np.column_stack(
        [
            np.sqrt(e[:, 3] ** 2 + e[:, 4] ** 2 + e[:, 5] ** 2),
            np.sqrt(e[:, 6] ** 2 + e[:, 7] ** 2 + e[:, 8] ** 2),
            np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2 + e[:, 2] ** 2),
        ]
    )  # the columns of error_norms, every sample
    out: dict = {}
    starts = [p.start_s for p in mission.phases]
    ends = [*starts[1:], math.inf]
    for slug, start, end in zip(slugs, starts, ends, strict=True):
        inside = np.flatnonzero((t >= start) & (t < end))
        if inside.size:
            s, o, c = error_norms(e[inside[-1]])
        else:
            s = o = c = None
        stop = (end if math.isfinite(end) else mission.end_s) - RMS_TAIL_S
        window = (t >= start + RMS_SKIP_S) & (t <= stop)
        rms = np.sqrt(np.mean(norms[window] ** 2, axis=0)) if window.any() else (None, None, None)
        values = (s, o, c, *(None if r is None else float(r) for r in rms))
        out.update({f"{pre}{slug}_{name}": v for name, v in zip(_PHASE_FIGURES, values, strict=True)})
    reference = np.asarray(inverse(q_d_end), dtype=float).reshape(3, 3)  # f^-1: R1, R2, R3 (SPEC §2)
    off = np.sqrt(((np.asarray(x[-1]).reshape(3, 3) - reference) ** 2).sum(axis=1)).max()
    return out | {f"{pre}final_position_error_m": float(off)}


def _max_speed(v: np.ndarray) -> float:
    """The largest vehicle speed in ``v`` (..., 3 vehicles or more, 3)."""
    return float(np.sqrt((v**2).sum(axis=-1)).max())


def _min_separation(x: np.ndarray) -> float | None:
    """The smallest distance between two of the vehicles over the run, ``x`` (N, n, 3)."""
    n = x.shape[1]
    best = math.inf
    for a in range(n):
        for b in range(a + 1, n):
            best = min(best, float(np.sqrt(((x[:, a] - x[:, b]) ** 2).sum(axis=1)).min()))
    return _finite(best)


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None
