"""`fly --live` (issue 13 part 2): during an emulated flight of the paper mission, a real headless
Chromium shows the page; it updates, at most 20 times a wall second, and the error norms it
displays are those of the formation CSV at the same mission time."""

from __future__ import annotations

import asyncio
import io
import math
import os
import time

import numpy as np
import pytest
from test_fly_helpers import ORIGIN, PAPER, SitlProcess, paper_homes
from test_live import CHROMIUM, CHROMIUM_ARGS, needs_chromium

from gcs_formation.formation import wrap_angle
from gcs_formation.logs import read_formation_csv
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import load_mission
from gcs_formation.station.flight import FlightConfig, Station, fly
from gcs_formation.station.status import StatusLine, error_norms

SCREENSHOT_ENV = "GCS_FORMATION_LIVE_SCREENSHOT"  # set to a PNG path to keep a screenshot


@needs_chromium
@pytest.mark.timeout(120)
def test_the_live_page_follows_the_flight_and_shows_the_csvs_errors(tmp_path):
    from playwright.async_api import async_playwright

    samples: list[dict] = []
    console_errors: list[str] = []

    with SitlProcess(homes=paper_homes(), speedup=4.0) as sitl:
        eps = [parse_connection_string(sitl.udpout(i)) for i in range(3)]
        cfg = FlightConfig(origin=ORIGIN, live=("127.0.0.1", 0))
        station = Station(
            load_mission(PAPER), eps, tmp_path / "fly", cfg, StatusLine(io.StringIO(), tty=False)
        )

        async def main() -> None:
            flight = asyncio.ensure_future(fly(station, plots=False))
            while station.report.live_url is None:
                assert not flight.done(), "the flight ended before the live view started"
                await asyncio.sleep(0.02)
            async with async_playwright() as pw:
                browser = await pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = await browser.new_page(viewport={"width": 1280, "height": 900})
                page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
                await page.goto(station.report.live_url)
                shot = os.environ.get(SCREENSHOT_ENV)
                while not flight.done():
                    s = await page.evaluate(
                        """() => ({frames: window.liveState.frames, t: window.liveState.last?.t ?? null,
                                   stage: window.liveState.last?.stage ?? null,
                                   cells: [...document.querySelectorAll('#norms td[data-norm]')].map(
                                     (td) => [td.dataset.formation, td.dataset.norm, td.dataset.value])})"""
                    )
                    s["wall"] = time.monotonic()
                    samples.append(s)
                    if shot and s["t"] is not None and s["t"] > 12.0 and not os.path.exists(shot):
                        await page.screenshot(path=shot)
                    await asyncio.sleep(0.2)
                await browser.close()
            await flight

        asyncio.run(main())
    assert station.report.outcome == "landed", station.report.reason
    assert not console_errors, console_errors
    ticking = [s for s in samples if s["stage"] == "mission" and s["t"] is not None]
    assert len(ticking) >= 6, samples[:3]  # sampled every 0.2 s + the evaluate's own time, under load
    # It updates, and at most 20 times a wall second (over the mission, 4x: 80 ticks a wall second).
    first, last = ticking[0], ticking[-1]
    rate = (last["frames"] - first["frames"]) / (last["wall"] - first["wall"])
    assert 5.0 < rate <= 20.0 * 1.15, rate  # the view sends <= 20 a second; sampling jitter on top
    assert last["t"] > first["t"] + 5.0
    # What the page shows is the CSV's row of the same instant.
    log = read_formation_csv(tmp_path / "fly" / "formation.csv")
    by_t = {float(t): i for i, t in enumerate(log.t)}
    matched = 0
    for s in ticking:
        i = by_t.get(float(s["t"]))
        if i is None:
            continue
        err = np.array(log.q_d[i]) - np.array(log.q[i])
        err[6:9] = wrap_angle(err[6:9])
        want = dict(zip(("shape", "orientation", "centroid"), error_norms(err), strict=True))
        shown = {norm: float(v) for _, norm, v in s["cells"] if v is not None}
        assert set(shown) == set(want), s["cells"]
        for k, v in want.items():
            assert math.isclose(shown[k], v, rel_tol=1e-12, abs_tol=1e-12), (s["t"], k, shown[k], v)
        matched += 1
    assert matched >= 0.8 * len(ticking), (matched, len(ticking))
