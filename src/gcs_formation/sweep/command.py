"""`gcs-formation sweep SPEC.toml`: validate, resume, run, tabulate, plot.

Exit codes: 0 the sweep is complete (failed runs are rows with their error, counted in the
summary); 2 a bad spec, mission or option (one line), or an output directory holding another
sweep's table; 1 a worker process died or the cluster failed (the runs done so far are kept);
130 / 143 Ctrl-C / SIGTERM (likewise: run the same command again to resume).
"""

from __future__ import annotations

import contextlib
import datetime
import math
import signal
import statistics
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from gcs_formation.errors import UserError
from gcs_formation.sweep.engine import (
    EngineFailed,
    Stopped,
    SweepProgress,
    chunk_size,
    dask_client,
    local_workers,
    run_dask,
    run_inline,
    run_pool,
)
from gcs_formation.sweep.plots import HISTOGRAMS_PNG
from gcs_formation.sweep.results import (
    MANIFEST_JSON,
    RESULTS_CSV,
    ResultsWriter,
    discard,
    read_manifest,
    read_results,
    rewrite_sorted,
    write_manifest,
)
from gcs_formation.sweep.run import RunContext, figure_columns
from gcs_formation.sweep.spec import SweepSpec, load_spec


def columns_of(spec: SweepSpec) -> list[str]:
    """results.csv's header."""
    params = [p.name for p in spec.parameters]
    offsets = [p.offset_column for p in spec.parameters if p.offset_column]
    return ["run", *params, *offsets, "error", *figure_columns(spec.phase_layout, spec.plan), "wall_s"]


