"""The live view (gcs_formation.live): the server on 127.0.0.1, its latest-only rate-limited push,
guards against slow or stuck clients, and the page in a real headless Chromium (Debian's, driven
by Playwright; skipped, saying why, where /usr/bin/chromium is missing).

Frames come from `live.synthetic` (known functions of t) published by a background task at 200 or
500 Hz, as a station ticking at 20 Hz of mission time would at 10x or 25x. All traffic stays on
127.0.0.1. The off-loopback warning is checked through its decision function (no bind elsewhere).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import os
import socket
import statistics
import time
from pathlib import Path

import aiohttp
import numpy as np
import pytest
from test_link_peer import async_test

from gcs_formation.live import LiveView, is_loopback_address, network_warning, plan_summary
from gcs_formation.live import server as live_server
from gcs_formation.live.synthetic import synthetic_frame, synthetic_norms, synthetic_plan
from gcs_formation.mission.loader import load_plan

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
needs_chromium = pytest.mark.skipif(
    not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} missing (Debian's chromium; .ci/run installs it)"
)


class Publisher:
    """A background task publishing ``frame_of(t)`` (default `synthetic_frame`) at ``hz`` wall,
    mission time t running ``speedup`` times wall time; each call timed (ns). ``pad`` bytes of
    filler make frames big enough to fill a stuck client's socket buffers within a second.
    ``call`` replaces ``view.publish`` (the benchmark times an empty function the same way)."""

    def __init__(
        self, view, hz: float, speedup: float = 10.0, pad: int = 0, frame_of=None, call=None
    ) -> None:
        self.hz, self.speedup, self.pad = hz, speedup, "x" * pad
        self.frame_of = frame_of or synthetic_frame
        self.call = call or view.publish
        self.costs_ns: list[int] = []
        self.task: asyncio.Task | None = None

    async def _run(self) -> None:
        start = time.monotonic()
        period = 1.0 / self.hz
        n = 0
        while True:
            frame = self.frame_of((time.monotonic() - start) * self.speedup)
            if self.pad:
                frame["pad"] = self.pad
            t0 = time.perf_counter_ns()
            self.call(frame)
            self.costs_ns.append(time.perf_counter_ns() - t0)
            n += 1
            await asyncio.sleep(max(0.0, start + n * period - time.monotonic()))

    def __enter__(self) -> Publisher:
        self.task = asyncio.create_task(self._run())
        return self

    def __exit__(self, *exc) -> None:
        self.task.cancel()

    def median_us(self) -> float:
        """The median publish() cost, µs. The tests bound it loosely (50 µs, measured 2-6 µs here
        on a loaded machine, 0.1-0.2 µs hot: benchmarks/bench_live.py): publish only stores a
        reference, so a bound breaks only if it starts doing the senders' work."""
        return statistics.median(self.costs_ns) / 1e3


