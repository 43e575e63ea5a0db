"""The figures a flight of the paper's mission is judged by, from its log directory.

``figures(run_dir)`` reads ``summary.json`` (phase ends, landed positions) and ``formation.csv``
and returns, as a dict:

* phase A and B end errors: |[d1, d2, beta]| (shape), |[phi, theta, psi]| rad (orientation),
  |[x, y, z]| m (centroid), the station's own ``phase_ends`` (the last tick of each phase); a
  run without a summary (``simulate``) gets them from the CSV's last tick before 5 and 15 s;
* the phase-B RMS centroid error over 8-14.9 s of mission time (steady tracking of the
  figure-eight, the transient after the 5 s orientation step excluded);
* the landed x-y distance of each vehicle from SPEC §6's final formation, and the worst one.

``python -m gcs_formation.figures RUN_DIR...`` prints one Markdown table row per run.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gcs_formation.errors import UserError
from gcs_formation.formation.geometry import wrap_angle
from gcs_formation.logs import FORMATION_CSV_NAME, read_formation_csv
from gcs_formation.station.status import error_norms

# SPEC §6: the exact final formation of configs/paper.toml (centroid 0, d1 = d2 = 3, beta = pi/4).
SPEC6_FINAL_XY = np.array(
    [
        [1.8477590650225735, 0.0],
        [-0.9238795325112867, 1.1480502970952693],
        [-0.9238795325112867, -1.1480502970952693],
    ]
)
PHASE_ENDS_S = {"A": 5.0, "B": 15.0}  # the paper's schedule (SPEC §6), for runs without a summary
B_RMS_WINDOW_S = (8.0, 14.9)
COLUMNS = (
    ("a_end_shape", "A shape"),
    ("a_end_orientation_rad", "A orient rad"),
    ("a_end_centroid_m", "A centroid m"),
    ("b_end_shape", "B shape"),
    ("b_end_orientation_rad", "B orient rad"),
    ("b_end_centroid_m", "B centroid m"),
    ("b_rms_centroid_m", "B RMS centroid 8-14.9 s m"),
    ("landed_xy_max_m", "landed x-y max m"),
)


def _error(q_d: np.ndarray, q: np.ndarray) -> np.ndarray:
    """q_d - q with the angles wrapped (SPEC order)."""
    e = q_d - q
    e[..., 6:9] = wrap_angle(e[..., 6:9])
    return e


def _b_rms(t: np.ndarray, centroid_err_m: np.ndarray) -> float | None:
    """RMS of the finite centroid errors (m) over the phase-B window, None without any."""
    lo, hi = B_RMS_WINDOW_S
    err = centroid_err_m[(t >= lo) & (t <= hi)]
    err = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(err**2))) if err.size else None


def _landed(positions_enu_m) -> dict:
    """Each vehicle's landed x-y distance from SPEC §6's final formation, and the worst."""
    xy = np.linalg.norm(np.asarray(positions_enu_m, dtype=float)[:, :2] - SPEC6_FINAL_XY, axis=1)
    return {"landed_xy_m": [float(v) for v in xy], "landed_xy_max_m": float(xy.max())}


def figures(run_dir: Path | str) -> dict:
    """The run's figures (keys: ``COLUMNS``' plus ``run``, ``outcome``, ``landed_xy_m``); a figure
    the run has no data for is None. UserError if the directory has no readable formation.csv."""
    d = Path(run_dir)
    log = read_formation_csv(d / FORMATION_CSV_NAME)
    summary = None
    if (d / "summary.json").exists():
        try:
            summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise UserError(f"{d / 'summary.json'}: cannot read it: {e}") from None
    out: dict = {"run": str(d), "outcome": summary.get("outcome") if summary else "simulated"}
    ends = {p["phase"]: p for p in (summary or {}).get("phase_ends", [])}
    for phase, boundary in PHASE_ENDS_S.items():
        k = phase.lower()
        if phase in ends:
            s, o, c = ends[phase]["shape"], ends[phase]["orientation_rad"], ends[phase]["centroid_m"]
        else:
            before = np.flatnonzero(log.t < boundary)
            if summary is not None or before.size == 0 or log.t[-1] < boundary - 0.5:
                s = o = c = None  # a flight that never got there
            else:
                s, o, c = error_norms(_error(log.q_d[before[-1]], log.q[before[-1]]))
        out[f"{k}_end_shape"], out[f"{k}_end_orientation_rad"], out[f"{k}_end_centroid_m"] = s, o, c
    reached_b_end = log.t.size > 0 and log.t[-1] >= B_RMS_WINDOW_S[1]
    centroid = np.linalg.norm(log.q_d[:, 0:3] - log.q[:, 0:3], axis=1)
    out["b_rms_centroid_m"] = _b_rms(log.t, centroid) if reached_b_end else None
    landed = (summary or {}).get("landed_positions_enu_m")
    out.update(_landed(landed) if landed else {"landed_xy_m": None, "landed_xy_max_m": None})
    return out


def truth_figures(run_dir: Path | str, truth_csvs: Sequence[Path | str]) -> dict:
    """The same figures from a simulator's ground truth (``autopilots/truth.py``'s CSVs, one per
    vehicle, R1 first) instead of the positions the station flew on: each log row at mission time
    t takes vehicle i's true position at its clock ``mission_start_time_boot_s[i] + t``
    (summary.json; valid while no link was lost), in the flight's world frame (``origin``). The
    truth's receipt stamps (UNIX s) are put on each vehicle's clock by a straight-line fit of the
    flight's tlog, which stamps every GLOBAL_POSITION_INT (time_boot_ms) the same way. The landed
    x-y is each vehicle's last true position."""
    from gcs_formation.formation import direct
    from gcs_formation.frames import LocalTangentPlane

    d = Path(run_dir)
    log = read_formation_csv(d / FORMATION_CSV_NAME)
    if len(log.t) == 0:
        raise UserError(f"{d / FORMATION_CSV_NAME}: no ticks to compare with the truth")
    try:
        summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
        plane = LocalTangentPlane(*summary["origin"])
        starts = summary["mission_start_time_boot_s"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(
            f"{d / 'summary.json'}: no origin / mission_start_time_boot_s for the truth: {e}"
        ) from None
    clocks = _tlog_clocks(d / "flight.tlog", [v["system_id"] for v in summary.get("vehicles", [])])
    tracks = []
    for path, (b, a0) in zip(truth_csvs, clocks, strict=False):
        try:
            a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        except (OSError, ValueError) as e:
            raise UserError(f"{path}: cannot read the ground truth: {e}") from None
        if a.shape[0] < 2:
            raise UserError(f"{path}: no ground truth samples")
        enu = np.array([plane.point_to_enu(lat, lon, alt) for _, lat, lon, alt in a])
        tracks.append((a0 + b * a[:, 0], enu))
    if len(tracks) != 3 or any(s is None for s in starts):
        raise UserError(f"{d}: need 3 truth tracks and every vehicle's mission start time")
    x = np.hstack(
        [
            np.column_stack([np.interp(t0 + log.t, tt, enu[:, k]) for k in range(3)])
            for (tt, enu), t0 in zip(tracks, starts, strict=True)
        ]
    )
    out: dict = {"run": f"{d} (truth)", "outcome": summary.get("outcome")}
    errs = _error(log.q_d, np.array([direct(row) for row in x]))
    for phase, boundary in PHASE_ENDS_S.items():
        before = np.flatnonzero(log.t < boundary)
        k = phase.lower()
        s, o, c = error_norms(errs[before[-1]]) if before.size else (None, None, None)
        out[f"{k}_end_shape"], out[f"{k}_end_orientation_rad"], out[f"{k}_end_centroid_m"] = s, o, c
    out["b_rms_centroid_m"] = _b_rms(log.t, np.linalg.norm(errs[:, 0:3], axis=1))
    out.update(_landed([enu[-1] for _, enu in tracks]))
    return out


def _tlog_clocks(tlog: Path, system_ids: Sequence[int]) -> list[tuple[float, float]]:
    """Per vehicle (slope, offset) with time_boot_s = offset + slope * unix_s, fitted over its
    GLOBAL_POSITION_INT in the tlog (8-byte big-endian UNIX us before each packet)."""
    from pymavlink import mavutil

    pairs: dict[int, list[tuple[float, float]]] = {s: [] for s in system_ids}
    try:
        m = mavutil.mavlink_connection(str(tlog))
    except OSError as e:
        raise UserError(f"{tlog}: cannot read it: {e}") from None
    while (msg := m.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        sid = msg.get_srcSystem()
        if sid in pairs:
            pairs[sid].append((msg._timestamp, msg.time_boot_ms * 1e-3))
    out = []
    for sid in system_ids:
        p = np.array(pairs[sid])
        if len(p) < 10:
            raise UserError(f"{tlog}: too few GLOBAL_POSITION_INT from system {sid} to time its clock")
        b, a0 = np.polyfit(p[:, 0] - p[0, 0], p[:, 1], 1)
        out.append((b, a0 - b * p[0, 0]))
    return out


def table_header() -> str:
    names = ["run", *(h for _, h in COLUMNS)]
    return "| " + " | ".join(names) + " |\n|" + "---|" * len(names)


def table_row(fig: dict) -> str:
    """One Markdown table row: the run, then ``COLUMNS`` to 3 decimals ('-' when missing)."""
    cells = [fig["run"]]
    for key, _ in COLUMNS:
        v = fig.get(key)
        cells.append("-" if v is None or not math.isfinite(v) else f"{v:.3f}")
    return "| " + " | ".join(cells) + " |"


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: python -m gcs_formation.figures [--truth SITL_DIR] RUN_DIR...  (directories with "
            "formation.csv; SITL_DIR: px4-sitl --truth's working directory, a row from i/truth.csv too)"
        )
        return 0 if args else 2
    truth_dir = None
    if args[0] == "--truth":
        if len(args) < 3:
            print("figures: error: --truth SITL_DIR RUN_DIR", file=sys.stderr)
            return 2
        truth_dir, args = Path(args[1]), args[2:]
    print(table_header())
    code = 0
    for run in args:
        try:
            print(table_row(figures(run)), flush=True)
            if truth_dir is not None:
                csvs = [truth_dir / str(i) / "truth.csv" for i in range(3)]
                print(table_row(truth_figures(run, csvs)), flush=True)
        except UserError as e:
            print(f"figures: error: {e}", file=sys.stderr)
            code = 2
    return code


if __name__ == "__main__":
    sys.exit(main())
