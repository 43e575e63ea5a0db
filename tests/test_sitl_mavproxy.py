"""MAVProxy as an independent client: the real ``mavproxy.py`` process flies the bundled SITL.

MAVProxy (a pinned test dependency) runs as a subprocess on a ``udpout`` link to the vehicle's
listen port, with its commands typed on stdin as a person would. Nothing here trusts MAVProxy
or the SITL: an independent pymavlink listener (``test_fly_helpers.Watcher``, its own socket)
on the SITL's out port watches what the vehicle does, and MAVProxy's own telemetry log
(both directions) shows what MAVProxy sent. Every wait is on a telemetry condition or a line of
MAVProxy's output, with a timeout; no sleeps.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

# A hard dependency on purpose (as for MAVSDK): MAVProxy is in the [test] extras, and a skipped
# test would let CI pass without the independent client ever flying.
import MAVProxy  # noqa: F401
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_fly_helpers import SitlProcess, Watcher

from sitl.autopilot import Autopilot
from sitl.flavours import make_flavour
from sitl.frames import Geodetic, TangentPlane

SPEEDUP = 5.0
READY_DELAY_S = 1.0  # simulated s before the SITL allows arming
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
# No console, no map (those load only with --console/--map); just what this flight uses. ftp is
# there so MAVProxy tries MAVFTP for the parameters first and falls back on the SITL's NAK.
MODULES = "ftp,param,mode,arm,cmdlong,misc"
GUIDED, LAND = 4, 9  # ArduCopter custom_mode
FTP_NAK, FTP_OPEN_FILE_RO = 129, 4  # MAVFTP opcodes (payload byte 3; byte 5: the request's)
TAKEOFF_ALT_M = 3.0
PREARM_HEALTHY = mavlink2.MAV_SYS_STATUS_PREARM_CHECK


class FlightWatcher(Watcher):
    """``Watcher`` on one ephemeral port that also keeps the heading, vertical speed and health.

    ``hdg_deg``: GLOBAL_POSITION_INT.hdg (NED heading, deg, 0 = north); ``vz_down_m_s``: its vz
    (NED, m/s, down positive); ``health``: SYS_STATUS.onboard_control_sensors_health bits.
    """

    def __init__(self) -> None:
        super().__init__(out_base=0, count=1)  # port 0: the kernel picks a free one
        self.port = self.socks[0].getsockname()[1]
        self.hdg_deg: float | None = None
        self.vz_down_m_s: float | None = None
        self.health = 0

    def _note(self, m) -> None:
        if m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
            with self._cv:
                t = m.get_type()
                if t == "GLOBAL_POSITION_INT":
                    self.hdg_deg = m.hdg * 0.01
                    self.vz_down_m_s = m.vz * 0.01
                elif t == "SYS_STATUS":
                    self.health = m.onboard_control_sensors_health
        super()._note(m)  # updates the views and wakes the waiters

    def wait(self, pred, timeout_s: float, what: str) -> None:
        """``Watcher.wait`` with a short failure message (the last state, not the whole history)."""
        try:
            super().wait(pred, timeout_s, what)
        except AssertionError:
            v = self.views[1]
            last = v.history[-1] if v.history else None
            raise AssertionError(
                f"timed out after {timeout_s} s waiting for {what}: armed={v.armed} mode={v.custom_mode} "
                f"landed_state={v.landed_state} relative_alt={v.relative_alt_m} m hdg={self.hdg_deg} deg "
                f"health=0x{self.health:x} last (t s, lat, lon, alt m, vn, ve m/s)={last}"
            ) from None


class MavProxyProcess:
    """The real ``mavproxy.py``: commands written to its stdin (its shell reads a pipe line by
    line), every output line kept; logs, parameters and ``HOME`` confined to ``state_dir``."""

    def __init__(self, listen_port: int, state_dir: Path) -> None:
        self.args = [
            str(MAVPROXY), f"--master=udpout:127.0.0.1:{listen_port}", f"--state-basedir={state_dir}",
            "--aircraft=sitl", f"--default-modules={MODULES}",
            "--cmd=set flushlogs 1",  # the tlog is read afterwards: nothing left in a buffer
        ]  # fmt: skip
        # HOME too: MAVProxy runs ~/.mavinit.scr and ~/.mavproxy/mavinit.scr if they exist.
        self.env = {**os.environ, "HOME": str(state_dir), "PYTHONUNBUFFERED": "1"}
        self.cwd = state_dir
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._eof = False
        self.proc: subprocess.Popen | None = None
        self.exit_code: int | None = None  # None: still running, or it had to be killed

    def __enter__(self) -> MavProxyProcess:
        self.proc = subprocess.Popen(
            self.args, cwd=self.cwd, env=self.env, text=True, bufsize=1,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )  # fmt: skip
        threading.Thread(target=self._pump, daemon=True).start()
        return self

    def _pump(self) -> None:  # a thread: a pipe's readline cannot time out
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._eof = True
            self._cv.notify_all()

    def send(self, command: str) -> int:
        """Type one command; returns the output line count so far (wait for replies after it)."""
        with self._cv:
            mark = len(self.lines)
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return mark

    def wait_line(self, pattern: str, timeout_s: float, after: int = 0) -> re.Match:
        """First output line from index ``after`` on that matches ``pattern`` (re.search)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        i = after
        with self._cv:
            while True:
                for line in self.lines[i:]:
                    m = rx.search(line)
                    if m:
                        return m
                i = len(self.lines)
                left = deadline - time.monotonic()
                if self._eof or left <= 0:
                    tail = "\n".join(self.lines[-30:])
                    why = "MAVProxy exited" if self._eof else f"timed out after {timeout_s} s"
                    raise AssertionError(f"{why} waiting for /{pattern}/; output ends:\n{tail}")
                self._cv.wait(left)

    def __exit__(self, *exc: object) -> None:
        """EOF on stdin ends MAVProxy's shell (a clean exit, logs closed); else SIGTERM, then
        SIGKILL, by this process's PID."""
        p = self.proc
        if p is None:
            return
        with contextlib.suppress(OSError):  # a broken pipe if MAVProxy already died
            p.stdin.close()
        try:
            self.exit_code = p.wait(5.0)
        except subprocess.TimeoutExpired:
            p.terminate()
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _expected_params() -> dict[str, float]:
    """The SITL's ardupilot parameter table for system 1 as sent (C cast: the value itself)."""
    ap = Autopilot(1, make_flavour("ardupilot"), Geodetic(-35.363261, 149.165230, 584.0))
    return {name: ap.params.encode(name) for name in ap.params.values}


