"""MAVLink 2 signing in the emulator, as ArduPilot does it (sitl.signing, GCS_Signing.cpp).

The emulator runs as a subprocess (``python -m sitl``, speed-up 5) on real UDP sockets on
127.0.0.1; the clients are plain pymavlink codecs on their own sockets, so every frame they
send and receive is bytes on the wire. A ground station ("gcs") sits on the vehicle's fixed out
address (``--out-base``, an ephemeral port): it hears all telemetry, whoever else talks, and
its commands come back on that link. The other clients talk to the listen port. Signatures on
the vehicle's frames are checked here with hashlib, independently of the emulator and of
pymavlink's signing code; the drop counters come from the emulator's exit line on stderr.
MAVProxy (a test dependency) sets a key by passphrase and a fresh MAVProxy drives the vehicle
with it.
"""

from __future__ import annotations

import hashlib
import queue
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from itertools import pairwise
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as M
from test_sitl_mavproxy import MavProxyProcess

from sitl.autopilot import Autopilot
from sitl.flavours import make_flavour
from sitl.frames import Geodetic
from sitl.launcher import main as sitl_main
from sitl.signing import SIGNING_KEY_MAGIC, Signing

ROOT = Path(__file__).resolve().parents[1]
SPEEDUP = 5.0
KEY = hashlib.sha256(b"emulator signing test").digest()
WRONG_KEY = hashlib.sha256(b"somebody else's key").digest()
PASSPHRASE = "formation-signing-test"
PASS_KEY = hashlib.sha256(PASSPHRASE.encode("ascii")).digest()  # MAVProxy's passphrase_to_key
EPOCH_2015 = 1420070400
MINUTE = 60 * 100_000  # signing timestamps: 10 us units
STABILIZE, GUIDED, LOITER, LAND = 0, 4, 5, 9
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
FORCE = 21196


def now_ts() -> int:
    """A signing timestamp from the wall clock (10 us units since 2015), as clients make them."""
    return int((time.time() - EPOCH_2015) * 100_000)


def signature(m) -> tuple[int, int] | None:
    """(link id, timestamp) of a signed frame, None if unsigned."""
    b = bytes(m.get_msgbuf())
    if b[0] != 0xFD or not b[2] & 0x01:
        return None
    return b[-13], int.from_bytes(b[-12:-6], "little")


def signed_with(m, key: bytes) -> bool:
    b = bytes(m.get_msgbuf())
    return signature(m) is not None and hashlib.sha256(key + b[:-6]).digest()[:6] == b[-6:]


class Sitl:
    """``python -m sitl --count 1`` on ephemeral ports, telemetry to ``out_port``; ``stop()``
    ends it (SIGTERM, by its PID) and returns its counters line as a dict."""

    def __init__(self, out_port: int, *extra: str) -> None:
        self.args = [
            sys.executable, "-m", "sitl", "--count", "1", "--speedup", f"{SPEEDUP:g}", "--ready-delay", "1",
            "--base-port", "0", "--out-base", str(out_port), *extra,
        ]  # fmt: skip
        self.proc: subprocess.Popen | None = None
        self.stderr = ""

    def __enter__(self) -> Sitl:
        self.proc = subprocess.Popen(
            self.args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(x) for x in self.proc.stdout], daemon=True).start()
        while True:
            line = lines.get(timeout=15)
            if line.startswith("SITL vehicle"):
                f = dict(re.findall(r"(\w+)=(\S+)", line))
                host, port = f["listen"].rsplit(":", 1)
                self.listen = (host, int(port))
                host, port = f["out_src"].rsplit(":", 1)
                self.out_src = (host, int(port))
            if line.startswith("SITL ready"):
                return self

    def stop(self) -> dict[str, str]:
        p = self.proc
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                _, self.stderr = p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
                raise
        line = next(x for x in self.stderr.splitlines() if x.startswith("sitl: vehicle 1: rx"))
        return {k: v.rstrip(",") for k, v in re.findall(r"(\w+)=(\S+)", line)}

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.stop()


