"""The emulator's readiness sequence on the wire: what ArduCopter SITL shows from boot until it
may arm (docs/notes-sitl-readiness.md), and the PX4 flavour's "nothing before valid".

One pymavlink ground station (udpout, real UDP on 127.0.0.1, ephemeral ports) records every
message of one emulated vehicle with its simulated time (time_boot_ms / time_usec), asks for
the readiness streams at 25 Hz, keeps the vehicle in GUIDED and tries to arm every simulated
second (disarming at once when accepted). Every assertion is on simulated time; every wait is a
poll with a wall-clock deadline.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from itertools import pairwise

import pytest
from test_sitl_mavlink_helpers import Client, M

from sitl.harness import SitlThread
from sitl.launcher import LaunchError, Plan, build_parser
from sitl.readiness import ARDUCOPTER, ReadinessProfile, fast_profile, make_profile, prearm_failures

GUIDED, STABILIZE = 4, 0
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
PREARM = PREARM_BIT = M.MAV_SYS_STATUS_PREARM_CHECK
AHRS_BIT = M.MAV_SYS_STATUS_AHRS
EKF_POS = M.EKF_POS_HORIZ_ABS | M.EKF_PRED_POS_HORIZ_ABS
STREAMS_25HZ = ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYS_STATUS", "EKF_STATUS_REPORT", "LOCAL_POSITION_NED")
STREAMS_OFF = ("ATTITUDE", "VFR_HUD", "BATTERY_STATUS", "EXTENDED_SYS_STATE", "SYSTEM_TIME")
EARLY, LATE = 0.05, 0.15  # s: a SYS_STATUS is dated by the last time_boot_ms before it; 25 Hz streams


@dataclass
class Attempt:
    t_s: float  # simulated time the arm was sent (latest time_boot_ms seen)
    mode: int  # the vehicle's mode then (latest HEARTBEAT)
    gs_ready: bool  # what a ground station read as ready from the latest reports then
    result: int | None = None
    texts: list[str] = field(default_factory=list)  # STATUSTEXTs between the ack and the next try


@dataclass
class Timeline:
    msgs: list[tuple[float, object]]  # (simulated s, message), in arrival order
    attempts: list[Attempt]

    def of(self, mtype: str, cond=lambda m: True) -> list[tuple[float, object]]:
        return [(t, m) for t, m in self.msgs if m.get_type() == mtype and cond(m)]

    def first(self, mtype: str, cond=lambda m: True) -> float:
        hits = self.of(mtype, cond)
        assert hits, f"no {mtype} matching the condition"
        return hits[0][0]

    def text_t(self, text: str) -> float:
        return self.first("STATUSTEXT", lambda m: m.text == text)


def _t(m, last_s: float) -> float:
    if getattr(m, "time_boot_ms", None) is not None:
        return m.time_boot_ms / 1000.0
    if m.get_type() in ("GPS_RAW_INT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"):
        return m.time_usec / 1e6
    return last_s


def gs_ready(last: dict) -> bool:
    """What a ground station reads as ready (the station's gcs_formation.vehicles.readiness)."""
    gps, gpi, ekf, sys = (last.get(k) for k in ("GPS_RAW_INT", "GLOBAL_POSITION_INT", "EKF_STATUS_REPORT",
                                               "SYS_STATUS"))  # fmt: skip
    return (
        gps is not None and gps.fix_type >= 3
        and gpi is not None and (gpi.lat, gpi.lon) != (0, 0)
        and "HOME_POSITION" in last
        and ekf is not None and ekf.flags & EKF_POS == EKF_POS and not ekf.flags & M.EKF_CONST_POS_MODE
        and sys is not None and bool(sys.onboard_control_sensors_health & PREARM_BIT)
    )  # fmt: skip


def record(port: int, until_s: float, *, mode: int = GUIDED, arm_every_s: float = 1.0,
           wall_timeout_s: float = 30.0) -> Timeline:  # fmt: skip
    """Everything vehicle 1 sends until simulated ``until_s``, keeping it in ``mode`` and trying
    to arm every ``arm_every_s``."""
    msgs: list[tuple[float, object]] = []
    attempts: list[Attempt] = []
    pending: list[Attempt | None] = []  # arm (an Attempt) and disarm (None) commands, acked in order
    current: Attempt | None = None  # the latest acked attempt: the STATUSTEXTs that follow are its
    last: dict[str, object] = {}
    t = 0.0
    next_arm = arm_every_s
    asked_t = -math.inf
    with Client(port) as c:
        deadline = time.monotonic() + wall_timeout_s
        while t < until_s:
            assert time.monotonic() < deadline, f"at simulated {t:.2f} s of {until_s} s after the timeout"
            m = c.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_srcSystem() != 1 or m.get_type() == "BAD_DATA":
                continue
            t = _t(m, t)
            msgs.append((t, m))
            typ = m.get_type()
            last[typ] = m
            if typ == "STATUSTEXT" and current is not None:
                current.texts.append(m.text)
            elif typ == "COMMAND_ACK" and m.command == ARM and pending:
                a = pending.pop(0)
                if a is not None:
                    current = a
                    a.result = m.result
                    if m.result == M.MAV_RESULT_ACCEPTED:
                        pending.append(None)
                        c.mav.command_long_send(1, 1, ARM, 0, 0, 0, 0, 0, 0, 0, 0)
            elif typ == "HEARTBEAT" and m.custom_mode != mode and not m.base_mode & 128:
                c.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, mode, 0, 0, 0, 0, 0)
            if typ == "HEARTBEAT" and t - asked_t > 5.0:  # (again after the boot phase)
                asked_t = t
                for name in STREAMS_25HZ + STREAMS_OFF:
                    us = 40_000 if name in STREAMS_25HZ else -1
                    mid = getattr(M, f"MAVLINK_MSG_ID_{name}")
                    c.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, us, 0, 0, 0, 0, 0)
            if t >= next_arm and "HEARTBEAT" in last:
                next_arm += arm_every_s
                a = Attempt(t, last["HEARTBEAT"].custom_mode, gs_ready(last))
                attempts.append(a)
                pending.append(a)
                c.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    return Timeline(msgs, attempts)


