"""`LiveView`: the aiohttp server of the live page, and its latest-only WebSocket push.

One sender task per browser. ``publish`` stores the frame and bumps a sequence number (and wakes
the senders that are waiting for a frame: one future, shared); each sender, when its rate allows
(consecutive updates 0.9 to 1 interval apart, ``1 / max_rate_hz`` on average, wall time), takes
whatever frame is latest then, so older ones are never queued. The JSON text of a frame is made
once, by the first sender that needs it, and shared. A browser whose socket does not drain
(bytes still in the transport's buffer beyond ``max_buffer_bytes``) is skipped; stalled for
``drop_after_s`` it is dropped (its connection aborted). None of that runs in ``publish``.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import math
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aiohttp import web

STATIC_DIR = Path(__file__).with_name("static")

# What the page may load: its own scripts, styles and WebSocket, nothing else (no inline code).
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)


def is_loopback_address(host: str) -> bool:
    """True for a loopback address or name (127.0.0.0/8, ::1, an IPv4-mapped loopback,
    "localhost"); False for anything else, the unspecified addresses ("", 0.0.0.0, ::) and other
    names included."""
    host = host.strip().strip("[]").lower()
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        addr = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return addr.is_loopback


def network_warning(addresses: Iterable[str], url: str) -> str | None:
    """The warning line to print when any of the bound ``addresses`` is not loopback (None when
    all are, or none is given)."""
    outside = [a for a in addresses if not is_loopback_address(a)]
    if not outside:
        return None
    where = ", ".join(sorted(set(outside)))
    return (
        f"warning: the live view {url} is bound to {where}: reachable from the network; it is "
        "read-only but unauthenticated, anyone who can reach this port sees the flight"
    )


def _plain(x: Any) -> Any:
    """``x`` with numpy arrays and scalars made lists and floats, non-finite floats None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if hasattr(x, "tolist"):  # numpy array or scalar
        return _plain(x.tolist())
    return x


