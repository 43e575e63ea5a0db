"""Link-loss failsafes of the emulated autopilots, as a ground station meets them (issue 9).

Each test starts ``python -m sitl`` as a user runs it (real UDP on 127.0.0.1, ephemeral ports)
and talks to it from a pymavlink station that keeps a ground station's periodic traffic going
on the vehicle's clock: a 1 Hz HEARTBEAT and, when asked, a 10 Hz velocity setpoint. The tests
turn failsafes on with PARAM_SET, fly, silence the station and watch the telemetry. Every wait
is for a condition in received telemetry with a wall-clock timeout; every duration asserted is
simulated time from the vehicle's own ``time_boot_ms``.

ArduCopter: FS_GCS_ENABLE / FS_GCS_TIMEOUT / FS_OPTIONS / MAV_GCS_SYSID and GUID_TIMEOUT.
PX4: NAV_DLL_ACT / COM_DL_LOSS_T / COM_FAIL_ACT_T and COM_OF_LOSS_T / COM_OBL_RC_ACT.
What the real autopilots do and the timings measured here: docs/notes-failsafes.md.
"""

from __future__ import annotations

import math
import queue
import re
import signal
import struct
import subprocess
import sys
import threading
from collections.abc import Iterator

import pytest
from test_sitl_mavlink_helpers import Client, M

SPEED = 10.0
PX4_LOITER = (4 << 16) | (3 << 24)
PX4_RTL = (4 << 16) | (5 << 24)
PX4_LAND = (4 << 16) | (6 << 24)
PX4_OFFBOARD = 6 << 16
AC_GUIDED, AC_LOITER, AC_RTL, AC_LAND = 4, 5, 6, 9
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
INT8, INT16, INT32, REAL32 = (M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16, M.MAV_PARAM_TYPE_INT32,
                              M.MAV_PARAM_TYPE_REAL32)  # fmt: skip
LISTEN = re.compile(r"^SITL vehicle sysid=1 .*listen=127\.0\.0\.1:(\d+) ")


