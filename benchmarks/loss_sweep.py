"""Fly the paper's mission N times through a lossy, jittery link and print what came of it.

Each run starts, as subprocesses (stopped afterwards by their PIDs):

* ``python -m sitl --count 3 --flavour ardupilot --speedup S --base-port 0 --out-base 0
  --homes=...`` (ephemeral ports; the homes put the vehicles on the paper's start triangle
  around the origin -35.363261, 149.165230, 584: R1 at (0, 0), R2 at (3, 0), R3 at (0, 3));
* ``tests/lossy_relay.py`` in front of all three vehicles (``--loss`` each way, ``--jitter-ms``
  divided by the speed-up, seed ``--seed`` + run index);
* ``gcs-formation fly --vehicles udpout:127.0.0.1:P1,udpout:...:P2,udpout:...:P3 --mission
  configs/paper.toml --log RUN_DIR`` (``python -m gcs_formation.cli``). ``fly`` has no
  ``--origin``: the world origin is R1's home, which the homes put at the paper's origin.

and prints, per run: the exit code, the outcome and reason from summary.json, the phase-end
errors (shape / orientation / centroid norms at A end 4.95 s and B end 14.95 s) and the landed
worst x-y distance from SPEC §6's final formation (``gcs_formation.figures.figures``), the
relay's counters, and the end of fly's stderr when it failed. Then one Markdown table of all
runs, and everything as JSON in OUT/results.json.

    .venv/bin/python benchmarks/loss_sweep.py --loss 0.3 [--runs 5] [--jitter-ms 50]
        [--speedup 1] [--seed 1] [--out runs/loss-sweep-<time>] [--tree DIR]
    .venv/bin/python benchmarks/loss_sweep.py --table OUT/results.json   # the table again

``--tree DIR`` flies another checkout's code (its ``sitl`` and ``src``; e.g. a ``git archive`` of
a commit), the relay always from this one. Every port is ephemeral (32768-60999 on Linux), so
never in 14540-14580 or 18570-18580. The runs are one after another, never at the same time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from lossy_relay import LossyRelayProcess  # noqa: E402

ORIGIN = (-35.363261, 149.165230, 584.0)
START_ENU = ((0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (0.0, 3.0, 0.0))  # configs/paper.toml's [initial_positions]
FIGURE_KEYS = (
    ("a_end_shape", "A shape"),
    ("a_end_orientation_rad", "A orient"),
    ("a_end_centroid_m", "A centroid"),
    ("b_end_shape", "B shape"),
    ("b_end_orientation_rad", "B orient"),
    ("b_end_centroid_m", "B centroid"),
    ("b_rms_centroid_m", "B RMS c."),
    ("landed_xy_max_m", "landed x-y max"),
)
# Run in the flown tree: its own gcs_formation, so the figures match the code that flew.
FIGURES_SNIPPET = (
    "import json, sys\n"
    "from gcs_formation.figures import figures\n"
    "try:\n"
    "    print(json.dumps(figures(sys.argv[1])))\n"
    "except Exception as e:\n"
    "    print(json.dumps({'error': f'{type(e).__name__}: {e}'}))\n"
)


def tree_env(tree: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree / "src"), str(tree), env.get("PYTHONPATH", "")]).rstrip(
        os.pathsep
    )
    env["PYTHONUNBUFFERED"] = "1"
    return env


def paper_homes(tree: Path) -> str:
    """--homes for the paper's start triangle around ORIGIN (the tangent plane fly uses)."""
    code = (
        "import sys\n"
        "from gcs_formation.frames import LocalTangentPlane\n"
        "import numpy as np\n"
        f"lat, lon, alt = LocalTangentPlane(*{ORIGIN!r}).to_geodetic(np.array({START_ENU!r}))\n"
        "print(';'.join(f'{a:.9f},{b:.9f},{c:.3f}' for a, b, c in zip(lat, lon, alt)))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=tree, env=tree_env(tree), capture_output=True, text=True, timeout=60
    )
    if r.returncode != 0:
        raise SystemExit(f"loss_sweep: cannot compute the homes: {r.stderr.strip()}")
    return r.stdout.strip()


