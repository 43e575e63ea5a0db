"""Preflight: everything up to "ready to arm"; nothing arms here.

    log directory -> links opened -> HEARTBEATs -> flavours -> (signing) -> streams -> readiness
    -> positions -> common ENU frame (given origin, mission [origin], else R1's home) ->
    geofence, spacing, separation at the start -> vehicle clock rate measured -> flight parameters

``Preflight(context, endpoints, logbook, params, plan_tick, separation)``: ``await run()`` (or
``await connect()`` alone: links and heartbeats) fills ``context.links`` and ``context.vehicles``,
sets their frame, and raises ``PreflightFailed`` (exit 4) for what cannot fly; afterwards
``drag`` (1/s per vehicle, fed forward by the ticks), ``signing`` (the links' SigningState or
None), and ``release()`` for the handlers and requests it left running.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import time
from collections.abc import Coroutine, Sequence
from typing import Any

import numpy as np

from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mavlink import Endpoint, Link, mavlink2
from gcs_formation.mavlink.forward import Forwarder
from gcs_formation.mavlink.signing import SigningState
from gcs_formation.station.context import FlightContext, preflight_failed
from gcs_formation.station.logbook import Logbook
from gcs_formation.station.params import FlightParams
from gcs_formation.station.plan_tick import PlanTick
from gcs_formation.station.safety import geofence_breaches, too_close
from gcs_formation.station.separation import SeparationRule
from gcs_formation.vehicles.vehicle import Vehicle, VehicleError

FLOWN_AUTOPILOTS = frozenset({mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink2.MAV_AUTOPILOT_PX4})


class Preflight:
    def __init__(
        self,
        context: FlightContext,
        endpoints: Sequence[Endpoint],
        logbook: Logbook,
        params: FlightParams,
        plan_tick: PlanTick,
        separation: SeparationRule,
    ) -> None:
        self._ctx = context
        self._endpoints = list(endpoints)
        self._logbook = logbook
        self._params = params
        self._plan_tick = plan_tick
        self._separation = separation
        self.signing: SigningState | None = None  # with a key: every link's, one clock
        # Per vehicle, 1/s: drag * v is added to the acceleration sent (tune, simulator compensation).
        self.drag = [0.0] * len(self._endpoints)
        self.unsubscribe: list = []  # the clock handlers on the links
        self.background: set[asyncio.Task] = set()  # fire-and-forget requests, kept referenced
        self.forwarders: list[Forwarder] = []  # --forward: one per other ground station

    async def run(self) -> None:
        ctx, cfg, logbook = self._ctx, self._ctx.config, self._logbook
        try:
            logbook.open_tlog()
        except OSError as e:
            raise preflight_failed(f"log directory {logbook.log_dir}: {e.strerror or e}") from None
        ctx.status.message(f"fly: {ctx.plan.name} from {ctx.plan.source}; logs in {logbook.log_dir}")
        await self.connect()

        ctx.stage_is("preflight: readiness")
        await self._all(self._request_streams)
        await self._wait_ready()
        ctx.stage_is("preflight: positions")
        fixes = await self._all(lambda v: v.wait_position(timeout=cfg.connect_timeout_s))
        for v, g in zip(ctx.vehicles, fixes, strict=True):
            if not all(math.isfinite(c) for c in (g.lat_deg, g.lon_deg, g.alt_amsl_m)) or (
                g.lat_deg == 0.0 and g.lon_deg == 0.0
            ):
                raise preflight_failed(
                    f"{v}: no valid global position (lat {g.lat_deg}, lon {g.lon_deg}): GPS fix?"
                )
        frame = await self._world_frame()
        for v in ctx.vehicles:
            v.set_frame(frame)
        x = ctx.positions()
        self._check_start(x)
        ctx.report.vehicles = [
            {
                "name": v.name,
                "system_id": v.system_id,
                "connection": v.link.endpoint.text,
                "flavour": v.flavour.name,
                "initial_position_enu_m": [round(c, 4) for c in p.tolist()],
            }
            for v, p in zip(ctx.vehicles, x, strict=True)
        ]
        for v, p in zip(ctx.vehicles, x, strict=True):
            ctx.status.message(
                f"fly: {v.name}: system id {v.system_id}, {v.flavour.name}, {v.mode}, at "
                f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m ENU, via {v.link.endpoint.text}"
            )
        await self._time_clocks()
        self.drag = await self._all(self._params.tune)
        gc.collect()  # the full collection (~25 ms here) now, on the ground (see Ticks.run)

    async def connect(self) -> None:
        """Open the links (tlog'd when the logbook's ``tlog`` is set) and wait for every autopilot
        HEARTBEAT; refuse unknown autopilots and vehicles already armed."""
        ctx, cfg = self._ctx, self._ctx.config
        if cfg.signing_key is not None:
            self.signing = SigningState(cfg.signing_key)
        for i, ep in enumerate(self._endpoints):
            link = Link(ep, tlog=self._logbook.tlog, signing=self.signing, link_id=i)
            await link.open()  # LinkError (a UserError, exit 2): port in use, bad host, refused
            ctx.links.append(link)
        for ep in cfg.forward:  # at once: the operator sees the vehicles through preflight too
            fwd = Forwarder(ep, signing=self.signing)
            for link in ctx.links:
                fwd.attach(link)
            await fwd.open()  # LinkError (exit 2): the forwarded station's port in use, bad host
            self.forwarders.append(fwd)
            ctx.status.message(f"fly: forwarding every vehicle's traffic to {ep.text}")
        ctx.vehicles = [
            Vehicle(link, name=n, autopilots=FLOWN_AUTOPILOTS)
            for link, n in zip(ctx.links, ctx.names, strict=True)
        ]

        ctx.stage_is("preflight: waiting for heartbeats")
        await self._all(lambda v: v.wait_heartbeat(timeout=cfg.connect_timeout_s))
        for v in ctx.vehicles:
            if v.flavour.offboard_mode is None:
                hb = v.heartbeat.value
                autopilot = hb.autopilot if hb is not None else "?"
                raise preflight_failed(
                    f"{v}: autopilot type {autopilot} is neither ArduPilot (3) nor PX4 (12)"
                )
            if v.armed:
                raise preflight_failed(f"{v} is already armed (mode {v.mode}): land and disarm it first")
        for i, v in enumerate(ctx.vehicles):
            self.unsubscribe.append(v.link.add_handler(self._clock_handler(i), v.system_id))
        if self.signing is not None:
            ctx.stage_is("preflight: signing")
            await self._all(self._setup_signing)
            for link in ctx.links:
                link.require_signed = True  # from now on nothing unsigned is taken from anyone
            ctx.status.message("fly: signing on: every vehicle signs, unsigned frames are dropped")

    def release(self) -> None:
        """Cancel the requests still running and take the clock handlers off the links."""
        for task in list(self.background):
            task.cancel()
        for release in self.unsubscribe:
            with contextlib.suppress(Exception):
                release()

    async def _setup_signing(self, v: Vehicle) -> None:
        """SETUP_SIGNING with the key to ``v`` (disarmed: ArduPilot takes it only then; it travels
        in clear), resent until the vehicle's own frames arrive signed with it. A vehicle already
        signing with the key needs none."""
        link, sid, clock = v.link, v.system_id, self._ctx.clock
        if sid in link.signed_systems:
            return
        key = list(self.signing.key)
        deadline = time.monotonic() + clock.wall_s(v.command_budget_s) + 1.0
        while sid not in link.signed_systems:
            if time.monotonic() > deadline:
                raise VehicleError(
                    f"{v}: did not start signing after SETUP_SIGNING for {v.command_budget_s:g} s "
                    "(is it armed? ArduPilot takes a key only disarmed; PX4 needs MAV_SIGN_CFG)"
                )
            msg = link.mav.setup_signing_encode(sid, v.component_id, key, self.signing.clock.next())
            link.send(msg, sid)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(v.heartbeat.next(), clock.wall_s(1.5))

    async def _all(self, fn) -> list:
        """fn(v) for every vehicle concurrently; the first failure(s) raise as one PreflightFailed."""
        results = await asyncio.gather(*(fn(v) for v in self._ctx.vehicles), return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        for e in errors:
            if not isinstance(e, Exception):
                raise e
        if errors:
            if all(isinstance(e, VehicleError) for e in errors):
                raise preflight_failed("; ".join(str(e) for e in errors))
            raise errors[0]
        return results

    def _clock_handler(self, i: int):
        observe = self._ctx.clock.observe
        mono = time.monotonic

        def handler(m) -> None:
            if m._type == "GLOBAL_POSITION_INT":
                observe(i, m.time_boot_ms * 1e-3, mono())

        return handler

    async def _request_streams(self, v: Vehicle) -> None:
        """Positions at telemetry_hz, landed state at 5 Hz, the readiness reports at 2 Hz (HOME
        at 1 Hz; EKF_STATUS_REPORT from ArduPilot only); a refusal only costs a note."""
        streams = [
            (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, self._ctx.config.telemetry_hz),
            (mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
            (mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, 2.0),
            (mavlink2.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
            (mavlink2.MAVLINK_MSG_ID_HOME_POSITION, 1.0),
        ]
        if v.flavour.name == "ardupilot":
            streams.append((mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 2.0))
        for msg_id, hz in streams:
            try:
                await v.set_message_interval(msg_id, hz)
            except VehicleError as e:
                self._ctx.status.message(f"fly: note: {e} (keeping the vehicle's own stream rate)")

    async def _wait_ready(self) -> None:
        """Wait until every vehicle can fly, from its own reports (vehicles/readiness.py): GPS
        fix, a non-zero position, home, ArduPilot's EKF flags, the pre-arm bit. One status line
        says what each still lacks, in the autopilot's words too; after ``ready_timeout_s``
        vehicle seconds (wall seconds x the vehicles' measured clock rate), PreflightFailed
        naming each vehicle not ready and what it lacked. Never arms to probe."""
        ctx = self._ctx
        cfg, vehicles, clock, status = ctx.config, ctx.vehicles, ctx.clock, ctx.status
        t0 = prev = time.monotonic()
        waited = 0.0  # vehicle s, accumulated at each step's rate (a new rate estimate rescales nothing)
        ready_at: dict[Vehicle, float] = {}  # ready, and so for ready_hold_s without a break
        since: dict[Vehicle, float] = {}
        asked_home: dict[Vehicle, float] = {}
        asked_checks: dict[Vehicle, float] = {}
        shown: tuple = ()
        while True:
            now = time.monotonic()
            rate = float(np.median([min(max(v.sim_rate, 1.0), 1000.0) for v in vehicles]))
            waited += (now - prev) * rate  # a vehicle is never slower than real time here
            prev = now
            lacks = {v: v.readiness_missing() for v in vehicles}
            for v, lack in lacks.items():
                if lack:
                    since.pop(v, None)
                    if ready_at.pop(v, None) is not None:
                        status.message(f"fly: {v.name} no longer ready: needs {', '.join(lack)}")
                else:
                    since.setdefault(v, waited)
                if not lack and v not in ready_at and waited - since[v] >= cfg.ready_hold_s:
                    ready_at[v] = waited
                    status.message(f"fly: {v.name} ready after {waited:.1f} s")
                elif (
                    lack
                    and v.home.value is None
                    and v.gps_fix_type.value is not None
                    and now - asked_home.get(v, -math.inf) > clock.wall_s(2.0)
                ):
                    # Some autopilots send HOME_POSITION only when asked (and only once home is set).
                    asked_home[v] = now
                    self._in_background(self._ask(v, mavlink2.MAV_CMD_REQUEST_MESSAGE, 242))
                if lack and now - asked_checks.get(v, -math.inf) > clock.wall_s(5.0):
                    # The autopilot's own words on what fails ("PreArm: ..."): ArduPilot reports
                    # its pre-arm failures on request; this is a check, not an arming attempt.
                    asked_checks[v] = now
                    self._in_background(self._ask(v, mavlink2.MAV_CMD_RUN_PREARM_CHECKS))
            if len(ready_at) == len(vehicles):
                ctx.report.wall_s["ready"] = round(now - t0, 3)
                return
            fresh_s = now - clock.wall_s(10.0)  # texts go stale once the checks pass
            if waited > cfg.ready_timeout_s:
                what = "; ".join(
                    self._not_ready(v, lack, fresh_s)
                    for v, lack in lacks.items()
                    if lack or v not in ready_at
                )
                raise preflight_failed(f"not ready after {cfg.ready_timeout_s:g} s (--ready-timeout): {what}")
            # The line names what is missing; the failure message gives the details.
            parts = [
                f"{v.name} "
                + (
                    ("ready" if v in ready_at else "steady?")
                    if not k
                    else "needs " + ", ".join(x.split(" (")[0] for x in k)
                )
                for v, k in lacks.items()
            ]
            said = [
                f"{v.name}: {v.prearm_text.text}"
                for v in vehicles
                if lacks[v] and v.prearm_text and v.prearm_text.received_s >= fresh_s
            ]
            line = f"preflight: waiting for readiness {waited:4.0f}/{cfg.ready_timeout_s:g} s  " + "  ".join(
                parts
            )
            if said:
                line += "  | " + "  ".join(said)
            changed = (parts, said) != shown
            shown = (parts, said)
            status.show(line, force=changed)  # each change at once, else at the line's pace
            await asyncio.sleep(0.1)  # a poll of the reports, not a synchronisation

    @staticmethod
    def _not_ready(v: Vehicle, lack: list[str], fresh_s: float) -> str:
        t = v.prearm_text
        said = f' (it said "{t.text}")' if t is not None and t.received_s >= fresh_s else ""
        if not lack:
            return f"{v} was not ready for long enough without a break{said}"
        return f"{v} lacks {', '.join(lack)}{said}"

    async def _ask(self, v: Vehicle, command: int, *params: float) -> None:
        """A request whose refusal changes nothing (the readiness reports decide)."""
        with contextlib.suppress(VehicleError):
            await v.command_long(command, *params, tries=1)

    def _in_background(self, coro: Coroutine[Any, Any, None]) -> None:
        task = asyncio.ensure_future(coro)
        self.background.add(task)
        task.add_done_callback(self.background.discard)

    async def _world_frame(self) -> LocalTangentPlane:
        """The common ENU frame: the given origin, the mission's [origin], else R1's home."""
        ctx = self._ctx
        if ctx.config.origin is not None:
            lat, lon, alt = ctx.config.origin
            src = "given"
        elif ctx.mission.origin is not None:
            o = ctx.mission.origin
            lat, lon, alt = o.lat_deg, o.lon_deg, o.alt_m
            src = f"{ctx.plan.source} [origin]"
        else:
            v = ctx.vehicles[0]
            try:
                h = await v.wait_home(timeout=min(5.0, ctx.config.connect_timeout_s))
                lat, lon, alt = h.lat_deg, h.lon_deg, h.alt_amsl_m
                src = f"{v.name}'s home"
            except VehicleError:
                g = v.global_position.value
                lat, lon, alt = g.lat_deg, g.lon_deg, g.alt_amsl_m
                src = f"{v.name}'s position (no HOME_POSITION)"
        ctx.report.origin = [lat, lon, alt]
        ctx.status.message(f"fly: world ENU origin {lat:.7f}, {lon:.7f}, {alt:.2f} m AMSL ({src})")
        return LocalTangentPlane(lat, lon, alt)

    def _check_start(self, x: np.ndarray) -> None:
        """Geofence and spacing of the start positions (3k, 3) world ENU m. With the avoidance task
        on, also the plan's minimum separation and obstacle margins: every take-off is a vertical
        climb from here, so the x-y distances measured now are those of the climb."""
        ctx = self._ctx
        fence = ctx.mission.geofence
        if fence is not None:
            breaches = geofence_breaches(x, fence.max_horizontal_m, fence.max_altitude_m)
            if breaches:
                what = "; ".join(b.describe(str(ctx.vehicles[b.vehicle])) for b in breaches)
                raise preflight_failed(f"{ctx.mission.source}: geofence: {what}")
        min_m = ctx.config.min_separation_m
        close = too_close(x, min_m)
        if close is not None:
            i, j, d = close
            raise preflight_failed(
                f"{ctx.vehicles[i]} and {ctx.vehicles[j]} are {d:.2f} m apart (need "
                f"{min_m:g} m): the same vehicle twice, or too close for a formation"
            )
        if self._plan_tick.avoiding:
            sep = self._plan_tick.separation(x)
            if sep.breached:
                raise preflight_failed(f"{ctx.plan.source}: at the start, {self._separation.describe(sep)}")

    async def _time_clocks(self) -> None:
        """The vehicles' clock rate (their speed-up) from their position streams; the station's
        HEARTBEAT rate set in their time (their failsafes count it)."""
        ctx, cfg = self._ctx, self._ctx.config
        ctx.stage_is("preflight: timing the vehicle clocks")
        deadline = time.monotonic() + cfg.speedup_timeout_s
        while any(vc.speedup is None for vc in ctx.clock.vehicles):
            if time.monotonic() > deadline:
                slow = ", ".join(
                    str(v)
                    for v, vc in zip(ctx.vehicles, ctx.clock.vehicles, strict=True)
                    if vc.speedup is None
                )
                raise preflight_failed(f"no steady GLOBAL_POSITION_INT stream to take the time from: {slow}")
            await asyncio.sleep(0.05)
        s = ctx.clock.speedup or 1.0
        ctx.report.speedup = round(s, 4)
        for link in ctx.links:
            link.set_heartbeat_rate(cfg.heartbeat_hz * s)  # of the vehicles' time: their failsafes count it
        r = ctx.report
        ctx.status.message(
            f"fly: vehicle clocks run at {s:.3g} x wall time; {cfg.rate_hz:g} ticks per vehicle second; "
            f"speed limit {r.speed_limit_m_s:g} m/s ({r.speed_limit_source})"
        )