class Station(Client):
    """A pymavlink ground station that keeps its periodic traffic going on the vehicle's clock.

    ``heartbeat_from`` (system id, MAV_TYPE) sends a HEARTBEAT every simulated second, None is
    silence; ``velocity`` (north, east, down m/s) streams a LOCAL_NED velocity setpoint at 10 Hz,
    None stops it. Both go out from ``_note``, that is whenever telemetry shows the simulated
    time moved on, so every wait keeps them going. ``log`` holds (simulated s, severity, text)
    of every STATUSTEXT, a chunked one (MAVLink 2 ``id``/``chunk_seq``) joined up.
    """

    flavour = "ardupilot"

    def __init__(self, port: int) -> None:
        super().__init__(port)  # sends one HEARTBEAT from system 255 (type GCS) at once
        self.heartbeat_from: tuple[int, int] | None = (255, M.MAV_TYPE_GCS)
        self.velocity: tuple[float, float, float] | None = None
        self.last_heartbeat_s = 0.0  # vehicle time of the last HEARTBEAT sent
        self.last_setpoint_s = -math.inf
        self.log: list[tuple[float, int, str]] = []
        self._encoders = {255: self.mav}
        self._chunks: dict[int, list[str]] = {}

    def _note(self, m) -> None:
        super()._note(m)
        if m.get_srcSystem() != self.target:
            return
        if m.get_type() == "STATUSTEXT":
            if not m.id:
                self.log.append((self.t_sim_s, m.severity, m.text))
            else:
                parts = self._chunks.setdefault(m.id, [])
                parts.append(m.text)
                if len(m.text) < 50:  # the last chunk
                    self.log.append((self.t_sim_s, m.severity, "".join(self._chunks.pop(m.id))))
        t = self.t_sim_s
        if self.heartbeat_from is not None and t >= self.last_heartbeat_s + 1.0:
            sysid, mav_type = self.heartbeat_from
            enc = self._encoders.get(sysid)
            if enc is None:  # another system on the same socket (so the same reply address)
                enc = self._encoders[sysid] = M.MAVLink(self.conn, srcSystem=sysid, srcComponent=190)
            enc.heartbeat_send(mav_type, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
            self.last_heartbeat_s = t
        if self.velocity is not None and t >= self.last_setpoint_s + 0.1:
            self.velocity_ned(*self.velocity)
            self.last_setpoint_s = t

    def wait_text(self, text: str, since: int = 0, timeout_s: float = 5.0) -> tuple[float, int, str]:
        """The first STATUSTEXT ``text`` from ``log[since:]`` on, waiting for it if need be."""

        def found():
            return next((e for e in self.log[since:] if e[2] == text), None)

        if found() is None:
            self.wait(lambda m: found() is not None, timeout_s, f"STATUSTEXT {text!r}")
        return found()

    def texts_since(self, since: int) -> list[str]:
        return [e[2] for e in self.log[since:]]

    def set_param(self, name: str, value: float, ptype: int) -> None:
        """PARAM_SET, and check PARAM_VALUE echoes it (PX4 integers bytewise, ArduPilot C-cast)."""
        bytewise = self.flavour == "px4" and ptype != REAL32
        wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if bytewise else float(value)
        self.mav.param_set_send(self.target, 1, name.encode(), wire, ptype)
        p = self.wait_type("PARAM_VALUE", lambda p: p.param_id == name)
        assert p.param_type == ptype
        assert self.decode(p) == value

    def get_param(self, name: str) -> float:
        self.mav.param_request_read_send(self.target, 1, name.encode(), -1)
        return self.decode(self.wait_type("PARAM_VALUE", lambda p: p.param_id == name))

    def decode(self, p) -> float:
        if self.flavour == "px4" and p.param_type != REAL32:
            return float(struct.unpack("<i", struct.pack("<f", p.param_value))[0])
        return p.param_value

    def hb(self):
        return self.wait_type("HEARTBEAT")


@pytest.fixture
def launch() -> Iterator:
    """``launch(flavour)``: one vehicle from ``python -m sitl``; a Station talking to it."""
    procs: list[subprocess.Popen] = []
    stations: list[Station] = []

    def start(flavour: str) -> Station:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sitl", "--count", "1", "--flavour", flavour, "--speedup", repr(SPEED),
             "--ready-delay", "0", "--base-port", "0", "--out-base", "0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        procs.append(proc)
        lines: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:  # readline on a pipe cannot time out by itself
            for line in proc.stdout:
                lines.put(line.rstrip("\n"))
            lines.put(None)

        threading.Thread(target=pump, daemon=True).start()
        port = None
        while True:
            line = lines.get(timeout=20.0)
            assert line is not None, f"sitl exited {proc.wait(5)}: {proc.stderr.read()}"
            if (m := LISTEN.match(line)) is not None:
                port = int(m.group(1))
            if line.startswith("SITL ready"):
                break
        assert port is not None
        st = Station(port)
        st.flavour = flavour
        stations.append(st)
        st.wait_type("HEARTBEAT")
        return st

    yield start
    for st in stations:
        st.close()
    for proc in procs:  # only the processes this fixture started, by their handle
        proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def _within(dt_s: float, nominal_s: float, late_s: float = 0.0) -> bool:
    """A failsafe ``dt_s`` after the station's last message, due ``nominal_s`` (+ up to ``late_s``)
    after the vehicle received it. A STATUSTEXT goes out ahead of its period's telemetry, so its
    stamp (the telemetry before it) may be one 40 ms period early; the station's message reaches
    the vehicle some simulated time after it was sent (wall latency x the speed-up)."""
    return nominal_s - 0.05 < dt_s <= nominal_s + late_s + 0.25


def _alt(st: Station) -> float:
    return -st.wait_type("LOCAL_POSITION_NED").z


def _speed(p) -> float:
    return math.sqrt(p.vx**2 + p.vy**2 + p.vz**2)


def _wait_disarmed(st: Station, timeout_s: float = 5.0) -> float:
    """Until a HEARTBEAT says disarmed; the vehicle time then."""
    st.wait_type("HEARTBEAT", lambda h: not h.base_mode & ARMED, timeout_s)
    return st.t_sim_s


def _px4_offboard_takeoff(st: Station, alt_m: float = 2.5) -> float:
    """Arm, stream setpoints, OFFBOARD, climb at 1 m/s to about ``alt_m``, then hover (zero
    velocity; it comes to rest some decimetres higher). Returns the hover altitude, m."""
    st.wait_armable()
    st.velocity = (0.0, 0.0, 0.0)
    st.wait_sim(0.3)
    assert st.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    assert st.set_mode(6).result == M.MAV_RESULT_ACCEPTED
    st.velocity = (0.0, 0.0, -1.0)
    st.wait_type("LOCAL_POSITION_NED", lambda p: -p.z >= alt_m - 0.15, timeout_s=5.0)
    st.velocity = (0.0, 0.0, 0.0)
    st.wait_type("LOCAL_POSITION_NED", lambda p: _speed(p) < 0.01, timeout_s=3.0)
    assert st.hb().custom_mode == PX4_OFFBOARD
    return st.alt_m()


# --- ArduCopter: the ground-station failsafe -----------------------------------------------------


def test_ardupilot_gcs_failsafe_lands_after_fs_gcs_timeout_and_clears_when_heartbeats_return(launch):
    """FS_GCS_ENABLE 5 (Land): FS_GCS_TIMEOUT (5 s) after the last HEARTBEAT, checked at 3 Hz,
    "GCS Failsafe" and LAND, which hovers 4 s (LAND_WITH_DELAY_MS), descends and disarms. The
    heartbeats coming back clear it ("GCS Failsafe Cleared"); the mode stays LAND."""
    st = launch("ardupilot")
    assert st.get_param("FS_GCS_ENABLE") == 0  # off by default
    assert st.get_param("FS_GCS_TIMEOUT") == 5.0
    assert st.get_param("MAV_GCS_SYSID") == 255
    st.set_param("FS_GCS_ENABLE", 5, INT8)
    st.takeoff_ardupilot(2.0, SPEED)
    st.wait_sim(1.0)
    mark = len(st.log)
    st.heartbeat_from = None
    t_last = st.last_heartbeat_s
    t_fs, severity, _ = st.wait_text("GCS Failsafe", mark, timeout_s=2.0)
    assert severity == M.MAV_SEVERITY_WARNING
    assert _within(t_fs - t_last, 5.0, 1 / 3), t_fs - t_last  # the next 3 Hz check after 5 s
    hb = st.wait_type("HEARTBEAT", lambda h: h.custom_mode == AC_LAND, 1.0)
    assert hb.system_status == M.MAV_STATE_CRITICAL
    # The 4 s pause: LAND holds its altitude first.
    st.wait_type("LOCAL_POSITION_NED", lambda p: p.time_boot_ms / 1000 >= t_fs + 3.6)
    assert abs(st.alt_m() - 2.0) < 0.05
    st.wait_type("LOCAL_POSITION_NED", lambda p: -p.z < 1.8, 2.0)  # then it descends
    assert st.t_sim_s >= t_fs + 4.0
    t_disarm = _wait_disarmed(st)
    assert "Disarming motors" in st.texts_since(mark)
    assert abs(_alt(st)) < 0.01
    assert 13.0 <= t_disarm - t_last <= 16.0, t_disarm - t_last
    print(f"\nArduCopter FS_GCS_ENABLE=5: trigger {t_fs - t_last:.2f} s, disarmed {t_disarm - t_last:.2f} s")
    mark = len(st.log)
    st.heartbeat_from = (255, M.MAV_TYPE_GCS)
    st.wait_text("GCS Failsafe Cleared", mark, timeout_s=2.0)
    hb = st.hb()
    assert hb.custom_mode == AC_LAND and hb.system_status == M.MAV_STATE_STANDBY


def test_ardupilot_gcs_failsafe_rtl_flies_home_and_lands(launch):
    """FS_GCS_ENABLE 1: RTL, which climbs to RTL_ALT, returns to home and lands there."""
    st = launch("ardupilot")
    st.set_param("FS_GCS_ENABLE", 1, INT8)
    st.set_param("RTL_ALT", 300.0, REAL32)
    st.takeoff_ardupilot(2.0, SPEED)
    st.target_local(3576, pos=(4.0, 0.0, -2.0))  # 4 m north of home
    st.wait_type("LOCAL_POSITION_NED", lambda p: abs(p.x - 4.0) < 0.05 and _speed(p) < 0.05, 5.0)
    mark = len(st.log)
    st.heartbeat_from = None
    st.wait_text("GCS Failsafe", mark, timeout_s=2.0)
    st.wait_type("HEARTBEAT", lambda h: h.custom_mode == AC_RTL, 1.0)
    st.wait_type("LOCAL_POSITION_NED", lambda p: -p.z > 2.95, 3.0)  # RTL_ALT 3 m first
    _wait_disarmed(st, timeout_s=5.0)
    lp = st.wait_type("LOCAL_POSITION_NED")
    assert math.hypot(lp.x, lp.y) < 0.1 and abs(lp.z) < 0.01


@pytest.mark.parametrize(
    ("setting", "texts", "mode"),
    [
        (3, ["SmartRTL Unavailable, Trying RTL Mode"], AC_RTL),
        (4, ["SmartRTL Unavailable, Using Land Mode"], AC_LAND),
        (6, ["Mode change to AUTO RTL failed: No return path or landing sequence found", "Trying RTL Mode"],
         AC_RTL),
        (7, [], 17),  # BRAKE
    ],
)  # fmt: skip
def test_ardupilot_gcs_failsafe_fallbacks(launch, setting, texts, mode):
    """FS_GCS_ENABLE 3/4 (SmartRTL: no path recorded here) and 6 (DO_LAND_START: no mission) take
    ArduCopter's fallbacks with its words (the 73-character one in two STATUSTEXT chunks); 7
    brakes."""
    st = launch("ardupilot")
    st.set_param("FS_GCS_ENABLE", setting, INT8)
    st.takeoff_ardupilot(2.0, SPEED)
    mark = len(st.log)
    st.heartbeat_from = None
    st.wait_type("HEARTBEAT", lambda h: h.custom_mode == mode, 1.5)
    assert st.texts_since(mark) == ["GCS Failsafe", *texts]


def test_ardupilot_gcs_failsafe_is_off_by_default(launch):
    """FS_GCS_ENABLE 0: a silent GCS changes nothing; GUIDED hovers on well past the timeout."""
    st = launch("ardupilot")
    st.takeoff_ardupilot(2.0, SPEED)
    mark = len(st.log)
    st.heartbeat_from = None
    st.wait_sim(5.0 + 4.0 + 6.0)  # timeout, the land pause and a margin
    hb = st.hb()
    assert hb.custom_mode == AC_GUIDED and hb.base_mode & ARMED and hb.system_status == M.MAV_STATE_ACTIVE
    assert abs(_alt(st) - 2.0) < 0.05
    assert not [t for t in st.texts_since(mark) if t.startswith("GCS Failsafe")]


def test_ardupilot_only_heartbeats_from_mav_gcs_sysid_count(launch):
    """HEARTBEATs from system 254 do not keep the failsafe off while MAV_GCS_SYSID is 255; once
    MAV_GCS_SYSID is 254 they do, and clear it."""
    st = launch("ardupilot")
    st.set_param("FS_GCS_ENABLE", 5, INT8)
    st.takeoff_ardupilot(2.0, SPEED)
    mark = len(st.log)
    t_last_255 = st.last_heartbeat_s
    st.heartbeat_from = (254, M.MAV_TYPE_GCS)
    t_fs, _, _ = st.wait_text("GCS Failsafe", mark, timeout_s=2.0)
    assert _within(t_fs - t_last_255, 5.0, 1 / 3), t_fs - t_last_255
    st.wait_type("HEARTBEAT", lambda h: h.custom_mode == AC_LAND, 1.0)
    mark = len(st.log)
    st.set_param("MAV_GCS_SYSID", 254, INT16)
    t_cleared, _, _ = st.wait_text("GCS Failsafe Cleared", mark, timeout_s=1.0)
    assert t_cleared - t_fs < 4.0  # within the LAND pause: it is still in the air
    assert st.hb().custom_mode == AC_LAND  # ArduCopter does not switch back


def test_ardupilot_gcs_failsafe_on_the_ground(launch):
    """Disarmed: "GCS Failsafe" and nothing else, then arming is refused ("GCS failsafe on")
    until the heartbeats return. Armed on the ground: "GCS Failsafe - Disarming", disarmed."""
    st = launch("ardupilot")
    st.set_param("FS_GCS_ENABLE", 5, INT8)
    assert st.set_mode(AC_GUIDED).result == M.MAV_RESULT_ACCEPTED
    mark = len(st.log)
    st.heartbeat_from = None
    st.wait_text("GCS Failsafe", mark, timeout_s=2.0)
    assert st.hb().custom_mode == AC_GUIDED
    assert st.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_FAILED
    st.wait_text("Arm: GCS failsafe on", mark)
    mark = len(st.log)
    st.heartbeat_from = (255, M.MAV_TYPE_GCS)
    st.wait_text("GCS Failsafe Cleared", mark, timeout_s=2.0)
    st.wait_armable()
    assert st.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    mark = len(st.log)
    st.heartbeat_from = None
    st.wait_text("GCS Failsafe - Disarming", mark, timeout_s=2.0)
    _wait_disarmed(st, timeout_s=1.0)
    assert st.hb().custom_mode == AC_GUIDED


def test_ardupilot_gcs_failsafe_continues_in_pilot_modes_by_default(launch):
    """FS_OPTIONS 16 (the default): in a pilot-controlled mode (LOITER) the failsafe only says so."""
    st = launch("ardupilot")
    assert st.get_param("FS_OPTIONS") == 16
    st.set_param("FS_GCS_ENABLE", 5, INT8)
    st.takeoff_ardupilot(2.0, SPEED)
    assert st.set_mode(AC_LOITER).result == M.MAV_RESULT_ACCEPTED
    mark = len(st.log)
    st.heartbeat_from = None
    st.wait_text("GCS Failsafe - Continuing Pilot Control", mark, timeout_s=2.0)
    st.wait_sim(5.0)
    hb = st.hb()
    assert hb.custom_mode == AC_LOITER and hb.base_mode & ARMED
    assert abs(_alt(st) - 2.0) < 0.05


# --- ArduCopter: GUID_TIMEOUT ---------------------------------------------------------------------


def test_ardupilot_guid_timeout_stops_a_velocity_target_sent_once(launch):
    """GUID_TIMEOUT 1 s: one velocity target is flown for 1 s, then the vehicle stops in GUIDED."""
    st = launch("ardupilot")
    assert st.get_param("GUID_TIMEOUT") == 3.0
    st.set_param("GUID_TIMEOUT", 1.0, REAL32)
    st.takeoff_ardupilot(2.0, SPEED)
    mark = len(st.log)
    st.velocity_ned(1.0, 0.0, 0.0)  # once
    t_sent = st.t_sim_s
    st.wait_type("LOCAL_POSITION_NED", lambda p: p.vx > 0.8, 1.0)
    t_out, _, _ = st.wait_text("Guided: velocity target timed out, stopping", mark, timeout_s=1.0)
    assert _within(t_out - t_sent, 1.0), t_out - t_sent
    stopped = st.wait_type("LOCAL_POSITION_NED", lambda p: _speed(p) < 0.02, timeout_s=2.0)
    assert stopped.time_boot_ms / 1000 - t_sent < 3.0
    assert 0.5 < stopped.x < 1.5  # about 1 s at 1 m/s, then the stop
    assert st.hb().custom_mode == AC_GUIDED


# --- PX4: GCS connection loss and offboard loss --------------------------------------------------


def test_px4_gcs_loss_lands_after_com_dl_loss_t_and_the_hold_delay(launch):
    """NAV_DLL_ACT 3 (Land), setpoints still streaming, no GCS HEARTBEAT (an onboard computer's
    HEARTBEATs do not count): COM_DL_LOSS_T after the receiver's 2.5 s heartbeat timeout PX4 says
    the link is lost, holds COM_FAIL_ACT_T (5 s), then lands and disarms."""
    st = launch("px4")
    assert st.get_param("NAV_DLL_ACT") == 0  # off by default
    assert (st.get_param("COM_DL_LOSS_T"), st.get_param("COM_FAIL_ACT_T")) == (10, 5.0)
    st.set_param("NAV_DLL_ACT", 3, INT32)
    st.set_param("COM_DL_LOSS_T", 5, INT32)
    _px4_offboard_takeoff(st)
    mark = len(st.log)
    t_last = st.last_heartbeat_s
    st.heartbeat_from = (255, M.MAV_TYPE_ONBOARD_CONTROLLER)
    t_lost, sev, _ = st.wait_text("Connection to ground station lost", mark, timeout_s=2.0)
    assert sev == M.MAV_SEVERITY_INFO
    assert _within(t_lost - t_last, 2.5 + 5.0), t_lost - t_last
    t_hold, sev, _ = st.wait_text("Failsafe activated: entering Hold for 5 seconds", mark, timeout_s=1.0)
    assert sev == M.MAV_SEVERITY_CRITICAL and t_hold - t_lost < 0.1
    hb = st.wait_type("HEARTBEAT", lambda h: h.custom_mode == PX4_LOITER, 1.0)
    assert hb.system_status == M.MAV_STATE_CRITICAL
    st.wait_type("HEARTBEAT", lambda h: h.custom_mode == PX4_LAND, 1.5)
    t_land, _, _ = st.wait_text("Failsafe activated", mark, timeout_s=1.0)
    assert 4.9 <= t_land - t_hold <= 5.15, t_land - t_hold
    t_disarm = _wait_disarmed(st, timeout_s=2.0)
    assert "Disarmed by landing" in st.texts_since(mark)
    assert abs(_alt(st)) < 0.01
    print(f"\nPX4 NAV_DLL_ACT=3: lost {t_lost - t_last:.2f} s, land {t_land - t_last:.2f} s, "
          f"disarmed {t_disarm - t_last:.2f} s")  # fmt: skip
    mark = len(st.log)
    st.heartbeat_from = (255, M.MAV_TYPE_GCS)
    st.wait_text("GCS connection regained", mark, timeout_s=1.0)


def test_px4_station_gone_offboard_loss_holds_then_gcs_loss_lands(launch):
    """The whole station goes: COM_OF_LOSS_T (1 s) after the last setpoint the offboard loss
    holds (COM_OBL_RC_ACT 0); the GCS loss Land then comes after its Hold delay, without a
    second "entering Hold" (a Hold is already in force), and lands."""
    st = launch("px4")
    st.set_param("NAV_DLL_ACT", 3, INT32)
    st.set_param("COM_DL_LOSS_T", 5, INT32)
    _px4_offboard_takeoff(st)
    mark = len(st.log)
    st.heartbeat_from = st.velocity = None
    t_last_sp, t_last_hb = st.last_setpoint_s, st.last_heartbeat_s
    t_obl, _, _ = st.wait_text("Failsafe: no offboard signal, switching to Hold", mark, timeout_s=1.0)
    assert _within(t_obl - t_last_sp, 1.0), t_obl - t_last_sp
    st.wait_text("Failsafe activated", mark)
    st.wait_type("HEARTBEAT", lambda h: h.custom_mode == PX4_LOITER, 1.0)
    t_lost, _, _ = st.wait_text("Connection to ground station lost", mark, timeout_s=2.0)
    assert _within(t_lost - t_last_hb, 2.5 + 5.0), t_lost - t_last_hb
    st.wait_type("HEARTBEAT", lambda h: h.custom_mode == PX4_LAND, 1.5)
    assert st.t_sim_s - t_lost >= 5.0
    assert st.texts_since(mark).count("Failsafe activated") == 2
    assert not [t for t in st.texts_since(mark) if t.startswith("Failsafe activated: entering Hold")]
    _wait_disarmed(st, timeout_s=2.0)


def test_px4_gcs_loss_is_off_by_default(launch):
    """NAV_DLL_ACT 0: the station gone, the offboard loss holds and the vehicle hovers on past
    the GCS timeout and the Hold delay; PX4 still reports the lost link."""
    st = launch("px4")
    alt = _px4_offboard_takeoff(st)
    mark = len(st.log)
    st.heartbeat_from = st.velocity = None
    st.wait_text("Connection to ground station lost", mark, timeout_s=2.0)
    st.wait_sim(5.0 + 3.0)  # the Hold delay and a margin
    hb = st.hb()
    assert hb.custom_mode == PX4_LOITER and hb.base_mode & ARMED
    assert abs(_alt(st) - alt) < 0.05
    assert st.texts_since(mark).count("Failsafe activated") == 1  # the offboard loss only


@pytest.mark.parametrize(("action", "mode"), [(4, PX4_LAND), (5, PX4_LOITER), (3, PX4_RTL)])
def test_px4_offboard_loss_follows_com_obl_rc_act(launch, action, mode):
    """COM_OBL_RC_ACT 4 lands (and disarms), 5 holds, 3 returns, COM_OF_LOSS_T after the last
    setpoint; the GCS is still there."""
    st = launch("px4")
    st.set_param("COM_OBL_RC_ACT", action, INT32)
    st.set_param("RTL_RETURN_ALT", 4.0, REAL32)
    alt = _px4_offboard_takeoff(st)
    mark = len(st.log)
    st.velocity = None
    t_last = st.last_setpoint_s
    word = {4: "Land", 5: "Hold", 3: "Return"}[action]
    t_fs, _, _ = st.wait_text(f"Failsafe: no offboard signal, switching to {word}", mark, timeout_s=1.0)
    assert _within(t_fs - t_last, 1.0), t_fs - t_last
    st.wait_text("Failsafe activated", mark)
    st.wait_type("HEARTBEAT", lambda h: h.custom_mode == mode, 1.0)
    if action == 4:
        _wait_disarmed(st, timeout_s=1.5)
    elif action == 3:
        st.wait_type("LOCAL_POSITION_NED", lambda p: -p.z > 3.9, 1.0)  # climbing to RTL_RETURN_ALT
    else:
        st.wait_sim(3.0)
        assert st.hb().custom_mode == PX4_LOITER and abs(_alt(st) - alt) < 0.05


def test_px4_arming_needs_a_gcs_when_nav_dll_act_is_set(launch):
    """NAV_DLL_ACT set and the GCS link lost: arming is refused until a GCS HEARTBEAT returns."""
    st = launch("px4")
    st.set_param("NAV_DLL_ACT", 2, INT32)
    st.set_param("COM_DL_LOSS_T", 5, INT32)
    st.wait_armable()
    mark = len(st.log)
    st.heartbeat_from = None
    st.wait_text("Connection to ground station lost", mark, timeout_s=2.0)
    assert st.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    st.wait_text("Preflight Fail: No connection to the GCS", mark)
    mark = len(st.log)
    st.heartbeat_from = (42, M.MAV_TYPE_GCS)  # PX4 takes any system's GCS HEARTBEAT
    st.wait_text("GCS connection regained", mark, timeout_s=1.0)
    assert st.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