class Sitl:
    """``python -m sitl`` with ephemeral listen ports and no telemetry to 14550+; stderr to a file."""

    def __init__(self, tree: Path, speedup: float, homes: str, log: Path) -> None:
        self.args = [
            sys.executable, "-m", "sitl", "--count", "3", "--flavour", "ardupilot",
            "--speedup", f"{speedup:g}", "--base-port", "0", "--out-base", "0", f"--homes={homes}",
        ]  # fmt: skip
        self.tree, self.log = tree, log
        self.proc: subprocess.Popen | None = None
        self.ports: list[int] = []

    def __enter__(self) -> Sitl:
        self._err = open(self.log, "w", encoding="utf-8")  # closed in __exit__
        self.proc = subprocess.Popen(
            self.args,
            cwd=self.tree,
            env=tree_env(self.tree),
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
        )
        lines: queue.Queue[str | None] = queue.Queue()

        def read() -> None:
            for x in self.proc.stdout:
                lines.put(x)
            lines.put(None)

        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + 30
        while True:
            try:
                line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                self.__exit__()
                raise RuntimeError("the SITL did not print 'SITL ready' within 30 s") from None
            if line is None:
                self.__exit__()
                raise RuntimeError(f"the SITL exited at start: {self.log.read_text()[-1000:]}")
            m = re.search(r"listen=127\.0\.0\.1:(\d+)", line)
            if m:
                self.ports.append(int(m.group(1)))
            if line.startswith("SITL ready"):
                return self

    def __exit__(self, *exc: object) -> None:
        stop(self.proc)
        self._err.close()


def stop(p: subprocess.Popen | None, timeout_s: float = 10.0) -> None:
    """SIGTERM to a process this script started (by its PID), SIGKILL if it lingers."""
    if p is None or p.poll() is not None:
        return
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


def fly(tree: Path, vehicles: str, run_dir: Path, timeout_s: float) -> tuple[int | str, float]:
    """`fly` as a subprocess; (exit code or 'timeout', wall s); its stdout/stderr in RUN_DIR."""
    args = [
        sys.executable, "-m", "gcs_formation.cli", "fly", "--vehicles", vehicles,
        "--mission", str(tree / "configs" / "paper.toml"), "--log", str(run_dir),
    ]  # fmt: skip
    t0 = time.monotonic()
    with (
        open(run_dir.parent / f"{run_dir.name}.fly.stdout", "w", encoding="utf-8") as out,
        open(run_dir.parent / f"{run_dir.name}.fly.stderr", "w", encoding="utf-8") as err,
    ):
        p = subprocess.Popen(args, cwd=tree, env=tree_env(tree), stdout=out, stderr=err, text=True)
        try:
            code: int | str = p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            code = "timeout"
            stop(p, 30)  # SIGTERM: fly lands the vehicles first
    return code, time.monotonic() - t0


