"""Ground truth beside a flight (autopilots/truth.py, figures.truth_figures): the recorder writes
what HIL_STATE_QUATERNION datagrams say and drops garbage; a truth that equals the positions the
station flew on gives the station's own figures back (the clocks are aligned through the tlog)."""

from __future__ import annotations

import asyncio
import io
import socket
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_fly_helpers import ORIGIN, PAPER, SitlProcess, free_out_base, paper_homes, until

from gcs_formation.autopilots.truth import TRUTH_HEADER, TruthRecorder
from gcs_formation.figures import _tlog_clocks, figures, truth_figures
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_recorder_writes_each_true_position_and_counts_garbage(tmp_path):
    port = _free_udp_port()
    path = tmp_path / "0" / "truth.csv"
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with TruthRecorder([port], [path]) as rec, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        t0 = time.time()
        for k in range(5):
            m = mav.hil_state_quaternion_encode(
                0, [1, 0, 0, 0], 0, 0, 0, 473977420 + k, 85455940, 488000 + 10 * k, 0, 0, 0, 0, 0, 0, 0, 0
            )
            tx.sendto(m.pack(mav), ("127.0.0.1", port))
        tx.sendto(b"\xfd\x09truncated", ("127.0.0.1", port))
        tx.sendto(b"no mavlink at all", ("127.0.0.1", port))
        until(lambda: rec.samples[0] == 5 and rec.dropped >= 2, 5.0, "5 samples and 2 dropped datagrams")
    lines = path.read_text().splitlines()
    assert lines[0] + "\n" == TRUTH_HEADER and len(lines) == 6
    rows = np.array([[float(c) for c in x.split(",")] for x in lines[1:]])
    assert np.all(rows[:, 0] >= t0 - 1) and np.all(np.diff(rows[:, 0]) >= 0)  # receipt stamps
    np.testing.assert_allclose(rows[:, 1], 47.397742 + 1e-7 * np.arange(5), atol=1e-9)
    np.testing.assert_allclose(rows[:, 3], 488.0 + 0.01 * np.arange(5), atol=1e-6)


@pytest.mark.timeout(90)
def test_a_truth_equal_to_the_flown_positions_gives_the_stations_figures(tmp_path):
    q = free_out_base()
    # 2x rather than 5x: the station's predictions to each tick's instant stay within the
    # tolerance of the truth there while another test runs beside this one (3x: 1 run in 3 was
    # 0.04 m off on B's RMS centroid on two workers)
    with SitlProcess(homes=paper_homes(), out_base=q, speedup=2.0) as sitl:
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        run = tmp_path / "fly"
        station = Station(
            load_mission(PAPER), eps, run, FlightConfig(origin=ORIGIN), StatusLine(io.StringIO())
        )
        asyncio.run(fly(station, plots=False))
    # The "truth": every GLOBAL_POSITION_INT of the tlog, stamped with the UNIX time that
    # truth_figures' own clock fit (time_boot = a0 + b * unix) maps back to its time_boot_ms, as
    # a recorder without receipt jitter would stamp it. (Under load the emulator sends catch-up
    # batches, one receipt time each; a second, independent fit would not invert the first.)
    log = mavutil.mavlink_connection(str(run / "flight.tlog"))
    msgs: dict[int, list] = {1: [], 2: [], 3: []}
    while (m := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        if m.get_srcSystem() in msgs and m.lat != 0:
            msgs[m.get_srcSystem()].append((m._timestamp, m.time_boot_ms * 1e-3, m.lat, m.lon, m.alt))
    clocks = _tlog_clocks(run / "flight.tlog", [1, 2, 3])
    csvs = []
    for i in (1, 2, 3):
        a = np.array(msgs[i])
        b, a0 = clocks[i - 1]
        stamps = (a[:, 1] - a0) / b
        rows = [
            f"{float(u)!r},{lat * 1e-7},{lon * 1e-7},{alt * 1e-3}"
            for u, (_, _, lat, lon, alt) in zip(stamps, a, strict=True)
        ]
        p = tmp_path / "truth" / f"{i - 1}.csv"
        p.parent.mkdir(exist_ok=True)
        p.write_text(TRUTH_HEADER + "\n".join(rows) + "\n")
        csvs.append(p)
    flown, truth = figures(run), truth_figures(run, csvs)
    for key in ("a_end_shape", "a_end_centroid_m", "b_end_shape", "b_end_centroid_m", "b_rms_centroid_m"):
        # the station predicts positions to the tick's instant; the truth is interpolated there
        assert truth[key] == pytest.approx(flown[key], abs=0.03), key
    assert truth["landed_xy_max_m"] == pytest.approx(flown["landed_xy_max_m"], abs=0.01)
    assert truth["run"].endswith("(truth)")