@pytest.fixture(scope="module")
def arducopter() -> Timeline:
    """The arducopter profile at 25x: ~44 simulated s in about 2 s."""
    with SitlThread(1, "ardupilot", 25.0, readiness="arducopter") as sitl:
        return record(sitl.listen_ports[0], ARDUCOPTER.position_s + 2.7)


def _near(t: float, stage_s: float) -> bool:
    return stage_s - EARLY <= t <= stage_s + LATE


# --- the profiles ---------------------------------------------------------------------------------


def test_profiles_arducopter_times_and_the_fast_one_scaled_into_the_ready_delay():
    a = ARDUCOPTER
    assert (a.gps_fix_s, a.origin_s, a.prearm_s, a.position_s) == (10.04, 19.84, 22.64, 41.44)
    f = fast_profile(2.0)
    assert f.boot_s == 0.0 and f.position_s == pytest.approx(2.0)
    for (name, fast_s), (_, ac_s) in zip(f.stages()[1:], a.stages()[1:], strict=True):
        assert fast_s == pytest.approx(ac_s * 2.0 / a.position_s), name
    assert make_profile("fast", "ardupilot", None) == fast_profile(2.0)
    assert make_profile("fast", "px4", 4.0).origin_s == 2.0  # PX4: valid at half the delay
    with pytest.raises(ValueError, match="out of order"):
        ReadinessProfile("x", 0, 0, 0, 0, 2.0, 2.0, 1.0, 3.0, 4.0)
    with pytest.raises(ValueError, match="finite"):
        ReadinessProfile("x", 0, 0, 0, 0, 1.0, 1.0, 1.0, 1.0, math.nan)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--readiness", "arducopter", "--flavour", "px4"], "needs --flavour ardupilot"),
        (["--readiness", "arducopter", "--ready-delay", "3"], "--ready-delay scales --readiness fast"),
    ],
)
def test_launcher_refuses_readiness_options_that_do_not_go_together(args, needle):
    with pytest.raises(LaunchError, match=needle):
        Plan(build_parser().parse_args(args))


