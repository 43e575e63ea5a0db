"""The paper mission, heartbeat to disarm, through a lossy radio-like link on all three vehicles
(issue 9): tests/lossy_relay.py (its own process, 127.0.0.1 only) drops 30 % of the datagrams
each way and delays each by 0..50 ms of vehicle time, and the flight still lands in formation.

What has to survive the loss (docs/notes-lossy-links.md): every command of the launch and the
landing (resent within a budget of vehicle time, confirmed by the vehicle's state), the flight
parameters, 30 % of the 20 Hz setpoints and of the telemetry. The phase-end errors are held to the
smoke test's looser phase-A bound from before the braking curve (A 1.0 / 0.15 / 0.8) and its
phase-B bound (0.05 / 0.03 / 0.12); the landing to 0.15 m of SPEC §6's final formation, on the
vehicles' own telemetry (an independent listener on their out ports, not through the relay).

Sped up 4x, with the relay's jitter divided by 4 so that it stays 0..50 ms of vehicle time. The
relay's seed is fixed, so the same datagram sequence loses the same datagrams; the flight's own
timing still varies from run to run. At speed-up 1 the sweep flies this 5 of 5 (30 %) and 10 of 10
(15 %) times (benchmarks/loss_sweep.py, docs/notes-lossy-links.md "After").
"""

from __future__ import annotations

import asyncio
import io

import numpy as np
import pytest
from lossy_relay import LossyRelayProcess
from test_fly_helpers import (
    ORIGIN,
    PAPER,
    SPEC6_FINAL_XY,
    SitlProcess,
    Watcher,
    enu_of,
    free_out_base,
    norms,
    paper_homes,
    phase_end_errors,
)

from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine

# 4x: three subprocesses (SITL, relay) and the station share a 2-core CI machine; at 4x a stall of
# the station or the relay costs less vehicle time than at the smoke test's 5x.
SPEEDUP = 4.0
LOSS = 0.30  # each way, every link
JITTER_MS = 50.0  # of vehicle time: the relay divides it by SPEEDUP
SEED = 9
TOLERANCES = {  # phase: (|[d1, d2, beta]|, |[phi, theta, psi]| rad, |[x, y, z]| m) at its end
    "A": (1.0, 0.15, 0.8),
    "B": (0.05, 0.03, 0.12),
}
LANDED_XY_TOL_M = 0.15
LOSS_BAND = (0.2, 0.4)  # the measured drop fraction, each way of each link


@pytest.mark.timeout(90)
def test_paper_mission_through_30_percent_loss_and_jitter_on_every_link_lands_in_formation(tmp_path):
    mission = load_mission(PAPER)
    q = free_out_base()
    status = io.StringIO()
    with (
        SitlProcess(homes=paper_homes(), out_base=q, speedup=SPEEDUP) as sitl,
        Watcher(q) as watcher,
        LossyRelayProcess(
            sitl.ports, loss_up=LOSS, loss_down=LOSS, jitter_ms=JITTER_MS, time_scale=SPEEDUP, seed=SEED
        ) as relay,
    ):
        eps = [parse_connection_string(relay.udpout(i)) for i in range(3)]
        station = Station(mission, eps, tmp_path, FlightConfig(origin=ORIGIN), StatusLine(status, tty=False))
        report = asyncio.run(fly(station, plots=False))
        watcher.wait_all_landed(timeout_s=10)  # the vehicles' own word, not the station's
        landed = np.array([enu_of(watcher.views[i].history[-1]) for i in (1, 2, 3)])
        stats = relay.stop()

    why = (report.outcome, report.reason, report.events)
    assert report.outcome == "landed" and report.exit_code == 0, why
    assert report.verdict["in_formation"], report.verdict
    assert report.mission_time_s > 19.9

    for (t, e), (phase, (tol_s, tol_o, tol_c)) in zip(
        phase_end_errors(tmp_path / "formation.csv", boundaries=(5.0, 15.0)), TOLERANCES.items(), strict=True
    ):
        s, o, c = norms(e)
        assert s <= tol_s and o <= tol_o and c <= tol_c, (
            f"phase {phase} end t={t:.2f}: shape {s:.3f} (<= {tol_s}), orientation {o:.3f} (<= {tol_o}), "
            f"centroid {c:.3f} (<= {tol_c}); {report.late_ticks} late ticks, events {report.events}"
        )

    xy_err = np.linalg.norm(landed[:, :2] - SPEC6_FINAL_XY, axis=1)
    assert np.all(xy_err <= LANDED_XY_TOL_M), f"landed x-y errors {xy_err} m"
    assert np.allclose(np.array(report.landed_positions_enu_m), landed, atol=0.05)

    # The link really was lossy: the relay dropped ~30 % each way of each link, with the jitter on.
    assert stats is not None and stats["event"] == "exit", stats
    assert stats["jitter_ms"] == pytest.approx(JITTER_MS) and stats["time_scale"] == pytest.approx(SPEEDUP)
    for link in stats["links"]:
        for way in ("up", "down"):
            c = link[way]
            assert c["received"] > 300, (link["link"], way, c)  # a whole flight's traffic
            assert c["cut"] == 0, (link["link"], way, c)
            lost = c["dropped"] / c["received"]
            assert LOSS_BAND[0] <= lost <= LOSS_BAND[1], f"link {link['link']} {way}: {lost:.1%} lost ({c})"
