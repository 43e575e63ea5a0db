"""The mission: control ticks at a fixed rate of mission (simulated) time, from the take-off
altitude to the end of the mission and past it, until the formation has settled (LAND next) or,
for autopilots that land under formation control (PX4), has descended and touched down.

Per tick (``fly_tick``): mode and geofence checks, eq. 21 for every formation on the positions
extrapolated to now (station/plan_tick.py), the separation rule (station/separation.py), one
setpoint per vehicle, one row per log. Between ticks, the link-loss policy (station/safety.py):
a vehicle silent > lost_after_s: the others hold (mission time paused); silent land_after_s
longer: ``Abort`` (all land); back in time: regroup (station/regroup.py), then the mission goes on.

``Ticks(context, plan_tick, logbook, separation, speed_limit_m_s)``: ``await run()`` (raises
``Abort`` to land all); ``fly_tick(t, now)``; ``drag`` (per vehicle, from preflight). What the
other stages read afterwards: ``lost`` (vehicles not heard from), ``down`` (disarmed on
touchdown in the descent), ``final_out`` (the formations when the landing began, for the
verdict), ``phase_last``, ``tick_wall``, ``tick_cpu`` (for the report).
"""

from __future__ import annotations

import asyncio
import gc
import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from gcs_formation.formation.avoidance import SeparationStatus
from gcs_formation.formation.braking import braking_scale
from gcs_formation.station.context import Abort, FlightContext
from gcs_formation.station.integral import VehicleIntegral
from gcs_formation.station.logbook import Logbook
from gcs_formation.station.plan_tick import PlanCommand, PlanTick
from gcs_formation.station.regroup import Regroup
from gcs_formation.station.safety import LinkAction, LinkLossPolicy, geofence_breaches, limit_speed
from gcs_formation.station.separation import SeparationRule
from gcs_formation.station.settle import SettleWatch
from gcs_formation.station.status import LinkHealth, error_norms, format_status
from gcs_formation.station.tick import TickOutput
from gcs_formation.vehicles.vehicle import Vehicle, VehicleError

MAX_EXTRAPOLATION_S = 0.1  # sim: a position is moved along its velocity for at most this (_predicted)


