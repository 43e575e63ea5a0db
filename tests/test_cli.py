"""The command line exists and reports its subcommands."""

import os
import subprocess
import sys

import pytest


def test_help_lists_subcommands():
    out = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for cmd in ("simulate", "plot", "sitl", "fly", "demo"):
        assert cmd in out


BLAS_THREADS = """
import os, sys
if sys.argv[1] == "cli":
    import gcs_formation.cli  # noqa: F401
import numpy as np
a = np.ones((400, 400))
for _ in range(5):
    a @ a  # a product large enough for OpenBLAS to start its threads
print(len(os.listdir("/proc/self/task")), os.environ.get("OPENBLAS_NUM_THREADS"))
"""


def _threads_after_a_product(how: str, **env: str) -> tuple[int, str | None]:
    clean = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run(
        [sys.executable, "-c", BLAS_THREADS, how],
        env={**clean, **env},
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return int(out[0]), (None if out[1] == "None" else out[1])


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux's /proc to count threads")
def test_the_command_line_runs_numpy_on_one_blas_thread_unless_told_otherwise():
    plain, _ = _threads_after_a_product("numpy")
    if plain == 1:
        pytest.skip("numpy's BLAS runs one thread on this machine anyway (one core, or no OpenBLAS)")
    assert _threads_after_a_product("cli") == (1, "1")
    assert _threads_after_a_product("cli", OPENBLAS_NUM_THREADS="2") == (2, "2")  # the user's own wins