async def stuck_client(port: int) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads (a small receive
    buffer, so that the server's side fills soon)."""
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.setblocking(False)
    await loop.sock_connect(sock, ("127.0.0.1", port))
    request = (
        f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    await loop.sock_sendall(sock, request.encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += await loop.sock_recv(sock, 1)  # byte by byte: read nothing past the headers
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


async def receive_frames(session: aiohttp.ClientSession, url: str, seconds: float) -> tuple[dict, list]:
    """Connect as a plain client for ``seconds``: the plan, and (arrival wall time, seq, frame)s."""
    frames = []
    async with session.ws_connect(url) as ws:
        plan = json.loads((await ws.receive(timeout=5)).data)
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                msg = await ws.receive(timeout=left)
            except TimeoutError:
                break
            data = json.loads(msg.data)
            frames.append((time.monotonic(), data["seq"], data["frame"]))
    return plan, frames


@contextlib.asynccontextmanager
async def serving(**options):
    """A started LiveView of the synthetic plan on 127.0.0.1 (any free port): (view, port)."""
    view = LiveView(plan=synthetic_plan(), **options)
    _, port = await view.start()
    try:
        yield view, port
    finally:
        await view.stop()


async def until(condition, timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "timed out"
        await asyncio.sleep(0.05)


# -- what needs no server ---------------------------------------------------------------------
def test_loopback_decision():
    for host in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost", "LOCALHOST", "::ffff:127.0.0.1"):
        assert is_loopback_address(host), host
    for host in (
        "0.0.0.0",
        "",
        "::",
        "192.168.1.10",
        "10.0.0.1",
        "fe80::1",
        "example.org",
        "::ffff:10.0.0.2",
    ):
        assert not is_loopback_address(host), host
    assert network_warning(["127.0.0.1", "::1"], "http://127.0.0.1:1/") is None
    assert network_warning([], "http://127.0.0.1:1/") is None
    line = network_warning(["0.0.0.0"], "http://127.0.0.1:8765/")
    assert "\n" not in line
    for words in ("0.0.0.0", "8765", "reachable from the network", "read-only", "unauthenticated"):
        assert words in line


@async_test
async def test_start_warns_only_off_loopback(capsys, monkeypatch):
    view = LiveView(plan=synthetic_plan())
    host, port = await view.start()
    await view.stop()
    assert host == "127.0.0.1" and port > 0 and view.url == f"http://127.0.0.1:{port}/"
    assert capsys.readouterr().err == ""
    # The same start, as if the bound address were elsewhere (nothing is bound off loopback).
    monkeypatch.setattr(live_server, "is_loopback_address", lambda host: False)
    async with serving() as (view, _):
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and "reachable from the network" in err[0] and view.url in err[0]
    await view.stop()  # idempotent


def test_constructor_checks():
    with pytest.raises(ValueError, match="max_rate_hz"):
        LiveView(plan={}, max_rate_hz=0)
    with pytest.raises(TypeError):
        LiveView(plan={"x": object()})
    view = LiveView(plan={})
    view.publish({"t": 0.0})  # before start: kept, nothing else
    with pytest.raises(RuntimeError, match="not started"):
        _ = view.url


def test_encode_numpy_and_non_finite():
    text = live_server.encode({"a": np.arange(3.0), "b": np.float32(0.5), "c": [math.nan, math.inf], "d": 1})
    assert json.loads(text) == {"a": [0.0, 1.0, 2.0], "b": 0.5, "c": [None, None], "d": 1}
    assert json.loads(live_server.encode({"a": np.array([1.0, np.nan])})) == {"a": [1.0, None]}
    with pytest.raises(TypeError):
        live_server.encode({"a": object()})


def test_plan_summary_of_the_showcase():
    plan = plan_summary(load_plan(ROOT / "configs" / "showcase.toml"))
    json.dumps(plan, allow_nan=False)
    assert plan["formations"] == ["west", "south", "east"]
    assert plan["vehicles"][:2] == ["west.R1", "west.R2"] and len(plan["vehicles"]) == 9
    assert plan["min_separation_m"] == 1.0
    pillar, balloon = plan["obstacles"]
    assert pillar == {"name": "pillar", "kind": "cylinder", "x_m": 0.0, "y_m": 0.0, "radius_m": 0.5,
                      "z_min_m": 0.0, "z_max_m": 8.0, "margin_m": 1.0}  # fmt: skip
    assert balloon == {"name": "balloon", "kind": "sphere", "centre_enu_m": [6.0, 6.0, 5.0],
                       "radius_m": 1.0, "margin_m": 0.5}  # fmt: skip


# -- the server, with plain clients --------------------------------------------------------------
@async_test
async def test_rate_limited_latest_only():
    async with serving(max_rate_hz=5.0) as (view, port):
        with Publisher(view, hz=200) as pub:
            async with aiohttp.ClientSession() as session:
                plan, frames = await receive_frames(session, f"ws://127.0.0.1:{port}/ws", 2.0)
        assert plan == {"type": "plan", "plan": synthetic_plan()}
        assert 8 <= len(frames) <= 11, len(frames)  # 5 Hz for 2 s
        gaps = [b[0] - a[0] for a, b in itertools.pairwise(frames)]
        assert min(gaps) > 0.9 * 0.2 - 0.02, gaps  # never two updates within 0.9 interval
        seqs = [s for _, s, _ in frames]
        assert seqs == sorted(set(seqs)) and min(np.diff(seqs)) >= 10  # older frames dropped
        assert pub.median_us() < 50


@async_test
async def test_http_routes_and_guards():
    async with serving(max_clients=1) as (view, port):
        base = f"http://127.0.0.1:{port}"
        view.publish(synthetic_frame(1.5))
        async with aiohttp.ClientSession() as session:
            async with session.get(base + "/") as r:
                assert r.status == 200 and "/static/live.js" in await r.text()
                assert "script-src 'self'" in r.headers["Content-Security-Policy"]
            for path in ("/static/live.js", "/static/live.css"):
                async with session.get(base + path) as r:
                    assert r.status == 200, path
            async with session.get(base + "/frame.json") as r:
                assert (await r.json())["frame"]["t"] == 1.5
            async with session.get(base + "/static/../server.py") as r:
                assert r.status in (403, 404)
            # DNS rebinding: a foreign host name on a loopback-only server
            async with session.get(base + "/", headers={"Host": f"evil.example:{port}"}) as r:
                assert r.status == 403
            # another site's page may not open the WebSocket
            with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                await session.ws_connect(base + "/ws", headers={"Origin": "http://evil.example"})
            assert info.value.status == 403
            async with session.ws_connect(base + "/ws", headers={"Origin": base}) as ws:
                assert json.loads((await ws.receive(timeout=5)).data)["type"] == "plan"
                assert json.loads((await ws.receive(timeout=5)).data)["frame"]["t"] == 1.5
                with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                    await session.ws_connect(base + "/ws")  # max_clients=1
                assert info.value.status == 503
                await ws.send_str("x" * 100)  # read-only: ignored
                await view.stop()  # closes the browsers: 1001, going away
                msg = await ws.receive(timeout=5)
                assert msg.type == aiohttp.WSMsgType.CLOSE and msg.data == 1001


@async_test
async def test_stuck_client_is_skipped_then_dropped_and_slows_nobody():
    async with serving(drop_after_s=1.0) as (view, port):
        # 200 kB frames at 20 Hz: the loopback's socket buffers (a few MB) fill in about a second
        with Publisher(view, hz=500, pad=200_000) as pub:
            sock = await stuck_client(port)
            async with aiohttp.ClientSession() as session:
                _, frames = await receive_frames(session, f"ws://127.0.0.1:{port}/ws", 3.0)
                await until(lambda: view.stats()["dropped"] == 1)
                _, after = await receive_frames(session, f"ws://127.0.0.1:{port}/ws", 1.5)
            stats = view.stats()
        sock.close()
        # Lower bounds with room for a loaded machine: a client held up by the stuck one gets ~0.
        rate, rate_after = ((len(f) - 1) / (f[-1][0] - f[0][0]) for f in (frames, after))
        assert 12 <= rate <= 21 and 12 <= rate_after <= 21, (rate, rate_after)
        assert stats["dropped"] == 1, stats  # the stuck one, after 1 s of skipped updates
        assert pub.median_us() < 50, pub.median_us()


# -- the page in a real headless Chromium ------------------------------------------------------
async def _open_page(playwright, url: str, errors: list[str]):
    """Debian's Chromium on ``url``, console errors and page errors into ``errors``, once frames
    are being drawn."""
    browser = await playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    page = await browser.new_page(viewport={"width": 1400, "height": 1000})
    page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
    await page.goto(url)
    await page.wait_for_function("() => window.liveState && window.liveState.frames > 5", timeout=10_000)
    return browser, page


_READ_PAGE = """() => {
    const s = window.liveState;
    const cells = [...document.querySelectorAll('#norms td[data-norm]')].map((td) => ({
        id: td.id, formation: td.dataset.formation, norm: td.dataset.norm, value: td.dataset.value}));
    return {frames: s.frames, last: s.last, cells, text: document.body.innerText};
}"""


async def _rate(page, seconds: float) -> float:
    n0, t0 = await page.evaluate("window.liveState.frames"), time.monotonic()
    await asyncio.sleep(seconds)
    n1, t1 = await page.evaluate("window.liveState.frames"), time.monotonic()
    return (n1 - n0) / (t1 - t0)


@needs_chromium
@async_test
async def test_page_in_chromium_shows_the_flight():
    from playwright.async_api import async_playwright

    errors: list[str] = []
    async with serving() as (view, port):
        with Publisher(view, hz=200, speedup=10.0) as pub:
            async with async_playwright() as playwright:
                browser, page = await _open_page(playwright, view.url, errors)
                rate = await _rate(page, 3.0)
                seen = await page.evaluate(_READ_PAGE)
                # The view stops (1001) and starts again on the same port: the page reconnects.
                await view.stop()
                await page.wait_for_function("() => !window.liveState.connected", timeout=5_000)
                count = await page.evaluate("window.liveState.frames")
                again = LiveView(port=port, plan=synthetic_plan())
                await again.start()
                with Publisher(again, hz=200):
                    await page.wait_for_function(
                        f"() => window.liveState.connected && window.liveState.frames > {count + 5}",
                        timeout=10_000,
                    )
                await again.stop()
                await browser.close()
        assert errors == []
        assert 10 <= rate <= 20 * 1.05 + 0.5, rate  # at most max_rate_hz, whatever the speed-up
        last = seen["last"]
        assert last["t"] > 3.0
        # The DOM's norms are those of the page's last frame, i.e. the known functions of its t.
        names = synthetic_plan()["formations"]
        assert len(seen["cells"]) == 3 * len(names)
        for cell in seen["cells"]:
            f, k = names.index(cell["formation"]), ["shape", "orientation", "centroid"].index(cell["norm"])
            assert cell["id"] == f"norm-{f}-{cell['norm']}"
            assert float(cell["value"]) == last["formations"][f]["norms"][k]
            assert float(cell["value"]) == pytest.approx(synthetic_norms(last["t"], f)[k], rel=1e-12, abs=0)
        text = seen["text"]
        for name in [*names, "pillar", "balloon", "synthetic-two-formations", "alpha.R1", "bravo.R3"]:
            assert name in text, name
        assert "1.00 m" in text  # the mission's minimum separation
        assert pub.median_us() < 50


@needs_chromium
@async_test
async def test_stuck_client_does_not_slow_publish_nor_the_browser():
    from playwright.async_api import async_playwright

    errors: list[str] = []
    async with serving(drop_after_s=3.0) as (view, port):
        # 100 kB frames at 20 Hz: the stuck client's socket buffers fill within about 2 s
        with Publisher(view, hz=500, speedup=25.0, pad=100_000) as pub:
            async with async_playwright() as playwright:
                browser, page = await _open_page(playwright, view.url, errors)
                sock = await stuck_client(port)
                await until(lambda: any(c["stalled"] for c in view.stats()["clients"]))
                rate_stalled = await _rate(page, 1.0)  # the stuck one skipped meanwhile
                stats_stalled = view.stats()
                await until(lambda: view.stats()["dropped"] == 1)
                rate_dropped = await _rate(page, 1.5)
                await browser.close()
            sock.close()
        assert errors == []
        skipped = sorted(c["skipped"] for c in stats_stalled["clients"])
        assert len(skipped) == 2 and skipped[0] == 0 and skipped[1] >= 10, stats_stalled
        # (lower bounds with room for a loaded machine: held up by the stuck client, it would get ~0)
        assert 10 <= rate_stalled <= 21 and 10 <= rate_dropped <= 21, (rate_stalled, rate_dropped)
        costs = sorted(pub.costs_ns)
        assert len(costs) > 2000
        assert pub.median_us() < 50 and costs[int(0.99 * len(costs))] / 1e3 < 1000, (
            pub.median_us(),
            costs[-10:],
        )
