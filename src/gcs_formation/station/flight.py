"""The flight: preflight -> arm -> take-off -> fixed-rate formation ticks -> land (`gcs-formation fly`).

    mission validated -> --vehicles parsed -> links opened -> HEARTBEATs -> flavours -> streams
    -> common ENU frame (mission origin, else R1's home) -> positions, geofence, spacing
    -> vehicle clock rate measured -> flight parameters -> per vehicle: offboard mode (ArduPilot
    GUIDED; PX4 setpoints streaming, then OFFBOARD) -> arm (waiting for readiness) -> take-off
    (ArduPilot NAV_TAKEOFF; PX4 climbs in OFFBOARD) -> ticks at --rate Hz of mission (simulated)
    time -> LAND all -> disarmed -> parameters restored -> exit 0

Failures and their exit codes: bad input 2 (``UserError``); anything before arming 4
(``PreflightFailed``, nothing armed); a refusal or fault once something armed 3
(``FlightAborted``, what flew lands); geofence breach 3 (all brake and land); a vehicle silent
> 1 s: the others hold (zero-velocity setpoints, mission time paused), still silent 3 s later:
all land, 3; back in time: resume. Ctrl-C / SIGTERM: all brake and land, wait (bounded), 130 /
143 (``Interrupted``); a second Ctrl-C stops waiting for the landing. Landed, but off the final
formation or its positions: 5 (station/verdict.py).

The station composes rooms, one a stage, sharing one ``FlightContext`` (station/context.py):
preflight.py (up to "ready to arm"), launch.py (arm, take off), ticks.py (the mission's
fixed-rate ticks, link loss, regroup; with separation.py, the hold-and-land rule), landing.py
(normal and emergency landings), and params.py, logbook.py for the parameters and files several
stages touch. Maths in ``tick``, ``plan_tick`` (and ``formation``), rules in ``safety``, mission
time in ``station.clock``, bytes in ``mavlink`` and ``vehicles``. docs/notes-station.md has the
why, and the rooms' interfaces ("Rooms").
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import sys
import time
import traceback
from collections.abc import Coroutine, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.errors import FlightAborted, UserError
from gcs_formation.mavlink import Endpoint, TlogWriter, parse_connection_list, parse_connection_string
from gcs_formation.mavlink.signing import load_key
from gcs_formation.mission import Mission, MissionPlan, check_flyable, load_flight_plan, plan_of
from gcs_formation.simulate_plan import plan_summary
from gcs_formation.station.clock import MissionClock
from gcs_formation.station.config import (
    DEFAULT_VEHICLE_PARAMS,
    FLIGHT_SPEED_CAP_M_S,
    FlightConfig,
    flight_speed_limit,
)
from gcs_formation.station.context import EXIT_PREFLIGHT, FlightContext, PreflightFailed, preflight_failed
from gcs_formation.station.context import Abort as _Abort
from gcs_formation.station.landing import Landing
from gcs_formation.station.launch import Launch
from gcs_formation.station.live import StationLive, parse_live_address
from gcs_formation.station.logbook import TLOG_NAME, Logbook
from gcs_formation.station.params import FlightParams
from gcs_formation.station.plan_tick import PlanTick
from gcs_formation.station.preflight import Preflight
from gcs_formation.station.report import FlightReport, PhaseEnd, default_log_dir, summary_lines
from gcs_formation.station.separation import SeparationRule
from gcs_formation.station.status import StatusLine, error_norms
from gcs_formation.station.tick import TickOutput
from gcs_formation.station.ticks import MAX_EXTRAPOLATION_S, Ticks
from gcs_formation.station.verdict import EXIT_OFF_FORMATION, judge
from gcs_formation.vehicles.vehicle import VehicleError

__all__ = [  # what other modules and the tests import from here (several live in the rooms)
    "DEFAULT_VEHICLE_PARAMS",
    "EXIT_ABORTED",
    "EXIT_PREFLIGHT",
    "EXIT_SIGINT",
    "EXIT_SIGTERM",
    "FLIGHT_SPEED_CAP_M_S",
    "MAX_EXTRAPOLATION_S",
    "SUMMARY_NAME",
    "TLOG_NAME",
    "VEHICLE_NAMES",
    "FlightConfig",
    "FlightReport",
    "Interrupted",
    "PreflightFailed",
    "Station",
    "_Abort",
    "check_rate",
    "config_from_args",
    "flight_speed_limit",
    "fly",
    "run_fly_cli",
    "summary_lines",
    "write_plots",
]

VEHICLE_NAMES = ("R1", "R2", "R3")  # one formation's; a plan's: MissionPlan.vehicle_names
SUMMARY_NAME = "summary.json"

EXIT_ABORTED = FlightAborted.exit_code  # 3
EXIT_SIGINT = 130
EXIT_SIGTERM = 143


class Interrupted(FlightAborted):
    """Ctrl-C (SIGINT, exit 130) or SIGTERM (exit 143); what flew was told to land."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.exit_code = EXIT_SIGTERM if signum == signal.SIGTERM else EXIT_SIGINT