def _read_param_file(path: Path) -> dict[str, float]:
    """MAVProxy's ``mav.parm``: 'NAME VALUE' lines."""
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            name, value = line.split()
            out[name] = float(value)
    return out


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _tlog(path: Path) -> list:
    """Every message of a MAVProxy telemetry log (what it received and what it sent), in order."""
    f = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while (m := f.recv_match()) is not None:
        out.append(m)
    f.close()
    return out


def test_mavproxy_fetches_params_arms_takes_off_flies_body_velocity_and_lands(tmp_path):
    assert MAVPROXY.exists(), f"{MAVPROXY} missing: pip install -e '.[test]'"
    state = tmp_path / "mavproxy"
    state.mkdir()
    with (
        FlightWatcher() as w,
        SitlProcess(
            count=1, speedup=SPEEDUP, out_base=w.port, extra=("--ready-delay", f"{READY_DELAY_S:g}")
        ) as sitl,
    ):
        v = w.views[1]
        with MavProxyProcess(sitl.ports[0], state) as mp:
            mp.wait_line(r"Detected vehicle 1:1", 10.0)
            # MAVFTP first (NAK'd), then PARAM_REQUEST_LIST: MAVProxy retries on a 1 s wall period.
            n_params = int(mp.wait_line(r"Received (\d+) parameters", 15.0).group(1))
            mark = mp.send("param show MAV_SYSID")
            assert float(mp.wait_line(r"MAV_SYSID\s+(\S+)$", 5.0, mark).group(1)) == 1.0

            mp.send("mode GUIDED")
            w.wait(lambda _: v.custom_mode == GUIDED, 5.0, "GUIDED")
            # The SITL refuses arming for --ready-delay simulated seconds: wait until it reports
            # pre-arm checks healthy, then arm (re-issued once if the first attempt crossed it).
            w.wait(lambda _: w.health & PREARM_HEALTHY, 10.0, "pre-arm checks healthy")
            for attempt in range(2):
                mark = mp.send("arm throttle")
                try:
                    w.wait(lambda _: v.armed, 3.0, "armed")
                    break
                except AssertionError:
                    if attempt:
                        raise
            mp.wait_line(r"COMPONENT_ARM_DISARM: ACCEPTED", 5.0, mark)

            mp.send(f"takeoff {TAKEOFF_ALT_M:g}")
            # Climb finished: near 3 m and no longer moving vertically (a velocity target would
            # interrupt the take-off climb, as on ArduCopter).
            w.wait(
                lambda _: v.relative_alt_m > TAKEOFF_ALT_M - 0.1 and abs(w.vz_down_m_s) <= 0.02,
                10.0, "take-off to 3 m finished",
            )  # fmt: skip
            with w._cv:
                i0 = len(v.history)
                _, lat0, lon0, alt0, _, _ = v.history[-1]
                hdg0 = w.hdg_deg
            plane = TangentPlane(Geodetic(lat0, lon0, alt0))
            # The SITL starts facing north; MAVProxy's `velocity x y z` is BODY_NED (x forward).
            assert abs(_wrap_deg(hdg0)) < 1.0, f"initial heading {hdg0} deg, expected north"
            forward = (math.sin(math.radians(hdg0)), math.cos(math.radians(hdg0)))  # (east, north)

            def moved() -> tuple[float, float]:
                """(forward, right) displacement since the velocity command, m."""
                _, lat, lon, alt, _, _ = v.history[-1]
                e, n, _ = plane.to_enu(lat, lon, alt)
                return e * forward[0] + n * forward[1], e * forward[1] - n * forward[0]

            mark = mp.send("velocity 1 0 0")
            w.wait(lambda _: moved()[0] > 1.5, 10.0, "1.5 m forward")
            # The SITL drops a velocity target after 3 s (ArduCopter GUIDED) and brakes to a hold.
            mp.wait_line(r"velocity target timed out", 10.0, mark)
            w.wait(lambda _: math.hypot(v.history[-1][4], v.history[-1][5]) < 0.02, 10.0, "stopped")
            with w._cv:
                fwd_m, right_m = moved()
                cruise = v.history[i0:]
            north_m = plane.to_enu(*cruise[-1][1:4])[1]

            mp.send("mode LAND")
            w.wait(lambda _: v.custom_mode == LAND, 5.0, "LAND")
            w.wait_all_landed(15.0, sysids=(1,))
            with w._cv:
                landing = v.history[i0 + len(cruise) :]
        param_file = next(state.glob("sitl/logs/*/flight*/mav.parm"))
        tlog = _tlog(next(state.glob("sitl/logs/*/flight*/flight.tlog")))

    # Flown as commanded, seen by the independent listener.
    assert v.armed_ever and v.armed is False
    assert 1.8 < fwd_m < 3.5, fwd_m  # 1 m/s for 3 s, less the ~0.5 s shaping lag, plus braking
    assert north_m > 1.8 and abs(right_m) < 0.1, (north_m, right_m)
    speeds = [math.hypot(vx, vy) for *_, vx, vy in cruise]
    assert 0.95 < max(speeds) < 1.05, max(speeds)
    alts = [alt - alt0 for _, _, _, alt, _, _ in cruise]
    assert max(abs(a) for a in alts) < 0.1, "altitude held during the BODY_NED velocity"
    assert all(r[3] - alt0 < 0.1 for r in landing)  # no climb on LAND
    (e_stop, n_stop, _), (e_land, n_land, _) = (plane.to_enu(*r[1:4]) for r in (cruise[-1], landing[-1]))
    assert math.hypot(e_land - e_stop, n_land - n_stop) < 0.1  # landed where it stopped

    # MAVProxy got every parameter with its value.
    expected = _expected_params()
    got = _read_param_file(param_file)
    assert n_params == len(expected) and set(got) == set(expected)
    for name, value in expected.items():
        assert math.isclose(got[name], value, rel_tol=1e-6, abs_tol=1e-6), (name, got[name], value)

    # MAVProxy's log: it tried MAVFTP, the vehicle NAK'd the open, then it asked for the list;
    # the velocity went out as BODY_NED.
    assert mp.exit_code is not None, "MAVProxy did not exit on EOF"
    kinds = [(m.get_srcSystem(), m.get_type()) for m in tlog]
    naks = [
        i for i, m in enumerate(tlog)
        if m.get_type() == "FILE_TRANSFER_PROTOCOL" and m.get_srcSystem() == 1
        and m.payload[3] == FTP_NAK and m.payload[5] == FTP_OPEN_FILE_RO
    ]  # fmt: skip
    assert naks, "no MAVFTP NAK of the parameter file's open in MAVProxy's tlog"
    assert (255, "FILE_TRANSFER_PROTOCOL") in kinds[: naks[0]]  # MAVProxy asked by FTP first
    assert (255, "PARAM_REQUEST_LIST") in kinds[naks[0] :]
    assert (255, "PARAM_REQUEST_LIST") not in kinds[: naks[0]]
    sp = [m for m in tlog if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert len(sp) == 1 and sp[0].coordinate_frame == mavlink2.MAV_FRAME_BODY_NED
    assert (sp[0].vx, sp[0].vy, sp[0].vz) == (1.0, 0.0, 0.0)
