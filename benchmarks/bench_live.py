"""The live view's cost to the station: publish(), the encoding, and a server under load. Prints figures.

publish      ns per ``LiveView.publish`` call, best of 5 runs of 200 000 calls: with no sender
             waiting, and with senders waiting for a frame (the call that wakes them)
encode       µs to make one frame's message (JSON), shared by every browser: the synthetic two
             formations, and a showcase-sized frame (three formations, nine links)
serving      publish() at --publish-hz (wall) for --seconds (first an empty function in its
             place, timed the same way: a call after a sleep meets cold caches), then with no
             client, then with --clients plain WebSocket clients reading and one that never reads
             (unless --no-stuck): the call's p50 / p99 / max, the updates per second each reader
             got, what became of the stuck one, the event loop's lag (a 1 ms sleep's oversleep:
             p50 / p99 / max) and the process's CPU share

  .venv/bin/python benchmarks/bench_live.py [--seconds 5] [--publish-hz 500] [--clients 2] [--pad 0]
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import statistics
import sys
import time
import timeit
from pathlib import Path

import aiohttp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_live import Publisher, receive_frames, stuck_client

from gcs_formation.live import LiveView
from gcs_formation.live.server import encode
from gcs_formation.live.synthetic import synthetic_frame, synthetic_plan


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]


def showcase_sized_frame(t: float) -> dict:
    """Three formations and nine links, the size of configs/showcase.toml's frames."""
    frame = synthetic_frame(t)
    third = copy.deepcopy(frame["formations"][0])
    third["name"] = "gamma"
    frame["formations"].append(third)
    frame["links"] += [dict(link, name=f"gamma.R{i + 1}") for i, link in enumerate(frame["links"][:3])]
    return frame


async def bench_publish() -> None:
    view = LiveView(plan=synthetic_plan())
    frame = synthetic_frame(1.0)
    n = 200_000
    idle = min(timeit.repeat(lambda: view.publish(frame), number=n, repeat=5)) / n
    # With senders parked on the wake-up future: every call sets it (as after a quiet spell).
    loop = asyncio.get_running_loop()

    def wake_one() -> None:
        view._wake = loop.create_future()
        view.publish(frame)

    base = min(timeit.repeat(lambda: loop.create_future(), number=n, repeat=5)) / n
    waking = min(timeit.repeat(wake_one, number=n, repeat=5)) / n - base
    print(
        f"publish    {idle * 1e9:.0f} ns a call (no sender waiting); {waking * 1e9:.0f} ns when it wakes them"
    )


def bench_encode() -> None:
    for name, frame in (
        ("synthetic (2 formations)", synthetic_frame(1.0)),
        ("showcase-sized (3)", showcase_sized_frame(1.0)),
    ):
        n = 5000
        cost = min(timeit.repeat(lambda f=frame: encode(f), number=n, repeat=5)) / n
        print(f"encode     {name}: {cost * 1e6:.1f} µs, {len(encode(frame))} bytes")


def _empty(frame: dict) -> None:
    pass


async def serve(
    seconds: float, hz: float, clients: int, stuck: bool, pad: int, *, empty: bool, keep: bool
) -> dict:
    view = LiveView(plan=synthetic_plan(), drop_after_s=max(1.0, seconds / 2))
    _, port = await view.start()
    lags: list[float] = []

    async def lag() -> None:
        while True:
            t0 = time.monotonic()
            await asyncio.sleep(0.001)
            lags.append(time.monotonic() - t0 - 0.001)

    kept: list[dict] = []  # keep=True: every frame stays alive, so no call frees the one before

    def frame_of(t: float) -> dict:
        frame = showcase_sized_frame(t)
        if keep:
            kept.append(frame)
        return frame

    publisher = Publisher(view, hz, speedup=25.0, pad=pad, frame_of=frame_of, call=_empty if empty else None)
    lagging = asyncio.create_task(lag())
    with publisher:
        sock = await stuck_client(port) if stuck else None
        cpu0, wall0 = time.process_time(), time.monotonic()
        async with aiohttp.ClientSession() as session:
            url = f"ws://127.0.0.1:{port}/ws"
            got = await asyncio.gather(*(receive_frames(session, url, seconds) for _ in range(clients)))
            if not clients:
                await asyncio.sleep(seconds)
        cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
        stats = view.stats()
    lagging.cancel()
    if sock is not None:
        sock.close()
    await view.stop()
    rates = [(len(f) - 1) / (f[-1][0] - f[0][0]) for _, f in got]
    return {"costs": publisher.costs_ns, "lags": lags, "rates": rates, "cpu": cpu, "stats": stats}


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--publish-hz", type=float, default=500.0)
    parser.add_argument("--clients", type=int, default=2)
    parser.add_argument("--no-stuck", dest="stuck", action="store_false")
    parser.add_argument(
        "--pad", type=int, default=0, help="filler bytes a frame (fills the stuck one's buffers)"
    )
    args = parser.parse_args()
    await bench_publish()
    bench_encode()
    runs = (
        ("an empty call instead", 0, False, True, False),
        ("no client, frames kept", 0, False, False, True),
        ("no client", 0, False, False, False),
        ("with clients", args.clients, args.stuck, False, False),
    )
    for label, clients, stuck, empty, keep in runs:
        r = await serve(args.seconds, args.publish_hz, clients, stuck, args.pad, empty=empty, keep=keep)
        us = [c / 1e3 for c in r["costs"]]
        lag_ms = [x * 1e3 for x in r["lags"]]
        print(
            f"serving    {label}: {len(us)} calls at {args.publish_hz:g} Hz:"
            f" p50 {statistics.median(us):.2f} µs, p99 {_pct(us, 99):.2f} µs, max {max(us):.1f} µs;"
            f" loop lag p50 {statistics.median(lag_ms):.2f} ms, p99 {_pct(lag_ms, 99):.2f} ms,"
            f" max {max(lag_ms):.1f} ms; CPU {r['cpu'] * 100:.0f} %"
        )
        if clients:
            rates = ", ".join(f"{x:.1f}" for x in r["rates"])
            st = r["stats"]
            stuck_line = [c for c in st["clients"] if c["skipped"]]
            print(
                f"{'':11}readers got {rates} updates/s; stuck: dropped {st['dropped']}, still on {stuck_line}"
            )


if __name__ == "__main__":
    asyncio.run(main())
