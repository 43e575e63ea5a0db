"""The emulator's MAVLink byte stream, pinned: every frame the same bytes as before issue 12.

benchmarks/bench_sitl_rtf.py's scripted flight (4 vehicles of each flavour: boot and readiness
stages, take-off, position then velocity targets, the velocity timeout, RTL or LAND, disarm;
every default stream) hashes every datagram each vehicle sends, in order. The SHA-256 below
is the base commit's (ac68511, the emulator before it was made fast: one vehicle at a time,
pymavlink packing); the datagrams are fewer now (runs of periods share them) but their
concatenation must be the same bytes, one vehicle at a time and vectorised.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

BASE_SHA256 = "455a39ff5a2d5e531c13509b0faf7269bee13ba0f683a0b355e06defd3108314"


def _bench():
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_sitl_rtf.py"
    spec = importlib.util.spec_from_file_location("bench_sitl_rtf", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("vectorise", [False, True], ids=["one-at-a-time", "vectorised"])
def test_scripted_flight_sends_the_base_commits_bytes(vectorise):
    out = _bench()._flight_hash(vectorise)
    assert out["sha256"] == BASE_SHA256