def test_launcher_help_documents_the_readiness_profiles():
    text = build_parser().format_help()
    assert "--readiness {fast,arducopter,px4}" in text
    assert "41.44" in text and "--ready-delay" in text
    assert Plan(build_parser().parse_args(["--readiness", "arducopter"])).ready_delay_s == 41.44


def test_prearm_failures_follow_arducopters_reasons_by_stage_and_mode():
    a = ARDUCOPTER
    assert prearm_failures(a, 3.0, True) == [
        "Need Alt Estimate", "Accels inconsistent", "EKF attitude is bad", "AHRS: waiting for home",
    ]  # fmt: skip
    assert prearm_failures(a, 3.0, False)[-1] == "AHRS: not using configured AHRS type"  # DCM
    assert prearm_failures(a, 5.0, False) == [
        "Accels inconsistent", "EKF attitude is bad", "AHRS: EKF3 still initialising",
    ]  # fmt: skip
    assert prearm_failures(a, 15.0, True) == ["Gyros inconsistent", "AHRS: waiting for home"]
    assert prearm_failures(a, 21.0, True) == ["Gyros inconsistent", "Need Position Estimate"]
    assert prearm_failures(a, 30.0, True) == ["Need Position Estimate"]
    assert prearm_failures(a, 30.0, False) == []  # STABILIZE arms before the position estimate
    assert prearm_failures(a, a.position_s, True) == []


# --- ArduCopter's sequence on the wire ------------------------------------------------------------


def test_boot_phase_sends_only_heartbeats_then_resets_the_mode(arducopter):
    tl, a = arducopter, ARDUCOPTER
    types = [m.get_type() for _, m in tl.msgs]
    k = next(i for i, ty in enumerate(types) if ty not in ("HEARTBEAT", "COMMAND_ACK"))
    boot_texts = ["Barometer 1 calibration complete", "Barometer 2 calibration complete", "ArduPilot Ready"]
    assert [getattr(m, "text", None) for _, m in tl.msgs[k : k + 3]] == boot_texts
    j = next(i for i in range(k, len(types)) if getattr(tl.msgs[i][1], "time_boot_ms", None) is not None)
    assert _near(tl.msgs[j][0], a.boot_s)  # the first telemetry, with the boot texts
    early = [m for _, m in tl.msgs[:k] if m.get_type() == "HEARTBEAT"]
    assert early and all(m.system_status == M.MAV_STATE_BOOT for m in early)
    assert any(m.custom_mode == GUIDED for m in early)  # the client's GUIDED, before boot...
    i, hb = next((i, m) for i, (_, m) in enumerate(tl.msgs) if i > k and types[i] == "HEARTBEAT")
    assert (hb.custom_mode, hb.system_status) == (STABILIZE, M.MAV_STATE_STANDBY)  # ...reset at boot
    assert i < j  # and said at once, not at the next 1 Hz HEARTBEAT


