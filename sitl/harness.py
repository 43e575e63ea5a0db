"""Run emulated vehicles on a background thread, for tests and scripts in the same process.

    with SitlThread(count=3, flavour="px4", speedup=5.0) as sitl:
        port = sitl.listen_ports[0]          # talk to vehicle 1 here (udpout:127.0.0.1:port)
        ...
        sitl.call(lambda: sitl.autopilots[0].counters.rx_bad)   # read state on the sim thread

The vehicles are exactly what the launcher starts (sitl.launcher.Plan, same options), on their
own asyncio loop in one daemon thread; ``__exit__`` stops the loop and joins the thread.
Default ports are ephemeral and outbound telemetry is off (``--base-port 0 --out-base 0``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import Callable, Sequence
from typing import TypeVar

from sitl.autopilot import Autopilot
from sitl.endpoint import VehicleEndpoint
from sitl.launcher import Plan, build_parser, make_vehicles
from sitl.simclock import SimClock

T = TypeVar("T")


class SitlThread:
    """N vehicles on a background thread; see the module docstring."""

    def __init__(
        self,
        count: int = 1,
        flavour: str = "ardupilot",
        speedup: float = 1.0,
        ready_delay_s: float = 0.0,
        extra_args: Sequence[str] = (),
        readiness: str = "fast",
    ) -> None:
        """``readiness``: "fast" (stages within ``ready_delay_s``) or "arducopter" (measured times;
        ``ready_delay_s`` is then ignored)."""
        delay = ["--ready-delay", repr(ready_delay_s)] if readiness == "fast" else []
        argv = [
            "--count", str(count), "--flavour", flavour, "--speedup", repr(speedup),
            "--readiness", readiness, *delay, "--base-port", "0", "--out-base", "0", *extra_args,
        ]  # fmt: skip
        self.plan = Plan(build_parser().parse_args(argv))
        self.endpoints: list[VehicleEndpoint] = []
        self.clock: SimClock | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="sitl", daemon=True)

    @property
    def autopilots(self) -> list[Autopilot]:
        return [ep.autopilot for ep in self.endpoints]

    @property
    def listen_ports(self) -> list[int]:
        """Each vehicle's listen port (where udpout-style clients talk first)."""
        return [ep.listen_addr[1] for ep in self.endpoints if ep.listen_addr is not None]

    def __enter__(self) -> SitlThread:
        self._thread.start()
        if not self._ready.wait(10.0):
            raise RuntimeError("sitl thread did not start within 10 s")
        if self._error is not None:
            raise RuntimeError(f"sitl thread failed to start: {self._error!r}") from self._error
        return self

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)

    def call(self, fn: Callable[[], T], timeout_s: float = 5.0) -> T:
        """Run ``fn()`` on the simulation thread (between control periods) and return its result."""
        assert self._loop is not None

        async def _run() -> T:
            return fn()

        fut: concurrent.futures.Future[T] = asyncio.run_coroutine_threadsafe(_run(), self._loop)
        return fut.result(timeout_s)

    def _main(self) -> None:
        try:
            asyncio.run(self._amain())
        except BaseException as e:  # reported to __enter__ or lost with the daemon thread
            self._error = e
            self._ready.set()

    async def _amain(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            self.endpoints = make_vehicles(self.plan)
            for ep in self.endpoints:
                await ep.start()
            self.clock = SimClock(self.endpoints, self.plan.speedup, vectorise=self.plan.vectorise)
        except BaseException as e:
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        try:
            await self.clock.run(self._stop)
        finally:
            for ep in self.endpoints:
                ep.close()
