"""Record a vehicle's readiness timeline from boot: ``python -m sitl.timeline``.

A measuring tool (docs/notes-sitl-readiness.md), for real ArduCopter SITL and for this
emulator alike. It starts the vehicle command given after ``--`` (and stops it at the end,
by its PID), listens with pymavlink on ``--listen`` (``udpin``: the vehicle sends there,
e.g. ArduCopter's ``--serial0 udpclient:HOST:PORT`` or the emulator's ``--gcs HOST:PORT``),
asks for the streams a ground station reads readiness from with SET_MESSAGE_INTERVAL, and
writes one JSON line per event:

* every change of GPS_RAW_INT fix type, of GLOBAL_POSITION_INT's zero fields (lat, lon, alt,
  relative_alt, velocities, hdg), of SYS_STATUS' present / enabled / health bits, of
  EKF_STATUS_REPORT flags, of HEARTBEAT mode / state / armed;
* the first HOME_POSITION, GPS_GLOBAL_ORIGIN and LOCAL_POSITION_NED;
* every STATUSTEXT with its severity and every COMMAND_ACK;
* an arm attempt every ``--arm-every`` vehicle seconds (in ``--mode``, GUIDED by default), and
  a disarm at once when one is accepted.

Times: ``t`` is vehicle time (the latest ``time_boot_ms`` seen, s), ``wall`` seconds since
the command was started. ``--duration`` is in vehicle seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

STREAMS_HZ = {
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 5.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 5.0,
}
MODES = {"stabilize": 0, "guided": 4}


def _bits(v: int) -> list[str]:
    names = {k: e.name.removeprefix("MAV_SYS_STATUS_") for k, e in M.enums["MAV_SYS_STATUS_SENSOR"].items()}
    return [names.get(1 << i, hex(1 << i)) for i in range(32) if v >> i & 1]


def _ekf_bits(v: int) -> list[str]:
    names = {k: e.name.removeprefix("EKF_") for k, e in M.enums["EKF_STATUS_FLAGS"].items()}
    return [names.get(1 << i, hex(1 << i)) for i in range(16) if v >> i & 1]


class Recorder:
    def __init__(self, conn, out, mode: int, arm_every_s: float, t0_wall: float) -> None:
        self.conn, self.out, self.mode, self.arm_every_s = conn, out, mode, arm_every_s
        self.t0 = t0_wall
        self.t = 0.0  # vehicle time, s
        self.sysid: int | None = None
        self.seen: set[str] = set()
        self.last: dict[str, object] = {}
        self.next_arm = arm_every_s
        self.pending_disarm = False
        self.streams_ok: set[int] = set()
        self.last_request = self.last_request_t = -1e9
        self.last_hb = -1e9

    def event(self, kind: str, **kw) -> None:
        rec = {"t": round(self.t, 3), "wall": round(time.monotonic() - self.t0, 3), "event": kind, **kw}
        print(json.dumps(rec), file=self.out, flush=True)

    def changed(self, key: str, value) -> bool:
        if self.last.get(key, object()) != value:
            self.last[key] = value
            return True
        return False

    def command(self, cmd: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)

    def send_periodic(self) -> None:
        now = time.monotonic()
        if now - self.last_hb >= 0.2:
            self.last_hb = now
            self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        # Every 2 s of vehicle time, or of wall time while the vehicle's clock is not known yet.
        if self.sysid is not None and (self.t - self.last_request_t >= 2.0 or now - self.last_request >= 2.0):
            self.last_request, self.last_request_t = now, self.t
            for mid, hz in STREAMS_HZ.items():
                if mid not in self.streams_ok:
                    self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz)
            hb = self.last.get("hb")
            if hb is not None and hb[0] != self.mode:
                self.command(M.MAV_CMD_DO_SET_MODE, 1, self.mode)
        if self.sysid is not None and self.t >= self.next_arm:
            self.next_arm += self.arm_every_s
            self.event("arm_try")
            self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def note(self, m) -> None:
        typ = m.get_type()
        if typ == "BAD_DATA" or m.get_srcComponent() != 1:
            return
        if self.sysid is None:
            if typ != "HEARTBEAT":
                return
            self.sysid = m.get_srcSystem()
        if m.get_srcSystem() != self.sysid:
            return
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None:
            self.t = tb / 1000.0
        for mid, _ in STREAMS_HZ.items():
            if M.mavlink_map[mid].msgname == typ:
                self.streams_ok.add(mid)
        first = typ not in self.seen
        self.seen.add(typ)
        if typ == "HEARTBEAT":
            v = (m.custom_mode, m.system_status, bool(m.base_mode & 128))
            if self.changed("hb", v):
                self.event("heartbeat", custom_mode=v[0], system_status=v[1], armed=v[2])
        elif typ == "STATUSTEXT":
            self.event("statustext", severity=m.severity, text=m.text)
        elif typ == "COMMAND_ACK":
            self.event("ack", command=m.command, result=m.result)
            if m.command == M.MAV_CMD_COMPONENT_ARM_DISARM and m.result == 0 and not self.pending_disarm:
                self.pending_disarm = True
                self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            elif m.command == M.MAV_CMD_COMPONENT_ARM_DISARM and self.pending_disarm:
                self.pending_disarm = False
        elif typ == "GPS_RAW_INT":
            v = (m.fix_type, m.satellites_visible)
            if self.changed("gps", v):
                self.event(
                    "gps_raw_int", fix_type=m.fix_type, sats=m.satellites_visible,
                    lat=m.lat, lon=m.lon, alt=m.alt, eph=m.eph, epv=m.epv,
                )  # fmt: skip
        elif typ == "GLOBAL_POSITION_INT":
            fields = ("lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg")
            zeros = tuple(getattr(m, f) == 0 for f in fields)
            if self.changed("gpi", zeros) or first:
                self.event("global_position_int", **{f: getattr(m, f) for f in fields})
        elif typ == "SYS_STATUS":
            v = (m.onboard_control_sensors_present, m.onboard_control_sensors_enabled,
                 m.onboard_control_sensors_health)  # fmt: skip
            old = self.last.get("sys")
            if self.changed("sys", v):
                diff = {}
                olds = old or (0, 0, 0)
                for name, new_v, old_v in zip(("present", "enabled", "health"), v, olds, strict=True):
                    if old is None:
                        diff[f"{name}_bits"] = _bits(new_v)
                    else:
                        if new_v & ~old_v:
                            diff[f"{name}+"] = _bits(new_v & ~old_v)
                        if old_v & ~new_v:
                            diff[f"{name}-"] = _bits(old_v & ~new_v)
                self.event("sys_status", present=hex(v[0]), enabled=hex(v[1]), health=hex(v[2]), **diff)
        elif typ == "EKF_STATUS_REPORT":
            if self.changed("ekf", m.flags):
                self.event("ekf_status_report", flags=hex(m.flags), names=_ekf_bits(m.flags))
        elif typ in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN") and first:
            self.event(typ.lower(), lat=m.latitude, lon=m.longitude, alt=m.altitude)
        elif typ == "LOCAL_POSITION_NED" and first:
            self.event("local_position_ned", x=m.x, y=m.y, z=m.z)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd: list[str] = []
    if "--" in argv:
        k = argv.index("--")
        argv, cmd = argv[:k], argv[k + 1 :]
    p = argparse.ArgumentParser(prog="python -m sitl.timeline", description=__doc__.split("\n")[0])
    p.add_argument("--listen", default="127.0.0.1:24650", help="HOST:PORT the vehicle sends to")
    p.add_argument("--duration", type=float, default=50.0, help="vehicle seconds to record")
    p.add_argument("--mode", choices=sorted(MODES), default="guided", help="mode to arm in")
    p.add_argument("--arm-every", type=float, default=5.0, help="vehicle seconds between arm attempts")
    p.add_argument("--out", default="-", help="JSON lines file (default stdout)")
    p.add_argument("--cwd", default=None, help="working directory for the command")
    p.add_argument("--wall-timeout", type=float, default=600.0)
    a = p.parse_args(argv)
    out = sys.stdout if a.out == "-" else open(a.out, "w")  # noqa: SIM115
    conn = mavutil.mavlink_connection(f"udpin:{a.listen}", source_system=255, source_component=190)
    t0 = time.monotonic()
    proc = None
    if cmd:
        proc = subprocess.Popen(cmd, cwd=a.cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rec = Recorder(conn, out, MODES[a.mode], a.arm_every, t0)
    if proc is not None:
        rec.event("started", pid=proc.pid, cmd=" ".join(cmd))
    try:
        while rec.t < a.duration and time.monotonic() - t0 < a.wall_timeout:
            m = conn.recv_match(blocking=True, timeout=0.02)
            if m is not None:
                rec.note(m)
            rec.send_periodic()
    finally:
        rec.event("end")
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        conn.close()
        if out is not sys.stdout:
            out.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