def _to_list(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON serializable")


def encode(obj: Any) -> str:
    """Compact JSON of ``obj`` that a browser's JSON.parse takes: numpy arrays and scalars as
    lists and numbers, NaN and infinities as null (TypeError for anything else unencodable)."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_to_list)
    except ValueError:  # a non-finite float somewhere: the slow path
        return json.dumps(_plain(obj), separators=(",", ":"), allow_nan=False, default=_to_list)


@dataclass(eq=False)
class _Client:
    ws: web.WebSocketResponse
    transport: asyncio.Transport | None
    peer: str
    sent: int = 0
    skipped: int = 0
    sent_seq: int = 0
    stalled_since: float | None = None
    connected_at: float = field(default_factory=time.monotonic)


def _host_of(authority: str) -> str:
    """The host of ``host[:port]`` / ``[v6][:port]``."""
    if authority.startswith("["):
        return authority[1 : authority.find("]")] if "]" in authority else authority
    return authority.rsplit(":", 1)[0] if authority.count(":") == 1 else authority


class LiveView:
    """The live page's server (see the package docstring for the plan and the frame).

    ``host``, ``port``: where to listen (port 0: any free one; ``start`` returns the bound
    address). ``plan``: sent to each browser on connect (encoded once, here: TypeError if it
    cannot be). ``max_rate_hz``: the most updates per wall second to one browser.
    ``max_clients``: browsers at once (more get HTTP 503). ``max_buffer_bytes``: unsent bytes
    in a browser's transport beyond which its updates are skipped; ``drop_after_s``: wall seconds
    of that (or of one send not completing) after which it is dropped.
    ``publish`` must be called on the event loop's thread (the station's tick is).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        plan: dict,
        max_rate_hz: float = 20.0,
        max_clients: int = 16,
        max_buffer_bytes: int = 64 * 1024,
        drop_after_s: float = 5.0,
    ) -> None:
        if not (math.isfinite(max_rate_hz) and max_rate_hz > 0):
            raise ValueError(f"max_rate_hz must be a positive number, got {max_rate_hz!r}")
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be 0-65535, got {port!r}")
        self.host = host
        self.port = port
        self.max_rate_hz = float(max_rate_hz)
        self.max_clients = max_clients
        self.max_buffer_bytes = max_buffer_bytes
        self.drop_after_s = drop_after_s
        self.plan = plan
        self._plan_message = '{"type":"plan","plan":' + encode(plan) + "}"
        self._interval = 1.0 / self.max_rate_hz
        # The latest frame and its number; the JSON of frame number _text_seq.
        self._latest: dict | None = None
        self._seq = 0
        self._text_seq = 0
        self._text: str | None = None
        self._wake: asyncio.Future | None = None
        self._clients: set[_Client] = set()
        self._runner: web.AppRunner | None = None
        self._bound: list[tuple[str, int]] = []
        self._loopback_only = True
        self._counts = {"refused": 0, "dropped": 0, "encode_errors": 0}
        self._encode_error: str | None = None

    # -- the station's side -----------------------------------------------------------------
    def publish(self, frame: dict) -> None:
        """Make ``frame`` the latest (older ones are never sent once a newer one exists).
        Never awaits, never raises, costs the same with any number of browsers."""
        self._latest = frame
        self._seq += 1
        wake = self._wake
        if wake is not None:
            self._wake = None
            if not wake.done():
                wake.set_result(None)

    @property
    def url(self) -> str:
        """The page's address (for an unspecified bind such as 0.0.0.0, this machine's loopback)."""
        if not self._bound:
            raise RuntimeError("LiveView.url: not started")
        host, port = self._bound[0]
        addr = host.split("%", 1)[0]
        if addr in ("0.0.0.0", "::", ""):
            addr = "127.0.0.1" if addr != "::" else "::1"
        if ":" in addr:
            addr = f"[{addr}]"
        return f"http://{addr}:{port}/"

    def stats(self) -> dict[str, Any]:
        """Counters: frames published, browsers connected, refused and dropped, and per browser
        the updates sent and skipped."""
        return {
            "published": self._seq,
            "clients": [
                {"peer": c.peer, "sent": c.sent, "skipped": c.skipped, "stalled": c.stalled_since is not None}
                for c in self._clients
            ],
            **self._counts,
            "encode_error": self._encode_error,
        }

    # -- lifecycle ----------------------------------------------------------------------------
    async def start(self) -> tuple[str, int]:
        """Listen; return the bound (host, port). Off loopback, print one warning line to
        stderr. OSError if the address cannot be bound."""
        if self._runner is not None:
            raise RuntimeError("LiveView.start: already started")
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/plan.json", self._plan_json)
        app.router.add_get("/frame.json", self._frame_json)
        app.router.add_static("/static/", STATIC_DIR, show_index=False, follow_symlinks=False)
        runner = web.AppRunner(app, handle_signals=False, access_log=None, shutdown_timeout=2.0)
        await runner.setup()
        try:
            await web.TCPSite(runner, self.host, self.port).start()
        except BaseException:
            await runner.cleanup()
            raise
        self._runner = runner
        self._bound = [(a[0], a[1]) for a in runner.addresses]
        self._loopback_only = all(is_loopback_address(a[0]) for a in self._bound)
        warning = network_warning([a[0] for a in self._bound], self.url)
        if warning is not None:
            print(warning, file=sys.stderr, flush=True)
        return self._bound[0]

    async def stop(self) -> None:
        """Close every browser's WebSocket (1001, going away) and stop listening. Idempotent."""
        runner, self._runner = self._runner, None
        if runner is None:
            return
        await asyncio.gather(*(self._close(c) for c in list(self._clients)), return_exceptions=True)
        await runner.cleanup()

    async def _close(self, client: _Client) -> None:
        try:
            async with asyncio.timeout(1.0):
                await client.ws.close(code=1001, message=b"flight over")
        except (TimeoutError, ConnectionError, RuntimeError):
            self._abort(client)

    def _abort(self, client: _Client) -> None:
        if client.transport is not None:
            client.transport.abort()

    # -- HTTP ----------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler) -> web.StreamResponse:
        # Bound to loopback only, a request must name a loopback host: a page elsewhere that
        # rebinds its DNS name to 127.0.0.1 (DNS rebinding) cannot read the flight.
        if self._loopback_only and not is_loopback_address(_host_of(request.host)):
            return web.Response(status=403, text="forbidden: not a loopback host name\n")
        response = await handler(request)
        if not response.prepared:
            response.headers["Content-Security-Policy"] = _CSP
            response.headers["X-Content-Type-Options"] = "nosniff"
            response.headers["Cache-Control"] = "no-cache"
        return response

    async def _index(self, _request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html")

    async def _plan_json(self, _request: web.Request) -> web.StreamResponse:
        return web.Response(text=self._plan_message, content_type="application/json")

    async def _frame_json(self, _request: web.Request) -> web.StreamResponse:
        text = self._latest_text()
        return web.Response(text=text if text is not None else "null", content_type="application/json")

    # -- WebSocket -----------------------------------------------------------------------------
    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        # A browser always sends Origin: only this page's own may connect (another site open in
        # the operator's browser may not read the flight). Tools without Origin may.
        origin = request.headers.get("Origin")
        if origin is not None and origin.partition("://")[2].lower() != request.host.lower():
            self._counts["refused"] += 1
            return web.Response(status=403, text="forbidden: cross-origin\n")
        if len(self._clients) >= self.max_clients or self._runner is None:
            self._counts["refused"] += 1
            return web.Response(status=503, text="too many viewers\n")
        ws = web.WebSocketResponse(compress=False, max_msg_size=4096, autoping=True)
        await ws.prepare(request)
        client = _Client(ws, request.transport, str(request.remote))
        self._clients.add(client)
        sender = asyncio.create_task(self._send_loop(client))
        try:
            async for _message in ws:  # read-only: what a browser sends is ignored
                pass
        finally:
            self._clients.discard(client)
            sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)
        return ws

    def _latest_text(self) -> str | None:
        """The latest frame's message, encoded once per frame and shared by the senders (None
        before the first frame, or while the latest does not encode)."""
        if self._text_seq != self._seq:
            self._text_seq = self._seq
            try:
                self._text = f'{{"type":"frame","seq":{self._seq},"frame":{encode(self._latest)}}}'
            except (TypeError, ValueError) as exc:
                self._text = None
                self._counts["encode_errors"] += 1
                if self._encode_error is None:
                    print(f"warning: live view: a frame does not encode ({exc}); not shown", file=sys.stderr)
                self._encode_error = f"{type(exc).__name__}: {exc}"
        return self._text

    async def _next_frame(self) -> None:
        wake = self._wake
        if wake is None:
            wake = self._wake = asyncio.get_running_loop().create_future()
        await asyncio.shield(wake)  # a cancelled sender must not cancel the others' wait

    async def _send_loop(self, client: _Client) -> None:
        ws = client.ws
        due = 0.0
        try:
            async with asyncio.timeout(self.drop_after_s):
                await ws.send_str(self._plan_message)
            while not ws.closed:
                if client.sent_seq == self._seq:
                    await self._next_frame()
                    continue
                now = time.monotonic()
                if now < due:
                    await asyncio.sleep(due - now)
                    continue  # and take whatever frame is latest by then
                # Due one interval after the last was due; never sooner than 0.9 interval after
                # the last send (a late send does not make a burst).
                due = max(due + self._interval, now + 0.9 * self._interval)
                seq, text = self._seq, self._latest_text()
                if text is None:
                    client.sent_seq = seq
                    continue
                transport = client.transport
                if transport is None or transport.is_closing():
                    return
                if transport.get_write_buffer_size() > self.max_buffer_bytes:
                    client.skipped += 1
                    if client.stalled_since is None:
                        client.stalled_since = now
                    elif now - client.stalled_since > self.drop_after_s:
                        self._drop(client)
                        return
                    continue
                client.stalled_since = None
                async with asyncio.timeout(self.drop_after_s):
                    await ws.send_str(text)
                client.sent += 1
                client.sent_seq = seq
        except TimeoutError:
            self._drop(client)
        except (ConnectionError, RuntimeError):
            pass  # the browser went away (closing transport): the handler cleans up

    def _drop(self, client: _Client) -> None:
        self._counts["dropped"] += 1
        self._abort(client)