def test_stages_arrive_in_arducopters_order_at_its_times(arducopter):
    tl, a = arducopter, ARDUCOPTER
    events = {
        "telemetry": tl.first("GLOBAL_POSITION_INT"),
        "EKF3 initialised": tl.text_t("EKF3 IMU0 initialised"),
        "GPS detected": tl.text_t("GPS 1: detected u-blox"),
        "GPS_RAW_INT fix 1": tl.first("GPS_RAW_INT", lambda m: m.fix_type == 1),
        "GPS_RAW_INT fix >= 3": tl.first("GPS_RAW_INT", lambda m: m.fix_type >= 3),
        "lat/lon non-zero": tl.first("GLOBAL_POSITION_INT", lambda m: m.lat != 0),
        "origin set": tl.text_t("EKF3 IMU0 origin set"),
        "HOME_POSITION": tl.first("HOME_POSITION"),
        "AHRS healthy": tl.first("SYS_STATUS", lambda m: m.onboard_control_sensors_health & AHRS_BIT),
        "using GPS": tl.text_t("EKF3 IMU0 is using GPS"),
        "EKF POS_HORIZ_ABS": tl.first("EKF_STATUS_REPORT", lambda m: m.flags & EKF_POS == EKF_POS),
        "pre-arm bit (GUIDED)": tl.first("SYS_STATUS", lambda m: m.onboard_control_sensors_health & PREARM),
        "LOCAL_POSITION_NED": tl.first("LOCAL_POSITION_NED"),
    }
    # In this order (events of one stage come within a 25 Hz period or two, in any order)
    for (k1, t1), (k2, t2) in pairwise(events.items()):
        assert t2 >= t1 - 0.1, (k1, t1, k2, t2)
    expected = {
        "telemetry": a.boot_s, "EKF3 initialised": a.ekf_init_s, "GPS detected": a.gps_detect_s,
        "GPS_RAW_INT fix 1": a.gps_detect_s, "GPS_RAW_INT fix >= 3": a.gps_fix_s,
        "lat/lon non-zero": a.gps_fix_s, "origin set": a.origin_s, "HOME_POSITION": a.origin_s,
        "AHRS healthy": a.prearm_s, "using GPS": a.position_s, "EKF POS_HORIZ_ABS": a.position_s,
        "pre-arm bit (GUIDED)": a.position_s, "LOCAL_POSITION_NED": a.position_s,
    }  # fmt: skip
    off = {k: round(events[k] - v, 3) for k, v in expected.items() if not _near(events[k], v)}
    assert not off, off
    assert tl.of("EKF_STATUS_REPORT")[0][1].flags == M.EKF_UNINITIALIZED
    assert {m.fix_type for _, m in tl.of("GPS_RAW_INT")} == {0, 1, 6}


def test_global_position_int_is_zero_before_the_gps_fix(arducopter):
    tl, a = arducopter, ARDUCOPTER
    gpi = tl.of("GLOBAL_POSITION_INT")
    assert _near(gpi[0][0], a.boot_s)  # sent from boot, as ArduCopter does
    before = [m for t, m in gpi if t < a.gps_fix_s]
    assert len(before) > 100
    assert all((m.lat, m.lon, m.alt, m.relative_alt) == (0, 0, 0, 0) for m in before)
    fixed = [m for t, m in gpi if t >= a.gps_fix_s + 0.05]
    assert all(m.lat != 0 and m.lon != 0 and abs(m.alt - 584_000) < 100 for m in fixed)
    # relative_alt is 0 until home is set (ArduCopter's is relative to a home it has not got)
    assert all(m.relative_alt == 0 for t, m in gpi if t < a.origin_s)
    raw = [m for t, m in tl.of("GPS_RAW_INT") if t < a.gps_detect_s]
    assert raw and all((m.fix_type, m.lat, m.lon, m.satellites_visible) == (0, 0, 0, 0) for m in raw)


def test_home_and_origin_only_after_origin_set(arducopter):
    tl, a = arducopter, ARDUCOPTER
    t_text = tl.text_t("EKF3 IMU0 origin set")
    for mtype in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN"):
        t_home = tl.first(mtype)  # pushed when home is set (GPS_GLOBAL_ORIGIN is not streamed)
        assert t_text - EARLY <= t_home <= t_text + 0.05, (mtype, t_home, t_text)
    home = tl.of("HOME_POSITION")[0][1]
    assert (home.latitude, home.longitude, home.altitude) == (-353632610, 1491652300, 584000)
    assert tl.text_t("Field Elevation Set: 584m") == pytest.approx(t_text, abs=0.05)
    assert not [t for t, _ in tl.of("LOCAL_POSITION_NED") if t < a.position_s]


