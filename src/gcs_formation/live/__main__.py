"""``python -m gcs_formation.live [--port 8765] [--speedup 1]``: the live page on a made-up flight
(`synthetic`), to look at it without flying anything. Ctrl-C stops it."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import time

from gcs_formation.live.server import LiveView
from gcs_formation.live.synthetic import synthetic_frame, synthetic_plan


async def _serve(host: str, port: int, speedup: float, tick_hz: float) -> None:
    view = LiveView(host, port, plan=synthetic_plan())
    await view.start()
    print(f"live view (synthetic flight): {view.url}", flush=True)
    start = time.monotonic()
    try:
        while True:
            view.publish(synthetic_frame((time.monotonic() - start) * speedup))
            await asyncio.sleep(1.0 / (tick_hz * speedup))
    finally:
        await view.stop()


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m gcs_formation.live", description=__doc__)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--speedup", type=float, default=1.0)
    parser.add_argument("--rate", type=float, default=20.0, help="frames per mission second")
    args = parser.parse_args()
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_serve(args.host, args.port, args.speedup, args.rate))


if __name__ == "__main__":
    main()
