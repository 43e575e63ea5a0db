"""`gcs-formation demo`: bundled SITL vehicles (three per formation), sped up, fly a mission with
the `fly` code path.

mission validated -> homes = the world origin + the mission's initial positions (so the
vehicles start where the mission says, in its world frame) -> `python -m sitl` started
(its own session, ephemeral ports) -> Station(udpout to each vehicle's port).run() ->
logs and plots in --out -> the SITL process stopped (SIGTERM to its PID, waited for)
-> where the outputs are, and the final position errors.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs_formation.errors import UserError
from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mavlink import parse_connection_string
from gcs_formation.mission import Mission, MissionPlan, load_flight_plan, plan_of
from gcs_formation.station.flight import (
    FlightConfig,
    FlightReport,
    Station,
    fly,
    summary_lines,
)
from gcs_formation.station.live import parse_live_address

DEFAULT_ORIGIN = (-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default home (CMAC), deg, deg, m AMSL
DEFAULT_START_ENU = ((0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (0.0, 3.0, 0.0))  # when the mission has none
SITL_START_TIMEOUT_S = 15.0  # wall
SITL_STOP_TIMEOUT_S = 5.0  # wall, after SIGTERM
PAPER_FINAL_XY = (  # SPEC §6, world ENU m
    (1.8477590650225735, 0.0),
    (-0.9238795325112867, 1.1480502970952693),
    (-0.9238795325112867, -1.1480502970952693),
)


def default_mission_path() -> Path:
    """configs/paper.toml here, else next to the package (an editable install from a clone)."""
    here = Path("configs") / "paper.toml"
    if here.exists():
        return here
    return Path(__file__).resolve().parents[3] / "configs" / "paper.toml"  # src/gcs_formation/station/


def homes_for(
    mission: Mission | MissionPlan, origin: tuple[float, float, float]
) -> tuple[list[tuple[float, float, float]], bool]:
    """Geodetic homes (deg, deg, m AMSL) that put the vehicles (3 per formation) at the mission's
    initial positions in the world frame at ``origin``; True if the mission gave them (else
    DEFAULT_START_ENU, one formation only)."""
    given = mission.initial_positions_enu is not None
    start = np.asarray(mission.initial_positions_enu if given else DEFAULT_START_ENU, dtype=float).reshape(
        -1, 3
    )
    plane = LocalTangentPlane(*origin)
    lat, lon, alt = plane.to_geodetic(start)
    return [(float(a), float(b), float(c)) for a, b, c in zip(lat, lon, alt, strict=True)], given


@dataclass
class FinalErrors:
    """Landed positions against the mission's final formation, world ENU m."""

    expected_xy: list[tuple[float, float]]
    horizontal_m: list[float]  # per vehicle, x-y distance
    z_m: list[float]  # landed altitude in the world frame (the ground: 0)


def final_errors(mission: Mission | MissionPlan, report: FlightReport) -> FinalErrors | None:
    """Landed x-y against each final reference formation x_d = f^-1(q_d(end_s)) (SPEC §2; for
    configs/paper.toml that is SPEC §6's R1, R2, R3)."""
    if not report.landed_positions_enu_m:
        return None
    from gcs_formation.formation import inverse

    plan = mission if isinstance(mission, MissionPlan) else plan_of(mission)
    x_d = np.concatenate([inverse(m.reference(m.end_s).q_d).reshape(3, 3) for m in plan.formations])
    landed = np.asarray(report.landed_positions_enu_m, dtype=float)
    expected = [(float(r[0]), float(r[1])) for r in x_d]
    horiz = [float(np.hypot(*(landed[i, :2] - x_d[i, :2]))) for i in range(len(x_d))]
    return FinalErrors(expected, horiz, [float(z) for z in landed[:, 2]])


def _is_paper(expected_xy: list[tuple[float, float]]) -> bool:
    return len(expected_xy) == len(PAPER_FINAL_XY) and all(
        math.isclose(a, b, abs_tol=1e-9)
        for e, p in zip(expected_xy, PAPER_FINAL_XY, strict=True)
        for a, b in zip(e, p, strict=True)
    )


