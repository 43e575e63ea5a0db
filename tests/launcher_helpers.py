"""What the two real-autopilot launchers' tests share: the launcher run as a user runs it, and
`fly` flown against the instances it started."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
from pathlib import Path

from test_fly_helpers import PAPER, ROOT

from gcs_formation.autopilots.common import log_tail


def fake_autopilot(inst_from_argv: str, record: str, failure: str) -> str:
    """The script of a fake autopilot binary (the launchers' tests, no real build): ``inst_from_argv``
    is an expression for its instance number from ``sys.argv``; ``record`` the lines that write
    what the test reads in its working directory; ``failure`` what a failing one prints. It prints
    "fake ... starting" on stdout and a line on stderr, and sleeps until SIGTERM (then leaves a
    got-sigterm file and exits 0). FAKE_MODE_<instance> makes one misbehave: ``exitC`` exits with
    code C (after FAKE_EXIT_AFTER s, counted once every other instance's workdir has its "ready"
    file: its SIGTERM handling in place, so that a stop as early as that finds it), ``stubborn``
    ignores SIGTERM. SIGTERM's handling is set before anything else: the launcher may stop an
    instance as soon as another exits."""
    return f"""#!{sys.executable}
import json, os, signal, sys, time
def on_term(*_):
    open("got-sigterm", "w").close()
    sys.exit(0)
inst = {inst_from_argv}
mode = os.environ.get("FAKE_MODE_" + inst, "")
if mode == "stubborn":
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
elif not mode.startswith("exit"):
    signal.signal(signal.SIGTERM, on_term)
{record}
print(f"fake {{os.path.basename(sys.argv[0])}} instance {{inst}} starting", flush=True)
print("fake stderr line", file=sys.stderr, flush=True)
if mode.startswith("exit"):
    here = os.path.basename(os.getcwd())
    others = [d for d in os.listdir("..") if d != here and os.path.isdir(os.path.join("..", d))]
    t_end = time.monotonic() + 10
    def all_ready():
        return all(os.path.exists(os.path.join("..", d, "ready")) for d in others)
    while time.monotonic() < t_end and not all_ready():
        time.sleep(0.01)
    time.sleep(float(os.environ.get("FAKE_EXIT_AFTER", "0")))
    print({failure!r} + inst, flush=True)
    sys.exit(int(mode[4:]))
open("ready", "w").close()
while True:
    time.sleep(0.05)
"""


class LauncherCli:
    """`python -m gcs_formation.cli SUBCOMMAND ...`; stdout read line by line (``next_line``)."""

    def __init__(self, subcommand: str, *args: str, env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gcs_formation.cli", subcommand, *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})},
        )  # fmt: skip
        self.lines: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:
            for line in self.proc.stdout:
                self.lines.put(line.rstrip("\n"))
            self.lines.put(None)

        threading.Thread(target=pump, daemon=True).start()

    def next_line(self, timeout: float = 20) -> str:
        """The next stdout line; AssertionError with its stderr if the launcher exited."""
        line = self.lines.get(timeout=timeout)
        if line is None:
            self.proc.wait(5)
            raise AssertionError(f"exited {self.proc.returncode}: {self.proc.stderr.read()}")
        return line

    def finish(self, timeout: float = 20) -> tuple[int, str]:
        try:
            _, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        return self.proc.returncode, err


def fly_paper(sitl, log_dir: Path, timeout_s: float) -> tuple[subprocess.CompletedProcess, str]:
    """`gcs-formation fly` the paper mission against ``sitl``'s instances, started at once as a
    user would; (the finished process, the tail of each instance's log). Checks that no instance
    exited by itself during the flight."""
    try:
        fly = subprocess.run(
            [
                sys.executable, "-m", "gcs_formation.cli", "fly", "--vehicles", sitl.vehicles_arg,
                "--mission", str(PAPER), "--log", str(log_dir),
            ],
            cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
        )  # fmt: skip
    finally:
        tails = "\n".join(f"--- {p}:\n{log_tail(p, 8)}" for p in sitl.log_paths)
    sitl.poll()  # no instance exited by itself during the flight
    return fly, tails
