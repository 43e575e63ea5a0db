"""Offline reproduction of a mission: null-space controller + kinematic robots (paper Section V).

Robots are ideal integrators, ẋ = ẋ_d, stepped with forward Euler: x(k+1) = x(k) + ẋ_d(k) dt, where
ẋ_d(k) comes from SPEC §4 (eq. 21) on the measured x(k) and the mission reference at t(k).
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from gcs_formation.errors import UserError
from gcs_formation.logs import formation_csv_path, write_formation_csv
from gcs_formation.mission import Mission, MissionError, load_mission


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """One simulated run, row k at mission time t[k] (s); N = number of samples (both ends included).

    x (N, 9) world ENU m; q, q_d, qdot_d (N, 9) SPEC q order; xdot_d (N, 9) m/s is the command applied
    from t[k] to t[k+1]; phase_index (N,); degenerate, saturated (N,) the controller's flags.
    """

    t: np.ndarray
    x: np.ndarray
    q: np.ndarray
    q_d: np.ndarray
    qdot_d: np.ndarray
    xdot_d: np.ndarray
    phase_index: np.ndarray
    degenerate: np.ndarray
    saturated: np.ndarray

    @property
    def final_positions_enu(self) -> np.ndarray:
        """(3, 3): rows R1, R2, R3 at the last sample, world ENU m."""
        return self.x[-1].reshape(3, 3)

    @property
    def error(self) -> np.ndarray:
        """q_d - q (N, 9), angles phi, theta, psi wrapped into (-pi, pi] (SPEC §0)."""
        from gcs_formation.formation import wrap_angle

        e = self.q_d - self.q
        e[:, 6:9] = wrap_angle(e[:, 6:9])
        return e


MAX_STEPS = 1_000_000
"""Steps one simulation may take: its four (steps, 9) float arrays stay near 300 MB."""


def time_grid(end_s: float, dt_s: float) -> np.ndarray:
    """0, dt, 2 dt, ... up to and including end_s (the last step is shorter if dt does not divide it)."""
    n = max(1, math.ceil(end_s / dt_s - 1e-9))
    t = np.arange(n + 1) * dt_s
    t[-1] = end_s
    return t


def reference_table(mission: Mission, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``mission.reference`` at each of the times ``t`` (s, >= 0): q_d and qdot_d (N, 9) and the
    phase index (N,), evaluated phase by phase on arrays. The centroid signals take the same
    elementwise operations either way, so the numbers are `reference`'s bit for bit; one call
    costs about what 20 steps of `reference` do."""
    t = np.asarray(t, dtype=float)
    phase = np.searchsorted(mission.phase_start_times, t, side="right") - 1  # bisect_right, as phase_index
    q_d = np.zeros((len(t), 9))
    qdot_d = np.zeros((len(t), 9))
    for i, p in enumerate(mission.phases):
        rows = np.flatnonzero(phase == i)
        if rows.size == 0:
            continue
        pos, vel, _ = p.centroid.evaluate(t[rows])
        q_d[rows, 0:3] = pos.T
        q_d[rows, 3:9] = p.q1_d
        if p.centroid_feedforward:
            qdot_d[rows, 0:3] = vel.T
    return q_d, qdot_d, phase


def check_step(mission: Mission, dt_s: float) -> None:
    """Reject a step the loop cannot use: non-positive, longer than the mission, or lambda*dt >= 1.

    With forward Euler each error shrinks by (1 - lambda dt) per step; at lambda dt >= 1 it overshoots
    every step instead of decaying like exp(-lambda t) (SPEC §4).
    """
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise UserError(f"--dt must be a positive number of seconds, got {dt_s!r}")
    if dt_s > mission.end_s:
        raise UserError(f"--dt {dt_s:g} s is longer than the mission ({mission.end_s:g} s)")
    steps = mission.end_s / dt_s
    if steps > MAX_STEPS:
        raise UserError(
            f"--dt {dt_s:g} s: {steps:.3g} steps for the {mission.end_s:g} s mission, at most "
            f"{MAX_STEPS:,} (about {MAX_STEPS * 4 * 9 * 8 / 1e6:.0f} MB of arrays); use a larger --dt"
        )
    lam = float(max(mission.lambda1.max(), mission.lambda2.max()))
    if lam * dt_s >= 1.0:
        raise UserError(
            f"--dt {dt_s:g} s is too coarse for the gains in {mission.source} (largest lambda {lam:g} 1/s): "
            f"lambda*dt must be < 1, i.e. dt < {1.0 / lam:.3g} s"
        )


def require_initial_positions(mission: Mission) -> None:
    """MissionError unless the mission gives its start positions (simulate starts there)."""
    if mission.initial_positions_enu is None:
        raise MissionError(
            mission.source,
            f"{mission.key_prefix}initial_positions",
            "missing: simulate needs r1_enu_m, r2_enu_m, r3_enu_m",
        )