class Ticks:
    def __init__(
        self,
        context: FlightContext,
        plan_tick: PlanTick,
        logbook: Logbook,
        separation: SeparationRule,
        speed_limit_m_s: float,
    ) -> None:
        self._ctx = context
        self._plan_tick = plan_tick
        self._logbook = logbook
        self._separation = separation
        self._speed_limit_m_s = speed_limit_m_s
        n = plan_tick.n_vehicles
        self.drag = [0.0] * n  # per vehicle, 1/s: drag * v is added to the acceleration sent
        self.lost: set[Vehicle] = set()  # not heard from: LAND is sent, no BRAKE first
        self.down: set[Vehicle] = set()  # disarmed by their land detector during the descent
        self.final_out: list[TickOutput] | None = None  # the formations when the landing began (verdict)
        self.phase_last: dict[tuple[int, int], TickOutput] = {}  # (formation, phase) -> its last tick
        # Per mission tick, s: wall and CPU time from the loop's start to the last setpoint sent
        # (the critical path), and the CPU spent after it (the log view, the log rows, observers).
        self.tick_wall: list[float] = []
        self.tick_cpu: list[float] = []
        self.tick_log_cpu: list[float] = []
        self.sent_at = (0.0, 0.0)  # perf_counter, thread_time when the latest tick's last setpoint went
        # One formation without obstacles, integral action or descent: the tick on plain floats
        # up to the last setpoint (``_lean_tick``); False: always the general path (tests).
        self.lean = True
        self._last: list[TickOutput] | None = None  # per formation
        self._settle: SettleWatch | None = None  # after end_s: waiting for the formation to settle
        self._x_now = np.zeros((n, 3))  # the latest tick's positions, world ENU m
        self._integral: list[VehicleIntegral] | None = None  # per formation (station/integral.py), at start
        self._integral_t: float | None = None
        self._under_control = False  # land by descending under formation control (flavour), at start
        self._descent_t0: float | None = None
        self._descent_timeout_s = math.inf  # set when the descent starts: its ramp + 15 s, or more
        self._logged_t = -math.inf  # mission time of the last row logged
        # Called after each tick's logs with (t, x_now (3k, 3) world ENU m, the formations' outputs,
        # the separation now or None): the live view (fly --live). Must be quick and must not await.
        self.on_tick: list[
            Callable[[float, np.ndarray, list[TickOutput], SeparationStatus | None], None]
        ] = []

    async def run(self) -> None:
        # A full (generation 2) collection walks every object the process holds: 11-50 ms here,
        # 0.1-0.5 s of mission time at 10x without a tick, and the flight's allocations bring one
        # due right around the end of the mission. Frozen objects are skipped, so one in flight
        # walks only what the mission itself allocated (docs/notes-station.md, tick stalls).
        gc.freeze()
        try:
            await self._ticks()
        finally:
            gc.unfreeze()

    def _start(self) -> None:
        """The mission's first moment: how it will land, the integral action, the tick logs."""
        ctx, cfg, pt = self._ctx, self._ctx.config, self._plan_tick
        mission, vehicles = ctx.mission, ctx.vehicles
        ctx.stage = "mission"
        ctx.status.message(f"fly: flying {ctx.plan.name} ({mission.end_s:g} s)")
        self._under_control = all(v.flavour.lands_under_control for v in vehicles)
        lam = float(max(mission.lambda1.max(), mission.lambda2.max()))

        def integral_gain(v: Vehicle) -> float:  # 0: none; None in the config: lambda^2 / 4
            g = cfg.integral_gain.get(v.flavour.name, 0.0)
            return lam * lam / 4.0 if g is None else g

        gains = {integral_gain(v) for v in vehicles}
        if len(gains) == 1 and (gain := gains.pop()):
            self._integral = [VehicleIntegral(gain) for _ in pt.ticks]
            ctx.status.message(f"fly: integral action on each vehicle's position error, {gain:g} 1/s^2")
        self._logbook.open_tick_logs(ctx.plan.formation_names if pt.k > 1 else (None,), pt.avoiding)

    async def _ticks(self) -> None:
        ctx = self._ctx
        cfg, clock, mission, vehicles, report = ctx.config, ctx.clock, ctx.mission, ctx.vehicles, ctx.report
        self._start()
        policy = LinkLossPolicy(cfg.lost_after_s, cfg.land_after_s)
        period = 1.0 / cfg.rate_hz
        # The tick's CPU: this thread's (every tick runs on the event loop's thread), which the
        # kernel reads several times cheaper than the whole process's.
        mono, perf, cpu = time.monotonic, time.perf_counter, time.thread_time
        start = mono()
        clock.start(start)
        starts = [vc.now(start) for vc in clock.vehicles]
        report.mission_start_time_boot_s = [None if x is None else round(x, 4) for x in starts]
        next_elapsed = 0.0
        regroup: Regroup | None = None  # after a hold: back to the held formation before time runs
        while True:
            w0, c0 = perf(), cpu()
            now = mono()
            elapsed = clock.elapsed(now)
            silences = clock.silences_s(now)
            decision = policy.update(elapsed, silences)
            if decision.action is LinkAction.LAND:
                self._event("land", elapsed, clock.mission_time(now))
                self.lost = {vehicles[i] for i in decision.lost}
                lost = ", ".join(str(vehicles[i]) for i in decision.lost)
                raise Abort(f"link lost: {lost} silent for {max(silences):.1f} s")
            t = clock.mission_time(now)
            if decision.action is LinkAction.HOLD:
                if not clock.paused:
                    clock.pause(now)
                    report.holds += 1
                    self._event("hold", elapsed, t)
                    lost = ", ".join(str(vehicles[i]) for i in decision.lost)
                    ctx.status.message(
                        f"fly: link lost: {lost} silent {max(silences):.1f} s: the others hold position, "
                        f"mission time stopped at {t:.2f} s; all land in {cfg.land_after_s:g} s unless "
                        "it returns"
                    )
                self._send_hold()
                self._show_live(t, silences, decision.lost)
            else:
                if decision.resumed:
                    await self._resume(now)
                    now = mono()
                    regroup = Regroup(t, clock.elapsed(now), cfg.regroup)
                    self._event("regroup", clock.elapsed(now), t)
                if regroup is not None:
                    back = regroup.update(clock.elapsed(now), self._regroup_tick(regroup.t_held_s, now))
                    if back is None:
                        raise Abort(
                            f"not back in formation {cfg.regroup.timeout_s:g} s after the link came back "
                            f"(worst vehicle {regroup.worst_m:.2f} m from its place at t = {t:.2f} s)"
                        )
                    if back:
                        regroup = None
                        clock.resume(now)
                        self._integral_t = None  # no integration across the hold and the regroup
                        self._event("resume", clock.elapsed(now), t)
                        ctx.status.message(
                            f"fly: back in formation: mission time runs again from t = {t:.2f} s"
                        )
                if regroup is None:  # regrouping: no mission tick (the regroup sent the setpoints)
                    self.fly_tick(t, now)
                    if t >= mission.end_s and self._descent_t0 is None:
                        self.final_out = self._last  # the latest before LAND or the descent: the verdict's
                    if t >= mission.end_s and (
                        self._descended(t) if self._under_control else self._settled(t)
                    ):
                        break
                    # The tick's critical path (loop start -> last setpoint sent) and, beside it,
                    # what the tick did after that (observe, log rows, observers, settle watch).
                    sent_w, sent_c = self.sent_at
                    self.tick_wall.append(sent_w - w0)
                    self.tick_cpu.append(sent_c - c0)
                    self.tick_log_cpu.append(cpu() - sent_c)
                if ctx.status.due():
                    self._show_live(t, silences, ())
            # Ticks every `period` of elapsed simulated time (holding and regrouping included),
            # never in bursts.
            next_elapsed += period
            e_now = clock.elapsed(mono())
            if next_elapsed < e_now:
                report.late_ticks += 1
                next_elapsed = e_now
            await asyncio.sleep(clock.wall_s(next_elapsed - e_now))

    def _event(self, what: str, elapsed_s: float, mission_time_s: float) -> None:
        self._ctx.report.events.append(
            {"elapsed_s": round(elapsed_s, 3), "mission_time_s": round(mission_time_s, 3), "event": what}
        )

    def _predicted(self, now: float, ahead_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Two (3k, 3) world ENU m: each latest position moved along its measured velocity from
        its own timestamp (the vehicle's clock) to now, and to ``ahead_s`` simulated seconds
        after now (the same array when ``ahead_s`` is 0)."""
        rows_now, rows_ahead = self._predicted_rows(now, ahead_s)
        x_now = np.array(rows_now, dtype=float)
        return x_now, (np.array(rows_ahead, dtype=float) if ahead_s else x_now)

    def _predicted_rows(
        self, now: float, ahead_s: float
    ) -> tuple[list[tuple[float, float, float]], list[tuple[float, float, float]]]:
        """``_predicted``'s positions as rows of 3 floats (the second list empty when ``ahead_s``
        is 0)."""
        rows_now, rows_ahead = [], []
        for v, vc in zip(self._ctx.vehicles, self._ctx.clock.vehicles, strict=True):
            s = v.snapshot()
            if s is None:
                raise VehicleError(f"{v}: no position in the common frame yet")
            t_v = vc.now(now)
            # Capped: telemetry older than a few periods (a starved process, a burst of late
            # datagrams) is stale, and its velocity is not the one commanded since.
            age = min(max(0.0, t_v - s.time_boot_s), MAX_EXTRAPOLATION_S) if t_v is not None else 0.0
            (px, py, pz), (vx, vy, vz) = s.position_enu_m, s.velocity_enu_mps
            rows_now.append((px + age * vx, py + age * vy, pz + age * vz))
            if ahead_s:
                h = ahead_s + age
                rows_ahead.append((px + h * vx, py + h * vy, pz + h * vz))
        return rows_now, rows_ahead

    def _regroup_tick(self, t_held: float, now: float) -> float:
        """After a hold, before mission time runs again: each vehicle straight to its place in the
        formation held at mission time ``t_held`` (zero-rate reference), on the braking curve at
        the flight's speed limit. Per vehicle, not eq. 21: a triangle that came back mirrored
        (orientation error near pi) must pass through the collinear configuration, where the
        formation's Jacobian is singular; straight lines to the places cross it without trouble.
        Returns the worst vehicle's distance to its place, m."""
        cfg, pt = self._ctx.config, self._plan_tick
        x_now, _ = self._predicted(now, 0.0)
        if pt.avoiding:
            self._separation.check(t_held, pt.separation(x_now), None)
        x_ref = pt.reference_positions(t_held)
        err = x_ref - x_now
        corr = pt.gain_1_s * err
        accel = cfg.braking_accel_m_s2
        vel = corr * (braking_scale(corr, pt.gain_1_s, accel) if accel else 1.0)
        limit_speed(vel, self._speed_limit_m_s)
        zero = np.zeros(3) if cfg.accel_feedforward else None
        for i, v in enumerate(self._ctx.vehicles):
            v.send_velocity_enu(vel[i], zero)
        self._x_now = x_now
        return float(np.max(np.linalg.norm(err, axis=1)))

    async def _resume(self, now: float) -> None:
        """Every lost vehicle is back: put any that its offboard-loss failsafe took out of its
        offboard mode back into it (PX4 holds after COM_OF_LOSS_T without setpoints), then the
        mission goes on. A vehicle back in any other mode was taken over (a pilot, another
        failsafe) while its link was down: that ends the mission, as it does in flight."""
        ctx = self._ctx
        await self._hold_for_fresh_heartbeats(now)
        back = [(v, v.flavour.offboard_mode) for v in ctx.vehicles if v.armed]
        for v, want in back:
            if v.mode == want:
                continue
            if v.mode not in v.flavour.offboard_loss_modes:
                raise Abort(f"{v} left {want} (now {v.mode}, armed): a pilot or a failsafe took over")
            try:
                await asyncio.wait_for(v.set_mode(want), ctx.clock.wall_s(3.0) + 2.0)
            except (VehicleError, TimeoutError) as e:
                raise Abort(f"{v} came back in {v.mode} and refused {want}: {e}") from None
        rule = ctx.config.regroup
        ctx.status.message(
            f"fly: link back: regrouping on the formation of t = {ctx.clock.mission_time(now):.2f} s "
            f"(within {rule.tolerance_m:g} m for {rule.hold_s:g} s), "
            "then the mission goes on"
        )

    async def _hold_for_fresh_heartbeats(self, since: float) -> None:
        """Go on holding (the hold setpoints, a tick period apart) until every armed vehicle's
        latest HEARTBEAT was received after ``since`` (monotonic s), so that its mode is the one
        it came back in, not the one before the cut: 2.5 heartbeat periods (1 Hz) at most."""
        ctx = self._ctx
        vehicles = ctx.vehicles
        deadline = time.monotonic() + ctx.clock.wall_s(2.5)
        period_s = ctx.clock.wall_s(1.0 / ctx.config.rate_hz)

        def stale(v) -> bool:
            hb = v.heartbeat.value
            return v.armed and (hb is None or hb.received_s <= since)

        while any(stale(v) for v in vehicles) and time.monotonic() < deadline:
            self._send_hold()
            await asyncio.sleep(period_s)  # the hold's setpoint period while the HEARTBEATs come

    def _send_hold(self) -> None:
        """One hold setpoint per vehicle (PlanTick.hold: zero velocity, zero acceleration)."""
        v0, a0 = self._plan_tick.hold()
        for i, v in enumerate(self._ctx.vehicles):
            v.send_velocity_enu(v0[i], None if a0 is None else a0[i])

    def _descended(self, t: float) -> bool:
        """After ``end_s``, for autopilots that land under formation control (PX4): the centroid
        altitude reference ramps down at ``descent_rate_m_s`` to below the ground; each vehicle's
        own land detector disarms it on touchdown. True once all are disarmed, or after
        ``descent_timeout_s`` (then LAND goes to what still flies)."""
        ctx, cfg = self._ctx, self._ctx.config
        if self._descent_t0 is None:
            self._descent_t0 = t
            ramp_s = max(
                tk.descend(t, cfg.descent_rate_m_s, cfg.descent_bottom_m) for tk in self._plan_tick.ticks
            )
            self._descent_timeout_s = max(cfg.descent_timeout_s, ramp_s + 15.0)
            ctx.status.message(
                f"fly: mission time {t:.2f} s: descending in formation at {cfg.descent_rate_m_s:g} m/s "
                "to touchdown (the autopilots disarm on landing)"
            )
        waited = t - self._descent_t0
        done = len(self.down) == len(ctx.vehicles)
        if done or waited >= self._descent_timeout_s:
            ctx.report.descent = {
                "descended": done,
                "waited_s": round(waited, 3),
                "down": sorted(v.name or "?" for v in self.down),
            }
            if not done:
                ctx.status.message(
                    f"fly: warning: not all down {waited:.1f} s into the descent: LAND for the others"
                )
            return True
        return False

    def _settled(self, t: float) -> bool:
        """After ``end_s``: the formation is held on its final reference until it has settled
        (``station.settle``), so that LAND, which brakes from the current velocity, lands it in
        formation; True once settled or after the settle timeout (noted in the report)."""
        ctx = self._ctx
        tol = ctx.config.settle
        if self._settle is None:
            self._settle = SettleWatch(tol, t)
            ctx.status.message(
                f"fly: mission time {t:.2f} s: holding the final formation until it settles "
                f"(each vehicle within {tol.position_m:g} m, {tol.speed_m_s:g} m/s and a mean drift of "
                f"{tol.drift_m_s:g} m/s for {tol.hold_s:g} s; at most {tol.timeout_s:g} s)"
            )
        x_ref = self._plan_tick.reference_positions(t)
        vel = np.array([v.snapshot().velocity_enu_mps for v in ctx.vehicles], dtype=float)
        st = self._settle.update(t, self._x_now, x_ref, vel)
        if not (st.settled or st.timed_out):
            return False
        waited = t - self._settle.start_s
        ctx.report.settle = {
            "settled": st.settled,
            "waited_s": round(waited, 3),
            "worst_position_m": round(st.worst_position_m, 4),
            "worst_speed_m_s": round(st.worst_speed_m_s, 4),
            "worst_drift_m_s": round(st.worst_drift_m_s, 4) if math.isfinite(st.worst_drift_m_s) else None,
        }
        if st.settled:
            ctx.status.message(
                f"fly: settled {waited:.2f} s after the end (worst {st.worst_position_m:.3f} m)"
            )
        else:
            ctx.status.message(
                f"fly: warning: not settled {waited:.1f} s after the end (worst {st.worst_position_m:.3f} m, "
                f"{st.worst_speed_m_s:.2f} m/s): landing anyway"
            )
        return True

    def fly_tick(self, t: float, now: float) -> TickOutput:
        """One control tick at mission time ``t`` (s), wall time ``now`` (monotonic s): checks,
        eq. 21 on the positions, one setpoint per vehicle, one formation-log row each. No awaiting."""
        ctx = self._ctx
        vehicles, down = ctx.vehicles, self.down
        descending = self._descent_t0 is not None
        for v in vehicles:
            want = v.flavour.offboard_mode
            if v in down:
                continue  # landed and disarmed by its land detector during the descent
            if descending and not v.armed and v.landed_state.value == "ON_GROUND":
                down.add(v)  # touched down: its land detector disarmed it, as the descent intends
                ctx.status.message(f"fly: {v.name} touched down and disarmed at t = {t:.2f} s")
                continue
            if v.mode != want or not v.armed:
                state = "armed" if v.armed else "disarmed"
                raise Abort(f"{v} left {want} (now {v.mode}, {state}): a pilot or a failsafe took over")
        cfg = ctx.config
        h = cfg.lookahead_s
        pt = self._plan_tick
        if self.lean and pt.avoidance is None and self._integral is None and not descending and h:
            return self._lean_tick(t, now, h)
        # Every position as of now (ages <= one telemetry period), and as of now + h for eq. 21.
        x_now, x_cmd = self._predicted(now, h)
        if descending:
            x_cmd = x_cmd.copy()
            # Landed and disarmed: it stays where it touched down, whatever its estimate does now
            # (PX4 SIH's wanders by decimetres on the ground); the others must not chase that.
            for i, v in enumerate(vehicles):
                if v in down and v.disarmed_snapshot is not None:
                    x_now[i] = x_cmd[i] = v.disarmed_snapshot.position_enu_m
            # The descent's vertical is its rate (below); a centroid altitude error must not shrink
            # the x-y corrections through the braking curve (PX4 SIH's altitude estimates read
            # 0.7-1.2 m on the ground), so the command sees each formation at its reference height.
            for f, ref in enumerate(pt.references(t + h)):
                rows = slice(3 * f, 3 * f + 3)
                x_cmd[rows, 2] += ref.q_d[2] - x_cmd[rows, 2].mean()
        self._check_geofence(x_now)
        if pt.avoidance is not None:  # each formation's Command is made after the setpoints went out
            parts, cmd = pt.command_parts(t, x_cmd, h), None
            vel, acc = parts.velocity_enu, parts.accel_enu
        else:
            parts, cmd = None, pt.command(t, x_cmd, h)
            vel, acc = cmd.velocity_enu, cmd.accel_enu
        sep = pt.separation(x_now) if pt.avoiding else None
        if sep is not None:
            self._separation.check(t, sep, cmd if cmd is not None else parts)  # it reads .avoidance
        if self._integral is not None:
            # The integral on each vehicle's own error against its reference formation now.
            x_ref = pt.reference_positions(t)
            dt = t - self._integral_t if self._integral_t is not None else 0.0
            self._integral_t = t
            if descending:
                dt = 0.0  # the descent's vertical is its rate, and on the ground nothing moves
            vel = vel + np.concatenate(
                [
                    g.update(x_now[3 * f : 3 * f + 3], x_ref[3 * f : 3 * f + 3], dt)
                    for f, g in enumerate(self._integral)
                ]
            )
            limit_speed(vel, self._speed_limit_m_s)
        if descending:
            # The descent's vertical command is the rate itself, not a correction on altitude
            # estimates that wander by decimetres on the ground (PX4 SIH): a vehicle whose estimate
            # reads low would be lifted again and never detected as landed. On the ground (its
            # land detector says so) no horizontal command either: it would slide.
            vel = vel.copy()
            vel[:, 2] = -cfg.descent_rate_m_s
            for i, v in enumerate(vehicles):
                if v.landed_state.value == "ON_GROUND":
                    vel[i, :2] = 0.0
            if acc is not None:
                acc = acc.copy()
                acc[:, 2] = 0.0
        drag = self.drag
        vel_rows = vel.tolist()  # plain floats: the setpoints are packed from them
        acc_rows = None if acc is None else acc.tolist()
        for i, v in enumerate(vehicles):
            if v in down:
                continue
            k, a = drag[i], (None if acc_rows is None else acc_rows[i])
            if k and a is not None:
                a = (acc[i] + k * vel[i]).tolist()
            v.send_velocity_enu(vel_rows[i], a)
        self.sent_at = (time.perf_counter(), time.thread_time())
        if cmd is None:
            cmd = pt.make_plan_command(parts)
        return self._after_send(t, x_now, cmd, sep, descending)

    def _check_geofence(self, x_now: np.ndarray | list[tuple[float, float, float]]) -> None:
        """Every vehicle's position now (rows, world ENU m) inside the mission's geofence, else
        ``Abort`` naming who is outside and by how much."""
        ctx = self._ctx
        fence = ctx.mission.geofence
        if fence is not None:
            breaches = geofence_breaches(x_now, fence.max_horizontal_m, fence.max_altitude_m)
            if breaches:
                what = "; ".join(b.describe(str(ctx.vehicles[b.vehicle])) for b in breaches)
                raise Abort(f"geofence breach: {what}")

    def _lean_tick(self, t: float, now: float, h: float) -> TickOutput:
        """``fly_tick``'s general path for one formation without obstacles, integral action or
        descent, on plain floats up to the last setpoint (the same numbers, the same bytes: the
        arrays, the `PlanCommand` and the log view are made after the setpoints went out)."""
        ctx = self._ctx
        rows_now, rows_cmd = self._predicted_rows(now, h)
        self._check_geofence(rows_now)
        (x1, y1, z1), (x2, y2, z2), (x3, y3, z3) = rows_cmd
        fc = self._plan_tick.command_floats(t, [x1, y1, z1, x2, y2, z2, x3, y3, z3], h)
        vel, a, drag = fc.velocity, fc.accel, self.drag
        for i, v in enumerate(ctx.vehicles):
            j = 3 * i
            vi = vel[j : j + 3]
            k = drag[i]
            if k and a is not None:  # as the general path's (acc[i] + k * vel[i])
                v.send_velocity_enu(vi, [a[0] + k * vi[0], a[1] + k * vi[1], a[2] + k * vi[2]])
            else:
                v.send_velocity_enu(vi, a)
        self.sent_at = (time.perf_counter(), time.thread_time())
        cmd = self._plan_tick.make_command(fc)
        return self._after_send(t, np.array(rows_now, dtype=float), cmd, None, False)

    def _after_send(
        self, t: float, x_now: np.ndarray, cmd: PlanCommand, sep: SeparationStatus | None, descending: bool
    ) -> TickOutput:
        """Off the latency path, after the last setpoint: the formations as of now, for the logs,
        the observers and the status line."""
        ctx, pt = self._ctx, self._plan_tick
        self._x_now = x_now
        outs = pt.observe(t, x_now, cmd)
        if self._log_tick(t, x_now, outs, cmd, sep):
            # the observers (the live view) see what the logs hold: one tick per mission instant
            for observer in self.on_tick:
                observer(t, x_now, outs, sep)
        self._last = outs
        if not descending:  # the descent's ticks are logged, not a phase's end
            for f, out in enumerate(outs):
                self.phase_last[(f, out.reference.phase_index)] = out
        ctx.report.ticks += 1
        ctx.report.mission_time_s = t
        return outs[0]

    def _log_tick(
        self,
        t: float,
        x_now: np.ndarray,
        outs: list[TickOutput],
        cmd: PlanCommand,
        sep: SeparationStatus | None,
    ) -> bool:
        """Write the tick's rows; False (nothing written) when mission time did not advance."""
        if t <= self._logged_t:
            # Mission time did not advance since the last row (the vehicles' clocks stalled, e.g. a
            # starved emulator): the tick is flown, but the logs keep one row per instant.
            return False
        self._logged_t = t
        csvs, names, obstacle_name = self._logbook.csvs, self._ctx.names, self._separation.obstacle_name
        if len(csvs) == len(outs):
            for f, (w, out) in enumerate(zip(csvs, outs, strict=True)):
                w.write_row(t, x_now[3 * f : 3 * f + 3].reshape(9), out.q, out.reference.q_d)
        w = self._logbook.separation_csv
        if w is not None and sep is not None:
            p = sep.closest_pair
            pair = None if p is None else (names[p[0]], names[p[1]])
            ob = None if sep.closest_obstacle is None else obstacle_name(sep.closest_obstacle[1])
            engaged = cmd.avoidance is not None and bool(cmd.avoidance.engaged)
            w.write_row(t, sep.min_separation_m, pair, sep.min_clearance_m, ob, engaged)
        return True

    def _show_live(self, t: float, silences: Sequence[float], lost: Sequence[int]) -> None:
        ctx = self._ctx
        outs = self._last
        # Several formations: the one furthest off its reference (the sum of its three norms).
        out = None if not outs else max(outs, key=lambda o: sum(error_norms(o.error)))
        note = "saturated" if outs and any(o.command.control.saturated for o in outs) else ""
        sep_now = self._separation.now
        if sep_now is not None:
            note = f"sep {sep_now.min_separation_m:.2f} m" + (f"  {note}" if note else "")
        links = [
            LinkHealth(v.name or "?", silences[i], "LOST" if i in lost else "ok")
            for i, v in enumerate(ctx.vehicles)
        ]
        line = format_status(
            "HOLD" if lost else "fly",
            out.reference.phase_name if out is not None else None,
            t,
            ctx.mission.end_s,
            out.error if out is not None else None,
            links,
            note,
        )
        ctx.status.show(line)
