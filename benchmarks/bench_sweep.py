"""Sweep throughput: 1000 paper missions (default controller, dt 0.01 s) on local worker processes.

The sweep (written to a temporary directory) is configs/paper.toml over a 10 x 10 grid of the gain
(``lambda``: both gains, 2.0-3.0 1/s) and the kinematic speed limit (``max_speed``, 5-14 m/s), with
10 seeded draws each of every start position (relative, normal, 0.2 m per coordinate): 1000 runs,
each the whole 20 s mission at dt 0.01 s (2001 steps). It runs as a user runs it, ``gcs-formation
sweep SPEC --workers N`` in a fresh interpreter, once without plots (the figure the issue's target
is about: 1000 runs in <= 60 s on 2 cores) and once more, resumed, to time the plots alone.

Figures, printed: the machine (cores, load average before and after), one run's cost in this
process (the mean of 20), and for the sweep its wall time (the whole command: interpreter, spec,
pool start, 1000 runs, table), the runs' own time and runs/s, the table's rows and failures, and the
plots' time.

    .venv/bin/python benchmarks/bench_sweep.py [--workers 2] [--runs 1000]
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"


def spec_text(out_dir: Path, draws: int) -> str:
    return f"""
[sweep]
mission = "{PAPER}"
dt_s = 0.01
draws = {draws}
seed = 13
out = "{out_dir}"

[[parameters]]
key = "lambda"
values = [2.0, 2.1, 2.2, 2.3, 2.4, 2.5, 2.6, 2.7, 2.8, 3.0]

[[parameters]]
key = "max_speed"
values = [5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0]

[[parameters]]
key = "start_positions"
normal = [0.0, 0.2]
relative = true
"""


def one_run_s(n: int = 20) -> float:
    """Mean wall time of one paper run (load from the parsed TOML, simulate, figures) in-process."""
    from gcs_formation.mission.loader import read_toml
    from gcs_formation.sweep.run import RunContext, run_chunk

    ctx = RunContext(PAPER, read_toml(PAPER), False, 0.01)
    run_chunk(ctx, [(0, ())])  # imports, caches
    t = time.perf_counter()
    run_chunk(ctx, [(i, ()) for i in range(n)])
    return (time.perf_counter() - t) / n


def sweep(spec: Path, workers: int, *extra: str) -> tuple[float, str]:
    cmd = [sys.executable, "-m", "gcs_formation.cli", "sweep", str(spec), "--workers", str(workers), *extra]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"sweep failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return wall, proc.stdout


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", type=int, default=1000, help="a multiple of 100 (the 10 x 10 grid)")
    args = ap.parse_args()
    draws = max(1, args.runs // 100)
    print(f"machine: {os.cpu_count()} cores; load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    per_run = one_run_s()
    print(f"one paper run in this process: {per_run * 1e3:.1f} ms (mean of 20)")
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        out_dir = Path(tmp) / "out"
        spec = Path(tmp) / "sweep-bench.toml"
        spec.write_text(spec_text(out_dir, draws), encoding="utf-8")
        n = 100 * draws
        wall, stdout = sweep(spec, args.workers, "--no-plots", "--quiet")
        m = re.search(r"(\d+) new in ([0-9.]+) s", stdout)
        runs_s = float(m.group(2)) if m else float("nan")
        with (out_dir / "results.csv").open(encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        failed = sum(1 for r in rows if r["error"])
        print(
            f"sweep of {n} paper missions on {args.workers} workers: wall time {wall:.1f} s (whole command), "
            f"runs {runs_s:.1f} s, {n / wall:.1f} runs/s overall, {n / runs_s:.1f} runs/s in the pool"
        )
        verdict = "met" if wall <= 60 else "MISSED"
        print(f"  results.csv: {len(rows)} rows, {failed} failed; target <= 60 s: {verdict}")
        plots_wall, _ = sweep(spec, args.workers, "--quiet")  # every run done: only the table and plots
        pngs = len(list(out_dir.glob("*.png")))
        print(f"  plots (resumed, nothing to run): {plots_wall:.1f} s for {pngs} PNGs")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
