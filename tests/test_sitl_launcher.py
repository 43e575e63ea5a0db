"""The launcher as a user (or the ground station's ``demo``) runs it: a real subprocess.

It prints one parseable line per vehicle, serves each vehicle on its ports, sends telemetry to
the out address (nobody listening is fine), stops cleanly on SIGTERM with exit code 0, and
refuses bad options with one line that names the option.
"""

from __future__ import annotations

import math
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from test_sitl_mavlink_helpers import Client, M

LINE = re.compile(
    r"^SITL vehicle sysid=(?P<sysid>\d+) flavour=(?P<flavour>\w+) listen=(?P<listen>\S+) "
    r"out=(?P<out>\S+) out_src=(?P<out_src>\S+) home=(?P<lat>[-\d.]+),(?P<lon>[-\d.]+),(?P<alt>[-\d.]+)$"
)


def _start(*args: str, entry: tuple[str, ...] = ("-m", "sitl")) -> tuple[subprocess.Popen, list[dict]]:
    """Start the launcher; return it and its parsed vehicle lines once it printed 'SITL ready'."""
    proc = subprocess.Popen(
        [sys.executable, *entry, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:  # a thread: readline on a pipe cannot time out by itself
        for line in proc.stdout:
            lines.put(line.rstrip("\n"))
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    vehicles = []
    try:
        while True:
            try:
                line = lines.get(timeout=20.0)
            except queue.Empty:
                raise AssertionError("no 'SITL ready' line within 20 s") from None
            if line is None:
                proc.wait(5.0)
                raise AssertionError(f"launcher exited {proc.returncode}: {proc.stderr.read()}")
            if line.startswith("SITL ready"):
                return proc, vehicles
            m = LINE.match(line)
            assert m, f"unparseable launcher line: {line!r}"
            vehicles.append(m.groupdict())
    except BaseException:
        proc.kill()
        proc.wait()
        raise


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=10.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return proc.returncode, err


def _port(addr: str) -> int:
    return int(addr.rsplit(":", 1)[1])


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("entry", [("-m", "sitl"), ("-m", "gcs_formation.cli", "sitl")])
def test_launcher_prints_vehicles_serves_them_and_exits_0_on_sigterm(entry):
    nobody = _free_udp_port()  # telemetry goes there and nobody listens
    proc, vehicles = _start(
        "--count", "2", "--base-port", "0", "--out-base", str(nobody), "--speedup", "10",
        "--ready-delay", "0.5", entry=entry,
    )  # fmt: skip
    try:
        assert [v["sysid"] for v in vehicles] == ["1", "2"]
        assert [v["out"] for v in vehicles] == [f"127.0.0.1:{nobody}", f"127.0.0.1:{nobody + 10}"]
        assert all(v["flavour"] == "ardupilot" for v in vehicles)
        # Homes 5 m apart toward east by default.
        lon0, lon1 = float(vehicles[0]["lon"]), float(vehicles[1]["lon"])
        east_m = (lon1 - lon0) * math.pi / 180 * 6378137.0 * math.cos(math.radians(float(vehicles[0]["lat"])))
        assert abs(east_m - 5.0) < 0.05
        with Client(_port(vehicles[1]["listen"]), target=2) as c:
            assert c.wait_type("HEARTBEAT").get_srcSystem() == 2
            c.wait_armable()
            assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
            st = c.wait_type("SYSTEM_TIME")
            assert st.time_boot_ms > 500 and st.time_unix_usec > 1_600_000_000 * 10**6
    finally:
        code, err = _stop(proc)
    assert code == 0, err
    assert "sitl: vehicle 2: rx" in err
    sent = [int(x) for x in re.findall(r"tx (\d+) datagrams", err)]
    assert len(sent) == 2 and min(sent) > 10  # it kept sending to nobody, and that was fine


def test_vehicle_sends_to_the_out_base_and_answers_there_and_ctrl_c_exits_0():
    with Client(0, device="udpin:127.0.0.1:0") as gcs:
        port = gcs.conn.port.getsockname()[1]
        proc, vehicles = _start(
            "--count", "1", "--base-port", "0", "--out-base", str(port), "--speedup", "10"
        )
        try:
            assert vehicles[0]["out"] == f"127.0.0.1:{port}"
            hb = gcs.wait_type("HEARTBEAT")
            assert hb.get_srcSystem() == 1
            assert {a[1] for a in gcs.conn.clients} == {_port(vehicles[0]["out_src"])}
            # udpin replies to the telemetry's source: the vehicle's out socket answers.
            assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
            gcs.wait_type("AUTOPILOT_VERSION")
        finally:
            code, err = _stop(proc, signal.SIGINT)  # Ctrl-C
        assert code == 0, err
        assert "Traceback" not in err and "sitl: vehicle 1: rx" in err


def test_gcs_option_sends_every_vehicle_to_one_address_with_explicit_homes():
    with Client(0, device="udpin:127.0.0.1:0") as gcs:
        port = gcs.conn.port.getsockname()[1]
        proc, vehicles = _start(
            "--flavour", "px4", "--homes", "47.3977,8.5456,488;47.3978,8.5456,489",
            "--gcs", f"127.0.0.1:{port}", "--base-port", "0", "--speedup", "10",
        )  # fmt: skip
        try:
            assert len(vehicles) == 2 and all(v["out"] == f"127.0.0.1:{port}" for v in vehicles)
            assert (vehicles[1]["lat"], vehicles[1]["alt"]) == ("47.3978000", "489.000")
            seen = set()
            deadline = time.monotonic() + 5.0
            while seen != {1, 2} and time.monotonic() < deadline:
                m = gcs.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                if m is not None:
                    assert m.autopilot == M.MAV_AUTOPILOT_PX4
                    seen.add(m.get_srcSystem())
            assert seen == {1, 2}
        finally:
            code, _ = _stop(proc)
        assert code == 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--count", "0"], "--count"),
        (["--home", "91,0,0"], "--home"),
        (["--home", "1,2"], "--home"),
        (["--homes", "1,2,3;4,5,6", "--count", "3"], "--count 3 but --homes lists 2"),
        (["--speedup", "0"], "--speedup"),
        (["--ready-delay", "nan"], "--ready-delay"),
        (["--gcs", "127.0.0.1"], "--gcs"),
        (["--base-port", "65535", "--count", "3"], "--base-port"),
        (["--count", "2", "--base-port", "16600", "--out-base", "16601"], "port 16601 would be both"),
        (["--count", "2", "--base-port", "16600", "--gcs", "0.0.0.0:16601"], "--gcs 0.0.0.0:16601: port"),
    ],
)
def test_bad_options_fail_with_one_line_naming_the_option(args, needle):
    r = subprocess.run(
        [sys.executable, "-m", "sitl", "--base-port", "0", "--out-base", "0", *args],
        capture_output=True, text=True, timeout=20,
    )  # fmt: skip
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert r.stdout == ""