def run_simulation(
    mission: Mission, dt_s: float = 0.01, *, progress: Callable[[float], None] | None = None
) -> SimulationResult:
    """Simulate `mission` from its initial positions to end_s with step dt_s (s).

    `progress(fraction)` is called now and then with the fraction of mission time done (0..1).
    """
    from gcs_formation.formation import NullSpaceController

    require_initial_positions(mission)
    check_step(mission, dt_s)
    ctrl = NullSpaceController(
        lambda1=mission.lambda1,
        lambda2=mission.lambda2,
        max_speed_m_s=mission.max_speed_m_s,
        orientation_error=mission.orientation_error,
    )
    t = time_grid(mission.end_s, dt_s)
    n = len(t)
    x = np.empty((n, 9))
    q = np.empty((n, 9))
    q_d, qdot_d, phase = reference_table(mission, t)  # the reference does not depend on the state
    xdot_d = np.empty((n, 9))
    degenerate = np.empty(n, dtype=bool)
    saturated = np.empty(n, dtype=bool)

    x_k = np.array(mission.initial_positions_enu, dtype=float).reshape(9)
    report_every = max(1, n // 100)
    for k in range(n):
        out = ctrl.step(x_k, q_d[k], qdot_d[k])
        x[k], q[k], xdot_d[k] = x_k, out.q, out.xdot_d
        degenerate[k], saturated[k] = out.degenerate, out.saturated
        if k + 1 < n:
            x_k = x_k + out.xdot_d * (t[k + 1] - t[k])
        if progress is not None and (k % report_every == 0 or k + 1 == n):
            progress(t[k] / mission.end_s)
    return SimulationResult(t, x, q, q_d, qdot_d, xdot_d, phase, degenerate, saturated)


class Progress:
    """Percent done on a stream: one line rewritten in place on a terminal, else a line every 10 %."""

    def __init__(self, label: str, stream: TextIO | None = None) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = -1

    def __call__(self, fraction: float) -> None:
        pct = int(100 * min(max(fraction, 0.0), 1.0))
        step = 1 if self.tty else 10
        if pct // step == self._last // step and self._last >= 0:
            return
        self._last = pct
        if self.tty:
            self.stream.write(f"\r{self.label}: {pct:3d}%")
            if pct == 100:
                self.stream.write("\n")
        else:
            self.stream.write(f"{self.label}: {pct}%\n")
        self.stream.flush()


@contextlib.contextmanager
def writable_out(out_dir: Path, probe: Path) -> Iterator[None]:
    """Make the --out directory and check that ``probe`` (a file in it) can be written, before a
    run, so a bad --out costs no simulation (UserError naming it); a run that fails inside the
    block leaves no empty ``probe`` behind."""
    try:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out_dir}: cannot make the directory: {e.strerror or e}") from None
    existed = probe.exists()
    try:
        probe.open("a").close()  # the probe a permission check cannot be (root, read-only mounts)
    except OSError as e:
        raise UserError(f"--out {out_dir}: cannot write {probe}: {e.strerror or e}") from None
    try:
        yield
    except BaseException:
        if not existed:
            probe.unlink(missing_ok=True)
        raise


def out_error(out_dir: Path, e: OSError, path: Path) -> UserError:
    """A write into --out that failed, as the one-line error (the file named, else ``path``)."""
    return UserError(f"--out {out_dir}: cannot write {e.filename or path}: {e.strerror or e}")


def run_simulation_cli(mission_path: Path, dt_s: float, out_dir: Path, plot: bool) -> int:
    """`gcs-formation simulate`: load, simulate, write DIR/formation.csv (and the plots). Returns 0."""
    started = time.perf_counter()
    mission = load_mission(mission_path)
    check_step(mission, dt_s)
    csv_path = formation_csv_path(out_dir)
    with writable_out(out_dir, csv_path):
        result = run_simulation(mission, dt_s, progress=Progress("simulate"))
    try:
        write_formation_csv(csv_path, result.t, result.x, result.q, result.q_d)
        written = [csv_path]
        if plot:
            from gcs_formation.plots import plot_run_dir

            written += plot_run_dir(out_dir)
    except OSError as e:
        raise out_error(out_dir, e, csv_path) from None
    print(f"{_summary(mission, result, dt_s)}; wall time {time.perf_counter() - started:.2f} s")
    for p in written:
        print(f"wrote {p}")
    return 0


def _summary(mission: Mission, result: SimulationResult, dt_s: float) -> str:
    """One line: what was simulated and the final task errors."""
    e = result.error[-1]
    return (
        f"simulated {mission.name} ({mission.end_s:g} s, dt {dt_s:g} s, {len(result.t)} rows); final errors: "
        f"centroid {np.linalg.norm(e[0:3]):.2e} m, shape {np.abs(e[3:5]).max():.2e} m / {abs(e[5]):.2e} rad, "
        f"orientation {np.abs(e[6:9]).max():.2e} rad"
    )