class Gcs:
    """A pymavlink codec on its own UDP socket: ``send`` packs (signed while ``key`` is set) and
    sends to ``dest``; ``wait`` parses what arrives (signing off: signed frames parse too)."""

    def __init__(self, dest=None, *, link_id: int = 0, sysid: int = 255, compid: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.dest = dest
        self.tx = M.MAVLink(None, sysid, compid)
        self.tx.signing.link_id = link_id
        self.rx = M.MAVLink(None)
        self.rx.robust_parsing = True

    def sign(self, key: bytes | None, timestamp: int | None = None) -> None:
        s = self.tx.signing
        s.secret_key, s.sign_outgoing = key, key is not None
        s.timestamp = now_ts() if timestamp is None else timestamp

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> bytes:
        b = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) & 0xFF
        self.sock.sendto(b, self.dest)
        return b

    def send_raw(self, b: bytes) -> None:
        self.sock.sendto(b, self.dest)

    def command(self, cmd: int, *p: float):
        p = [*p, *[0.0] * (7 - len(p))]
        return self.send(self.tx.command_long_encode(1, 1, cmd, 0, *p))

    def set_mode(self, mode: int):
        return self.command(M.MAV_CMD_DO_SET_MODE, 1, mode)

    def arm(self, arm: bool = True):
        return self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1 if arm else 0, FORCE)

    def setup_signing(self, key: bytes, timestamp: int):
        return self.send(self.tx.setup_signing_encode(1, 1, list(key), timestamp))

    def velocity_north(self, v: float):
        return self.send(
            self.tx.set_position_target_local_ned_encode(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, v, 0, 0, 0, 0, 0, 0, 0
            )
        )

    def messages(self, timeout_s: float):
        """Every vehicle message arriving within ``timeout_s`` (wall), as a generator."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                return
            for m in self.rx.parse_buffer(data) or []:
                if m.get_srcSystem() == 1 and m.get_type() != "BAD_DATA":
                    yield m

    def wait(self, mtype: str, pred=lambda m: True, timeout_s: float = 5.0):
        for m in self.messages(timeout_s):
            if m.get_type() == mtype and pred(m):
                return m
        raise AssertionError(f"no {mtype} matching within {timeout_s} s")

    def ack(self, cmd: int, timeout_s: float = 5.0):
        return self.wait("COMMAND_ACK", lambda a: a.command == cmd, timeout_s)

    def no_ack(self, timeout_s: float) -> None:
        acks = [m for m in self.messages(timeout_s) if m.get_type() == "COMMAND_ACK"]
        assert not acks, acks

    def heartbeat(self, timeout_s: float = 5.0):
        return self.wait("HEARTBEAT", timeout_s=timeout_s)

    def __enter__(self) -> Gcs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _wait_armable(g: Gcs) -> None:
    g.wait("SYS_STATUS", lambda s: s.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)


def _signed_from_now_on(g: Gcs, key: bytes, window_s: float = 1.0) -> list:
    """The vehicle's frames from the first signed one on, for ``window_s``: all signed with ``key``."""
    first = g.wait("HEARTBEAT", lambda m: signature(m) is not None)
    frames = [first, *g.messages(window_s)]
    assert all(signed_with(m, key) for m in frames), [m.get_type() for m in frames if not signed_with(m, key)]
    return frames


# --- in-process: the check itself and the launcher's option ---------------------------------------


def _frame(key: bytes | None, link_id: int, ts: int, sysid: int = 255) -> bytes:
    mav = M.MAVLink(None, sysid, 190)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.link_id, mav.signing.timestamp = link_id, ts
    return mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0).pack(mav)