def figures_of(tree: Path, run_dir: Path) -> dict:
    r = subprocess.run(
        [sys.executable, "-c", FIGURES_SNIPPET, str(run_dir)],
        cwd=tree, env=tree_env(tree), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    try:
        return json.loads(r.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        return {"error": r.stderr.strip()[-500:]}


def one_run(args, i: int, out: Path, homes: str) -> dict:
    run_dir = out / f"run-{i + 1}"
    seed = args.seed + i
    res: dict = {"run": i + 1, "seed": seed, "dir": str(run_dir)}
    with contextlib.ExitStack() as stack:
        sitl = stack.enter_context(Sitl(args.tree, args.speedup, homes, out / f"run-{i + 1}.sitl.log"))
        relay = stack.enter_context(
            LossyRelayProcess(
                sitl.ports,
                loss_up=args.loss,
                loss_down=args.loss,
                jitter_ms=args.jitter_ms,
                time_scale=args.speedup,
                seed=seed,
            )
        )
        vehicles = ",".join(relay.udpout(k) for k in range(3))
        res["exit"], res["wall_s"] = fly(args.tree, vehicles, run_dir, args.timeout_s)
        relay.stop()
        res["relay"] = relay.final_stats
    summary = run_dir / "summary.json"
    if summary.exists():
        s = json.loads(summary.read_text(encoding="utf-8"))
        res["outcome"], res["reason"] = s.get("outcome"), s.get("reason", "")
        res["mission_time_s"] = s.get("mission_time_s")
    else:
        res["outcome"], res["reason"] = None, "(no summary.json)"
    res["figures"] = figures_of(args.tree, run_dir) if (run_dir / "formation.csv").exists() else {}
    err = (out / f"{run_dir.name}.fly.stderr").read_text(encoding="utf-8", errors="replace")
    res["stderr_tail"] = err.strip().splitlines()[-args.tail :] if err.strip() else []
    return res


def fmt(v, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def relay_totals(stats: dict | None) -> dict[str, dict[str, int]]:
    tot = {w: {"received": 0, "forwarded": 0, "dropped": 0, "cut": 0} for w in ("up", "down")}
    for link in (stats or {}).get("links", []):
        for w in tot:
            for k in tot[w]:
                tot[w][k] += link[w][k]
    return tot


def print_run(res: dict, runs: int) -> None:
    f = res["figures"]
    print(
        f"run {res['run']}/{runs} (seed {res['seed']}): exit {res['exit']}, {res['outcome']}, "
        f"mission t {fmt(res.get('mission_time_s'), 2)} s, wall {res['wall_s']:.1f} s"
    )
    if res["reason"]:
        print(f"  reason: {res['reason']}")
    if f.get("error"):
        print(f"  figures: {f['error']}")
    elif f:
        print(
            "  A end: shape {} orient {} rad centroid {} m | B end: shape {} orient {} rad centroid {} m | "
            "B RMS centroid {} m | landed x-y max {} m".format(*(fmt(f.get(k)) for k, _ in FIGURE_KEYS))
        )
    for link in (res["relay"] or {}).get("links", []):
        parts = []
        for w in ("up", "down"):
            c = link[w]
            parts.append(
                f"{w} {c['received']} in, {c['forwarded']} out, {c['dropped']} dropped"
                + (f" ({c['dropped'] / c['received']:.1%})" if c["received"] else "")
            )
        print(f"  relay link {link['link']}: " + "; ".join(parts))
    if res["exit"] != 0 and res["stderr_tail"]:
        print("  fly stderr (end):")
        for line in res["stderr_tail"]:
            print(f"    {line}")
    sys.stdout.flush()


def short_reason(reason: str, width: int = 200) -> str:
    """The reason without connection details, '|'-free, at most ``width`` characters."""
    r = re.sub(r" \(system id \d+, [^()]*\)", "", reason).replace("|", "/").replace("\n", " ")
    r = r.removeprefix("before the formation moved: ")
    return r if len(r) <= width else r[: width - 3] + "..."


def table(results: list[dict]) -> str:
    head = [
        "run",
        "seed",
        "exit",
        "outcome",
        *(h for _, h in FIGURE_KEYS),
        "up lost %",
        "down lost %",
        "reason",
    ]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        tot = relay_totals(r["relay"])
        lost = [
            f"{100 * tot[w]['dropped'] / tot[w]['received']:.1f}" if tot[w]["received"] else "-"
            for w in ("up", "down")
        ]
        reason = short_reason(r["reason"] or "")
        cells = [str(r["run"]), str(r["seed"]), str(r["exit"]), str(r["outcome"])]
        cells += [fmt(r["figures"].get(k)) for k, _ in FIGURE_KEYS]
        rows.append("| " + " | ".join([*cells, *lost, reason]) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--loss", type=float, default=None, help="loss probability each way, 0..1")
    p.add_argument("--jitter-ms", type=float, default=50.0, help="uniform 0..J ms per datagram (default 50)")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--speedup", type=float, default=1.0, help="SITL speed-up; the jitter is divided by it")
    p.add_argument("--seed", type=int, default=1, help="the relay's seed for run 1 (run k: seed + k - 1)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default runs/loss-sweep-<time>)")
    p.add_argument("--tree", type=Path, default=ROOT, help="checkout whose sitl and gcs_formation fly")
    p.add_argument("--timeout-s", type=float, default=None, help="wall s per flight (default 60 + 240 / S)")
    p.add_argument("--tail", type=int, default=6, help="lines of fly's stderr shown when it failed")
    p.add_argument("--table", type=Path, default=None, metavar="RESULTS_JSON",
                   help="only print the table of an earlier sweep's results.json")  # fmt: skip
    args = p.parse_args(argv)
    if args.table is not None:
        print(table(json.loads(args.table.read_text(encoding="utf-8"))["results"]))
        return 0
    if args.loss is None:
        p.error("--loss is required (or --table)")
    if not 0.0 <= args.loss <= 1.0:
        p.error("--loss must be in [0, 1]")
    args.tree = args.tree.resolve()
    if args.timeout_s is None:
        args.timeout_s = 60.0 + 240.0 / args.speedup
    out = args.out or ROOT / "runs" / time.strftime("loss-sweep-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    homes = paper_homes(args.tree)
    print(
        f"loss sweep: {args.runs} runs, loss {args.loss:g} each way, jitter 0..{args.jitter_ms:g} ms "
        f"(/{args.speedup:g}), speed-up {args.speedup:g}, seeds {args.seed}..{args.seed + args.runs - 1}, "
        f"tree {args.tree}, out {out}",
        flush=True,
    )
    results = []
    for i in range(args.runs):
        results.append(one_run(args, i, out, homes))
        print_run(results[-1], args.runs)
    record = {"args": {k: str(v) for k, v in vars(args).items()}, "results": results}
    (out / "results.json").write_text(json.dumps(record, indent=1), encoding="utf-8")
    ok = sum(r["exit"] == 0 for r in results)
    print(
        f"\n{ok}/{len(results)} flights exited 0 "
        f"(loss {args.loss:g} each way, jitter {args.jitter_ms:g} ms)\n"
    )
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
