"""The command line exists and reports its subcommands."""

import subprocess
import sys


def test_help_lists_subcommands():
    out = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for cmd in ("simulate", "plot", "sitl", "fly", "demo"):
        assert cmd in out
