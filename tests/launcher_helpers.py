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