@pytest.mark.parametrize("entry", [("-m", "sitl"), ("-m", "gcs_formation.cli", "sitl")])
def test_southern_and_western_coordinates_as_typed_after_a_space(entry):
    # argparse alone takes "-35.36,..." for an option: `--home -35.36,...` failed, only `--home=` worked.
    proc, vehicles = _start(
        "--count", "1", "--base-port", "0", "--out-base", "0", "--home", "-35.36,-149.17,584", entry=entry
    )
    _stop(proc)
    v = vehicles[0]
    assert (v["lat"], v["lon"], v["alt"]) == ("-35.3600000", "-149.1700000", "584.000")
    proc, vehicles = _start(
        "--base-port", "0", "--out-base", "0", "--homes", "-35.36,149.17,584;-35.37,149.17,585", entry=entry
    )
    _stop(proc)
    expected = [("-35.3600000", "584.000"), ("-35.3700000", "585.000")]
    assert [(v["lat"], v["alt"]) for v in vehicles] == expected


def test_attach_coordinate_values_only_touches_coordinate_values():
    from sitl.launcher import attach_coordinate_values as attach

    assert attach(["--home", "-35.3,149.1,584", "--count", "2"]) == ["--home=-35.3,149.1,584", "--count", "2"]
    assert attach(["--homes", "-.5,1,2;3,4,5"]) == ["--homes=-.5,1,2;3,4,5"]
    assert attach(["--home", "35.3,149.1,584"]) == ["--home", "35.3,149.1,584"]  # argparse handles these
    assert attach(["--home", "--count", "2"]) == ["--home", "--count", "2"]  # a missing value stays missing
    assert attach(["--speedup", "-1", "--home"]) == ["--speedup", "-1", "--home"]
    assert attach(["--", "--home", "-1,2,3"]) == ["--", "--home", "-1,2,3"]