class Sitl:
    """The bundled emulator as a child process (``python -m sitl``), in its own session so a
    Ctrl-C at the terminal reaches only the station, which lands the vehicles first."""

    def __init__(
        self, flavour: str, speedup: float, homes: list[tuple[float, float, float]], log: Path
    ) -> None:
        self.count = len(homes)
        self.args = [
            sys.executable, "-m", "sitl", "--count", str(self.count), "--flavour", flavour,
            "--speedup", f"{speedup:g}",
            "--base-port", "0", "--out-base", "0",
            "--homes=" + ";".join(f"{a:.9f},{b:.9f},{c:.3f}" for a, b, c in homes),
        ]  # fmt: skip
        self.log_path = log
        self.proc: asyncio.subprocess.Process | None = None
        self.ports: list[int] = []

    async def start(self) -> list[int]:
        """Start it and read the listen ports from its `SITL vehicle` lines."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = await asyncio.create_subprocess_exec(
            *self.args, stdout=asyncio.subprocess.PIPE, stderr=self._log, start_new_session=True
        )
        deadline = time.monotonic() + SITL_START_TIMEOUT_S
        while True:
            left = deadline - time.monotonic()
            try:
                line = (await asyncio.wait_for(self.proc.stdout.readline(), max(left, 0.01))).decode()
            except TimeoutError:
                raise UserError(  # noqa: B904 - the timeout is the whole story
                    f"demo: the SITL did not start within {SITL_START_TIMEOUT_S:g} s (see {self.log_path})"
                )
            if not line:
                raise UserError(
                    f"demo: the SITL exited at start (code {await self.proc.wait()}); see {self.log_path}"
                )
            m = re.search(r"listen=127\.0\.0\.1:(\d+)", line)
            if line.startswith("SITL vehicle") and m:
                self.ports.append(int(m.group(1)))
            if line.startswith("SITL ready"):
                break
        if len(self.ports) != self.count:
            raise UserError(f"demo: the SITL announced {len(self.ports)} vehicles, expected {self.count}")
        return self.ports

    async def stop(self) -> int | None:
        """SIGTERM to the process we started (by its PID), wait; SIGKILL if it hangs."""
        p = self.proc
        code = None
        if p is not None and p.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
            try:
                code = await asyncio.wait_for(p.wait(), SITL_STOP_TIMEOUT_S)
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                code = await p.wait()
        elif p is not None:
            code = p.returncode
        if getattr(self, "_log", None) is not None:
            self._log.close()
        return code


async def run_demo(
    mission: Mission | MissionPlan,
    *,
    speedup: float,
    flavour: str,
    out_dir: Path,
    config: FlightConfig | None = None,
    holder: dict | None = None,
) -> Station:
    """Start the SITL, fly ``mission`` with ``fly``'s code path, stop the SITL. Returns the station
    (its ``report``); raises as ``Station.run`` when the flight did not end landed (``holder``
    then has the station under "station")."""
    holder = holder if holder is not None else {}
    given = (mission if isinstance(mission, Mission) else mission.formations[0]).origin  # shared by a plan's
    origin = (given.lat_deg, given.lon_deg, given.alt_m) if given is not None else DEFAULT_ORIGIN
    homes, _ = homes_for(mission, origin)
    sitl = Sitl(flavour, speedup, homes, out_dir / "sitl.log")
    try:  # start inside: a failed start or a Ctrl-C while it starts still stops the process
        ports = await sitl.start()
        endpoints = [parse_connection_string(f"udpout:127.0.0.1:{p}") for p in ports]
        cfg = config or FlightConfig()
        if cfg.origin is None:
            from dataclasses import replace

            cfg = replace(cfg, origin=origin)
        station = holder["station"] = Station(mission, endpoints, out_dir, cfg)
        await fly(station)
        return station
    finally:
        await sitl.stop()


def default_speedup(plan: MissionPlan) -> float:
    """10x for one formation; 3x for several: at 10x nine vehicles' emulator and the station's
    avoidance ticks do not fit in two cores (56 of 152 ticks late and the separation lost, measured;
    3x: 1-5 late of 550)."""
    return 10.0 if len(plan.formations) == 1 else 3.0


def _check_speedup(speedup: float) -> None:
    if not (math.isfinite(speedup) and 0.1 <= speedup <= 50.0):
        raise UserError(f"--speedup must be between 0.1 and 50, got {speedup!r}")


def run_demo_cli(args) -> int:
    """`gcs-formation demo [--mission FILE] [--speedup S] [--flavour F] [--out DIR]` -> 0, or raises."""
    started = time.monotonic()
    mission_path = Path(args.mission) if args.mission else default_mission_path()
    mission = load_flight_plan(mission_path)
    speedup = args.speedup if args.speedup is not None else default_speedup(mission)
    _check_speedup(speedup)
    out_dir = Path(args.out)
    if mission.initial_positions_enu is None:
        print(f"demo: {mission_path} has no [initial_positions]; starting from {DEFAULT_START_ENU}")
    holder: dict[str, Station] = {}

    async def main() -> None:
        live = getattr(args, "live", None)
        config = FlightConfig(live=parse_live_address(live)) if live is not None else None
        await run_demo(
            mission, speedup=speedup, flavour=args.flavour, out_dir=out_dir, config=config, holder=holder
        )

    try:
        asyncio.run(main())
    finally:
        _print_outcome(mission, holder.get("station"), out_dir, time.monotonic() - started)
    return 0


def _print_outcome(mission: MissionPlan, station: Station | None, out_dir: Path, wall_s: float) -> None:
    if station is None:
        return
    report = station.report
    print(
        f"demo: {mission.name}, {mission.n_vehicles} bundled SITL vehicles: {report.outcome}; "
        f"wall time {wall_s:.1f} s"
    )
    for line in summary_lines(report):
        print(line)
    fe = final_errors(mission, report)
    if fe is not None:
        against = "SPEC §6" if _is_paper(fe.expected_xy) else "the mission's final formation"
        names = mission.vehicle_names
        for name, (ex, ey), dh, z in zip(names, fe.expected_xy, fe.horizontal_m, fe.z_m, strict=True):
            print(
                f"{name}: final x-y error {dh:.3f} m against {against} ({ex:.3f}, {ey:.3f}); "
                f"landed z {z:.3f} m"
            )
    print(f"outputs in {out_dir}/:")
    extra = [out_dir / "summary.json", out_dir / "sitl.log"]
    for f in [*report.files, *(str(p) for p in extra if p.exists())]:
        print(f"  {f}")
