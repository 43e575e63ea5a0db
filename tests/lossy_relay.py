"""A UDP relay that behaves like a bad radio link, run as its own process.

Each link relays one station <-> vehicle pair: the relay listens on 127.0.0.1 (an ephemeral port)
for the station and forwards what it hears there to the vehicle's UDP port; what the vehicle
sends back goes to the last address the station sent from. On the way, each datagram is

* dropped with probability ``--loss-up`` (station -> vehicle) or ``--loss-down`` (vehicle ->
  station), independently;
* delayed by a uniform 0..``--jitter-ms`` ms (divided by ``--time-scale``), independently, so
  datagrams reorder;
* dropped while the link is cut (``--cut`` or the ``cut`` command on stdin).

The relay does not parse MAVLink: a datagram is bytes, malformed or not. It runs in its own
process (not a thread of the test) so it never waits for the test process's GIL; asyncio stdlib
only.

Command line::

    python tests/lossy_relay.py --link VPORT [--link [HOST:]VPORT ...] [--loss-up P] [--loss-down P]
        [--jitter-ms J] [--time-scale S] [--seed N] [--cut LINK:START:DURATION[:up|down|both]]
        [--exit-on-eof]

Links are numbered from 1 in the order given (link 1 = the first ``--link``: R1 in a flight).
``--cut`` START and DURATION are wall seconds since the first datagram the relay received on
any link (DURATION may be ``inf``); ``--time-scale`` applies to the jitter only.

Stdout, one line each, flushed::

    link=1 listen=127.0.0.1:PORT via=127.0.0.1:VIA vehicle=127.0.0.1:VPORT   (one per link)
    relay ready links=N loss_up=P loss_down=P jitter_ms=J time_scale=S seed=N
    ok cut 1 2.5                                             (one reply per command, in order)
    error: ...                                               (a command it could not do)
    {"event": "stats", ...}                                  (the counters, one JSON line)
    event cut-start link=1 dir=both t=...                    (a cut starting or ending)
    event cut-end link=1 dir=both t=...

Stdin commands, one a line (LINK is a link number or ``all``; the reply is printed once the
command is in force, so a test can synchronise on it)::

    cut LINK DURATION [up|down|both]    cut starting now, DURATION wall s (``inf``: until restore)
    restore LINK                        end any cut on LINK now
    loss LINK UP DOWN                   set the loss probabilities
    jitter MS                           set the jitter (ms, before --time-scale) on every link
    stats                               print the counters
    quit                                exit as on SIGTERM

Counters per link and direction: ``received`` (datagrams read), ``forwarded`` (sent on),
``dropped`` (by the loss draw), ``cut`` (arrived while cut), ``unrouted`` (from the vehicle
before the station ever sent anything: nowhere to send it), ``pending`` (delayed, not sent yet);
received = forwarded + dropped + cut + unrouted + pending. A datagram is judged (loss, cut) when
it arrives; one already delayed when a cut starts is still delivered.

On SIGTERM, SIGINT, ``quit`` or (with ``--exit-on-eof``) the end of stdin it prints the counters
as ``{"event": "exit", ...}`` and exits 0.

``LossyRelayProcess`` (below) starts it as a subprocess from a test.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import queue
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

DIRECTIONS = ("up", "down")
COUNTERS = ("received", "forwarded", "dropped", "cut", "unrouted", "pending")
RCVBUF_BYTES = 1 << 20


def _probability(text: str) -> float:
    p = float(text)
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a probability in [0, 1]")
    return p


def _non_negative(text: str) -> float:
    v = float(text)
    if not (v >= 0.0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number >= 0")
    return v


def _positive(text: str) -> float:
    v = float(text)
    if not (v > 0.0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number > 0")
    return v


def _target(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected [HOST:]PORT") from None
    if not 0 < p < 65536:
        raise argparse.ArgumentTypeError(f"{text!r}: port out of range")
    return (host or "127.0.0.1", p)


def _direction(text: str) -> tuple[str, ...]:
    if text == "both":
        return DIRECTIONS
    if text in DIRECTIONS:
        return (text,)
    raise ValueError(f"direction {text!r}: expected up, down or both")


def _duration(text: str) -> float:
    v = float(text)
    if not v >= 0.0:  # inf allowed, nan not
        raise ValueError(f"duration {text!r}: expected seconds >= 0 or inf")
    return v


@dataclass
class ScheduledCut:
    link: int  # 1-based
    start_s: float  # wall s after the first datagram
    duration_s: float
    directions: tuple[str, ...]


def _scheduled_cut(text: str) -> ScheduledCut:
    parts = text.split(":")
    if len(parts) not in (3, 4):
        raise argparse.ArgumentTypeError(f"--cut {text!r}: expected LINK:START:DURATION[:up|down|both]")
    try:
        link = int(parts[0])
        start = float(parts[1])
        if not (start >= 0.0 and math.isfinite(start)):
            raise ValueError(f"start {parts[1]!r}: expected seconds >= 0")
        duration = _duration(parts[2])
        dirs = _direction(parts[3]) if len(parts) == 4 else DIRECTIONS
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--cut {text!r}: {e}") from None
    return ScheduledCut(link, start, duration, dirs)


@dataclass
class Direction:
    """One way of one link: its loss, its RNG, its counters and its cut."""

    loss: float
    rng: random.Random
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTERS, 0))
    cut_until: float = -math.inf  # monotonic s; inf = until restored


class _Side(asyncio.DatagramProtocol):
    def __init__(self, on_datagram) -> None:
        self.on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr) -> None:
        self.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable etc.: a lossy link
        pass


class Link:
    def __init__(self, relay: Relay, number: int, vehicle: tuple[str, int], loss_up: float, loss_down: float):
        self.relay = relay
        self.number = number
        self.vehicle = vehicle
        seed = relay.seed
        self.dirs = {
            "up": Direction(loss_up, random.Random(f"{seed}:{number}:up")),
            "down": Direction(loss_down, random.Random(f"{seed}:{number}:down")),
        }
        self.station: tuple[str, int] | None = None
        self.station_transport: asyncio.DatagramTransport | None = None
        self.vehicle_transport: asyncio.DatagramTransport | None = None
        self.listen_port = 0
        self.via_port = 0  # the port the relay talks to the vehicle from
        self.raw: dict[asyncio.DatagramTransport, socket.socket] = {}

    async def open(self, loop: asyncio.AbstractEventLoop, host: str) -> None:
        for side in ("station", "vehicle"):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            s.bind((host if side == "station" else "127.0.0.1", 0))
            s.setblocking(False)
            handler = self._from_station if side == "station" else self._from_vehicle
            transport, _ = await loop.create_datagram_endpoint(lambda h=handler: _Side(h), sock=s)
            self.raw[transport] = s
            if side == "station":
                self.station_transport = transport
                self.listen_port = s.getsockname()[1]
            else:
                self.vehicle_transport = transport
                self.via_port = s.getsockname()[1]

    def _from_station(self, data: bytes, addr) -> None:
        self.station = addr
        self._relay("up", data, self.vehicle_transport, self.vehicle)

    def _from_vehicle(self, data: bytes, addr) -> None:
        if self.station is None:
            self.relay.note_first()
            d = self.dirs["down"]
            d.counts["received"] += 1
            d.counts["unrouted"] += 1
            return
        self._relay("down", data, self.station_transport, self.station)

    def _relay(self, way: str, data: bytes, transport, addr) -> None:
        relay = self.relay
        relay.note_first()
        d = self.dirs[way]
        c = d.counts
        c["received"] += 1
        now = time.monotonic()
        if now < d.cut_until:
            c["cut"] += 1
            return
        if d.loss > 0.0 and d.rng.random() < d.loss:
            c["dropped"] += 1
            return
        delay = d.rng.uniform(0.0, relay.jitter_s) if relay.jitter_s > 0.0 else 0.0
        if delay <= 0.0:
            self._send(c, transport, data, addr, pending=False)
        else:
            c["pending"] += 1
            relay.loop.call_later(delay, self._send, c, transport, data, addr, True)

    def _send(self, c: dict, transport, data: bytes, addr, pending: bool) -> None:
        if pending:
            c["pending"] -= 1
        c["forwarded"] += 1
        if transport.is_closing():
            return
        if data:
            transport.sendto(data, addr)
        else:  # asyncio's sendto silently skips an empty datagram; UDP carries it
            with contextlib.suppress(OSError):
                self.raw[transport].sendto(data, addr)

    def cut(self, duration_s: float, directions: tuple[str, ...]) -> float:
        until = time.monotonic() + duration_s
        for w in directions:
            self.dirs[w].cut_until = until
        return until

    def end_cut(self, until: float, directions: tuple[str, ...]) -> None:
        """End the cut that was to last until ``until`` (not a later one)."""
        for w in directions:
            if self.dirs[w].cut_until == until:
                self.dirs[w].cut_until = -math.inf

    def restore(self) -> None:
        for d in self.dirs.values():
            d.cut_until = -math.inf

    def stats(self) -> dict:
        now = time.monotonic()
        out = {
            "link": self.number,
            "listen": self.listen_port,
            "via": self.via_port,
            "vehicle": f"{self.vehicle[0]}:{self.vehicle[1]}",
        }
        for w, d in self.dirs.items():
            out[w] = dict(d.counts, loss=d.loss, cut_now=now < d.cut_until)
        return out

    def close(self) -> None:
        for t in (self.station_transport, self.vehicle_transport):
            if t is not None:
                t.close()


class Relay:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.seed = args.seed
        self.jitter_s = args.jitter_ms * 1e-3 / args.time_scale
        self.links = [Link(self, i + 1, v, args.loss_up, args.loss_down) for i, v in enumerate(args.link)]
        self.t0 = time.monotonic()
        self.first_at: float | None = None
        self.loop: asyncio.AbstractEventLoop = None  # type: ignore[assignment]
        self.stop = asyncio.Event()

    def out(self, line: str) -> None:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()

    def t(self) -> float:
        return round(time.monotonic() - self.t0, 4)

    def note_first(self) -> None:
        if self.first_at is not None:
            return
        self.first_at = time.monotonic()
        for c in self.args.cut:
            self.loop.call_later(c.start_s, self._start_cut, c)

    def _start_cut(self, c: ScheduledCut) -> None:
        link = self.links[c.link - 1]
        until = link.cut(c.duration_s, c.directions)
        dirs = "both" if c.directions == DIRECTIONS else c.directions[0]
        self.out(f"event cut-start link={c.link} dir={dirs} t={self.t()}")

        def end() -> None:  # the link is whole again once this line is out
            link.end_cut(until, c.directions)
            self.out(f"event cut-end link={c.link} dir={dirs} t={self.t()}")

        if math.isfinite(c.duration_s):
            self.loop.call_later(c.duration_s, end)

    def stats(self, event: str) -> str:
        return json.dumps(
            {
                "event": event,
                "t": self.t(),
                "first_datagram_t": None if self.first_at is None else round(self.first_at - self.t0, 4),
                "jitter_ms": self.jitter_s * 1e3 * self.args.time_scale,
                "time_scale": self.args.time_scale,
                "seed": self.seed,
                "links": [k.stats() for k in self.links],
            },
            separators=(",", ":"),
        )

    def _links(self, token: str) -> list[Link]:
        if token == "all":
            return self.links
        n = int(token)
        if not 1 <= n <= len(self.links):
            raise ValueError(f"no link {token} (1..{len(self.links)})")
        return [self.links[n - 1]]

    def command(self, line: str | None) -> None:
        if line is None:  # end of stdin
            if self.args.exit_on_eof:
                self.stop.set()
            return
        words = line.split()
        if not words:
            return
        try:
            op = words[0]
            if op == "stats" and len(words) == 1:
                self.out(self.stats("stats"))
            elif op == "cut" and len(words) in (3, 4):
                links = self._links(words[1])
                duration = _duration(words[2])
                dirs = _direction(words[3]) if len(words) == 4 else DIRECTIONS
                for k in links:
                    k.cut(duration, dirs)
                self.out("ok " + " ".join(words))
            elif op == "restore" and len(words) == 2:
                for k in self._links(words[1]):
                    k.restore()
                self.out("ok " + " ".join(words))
            elif op == "loss" and len(words) == 4:
                links = self._links(words[1])
                up, down = (_probability(w) for w in words[2:4])
                for k in links:
                    k.dirs["up"].loss, k.dirs["down"].loss = up, down
                self.out("ok " + " ".join(words))
            elif op == "jitter" and len(words) == 2:
                self.jitter_s = _non_negative(words[1]) * 1e-3 / self.args.time_scale
                self.out("ok " + " ".join(words))
            elif op == "quit" and len(words) == 1:
                self.stop.set()
            else:
                raise ValueError(f"unknown command {line.strip()!r}")
        except (ValueError, argparse.ArgumentTypeError) as e:
            self.out(f"error: {e}")

    async def run(self) -> int:
        self.loop = asyncio.get_running_loop()
        for k in self.links:
            await k.open(self.loop, self.args.listen_host)
        for sig in (signal.SIGTERM, signal.SIGINT):
            self.loop.add_signal_handler(sig, self.stop.set)
        for k in self.links:
            host, port = k.vehicle
            self.out(
                f"link={k.number} listen={self.args.listen_host}:{k.listen_port} via=127.0.0.1:{k.via_port} "
                f"vehicle={host}:{port}"
            )
        a = self.args
        self.out(
            f"relay ready links={len(self.links)} loss_up={a.loss_up:g} loss_down={a.loss_down:g} "
            f"jitter_ms={a.jitter_ms:g} time_scale={a.time_scale:g} seed={a.seed}"
        )

        def read_stdin() -> None:  # a thread: works for pipes, ttys and /dev/null alike
            for line in sys.stdin:
                self.loop.call_soon_threadsafe(self.command, line)
            self.loop.call_soon_threadsafe(self.command, None)

        threading.Thread(target=read_stdin, daemon=True).start()
        await self.stop.wait()
        self.out(self.stats("exit"))
        for k in self.links:
            k.close()
        return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lossy_relay.py", description=__doc__.splitlines()[0])
    p.add_argument("--link", action="append", type=_target, required=True, metavar="[HOST:]VPORT",
                   help="a vehicle's UDP port (one link per --link, numbered from 1)")  # fmt: skip
    p.add_argument("--loss-up", type=_probability, default=0.0, help="station -> vehicle loss, 0..1")
    p.add_argument("--loss-down", type=_probability, default=0.0, help="vehicle -> station loss, 0..1")
    p.add_argument("--jitter-ms", type=_non_negative, default=0.0, help="uniform 0..J ms delay per datagram")
    p.add_argument(
        "--time-scale", type=_positive, default=1.0, help="divide the jitter by this (a sped-up sim)"
    )
    p.add_argument("--seed", type=int, default=None, help="seed of the loss and jitter draws")
    p.add_argument("--cut", action="append", type=_scheduled_cut, default=[], metavar="LINK:START:DURATION",
                   help="cut LINK (both ways, or :up / :down) START wall s after the first datagram, "
                   "for DURATION s (inf: for good)")  # fmt: skip
    p.add_argument(
        "--listen-host", default="127.0.0.1", help="address the station side binds (default 127.0.0.1)"
    )
    p.add_argument("--exit-on-eof", action="store_true", help="exit when stdin ends (the parent went away)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.seed is None:
        args.seed = random.randrange(1 << 31)
    for c in args.cut:
        if not 1 <= c.link <= len(args.link):
            p.error(f"--cut: no link {c.link} (1..{len(args.link)})")
    return asyncio.run(Relay(args).run())


# -- the subprocess, from a test or a benchmark -------------------------------------------------


class LossyRelayProcess:
    """``tests/lossy_relay.py`` as a subprocess (stdin/stdout pipes, ``--exit-on-eof``).

    ``ports[i]`` is where the station talks to link i + 1 (vehicle_ports[i]); ``udpout(i)`` the
    connection string. ``cut``/``restore``/``set_loss``/``set_jitter`` return once the relay has
    the change in force; ``stats()`` returns the counters; ``final_stats`` holds the exit
    counters after the ``with`` block (SIGTERM to this process's PID)."""

    SCRIPT = Path(__file__).resolve()

    def __init__(
        self,
        vehicle_ports,
        *,
        loss_up: float = 0.0,
        loss_down: float = 0.0,
        jitter_ms: float = 0.0,
        time_scale: float = 1.0,
        seed: int | None = None,
        cuts: tuple[str, ...] = (),
        start_timeout_s: float = 10.0,
    ) -> None:
        self.args = [sys.executable, str(self.SCRIPT), "--exit-on-eof"]
        for v in vehicle_ports:
            self.args += ["--link", str(v)]
        self.args += ["--loss-up", f"{loss_up!r}", "--loss-down", f"{loss_down!r}"]
        self.args += ["--jitter-ms", f"{jitter_ms!r}", "--time-scale", f"{time_scale!r}"]
        if seed is not None:
            self.args += ["--seed", str(seed)]
        for c in cuts:
            self.args += ["--cut", c]
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None
        self.ports: list[int] = []
        self.via_ports: list[int] = []  # where the relay sends to the vehicles from
        self.events: list[str] = []
        self.final_stats: dict | None = None
        self.stderr = ""
        self.returncode: int | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._lock = threading.Lock()
        self._events_cv = threading.Condition()
        self._err_chunks: list[str] = []
        self._threads: list[threading.Thread] = []

    # lifecycle

    def start(self) -> LossyRelayProcess:
        self.proc = subprocess.Popen(
            self.args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        proc = self.proc
        self._threads = [
            threading.Thread(target=self._read, args=(proc,), daemon=True),
            threading.Thread(target=lambda: self._err_chunks.extend(proc.stderr), daemon=True),
        ]
        for t in self._threads:
            t.start()
        while True:
            line = self._next(self.start_timeout_s, "the relay's ready line")
            if line.startswith("link="):
                fields = dict(w.split("=", 1) for w in line.split())
                self.ports.append(int(fields["listen"].rpartition(":")[2]))
                self.via_ports.append(int(fields["via"].rpartition(":")[2]))
            elif line.startswith("relay ready"):
                return self

    def stop(self, timeout_s: float = 5.0) -> dict | None:
        p = self.proc
        if p is None:
            return self.final_stats
        if p.poll() is None:
            p.terminate()  # the process this helper started, by its PID
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.returncode = p.returncode
        deadline = time.monotonic() + timeout_s
        while self.final_stats is None and time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            if line.startswith("{"):
                d = json.loads(line)
                if d.get("event") == "exit":
                    self.final_stats = d
        with contextlib.suppress(OSError, ValueError):
            p.stdin.close()
        for t in self._threads:
            t.join(timeout_s)
        self.stderr = "".join(self._err_chunks)
        self.proc = None
        return self.final_stats

    def __enter__(self) -> LossyRelayProcess:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # commands

    def udpout(self, i: int) -> str:
        return f"udpout:127.0.0.1:{self.ports[i]}"

    def command(self, line: str, timeout_s: float = 5.0) -> str:
        """Send one command; its reply line (``ok ...``, ``error: ...`` or the stats JSON)."""
        with self._lock:
            self.proc.stdin.write(line.rstrip("\n") + "\n")
            self.proc.stdin.flush()
            return self._next(timeout_s, f"the reply to {line!r}")

    def _ok(self, line: str) -> None:
        r = self.command(line)
        if not r.startswith("ok "):
            raise RuntimeError(f"lossy relay: {line!r} -> {r!r}")

    def cut(self, link: int | str, duration_s: float = math.inf, direction: str = "both") -> None:
        self._ok(f"cut {link} {duration_s!r} {direction}")

    def restore(self, link: int | str) -> None:
        self._ok(f"restore {link}")

    def set_loss(self, link: int | str, up: float, down: float) -> None:
        self._ok(f"loss {link} {up!r} {down!r}")

    def set_jitter(self, jitter_ms: float) -> None:
        self._ok(f"jitter {jitter_ms!r}")

    def stats(self) -> dict:
        r = self.command("stats")
        return json.loads(r)

    def wait_event(self, prefix: str, timeout_s: float = 10.0) -> str:
        """The first ``event ...`` line starting with ``event PREFIX`` (already seen or to come)."""
        deadline = time.monotonic() + timeout_s
        with self._events_cv:
            while True:
                for e in self.events:
                    if e.startswith("event " + prefix):
                        return e
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(
                        f"lossy relay: no 'event {prefix}' within {timeout_s} s: {self.events}"
                    )
                self._events_cv.wait(left)

    # stdout

    def _read(self, proc: subprocess.Popen) -> None:
        for raw in proc.stdout:
            line = raw.rstrip("\n")
            if line.startswith("event "):
                with self._events_cv:
                    self.events.append(line)
                    self._events_cv.notify_all()
            else:
                self._lines.put(line)
        self._lines.put(None)

    def _next(self, timeout_s: float, what: str) -> str:
        try:
            line = self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise TimeoutError(f"lossy relay: no {what} within {timeout_s} s") from None
        if line is None:
            rc = self.proc.wait(5) if self.proc else None
            raise RuntimeError(
                f"lossy relay exited (rc {rc}) before {what}: {''.join(self._err_chunks)[-2000:]}"
            )
        return line


if __name__ == "__main__":
    sys.exit(main())