def _chunks(spec: SweepSpec, todo: list[int], size: int) -> Iterator[list]:
    for k in range(0, len(todo), size):
        yield [(i, spec.run(i).overrides) for i in todo[k : k + size]]


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[None]:
    """Ctrl-C and SIGTERM raise `Stopped` in the main thread while the sweep runs."""

    def handler(signum, _frame):
        raise Stopped(130 if signum == signal.SIGINT else 143)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def run_sweep_cli(
    spec_path: Path,
    *,
    out: Path | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk: int | None = None,
    restart: bool = False,
    retry_failed: bool = False,
    plots: bool = True,
    quiet: bool = False,
) -> int:
    started = time.perf_counter()
    if workers is not None and scheduler is not None:
        raise UserError("--workers is for local runs: a Dask cluster (--scheduler) has its own workers")
    if workers is not None and workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")
    if chunk is not None and chunk < 1:
        raise UserError(f"--chunk must be at least 1, got {chunk}")
    spec = load_spec(spec_path, out)
    columns = columns_of(spec)
    out_dir = spec.out
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out_dir}: cannot make the directory: {e.strerror or e}") from None
    results_path = out_dir / RESULTS_CSV
    fingerprint = spec.fingerprint()
    if restart:
        discard(
            out_dir,
            [RESULTS_CSV, MANIFEST_JSON, HISTOGRAMS_PNG, *(p.name for p in out_dir.glob("sweep-*.png"))],
        )
    manifest = read_manifest(out_dir)
    if results_path.exists() and (manifest is None or manifest.get("fingerprint") != fingerprint):
        raise UserError(
            f"{out_dir}: holds the results of another sweep (its {MANIFEST_JSON} names another mission, "
            "parameters, seed, draws or dt); --restart discards them, or choose another --out"
        )
    rows = read_results(results_path, columns)
    if retry_failed:
        rows = {i: r for i, r in rows.items() if not r["error"]}
    try:
        rewrite_sorted(results_path, columns, rows)  # a torn last line repaired before appending
    except OSError as e:
        raise UserError(f"--out {out_dir}: cannot write {results_path}: {e.strerror or e}") from None
    n = spec.n_runs
    todo = [i for i in range(n) if i not in rows]
    context = RunContext(spec.mission_path, spec.base, spec.plan, spec.dt_s)

    client = dask_client(scheduler) if scheduler is not None and todo else None
    if client is not None:
        n_workers = max(1, sum(client.nthreads().values()))
        engine = f"on Dask at {scheduler} ({n_workers} worker threads)"
    else:
        n_workers = min(workers or local_workers(), max(1, len(todo)))
        engine = "in this process" if n_workers == 1 else f"on {n_workers} local worker processes"
    size = chunk or chunk_size(len(todo), n_workers)
    manifest = {
        "spec": str(spec.source),
        "mission": str(spec.mission_path),
        "fingerprint": fingerprint,
        "runs": n,
        "dt_s": spec.dt_s,
        "seed": spec.seed,
        "draws": spec.draws,
        "parameters": spec.describe(),
        "columns": columns,
        "status": "running",
        "engine": engine,
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    write_manifest(out_dir, manifest)
    print(
        f"sweep {spec.source.name}: {n} runs of {spec.mission_path.name} (dt {spec.dt_s:g} s), "
        f"{len(rows)} done before, {len(todo)} to run {engine}",
        flush=True,
    )
    progress = SweepProgress(n, len(rows), quiet=quiet)
    new_failed = 0

    def on_result(results: list) -> None:
        nonlocal new_failed
        out_rows = []
        for index, figs in results:
            run = spec.run(index)
            row = {"run": index, **dict(zip((p.name for p in spec.parameters), run.values, strict=True))}
            row |= run.offset_norms | figs
            row["error"] = figs.get("error", "")
            out_rows.append(row)
        writer.write(out_rows)
        failed = sum(1 for r in out_rows if r["error"])
        new_failed += failed
        progress.update(len(out_rows), failed)

    run_started = time.perf_counter()
    code = 0
    try:
        with ResultsWriter(results_path, columns) as writer, _stop_on_signals():
            chunks = _chunks(spec, todo, size)
            if client is not None:
                run_dask(client, context, chunks, on_result)
            elif n_workers == 1:
                run_inline(context, chunks, on_result)
            else:
                run_pool(context, chunks, n_workers, on_result)
    except Stopped as e:
        code = e.exit_code
    except EngineFailed as e:
        progress.close()
        print(f"gcs-formation: error: sweep stopped: {e}", file=sys.stderr)
        code = 1
    finally:
        progress.close()
        if client is not None:
            client.close()
    run_s = time.perf_counter() - run_started
    rows = read_results(results_path, columns)
    manifest |= {"done": len(rows), "failed": sum(1 for r in rows.values() if r["error"]), "run_s": run_s}
    if code:
        manifest["status"] = "interrupted" if code != 1 else "failed"
        write_manifest(out_dir, manifest)
        print(
            f"sweep stopped: {len(rows)} of {n} runs in {results_path}; run the same command again to resume",
            file=sys.stderr,
        )
        return code
    rewrite_sorted(results_path, columns, rows)
    written = [results_path]
    ran = [r for r in rows.values() if not r["error"]]
    if plots:
        from gcs_formation.sweep.plots import plot_sweep

        written += plot_sweep(out_dir, spec, ran, len(rows) - len(ran))
    manifest |= {
        "status": "complete",
        "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "wall_s": time.perf_counter() - started,
    }
    written.append(write_manifest(out_dir, manifest))
    new = len(todo)
    rate = f", {new / run_s:.1f} runs/s" if new and run_s > 0 else ""
    print(
        f"swept {n} runs ({new} new in {run_s:.1f} s{rate}, {n - new} done before); "
        f"{manifest['failed']} failed{' (see the error column)' if manifest['failed'] else ''}; "
        f"wall time {time.perf_counter() - started:.1f} s"
    )
    for line in _figure_lines(columns, ran):
        print(line)
    print(f"wrote {out_dir}: {', '.join(p.name for p in written)}")
    return 0


def _figure_lines(columns: list[str], rows: list[dict[str, str]]) -> list[str]:
    """Median and worst of the headline figures over the runs that ran."""
    keys = [c for c in columns if c.endswith("_rms_centroid_m") and c.count(".") == 0]
    keys += [c for c in ("final_position_error_m", "saturated_s", "engaged_s") if c in columns]
    keys += [c for c in ("min_separation_m", "min_clearance_m") if c in columns]
    lines = []
    for key in keys:
        vals = []
        for r in rows:
            with contextlib.suppress(ValueError):
                v = float(r[key])
                if math.isfinite(v):
                    vals.append((v, r["run"]))
        if not vals:
            continue
        smallest = key.startswith("min_")
        worst = min(vals) if smallest else max(vals)
        word = "min" if smallest else "max"
        med = statistics.median(v for v, _ in vals)
        lines.append(f"  {key}: median {med:.3g}, {word} {worst[0]:.3g} (run {worst[1]})")
    return lines
