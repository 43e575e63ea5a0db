"""Where a sweep's runs run: in this process (one worker), in a pool of local processes (the
default, one per core), or on a Dask cluster (``--scheduler ADDRESS``). Runs travel in chunks
(a list of (index, overrides)); each finished chunk is handed to ``on_result`` in this process
as soon as it is back, in whatever order. At most a few chunks per worker are in flight, so a huge
sweep holds little in memory and an interruption cancels the rest at once.

On Ctrl-C / SIGTERM (`Stopped`) the chunks not started are cancelled, those running in local
processes are waited for (up to `DRAIN_S`) and handed over too (on Dask those finished are, the
rest cancelled), then `Stopped` goes on up: the table keeps every run that finished. A pool
worker that dies, or a cluster that loses a chunk, is `EngineFailed`.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import TextIO

from gcs_formation.sweep.run import RunContext, run_chunk

DRAIN_S = 30.0
"""How long an interrupted sweep waits for the chunks already running (a chunk is ~1 s)."""
IN_FLIGHT_PER_WORKER = 3

Chunk = list
OnResult = Callable[[list], None]


class Stopped(Exception):
    """Ctrl-C (SIGINT, 130) or SIGTERM (143) during a sweep."""

    def __init__(self, exit_code: int) -> None:
        super().__init__("interrupted")
        self.exit_code = exit_code


class EngineFailed(Exception):
    """A worker died or the cluster failed a chunk; the runs done so far are kept."""


def local_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def chunk_size(n_runs: int, workers: int) -> int:
    """About 8 chunks per worker, 1 to 16 runs each (a paper run is ~0.05 s: chunks of ~0.8 s)."""
    return max(1, min(16, -(-n_runs // (8 * workers))))


# -- this process -----------------------------------------------------------------------------------------
def run_inline(context: RunContext, chunks: Iterator[Chunk], on_result: OnResult) -> None:
    for chunk in chunks:
        on_result(run_chunk(context, chunk))


# -- local processes --------------------------------------------------------------------------------------
_CONTEXT: RunContext | None = None


def _init_worker(context: RunContext) -> None:
    global _CONTEXT
    _CONTEXT = context
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the sweep; workers finish their chunk
    import gcs_formation.simulate  # noqa: F401  (imports paid once, before the first chunk)


def _pool_chunk(chunk: Chunk) -> list:
    assert _CONTEXT is not None
    return run_chunk(_CONTEXT, chunk)


def run_pool(context: RunContext, chunks: Iterator[Chunk], workers: int, on_result: OnResult) -> None:
    from concurrent.futures.process import BrokenProcessPool

    pool = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(context,))
    running: set[Future] = set()
    try:
        try:
            for chunk in chunks:
                while len(running) >= workers * IN_FLIGHT_PER_WORKER:
                    done, running = wait(running, return_when=FIRST_COMPLETED)
                    for f in done:
                        on_result(f.result())
                running.add(pool.submit(_pool_chunk, chunk))
            while running:
                done, running = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    on_result(f.result())
        except Stopped:
            _drain_pool(running, on_result)
            raise
        except BrokenProcessPool as e:
            raise EngineFailed(f"a worker process died ({e})") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _drain_pool(running: set[Future], on_result: OnResult) -> None:
    for f in running:
        f.cancel()
    started = [f for f in running if not f.cancelled()]
    try:
        done, _ = wait(started, timeout=DRAIN_S)
    except Stopped:  # a second Ctrl-C: stop waiting
        return
    for f in done:
        if f.exception() is None:
            on_result(f.result())


# -- a Dask cluster ---------------------------------------------------------------------------------------
def dask_client(address: str, timeout_s: float = 10.0):
    """A distributed.Client of the scheduler at ``address``; UserError (exit 2) if dask.distributed is
    not installed or the scheduler does not answer."""
    from gcs_formation.errors import UserError

    try:
        from distributed import Client
    except ImportError:
        raise UserError(
            "--scheduler needs dask.distributed: pip install 'gcs-formation[dask]' (here and on the workers)"
        ) from None
    try:
        return Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise UserError(f"--scheduler {address}: cannot connect: {e}") from None


def run_dask(client, context: RunContext, chunks: Iterator[Chunk], on_result: OnResult) -> None:
    """Run the chunks as tasks on ``client``'s cluster (gcs_formation installed on every worker)."""
    from distributed import as_completed

    workers = max(1, sum(client.nthreads().values()))
    ctx = client.scatter(context, broadcast=True, hash=False)
    pending = as_completed(loop=client.loop, raise_errors=False)
    running: set = set()

    def submit(chunk: Chunk) -> None:
        f = client.submit(run_chunk, ctx, chunk, pure=False)
        running.add(f)
        pending.add(f)

    def take(f) -> None:
        running.discard(f)
        if f.status != "finished":
            raise EngineFailed(f"the cluster failed a chunk: {f.exception()!r}")
        on_result(f.result())

    try:
        source = iter(chunks)
        for chunk in source:
            submit(chunk)
            if len(running) >= workers * IN_FLIGHT_PER_WORKER:
                break
        for f in pending:
            take(f)
            nxt = next(source, None)
            if nxt is not None:
                submit(nxt)
    except Stopped:
        for f in list(running):
            if f.status == "finished":
                running.discard(f)
                on_result(f.result())
        client.cancel(list(running))  # a Dask worker cannot be told to finish a task and stop: all go
        raise


# -- progress ---------------------------------------------------------------------------------------------
class SweepProgress:
    """Runs done on stderr: on a terminal one bar redrawn in place (at most 10 times a second); else
    a line at most every `LOG_EVERY_S` (none for a short sweep); nothing when quiet."""

    LOG_EVERY_S = 15.0

    def __init__(
        self, total: int, done_before: int, stream: TextIO | None = None, quiet: bool = False
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.quiet = quiet
        self.total = total
        self.done = done_before
        self.failed = 0
        self._start_done = done_before
        self._t0 = time.monotonic()
        self._last = self._t0 if not self.tty else 0.0
        self._drawn = False

    def update(self, runs: int, failed: int) -> None:
        self.done += runs
        self.failed += failed
        now = time.monotonic()
        every = 0.1 if self.tty else self.LOG_EVERY_S
        if self.quiet or (now - self._last < every and self.done < self.total):
            return
        if not self.tty and self.done >= self.total:
            return  # the summary says it
        self._last = now
        line = self.line(now)
        if self.tty:
            self.stream.write("\r" + line.ljust(78))
            self._drawn = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def line(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        new = self.done - self._start_done
        rate = new / max(now - self._t0, 1e-9)
        left = self.total - self.done
        eta = f"ETA {left / rate:.0f} s" if rate > 0 and left else ""
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        failed = f"  {self.failed} failed" if self.failed else ""
        if self.tty:
            return (
                f"sweep [{bar}] {self.done}/{self.total} {100 * frac:3.0f}%  {rate:.1f} runs/s  {eta}{failed}"
            )
        return f"sweep: {self.done}/{self.total} runs ({100 * frac:.0f}%), {rate:.1f} runs/s, {eta}{failed}"

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
