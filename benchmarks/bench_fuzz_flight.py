"""The paper mission flown under a flood of hostile datagrams, beside the same flight without.

Three emulated vehicles send to the station's ``udpin`` ports; tests/fuzz_datagrams.py, its own
process, sends ``--count`` datagrams (default 10^6) to those ports over ``--seconds`` while the
station flies: random bytes, truncated and oversized datagrams, CRC-valid frames of random
messages from other system ids, and with ``--signed`` (the station and the vehicles sign with a
key) frames of random messages from any system id, unsigned or signed with a wrong key. The
baseline flight comes first, in the same run, so the two are compared on the same machine state.

    .venv/bin/python benchmarks/bench_fuzz_flight.py [--count 1000000] [--seconds 22] [--speedup 1] [--signed]

Prints, per flight: exit and verdict, phase-end errors, landed x-y, tick p50 / p99 and late ticks,
what the links counted (bad, unknown, rx), the signing counters; no pass/fail.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import io
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from fuzz_datagrams import fuzz_during  # noqa: E402
from test_fly_helpers import ORIGIN, PAPER, SitlProcess, free_out_base, paper_homes  # noqa: E402

from gcs_formation.figures import figures  # noqa: E402
from gcs_formation.mavlink import parse_connection_string  # noqa: E402
from gcs_formation.mission import load_mission  # noqa: E402
from gcs_formation.station.flight import FlightConfig, Station, fly  # noqa: E402
from gcs_formation.station.status import StatusLine  # noqa: E402

KEY = hashlib.sha256(b"bench_fuzz_flight").digest()


async def _flight(ports: list[int], log_dir: Path, fuzz_args: list[str] | None, signed: bool) -> tuple:
    eps = [parse_connection_string(f"udpin:127.0.0.1:{p}") for p in ports]
    cfg = FlightConfig(origin=ORIGIN, signing_key=KEY if signed else None)
    station = Station(load_mission(PAPER), eps, log_dir, cfg, StatusLine(io.StringIO(), tty=False))
    task = asyncio.ensure_future(fly(station, plots=False))
    sent = None
    if fuzz_args is not None:
        sent = await fuzz_during(task, station, ports, fuzz_args, finish=False)
    else:
        await asyncio.wait({task})
    e = task.exception()
    outcome = None if e is None else f"{type(e).__name__}: {e}"  # the figures say what happened
    return station.report, sent, outcome


def run(label: str, args, fuzz: bool) -> dict:
    q = free_out_base()
    ports = [q + 10 * i for i in range(3)]
    kinds = "random,truncated,oversized,foreign" + (",forged" if args.signed else "")
    fuzz_args = ["--count", str(args.count), "--seconds", str(args.seconds), "--kinds", kinds, "--seed", "1"]
    # With --signed the station's SETUP_SIGNING gives the emulated vehicles the key.
    with (
        tempfile.TemporaryDirectory() as d,
        SitlProcess(homes=paper_homes(), out_base=q, speedup=args.speedup),
    ):
        report, sent, outcome = asyncio.run(_flight(ports, Path(d), fuzz_args if fuzz else None, args.signed))
        f = figures(d) if report.ticks > 1 else {}
    links = report.links.values()
    row = {
        "flight": label,
        "exit": report.exit_code,
        "outcome": outcome or report.outcome,
        "in formation": (report.verdict or {}).get("in_formation"),
        "sent": sent["total"] if sent else 0,
        "bad": sum(c["bad"] for c in links),
        "unknown": sum(c["unknown"] for c in links),
        "rx": sum(c["rx"] for c in links),
        "address conflicts": sum(c["address_conflicts"] for c in links),
        "signing rejected": sum(v for k, v in (report.signing or {}).items() if k != "signed_ok"),
        "tick p50 us": report.tick_wall_us_p50,
        "tick p99 us": report.tick_wall_us_p99,
        "late ticks": report.late_ticks,
        "B shape": f.get("b_end_shape"),
        "B centroid m": f.get("b_end_centroid_m"),
        "B RMS centroid m": f.get("b_rms_centroid_m"),
        "landed x-y max m": f.get("landed_xy_max_m"),
    }
    print(json.dumps(row), flush=True)
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=1_000_000)
    p.add_argument(
        "--seconds", type=float, default=22.0,
        help="spread the datagrams over this long (the flight at 1x lasts ~30 s after its links open)",
    )  # fmt: skip
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--signed", action="store_true", help="station and vehicles sign; fuzz from any system id")
    args = p.parse_args()
    rows = [run("baseline", args, False), run(f"{args.count:.0e} datagrams", args, True)]
    keys = list(rows[0])
    print("\n| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(_cell(r[k]) for k in keys) + " |")


def _cell(x) -> str:
    return "" if x is None else f"{x:.3f}" if isinstance(x, float) else str(x)
    return 0


if __name__ == "__main__":
    sys.exit(main())