def test_arm_in_guided_is_refused_until_the_ekf_uses_gps_and_accepted_exactly_when_ready(arducopter):
    tl, a = arducopter, ARDUCOPTER
    tries = [x for x in tl.attempts if x.mode == GUIDED and x.result is not None]
    assert len(tries) >= 30
    for x in tries:
        assert (x.result == M.MAV_RESULT_ACCEPTED) == x.gs_ready == (x.t_s >= a.position_s), x
        if x.result != M.MAV_RESULT_ACCEPTED:
            assert x.result == M.MAV_RESULT_FAILED
            reasons = [s for s in x.texts if s.startswith("Arm: ")]
            assert reasons, x
            if a.prearm_s + 0.1 < x.t_s < a.position_s:
                assert reasons == ["Arm: Need Position Estimate"], x
    assert tries[-1].result == M.MAV_RESULT_ACCEPTED
    assert any("Disarming motors" in s for x in tries[:-1] for s in x.texts)
    # ArduCopter's 30 s reminder while not armable (GUIDED then: only the position is missing)
    reminders = tl.of("STATUSTEXT", lambda m: m.text.startswith("PreArm: "))
    assert [(round(t), m.text, m.severity) for t, m in reminders] == [
        (30, "PreArm: Need Position Estimate", M.MAV_SEVERITY_CRITICAL)
    ]
    assert tl.text_t("EKF3 IMU0 is using GPS") == pytest.approx(a.position_s, abs=LATE)


# --- the fast profile and the PX4 flavour ----------------------------------------------------------


def test_fast_profile_runs_the_same_sequence_within_the_ready_delay_and_stabilize_arms_earlier():
    delay = 4.0
    f = fast_profile(delay)
    with SitlThread(1, "ardupilot", 10.0, ready_delay_s=delay) as sitl:
        tl = record(sitl.listen_ports[0], delay + 0.5, mode=STABILIZE, arm_every_s=0.25)
    assert _near(tl.first("GPS_RAW_INT", lambda m: m.fix_type >= 3), f.gps_fix_s)
    assert _near(tl.first("HOME_POSITION"), f.origin_s)
    assert _near(tl.first("EKF_STATUS_REPORT", lambda m: m.flags & EKF_POS == EKF_POS), delay)
    assert all(m.lat == 0 for t, m in tl.of("GLOBAL_POSITION_INT") if t < f.gps_fix_s)
    # STABILIZE needs no position: its pre-arm bit and arming come at the prearm stage
    assert _near(tl.first("SYS_STATUS", lambda m: m.onboard_control_sensors_health & PREARM_BIT), f.prearm_s)
    tries = [x for x in tl.attempts if x.result is not None and x.mode == STABILIZE]
    accepted = [x.t_s for x in tries if x.result == M.MAV_RESULT_ACCEPTED]
    assert accepted and f.prearm_s <= accepted[0] <= f.prearm_s + 0.3 < delay
    assert all(x.t_s < f.prearm_s + 0.05 for x in tries if x.result != M.MAV_RESULT_ACCEPTED)


def test_px4_sends_no_global_position_before_it_is_valid():
    delay = 2.0
    with SitlThread(1, "px4", 10.0, ready_delay_s=delay) as sitl:
        tl = record(sitl.listen_ports[0], delay + 0.3, mode=(4 << 16) | (3 << 24), arm_every_s=10.0)
    gpi = tl.of("GLOBAL_POSITION_INT")
    assert _near(gpi[0][0], 0.5 * delay) and _near(tl.first("HOME_POSITION"), 0.5 * delay)
    assert all(m.lat != 0 and m.lon != 0 for _, m in gpi)
    assert not tl.of("EKF_STATUS_REPORT")
    assert _near(tl.first("SYS_STATUS", lambda m: m.onboard_control_sensors_health & PREARM_BIT), delay)
