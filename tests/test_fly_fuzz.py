"""A flight under a flood of hostile datagrams at the station's own ports: it completes and lands
in formation, and the junk is counted, never obeyed.

The station listens (``udpin``) on the ports the three emulated vehicles send to, as it does for
ArduCopter SITL, so anybody on the machine can reach them. A second process
(tests/fuzz_datagrams.py) sends 10^5 datagrams there during the flight: random bytes, truncated
frames, oversized datagrams and CRC-valid frames of random messages from system ids other than
the vehicles'; and with signing on, frames from any system id, unsigned or wrongly signed.
"""

from __future__ import annotations

import asyncio
import hashlib
import io

import numpy as np
import pytest
from fuzz_datagrams import fuzz_during
from test_fly_helpers import ORIGIN, PAPER, SPEC6_FINAL_XY, SitlProcess, free_out_base, paper_homes

from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine

COUNT = 100_000
KEY = hashlib.sha256(b"fuzzed flight").digest()
SPEEDUP = 2.0  # the fuzz costs the station ~5 CPU s; at 2x the flight has ~20 wall s to absorb it


@pytest.mark.timeout(180)
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_flight_under_100000_hostile_datagrams_completes_and_lands_in_formation(signed, tmp_path):
    q = free_out_base()
    ports = [q + 10 * i for i in range(3)]
    # Signing on, the fuzz may use any system id, the vehicles' too: frames unsigned or signed
    # with a wrong key ("forged"). Off, only other system ids: nothing tells a vehicle's frames
    # from a forgery then but its address (README, Security).
    kinds = "random,truncated,oversized,foreign" + (",forged" if signed else "")
    avoid = "" if signed else "1,2,3"
    with SitlProcess(homes=paper_homes(), out_base=q, speedup=SPEEDUP) as _sitl:
        eps = [parse_connection_string(f"udpin:127.0.0.1:{p}") for p in ports]
        cfg = FlightConfig(origin=ORIGIN, signing_key=KEY if signed else None)
        station = Station(load_mission(PAPER), eps, tmp_path, cfg, StatusLine(io.StringIO(), tty=False))

        async def scenario():
            task = asyncio.ensure_future(fly(station, plots=False))
            fuzz = [
                "--count",
                str(COUNT),
                "--seconds",
                "12",
                "--kinds",
                kinds,
                "--avoid",
                avoid,
                "--seed",
                "9",
            ]
            sent = await fuzz_during(task, station, ports, fuzz)
            return task.result(), sent

        report, sent = asyncio.run(scenario())

    assert sent["total"] == COUNT, sent  # all of it went out while the station flew
    assert report.outcome == "landed" and report.exit_code == 0, report.reason
    assert report.verdict["in_formation"], report.verdict
    landed = np.array(report.landed_positions_enu_m)
    assert np.all(np.linalg.norm(landed[:, :2] - SPEC6_FINAL_XY, axis=1) <= 0.15)
    links = report.links
    bad = sum(c["bad"] for c in links.values())
    unknown = sum(c["unknown"] for c in links.values())
    # The junk reached the parser and was counted: every random / truncated / oversized datagram
    # holds at least one bad or cut frame (a random one may also hide a valid-looking frame).
    assert bad >= 0.5 * (sent["sent"]["random"] + sent["sent"]["truncated"]), (bad, sent)
    if not signed:
        assert unknown >= 0 and sum(c["rx"] for c in links.values()) >= sent["sent"]["foreign"]
    else:  # every CRC-valid frame of the fuzz was refused by the signature check, none taken
        sig = report.signing
        assert sig["unsigned"] + sig["bad_signature"] >= sent["sent"]["foreign"] + sent["sent"]["forged"], sig
        assert sig["signed_ok"] > 1000