def test_the_check_takes_the_signature_before_the_timestamp_and_counts_each_reason():
    """mavlink_signature_check's order: a forged frame with a far-future timestamp is a bad
    signature and moves nothing (pymavlink's check_signature records the timestamp first, and
    the genuine stream would be "old" after it); replays, stale new streams, unsigned frames
    (but RADIO_STATUS) and a 17th stream are refused."""
    s = Signing()
    t0 = now_ts()
    s.setup(KEY, t0)
    assert s.timestamp == t0 + MINUTE  # load_signing_key: stored + 60 s
    cid = M.MAVLINK_MSG_ID_COMMAND_LONG
    assert s.check(_frame(WRONG_KEY, 0, t0 + 100 * MINUTE), cid, 255, 190) == "rx_bad_signature"
    assert s.streams == {} and s.timestamp == t0 + MINUTE
    genuine = _frame(KEY, 0, t0 + 1)
    assert s.check(genuine, cid, 255, 190) is None
    assert s.check(genuine, cid, 255, 190) == "rx_replayed"
    assert s.check(_frame(KEY, 0, t0 + 2), cid, 255, 190) is None
    assert s.check(_frame(KEY, 1, t0 - 2 * MINUTE), cid, 255, 190) == "rx_stale"  # a new stream, old
    assert s.check(_frame(None, 0, 0), cid, 255, 190) == "rx_unsigned"
    radio = M.MAVLink(None, 255, 190)
    rs = radio.radio_status_encode(200, 200, 100, 10, 10, 0, 0).pack(radio)
    assert s.check(rs, M.MAVLINK_MSG_ID_RADIO_STATUS, 255, 190) is None
    s.check(_frame(KEY, 5, t0 + 10 * MINUTE), cid, 255, 190)
    assert s.timestamp == t0 + 10 * MINUTE  # never behind the last genuine frame
    for i in range(len(s.streams), 16):
        assert s.check(_frame(KEY, 100 + i, t0 + 10 * MINUTE), cid, 255, 190) is None
    assert s.check(_frame(KEY, 99, t0 + 10 * MINUTE), cid, 255, 190) == "rx_signing_streams_full"
    s.setup(bytes(32), 0)
    assert not s.active and s.check(_frame(None, 0, 0), cid, 255, 190) is None
    assert s.timestamp == t0 + 10 * MINUTE  # forward only


def test_setup_signing_is_ignored_by_the_px4_flavour():
    """This PX4 has no MAVLink signing (no SETUP_SIGNING handler in its mavlink module)."""
    ap = Autopilot(1, make_flavour("px4"), Geodetic(-35.36, 149.17, 584.0))
    codec = M.MAVLink(None, 255, 190)
    assert ap.handle(codec.setup_signing_encode(1, 1, list(KEY), now_ts()), None) == []
    assert not ap.signing.active and ap.counters.rx_unhandled == 1


def test_signing_key_file_options_and_a_damaged_key_file_are_refused(tmp_path, capsys):
    base = ["--count", "2", "--base-port", "0", "--out-base", "0"]
    assert sitl_main([*base, "--signing-key-file", str(tmp_path / "one.key")]) == 2
    assert "one file holds one vehicle's key, but --count is 2" in capsys.readouterr().err
    assert sitl_main([*base, "--flavour", "px4", "--signing-key-file", str(tmp_path)]) == 2
    assert "--signing-key-file needs --flavour ardupilot" in capsys.readouterr().err
    (tmp_path / "signing-key-1.bin").write_bytes(b"not a key")
    assert sitl_main([*base, "--signing-key-file", str(tmp_path)]) == 2
    assert "signing-key-1.bin: 9 bytes, expected 44" in capsys.readouterr().err


# --- on the wire -------------------------------------------------------------------------------------


def test_setup_signing_is_refused_while_armed_taken_disarmed_then_every_frame_is_signed():
    with Gcs() as g, Sitl(g.port) as sitl:
        g.dest = sitl.out_src
        assert signature(g.heartbeat()) is None  # no key yet: unsigned
        _wait_armable(g)
        g.arm()
        assert g.ack(M.MAV_CMD_COMPONENT_ARM_DISARM).result == M.MAV_RESULT_ACCEPTED
        g.setup_signing(KEY, now_ts())
        st = g.wait("STATUSTEXT", lambda t: "signing" in t.text)
        assert st.text == "ERROR: Won't setup signing when armed" and st.severity == M.MAV_SEVERITY_WARNING
        hb = g.heartbeat()
        assert signature(hb) is None and hb.base_mode & ARMED  # nothing changed
        g.arm(False)  # unsigned, and obeyed: still no key
        assert g.ack(M.MAV_CMD_COMPONENT_ARM_DISARM).result == M.MAV_RESULT_ACCEPTED

        t0 = now_ts()
        g.setup_signing(KEY, t0)  # no ack exists for SETUP_SIGNING
        frames = _signed_from_now_on(g, KEY)
        sigs = [signature(m) for m in frames]
        assert {link for link, _ in sigs} == {0}  # the out link's id
        stamps = [ts for _, ts in sigs]
        assert all(b > a for a, b in pairwise(stamps))
        assert stamps[0] >= t0 + MINUTE  # ArduPilot: the initial timestamp + 1 minute

        g.set_mode(GUIDED)  # unsigned: dropped
        g.no_ack(1.0)
        g.sign(KEY)
        g.set_mode(GUIDED)
        ack = g.ack(M.MAV_CMD_DO_SET_MODE)
        assert ack.result == M.MAV_RESULT_ACCEPTED and signed_with(ack, KEY)

        g.setup_signing(bytes(32), 0)  # all zero: signing off (sent signed: it is still on)
        g.wait("HEARTBEAT", lambda m: signature(m) is None)
        g.sign(None)
        g.set_mode(LOITER)
        ack = g.ack(M.MAV_CMD_DO_SET_MODE)
        assert ack.result == M.MAV_RESULT_ACCEPTED and signature(ack) is None
        c = sitl.stop()
    assert c["signing"] == "off" and c["setups"] == "2" and c["refused"] == "1"
    assert (c["unsigned"], c["bad_signature"], c["replayed"], c["stale"]) == ("1", "0", "0", "0")


