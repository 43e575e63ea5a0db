"""What a flight reports: ``summary.json`` (FlightReport) and the human summary printed after it.

Data only, no I/O beyond writing the JSON: the station fills a `FlightReport` as it flies.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

from gcs_formation.station.verdict import EXIT_OFF_FORMATION

EXIT_OK = 0


@dataclass
class PhaseEnd:
    """The last tick of a phase: task errors q_d - q (SPEC order, angles wrapped)."""

    phase: str
    t_s: float
    error: list[float]
    shape: float  # |[d1, d2, beta]| (m, rad)
    orientation_rad: float  # |[phi, theta, psi]|
    centroid_m: float  # |[x, y, z]|
    formation: str | None = None  # its formation's name in a plan of several, else None


@dataclass
class FlightReport:
    """What happened; written to DIR/summary.json."""

    log_dir: str
    outcome: str = "not started"  # "landed", "aborted", "interrupted", "preflight failed", "error"
    exit_code: int = EXIT_OK
    reason: str = ""
    vehicles: list[dict] = field(default_factory=list)
    origin: list[float] | None = None
    speedup: float | None = None
    speed_limit_m_s: float | None = None
    speed_limit_source: str = ""  # "--max-speed", "mission [flight] max_speed_m_s", ...
    ticks: int = 0
    late_ticks: int = 0
    holds: int = 0
    # A mission tick's critical path, from the loop's start to its last setpoint sent: wall time
    # p50 / p99 and thread CPU (mean); and, beside it, the CPU the tick spent after its last
    # setpoint (the log view, the CSV rows, observers, the settle watch). Both are the event
    # loop thread's; their sum is the whole tick's.
    tick_wall_us_p50: float | None = None
    tick_wall_us_p99: float | None = None
    tick_cpu_us_mean: float | None = None
    tick_log_cpu_us_mean: float | None = None
    mission_time_s: float = 0.0
    phase_ends: list[PhaseEnd] = field(default_factory=list)
    landed_positions_enu_m: list[list[float]] | None = None  # each where it disarmed
    final_positions_enu_m: list[list[float]] | None = None  # each as last reported (estimates drift)
    # Each vehicle's clock (time_boot, s) when mission time was 0: mission time t is that + t on
    # every vehicle while no link was lost (maps the log onto a simulator's ground truth).
    mission_start_time_boot_s: list[float | None] | None = None
    wall_s: dict[str, float] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    log_errors: list[str] = field(default_factory=list)  # a log file given up mid-flight (disk full...)
    # What the link-loss policy did, stamped in the vehicles' time: {"elapsed_s": simulated s
    # since the mission started (holds included), "mission_time_s",
    # "event": "hold" | "regroup" | "resume" | "land"}.
    events: list[dict] = field(default_factory=list)
    # Before LAND: {"settled": bool, "waited_s" after end_s, "worst_position_m", "worst_speed_m_s"}.
    settle: dict | None = None
    # Landing under formation control: {"descended": all disarmed on touchdown, "waited_s", "down"}.
    descent: dict | None = None
    # Landed: in formation at the end and on the ground? (station/verdict.py Verdict.as_dict)
    verdict: dict | None = None
    # Per vehicle link: what was received and dropped (LinkCounters), and with signing on the
    # frames rejected as unsigned, forged, replayed or stale (SigningCounters, all links).
    links: dict[str, dict] = field(default_factory=dict)
    signing: dict | None = None
    # A plan of several formations or with obstacles (simulate_plan.plan_summary): formations,
    # minimum separation, obstacles; and the closest approach flown {"min_separation_m", "pair"
    # (two names), "t_s", "required_m", "min_clearance_m", "obstacle"} (None: no avoidance task).
    plan: dict | None = None
    separation: dict | None = None
    # --forward: per forwarded station, its ForwardCounters (frames up, down, refused).
    forwards: dict[str, dict] = field(default_factory=dict)
    live_url: str | None = None  # --live: the page's address

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=2) + "\n", encoding="utf-8")


def default_log_dir(now: datetime | None = None) -> Path:
    """runs/fly-YYYYmmdd-HHMMSS (with -2, -3, ... if taken)."""
    base = Path("runs") / f"fly-{(now or datetime.now()).strftime('%Y%m%d-%H%M%S')}"
    p, k = base, 2
    while p.exists():
        p, k = Path(f"{base}-{k}"), k + 1
    return p


def summary_lines(report: FlightReport) -> list[str]:
    """The human summary: errors at each phase end, landed positions, tick figures."""
    lines = [
        f"{p.formation + ': ' if p.formation else ''}phase {p.phase} end (t = {p.t_s:.2f} s): |e| shape "
        f"{p.shape:.3f}, orientation {p.orientation_rad:.3f} rad, centroid {p.centroid_m:.3f} m"
        for p in report.phase_ends
    ]
    st = report.settle
    if st is not None:
        how = "settled" if st["settled"] else "NOT settled (landed anyway)"
        lines.append(
            f"before LAND: {how} {st['waited_s']:.2f} s after the end, worst vehicle "
            f"{st['worst_position_m']:.3f} m from its final position, {st['worst_speed_m_s']:.3f} m/s"
        )
    d = report.descent
    if d is not None:
        how = (
            "all touched down and disarmed"
            if d["descended"]
            else f"only {', '.join(d['down']) or 'none'} down"
        )
        lines.append(f"descent under formation control: {how} {d['waited_s']:.2f} s after the end")
    sep = report.separation
    if sep is not None:
        lines.append(
            f"closest approach: {sep['min_separation_m']:.3f} m ({' and '.join(sep['pair'] or ['-'])} at "
            f"t = {sep['t_s']:.2f} s; minimum {sep['required_m']:g} m), obstacle clearance "
            f"{sep['min_clearance_m']:.3f} m"
            + (
                f"; {sep['avoidance_steps_cut']} avoidance steps stopped at the solver's bound (the "
                "separation kept, the formations' own tasks short of their optimum for those ticks)"
                if sep.get("avoidance_steps_cut")
                else ""
            )
        )
    names = [v.get("name") or f"R{i + 1}" for i, v in enumerate(report.vehicles)]
    for name, row in zip(names, report.landed_positions_enu_m or [], strict=False):
        lines.append(f"{name} on the ground at ({row[0]:.3f}, {row[1]:.3f}, {row[2]:.3f}) m ENU")
    vd = report.verdict
    if vd is not None:
        if vd["in_formation"]:
            worst = max(vd["landed_xy_m"] or [0.0])
            lines.append(f"verdict: in formation (landed within {worst:.3f} m of the final positions)")
        else:
            lines.append(f"verdict: OFF FORMATION (exit {EXIT_OFF_FORMATION}): {'; '.join(vd['reasons'])}")
    if report.ticks:
        lines.append(
            f"{report.ticks} ticks over {report.mission_time_s:.2f} s of mission time at speed-up "
            f"{report.speedup}, {report.late_ticks} late; tick {report.tick_wall_us_p50} us p50, "
            f"{report.tick_wall_us_p99} us p99"
        )
    return lines