def check_rate(mission: Mission, rate_hz: float) -> None:
    """--rate: a positive number of Hz, above the largest gain (lambda / rate < 1), at most 200."""
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
        raise UserError(f"--rate must be a positive number of Hz, got {rate_hz!r}")
    lam = float(max(mission.lambda1.max(), mission.lambda2.max()))
    if lam / rate_hz >= 1.0:
        raise UserError(
            f"--rate {rate_hz:g} Hz is too slow for the gains in {mission.source} "
            f"(largest lambda {lam:g} 1/s): need more than {lam:g} Hz"
        )
    if rate_hz > 200:
        raise UserError(f"--rate {rate_hz:g} Hz: at most 200 Hz (autopilots take setpoints at up to ~50 Hz)")


def _positive(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UserError(f"{name} must be a positive number, got {value!r}")


class Station:
    """One flight of k formations of three vehicles (a `Mission` is a plan of one).
    ``await Station(...).run()`` -> FlightReport (or raises).

    The stages are rooms of their own, sharing one ``FlightContext`` (station/context.py):
    ``preflight`` (station/preflight.py), ``launch`` (launch.py), ``ticks`` (ticks.py; with the
    ``separation`` rule, separation.py), ``landing`` (landing.py); ``params`` (params.py) and
    ``logbook`` (logbook.py) serve several. The station runs them in order, turns a fault or a
    signal into a landing and an exit code, closes everything and writes the report."""

    def __init__(
        self,
        mission: Mission | MissionPlan,
        endpoints: Sequence[Endpoint],
        log_dir: Path,
        config: FlightConfig | None = None,
        status: StatusLine | None = None,
    ) -> None:
        plan = mission if isinstance(mission, MissionPlan) else plan_of(mission)
        n = plan.n_vehicles
        if len(endpoints) != n:
            k = len(plan.formations)
            raise UserError(
                f"--vehicles: need {n} connection strings ({k} formation{'s' if k > 1 else ''} of three, "
                f"in {plan.source}'s order), got {len(endpoints)}"
            )
        for m in plan.formations:
            check_flyable(m)  # a simulation-only file was not checked for flight limits
        self.plan = plan
        # What every formation shares (end time, take-off, limits, geofence, origin) is the first's.
        self.mission = mission = plan.formations[0]
        self.names = plan.vehicle_names
        self.endpoints = list(endpoints)
        self.log_dir = Path(log_dir)
        self.config = cfg = config or FlightConfig()
        self.status = status or StatusLine()
        self.report = FlightReport(log_dir=str(self.log_dir))
        self.speed_limit_m_s, self.speed_limit_source = flight_speed_limit(mission, cfg.max_speed_m_s)
        self.report.speed_limit_m_s = self.speed_limit_m_s
        self.report.speed_limit_source = self.speed_limit_source
        self.plan_tick = PlanTick(
            plan,
            lead_s=cfg.lead_s,
            accel_feedforward=cfg.accel_feedforward,
            max_speed_m_s=self.speed_limit_m_s,
            braking_accel_m_s2=cfg.braking_accel_m_s2,
            separation_buffer_m=cfg.separation_buffer_m,
        )
        self.tick = self.plan_tick.ticks[0]  # the first formation's (one formation: the flight's)
        if self.plan_tick.avoiding:
            self.report.plan = plan_summary(plan)
        self.clock = MissionClock(n)
        self._signal: int | None = None
        self._signal_event = asyncio.Event()
        # The rooms.
        self.context = ctx = FlightContext(plan, self.names, cfg, self.status, self.report, self.clock)
        self.logbook = Logbook(self.log_dir, self.status, self.report)
        self.params = FlightParams(cfg, self.status)
        self.separation = SeparationRule(ctx)
        self.preflight = Preflight(
            ctx, self.endpoints, self.logbook, self.params, self.plan_tick, self.separation
        )
        self.landing = Landing(ctx, self.logbook, self.params, self._signal_event)
        self.launch = Launch(ctx, self.landing)
        self.ticks = Ticks(ctx, self.plan_tick, self.logbook, self.separation, self.speed_limit_m_s)
        self.live = StationLive(ctx, self.plan_tick, *cfg.live) if cfg.live is not None else None
        if self.live is not None:
            self.ticks.on_tick.append(self.live.on_tick)

    # What callers and tests reach: the rooms' state under the station's names.
    links = property(lambda self: self.context.links)
    vehicles = property(lambda self: self.context.vehicles)
    csvs = property(lambda self: self.logbook.csvs)
    separation_csv = property(lambda self: self.logbook.separation_csv)
    signing = property(lambda self: self.preflight.signing)
    _unsubscribe = property(lambda self: self.preflight.unsubscribe)
    _stage = property(lambda self: self.context.stage)
    _landing_summary = property(lambda self: self.landing.summary)

    @property
    def tlog(self) -> TlogWriter | None:
        return self.logbook.tlog

    @tlog.setter
    def tlog(self, writer: TlogWriter | None) -> None:  # benchmarks/bench_tick.py: connect() alone
        self.logbook.tlog = writer

    async def connect(self) -> None:
        """Open the links and wait for every autopilot HEARTBEAT (``Preflight.connect``)."""
        await self.preflight.connect()

    def fly_tick(self, t: float, now: float) -> TickOutput:
        """One control tick (``Ticks.fly_tick``)."""
        return self.ticks.fly_tick(t, now)

    def _check_separation(self, t: float, sep, cmd) -> None:
        self.separation.check(t, sep, cmd)

    # ---- top level ---------------------------------------------------------------------------
    async def run(self) -> FlightReport:
        """Fly. Returns the report of a landed flight; raises PreflightFailed, FlightAborted,
        Interrupted or UserError otherwise. Links and logs are closed and DIR/summary.json is
        written in every case (``self.report``)."""
        t0 = time.monotonic()
        loop = asyncio.get_running_loop()
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self._on_signal, sig)
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass  # not the main thread: the caller stops the flight by cancelling it
        r = self.report
        try:
            await self._guarded(self._flight())
            r.outcome = "landed"
            self._judge()
            return r
        except (UserError, FlightAborted) as e:
            r.exit_code, r.reason = e.exit_code, str(e)
            r.outcome = (
                "interrupted"
                if isinstance(e, Interrupted)
                else "preflight failed"
                if isinstance(e, PreflightFailed)
                else "aborted"
                if isinstance(e, FlightAborted)
                else "error"
            )
            raise
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)
            self.status.end()
            await self._close()
            r.wall_s["total"] = round(time.monotonic() - t0, 3)
            self._finish_report()

    def _judge(self) -> None:
        """A landed flight: in formation at the end, and landed on the final positions? Else
        exit 5 and the reasons (``report.verdict``)."""
        r, m = self.report, self.mission
        final = self.plan_tick.reference_positions(m.end_s)
        outs, landed = self.ticks.final_out, r.landed_positions_enu_m
        verdicts = [
            judge(
                None if outs is None else outs[f].error,
                None if landed is None else landed[3 * f : 3 * f + 3],
                final[3 * f : 3 * f + 3],
                self.config.formation_tolerance,
                self.names[3 * f : 3 * f + 3],
            )
            for f in range(self.plan_tick.k)
        ]
        if len(verdicts) == 1:
            r.verdict = verdicts[0].as_dict()
        else:
            parts = [v.as_dict() for v in verdicts]
            r.verdict = {
                "in_formation": all(v.in_formation for v in verdicts),
                "landed_xy_m": [d for p in parts for d in (p.get("landed_xy_m") or [])],
                "reasons": [
                    f"{name}: {why}"
                    for name, p in zip(self.plan.formation_names, parts, strict=True)
                    for why in p["reasons"]
                ],
                "formations": dict(zip(self.plan.formation_names, parts, strict=True)),
            }
        if not r.verdict["in_formation"]:
            r.outcome, r.exit_code = "landed off formation", EXIT_OFF_FORMATION
            r.reason = "; ".join(r.verdict["reasons"])
            self.status.message(f"fly: landed, but off the formation: {r.reason}")

    def _on_signal(self, signum: int) -> None:
        if self._signal is None:
            self._signal = signum
        self._signal_event.set()  # the first stops the flight, a second one the landing wait

    async def _emergency_land(self, reason: str, *, hold_first: bool) -> None:
        await self.landing.emergency(reason, hold_first=hold_first, lost=self.ticks.lost)

    async def _guarded(self, flight: Coroutine[Any, Any, None]) -> None:
        """Run the flight; on a fault or a signal, land what flew and raise the matching error."""
        task = asyncio.ensure_future(flight)
        sig_wait = asyncio.ensure_future(self._signal_event.wait())
        try:
            done, _ = await asyncio.wait({task, sig_wait}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            # Our caller stops the flight (run() off the main thread has no signal handlers):
            # what flies lands first; a second cancel stops that wait, like a second Ctrl-C.
            task.cancel()
            sig_wait.cancel()
            with contextlib.suppress(BaseException):
                await task
            if self.launch.armed_any:
                await self._emergency_land("cancelled", hold_first=self._stage != "landing")
            raise
        if task in done:
            sig_wait.cancel()
            exc = (
                asyncio.CancelledError("the flight task was cancelled")
                if task.cancelled()
                else task.exception()
            )
            if exc is None:
                return
            if isinstance(exc, FlightAborted):
                raise exc
            if not self.launch.armed_any:
                if isinstance(exc, VehicleError):
                    await self.params.restore()
                    raise preflight_failed(str(exc)) from None
                raise exc
            hold_first = self._stage != "landing"  # already descending: LAND again, no BRAKE
            if isinstance(exc, (_Abort, VehicleError, UserError)):
                await self._emergency_land(str(exc), hold_first=hold_first)
                raise FlightAborted(f"{exc}; {self._landing_summary}") from None
            # Anything else once a vehicle is armed (a bug, an OS error) still lands them first;
            # the traceback goes to stderr for whoever has to fix it.
            traceback.print_exception(exc, file=sys.stderr)
            what = f"unexpected {type(exc).__name__} during {self._stage}: {exc}"
            await self._emergency_land(what, hold_first=hold_first)
            raise FlightAborted(f"{what}; {self._landing_summary}") from None
        task.cancel()  # a signal came first
        with contextlib.suppress(BaseException):
            await task
        signum = self._signal or signal.SIGINT
        name = "Ctrl-C (SIGINT)" if signum == signal.SIGINT else "SIGTERM"
        stage = self._stage
        if not self.launch.armed_any:
            await self.params.restore()
            raise Interrupted(f"{name} during {stage}: nothing was armed", signum)
        self._signal_event.clear()
        # Already landing: LAND again, without a BRAKE that would stop the descent first.
        await self._emergency_land(name, hold_first=stage != "landing")
        raise Interrupted(f"{name} during {stage}; {self._landing_summary}", signum)

    async def _flight(self) -> None:
        if self.live is not None:
            url = await self.live.start()
            self.report.live_url = url
            self.status.message(f"fly: live view at {url} (read-only)")
        for name, step in (
            ("preflight", self._preflight),
            ("launch", self.launch.run),
            ("mission", self.ticks.run),
            ("landing", self._land),
        ):
            t = time.monotonic()
            if self.live is not None:
                self.live.stage(name)
            await step()
            self.report.wall_s[name] = round(time.monotonic() - t, 3)
        if self.live is not None:
            self.live.stage("landed")

    async def _preflight(self) -> None:
        await self.preflight.run()
        self.ticks.drag = self.preflight.drag  # measured in preflight, fed forward by the ticks

    async def _land(self) -> None:
        await self.landing.land_all(self.ticks.down)

    # ---- closing -----------------------------------------------------------------------------
    async def _close(self) -> None:
        """Release everything; each step on its own, so one failure cannot skip the others."""
        self.preflight.release()
        if self.live is not None:
            with contextlib.suppress(Exception):
                await self.live.stop()
        for fwd in self.preflight.forwarders:
            with contextlib.suppress(Exception):
                await fwd.close()
        for v in self.vehicles:
            with contextlib.suppress(Exception):
                v.close()
        for link in self.links:
            with contextlib.suppress(Exception):
                await link.close()
        self.logbook.close()

    def _finish_report(self) -> None:
        r = self.report
        for name, link in zip(self.names, self.links, strict=False):
            r.links[name] = asdict(link.counters)
        if self.signing is not None:
            r.signing = asdict(self.signing.counters)
        for fwd in self.preflight.forwarders:
            r.forwards[fwd.endpoint.text] = asdict(fwd.counters)
        several = self.plan_tick.k > 1
        phase_last = self.ticks.phase_last
        for f, idx in sorted(phase_last):
            out = phase_last[(f, idx)]
            s, o, c = error_norms(out.error)
            err = [round(e, 6) for e in out.error.tolist()]
            name = self.plan.formation_names[f] if several else None
            r.phase_ends.append(PhaseEnd(out.reference.phase_name, round(out.t_s, 4), err, s, o, c, name))
        if self.separation.closest is not None:
            r.separation = self.separation.summary()
        wall, cpu = self.ticks.tick_wall, self.ticks.tick_cpu
        if wall:
            w = np.array(wall) * 1e6
            r.tick_wall_us_p50 = round(float(np.percentile(w, 50)), 1)
            r.tick_wall_us_p99 = round(float(np.percentile(w, 99)), 1)
            r.tick_cpu_us_mean = round(float(np.mean(cpu)) * 1e6, 1)
            r.tick_log_cpu_us_mean = round(float(np.mean(self.ticks.tick_log_cpu)) * 1e6, 1)
        if self.log_dir.exists():
            r.files = self.logbook.files()
            with contextlib.suppress(OSError):
                r.write(self.log_dir / SUMMARY_NAME)


def write_plots(station: Station) -> list[Path]:
    """errors.png and formation3d.png from DIR/formation.csv (none without two mission ticks)."""
    report = station.report
    if report.ticks < 2:
        return []
    from gcs_formation.plots import plot_run_dir

    try:
        paths = list(plot_run_dir(station.log_dir))
    except (UserError, ValueError, OSError) as e:
        station.status.message(f"fly: plots not written: {e}")
        return []
    report.files += [str(p) for p in paths]
    with contextlib.suppress(OSError):
        report.write(station.log_dir / SUMMARY_NAME)
    return paths


async def fly(station: Station, *, plots: bool = True) -> FlightReport:
    """Run ``station``'s flight, then write the plots (whatever the outcome, once it ticked).
    Returns the report or raises as ``Station.run``; ``station.report`` has what happened."""
    try:
        return await station.run()
    finally:
        if plots:
            write_plots(station)


def config_from_args(args, **overrides) -> FlightConfig:
    """FlightConfig from the `fly` options (--rate, --max-speed, --connect-timeout)."""
    max_speed = getattr(args, "max_speed", None)
    timeout = getattr(args, "connect_timeout", None)
    ready = getattr(args, "ready_timeout", None)
    _positive("--max-speed", max_speed)
    _positive("--connect-timeout", timeout)
    _positive("--ready-timeout", ready)
    braking = getattr(args, "braking_accel", None)
    if braking is not None:
        if not (math.isfinite(braking) and braking >= 0):
            raise UserError(f"--braking-accel must be a number of m/s^2 >= 0 (0 = off), got {braking!r}")
        overrides.setdefault("braking_accel_m_s2", braking or None)
    overrides.setdefault("signing_key", load_key(getattr(args, "signing_key_file", None)))
    overrides.setdefault("forward", parse_forwards(getattr(args, "forward", None) or ()))
    live = getattr(args, "live", None)
    overrides.setdefault("live", parse_live_address(live) if live is not None else None)
    return FlightConfig(
        rate_hz=float(args.rate),
        max_speed_m_s=max_speed,
        connect_timeout_s=timeout if timeout is not None else FlightConfig.connect_timeout_s,
        ready_timeout_s=ready if ready is not None else FlightConfig.ready_timeout_s,
        **overrides,
    )


def parse_forwards(texts: Sequence[str], vehicles: Sequence[Endpoint] = ()) -> tuple[Endpoint, ...]:
    """--forward URLs -> endpoints; one that repeats another or a vehicle's is refused (the station
    keeps the vehicles' ports, each forwarded station gets its own)."""
    out: list[Endpoint] = []
    for text in texts:
        try:
            ep = parse_connection_string(text)
        except UserError as e:
            raise UserError(f"--forward: {e}") from None
        key = (ep.kind, ep.host, ep.port)
        for other in (*vehicles, *out):
            if (other.kind, other.host, other.port) == key:
                raise UserError(
                    f"--forward {text!r}: {other.text!r} is already used; each link needs its own port"
                )
        out.append(ep)
    return tuple(out)


def run_fly_cli(args) -> int:
    """`gcs-formation fly --vehicles A,B,C --mission FILE [--rate HZ] [--log DIR] ...` -> 0, or raises."""
    mission = load_flight_plan(Path(args.mission))  # first: a bad mission never opens a socket
    endpoints = parse_connection_list(args.vehicles, count=mission.n_vehicles)
    check_rate(mission.formations[0], args.rate)
    config = config_from_args(args, forward=parse_forwards(getattr(args, "forward", None) or (), endpoints))
    station = Station(mission, endpoints, Path(args.log) if args.log else default_log_dir(), config)
    try:
        asyncio.run(fly(station))
    finally:
        for line in summary_lines(station.report):
            print(line)
        if station.log_dir.exists():
            print(f"logs: {station.log_dir}")
        sys.stdout.flush()
    return station.report.exit_code  # 0, or 5 landed off the formation (station/verdict.py)