def test_with_a_key_unsigned_forged_replayed_and_stale_frames_are_ignored_and_genuine_ones_obeyed():
    with Gcs() as g, Gcs(link_id=5) as intruder, Sitl(g.port) as sitl:
        g.dest, intruder.dest = sitl.out_src, sitl.listen
        g.heartbeat()
        g.setup_signing(KEY, now_ts())
        _signed_from_now_on(g, KEY, 0.2)
        g.sign(KEY, now_ts())
        _wait_armable(g)
        sent = {"unsigned": 0, "bad_signature": 0}

        def attack(kind: str, *sends) -> None:
            intruder.sign(None if kind == "unsigned" else WRONG_KEY)
            for send in sends:
                send()
                sent[kind] += 1

        # Disarmed in STABILIZE: an unsigned or forged arm and mode change do nothing.
        for kind in sent:
            attack(kind, intruder.arm, lambda: intruder.set_mode(GUIDED))
        intruder.no_ack(0.6)
        g.no_ack(0.4)
        hb = g.heartbeat()
        assert hb.custom_mode == STABILIZE and not hb.base_mode & ARMED

        # The genuine station is obeyed: GUIDED, armed, 2 m up.
        g.set_mode(GUIDED)
        assert g.ack(M.MAV_CMD_DO_SET_MODE).result == M.MAV_RESULT_ACCEPTED
        g.arm()
        assert g.ack(M.MAV_CMD_COMPONENT_ARM_DISARM).result == M.MAV_RESULT_ACCEPTED
        g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
        assert g.ack(M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_ACCEPTED
        g.wait("GLOBAL_POSITION_INT", lambda p: p.relative_alt > 1950, timeout_s=10.0)
        g.wait("LOCAL_POSITION_NED", lambda p: abs(p.vz) < 0.02, timeout_s=10.0)

        # Hovering: unsigned and forged setpoints, LAND and a forced disarm do nothing.
        for kind in sent:
            attack(
                kind, *[lambda: intruder.velocity_north(5.0)] * 5, lambda: intruder.set_mode(LAND),
                lambda: intruder.arm(False),
            )  # fmt: skip
        intruder.no_ack(0.6)
        for m in g.messages(0.6):
            assert m.get_type() != "COMMAND_ACK"
            if m.get_type() == "LOCAL_POSITION_NED":
                assert abs(m.x) < 0.05 and abs(m.vx) < 0.05, (m.x, m.vx)
        hb = g.heartbeat()
        assert hb.custom_mode == GUIDED and hb.base_mode & ARMED

        # A captured genuine frame, replayed: ignored.
        loiter = g.set_mode(LOITER)
        assert g.ack(M.MAV_CMD_DO_SET_MODE).result == M.MAV_RESULT_ACCEPTED
        g.set_mode(GUIDED)
        assert g.ack(M.MAV_CMD_DO_SET_MODE).result == M.MAV_RESULT_ACCEPTED
        intruder.send_raw(loiter)
        # A new stream with the right key but two minutes behind the vehicle's clock: stale.
        with Gcs(sitl.listen, link_id=9) as late:
            late.sign(KEY, now_ts() - 2 * MINUTE)
            late.set_mode(LAND)
            late.no_ack(0.6)
        g.no_ack(0.4)
        assert g.heartbeat().custom_mode == GUIDED

        # A third client with the key, on the listen port: obeyed, its ack signed.
        with Gcs(sitl.listen, link_id=3) as third:
            third.sign(KEY)
            third.set_mode(LAND)
            ack = third.ack(M.MAV_CMD_DO_SET_MODE)
            assert ack.result == M.MAV_RESULT_ACCEPTED and signed_with(ack, KEY)
            assert signature(ack)[0] == 1  # the listen link's id
        assert g.heartbeat().custom_mode == LAND
        c = sitl.stop()
    assert c["signing"] == "on" and c["setups"] == "1"
    assert c["unsigned"] == str(sent["unsigned"]) and c["bad_signature"] == str(sent["bad_signature"])
    assert (c["replayed"], c["stale"]) == ("1", "1")
    assert (c["ok"], c["rejected"], c["ignored"]) == ("0", "0", "0")  # no setpoint reached the autopilot


def _mavproxy(port: int, state: Path) -> MavProxyProcess:
    mp = MavProxyProcess(port, state)
    mp.args = [
        a if not a.startswith("--default-modules=") else "--default-modules=signing,mode,arm" for a in mp.args
    ]
    return mp


def _key_file(path: Path) -> tuple[bytes, int]:
    magic, ts, key = struct.unpack("<IQ32s", path.read_bytes())
    assert magic == SIGNING_KEY_MAGIC
    return key, ts


def test_mavproxy_signing_setup_then_a_fresh_mavproxy_with_the_key_drives_it_and_a_restart_keeps_it(tmp_path):
    keys = tmp_path / "keys"
    key_file = keys / "signing-key-1.bin"
    (tmp_path / "mp1").mkdir()
    (tmp_path / "mp2").mkdir()
    with Gcs() as g:
        with Sitl(g.port, "--signing-key-file", f"{keys}/") as sitl:
            g.dest = sitl.out_src
            assert signature(g.heartbeat()) is None and not key_file.exists()
            with _mavproxy(sitl.listen[1], tmp_path / "mp1") as mp:
                mp.wait_line(r"Detected vehicle 1:1", 10.0)
                mark = mp.send(f"signing setup {PASSPHRASE}")
                mp.wait_line(r"Setup signing key", 5.0, mark)
                _signed_from_now_on(g, PASS_KEY, 0.2)
            key, t_setup = _key_file(key_file)
            assert key == PASS_KEY

            with _mavproxy(sitl.listen[1], tmp_path / "mp2") as mp:
                mp.send(f"signing key {PASSPHRASE}")
                mp.wait_line(r"Detected vehicle 1:1", 10.0)
                mp.send("mode GUIDED")
                g.wait("HEARTBEAT", lambda h: h.custom_mode == GUIDED)
                mark = mp.send("arm throttle")
                g.wait("HEARTBEAT", lambda h: h.base_mode & ARMED)
                mp.wait_line(r"COMPONENT_ARM_DISARM: ACCEPTED", 5.0, mark)
                mp.send("disarm")
                g.wait("HEARTBEAT", lambda h: not h.base_mode & ARMED)
            sitl.stop()
        _, t_saved = _key_file(key_file)
        assert t_saved > t_setup  # the timestamp saved on exit

    with Gcs() as g, Sitl(g.port, "--signing-key-file", f"{keys}/") as sitl:  # a new socket: nothing queued
        assert "signing with the key in" in sitl.proc.stderr.readline()
        g.dest = sitl.out_src
        hb = g.heartbeat()
        assert signed_with(hb, PASS_KEY) and signature(hb)[1] >= t_saved + MINUTE
        g.set_mode(GUIDED)  # unsigned: ignored
        g.no_ack(0.6)
        # The vehicle's clock is now ahead of the wall clock (saved + 60 s, twice): a client
        # that signs from the wall clock is a stale new stream until it has heard a newer
        # genuine timestamp and moved its own past it, as pymavlink and MAVProxy do.
        g.sign(PASS_KEY)
        g.set_mode(GUIDED)
        g.no_ack(0.6)
        g.sign(PASS_KEY, signature(g.heartbeat())[1])
        g.set_mode(GUIDED)
        assert g.ack(M.MAV_CMD_DO_SET_MODE).result == M.MAV_RESULT_ACCEPTED
        c = sitl.stop()
    assert c["signing"] == "on" and c["setups"] == "0"
    assert (c["unsigned"], c["stale"], c["bad_signature"], c["replayed"]) == ("1", "1", "0", "0")
