"""`gcs-formation fly` input checks and preflight failures: one clear line, non-zero exit, nothing armed."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest
from test_fly_helpers import PAPER, ROOT, SitlProcess, Watcher, free_out_base

from gcs_formation import cli
from gcs_formation.mavlink.link import Link

GOOD3 = "udpin:127.0.0.1:0,udpin:127.0.0.1:0,udpin:127.0.0.1:0"


@pytest.fixture
def no_sockets(monkeypatch):
    """Fail the test if a link is opened: input errors must be found before any socket."""

    async def refuse(self):
        raise AssertionError(f"a socket was opened for {self.endpoint}")

    monkeypatch.setattr(Link, "open", refuse)


def _fly(capsys, *args: str) -> tuple[int, str]:
    code = cli.main(["fly", *args])
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("vehicles", "expected"),
    [
        ("udpin:127.0.0.1:14550,udpin:127.0.0.1:14560", "2 connection strings, need 3"),
        (
            "udpin:127.0.0.1:1,udpin:127.0.0.1:2,udpin:127.0.0.1:3,udpin:127.0.0.1:4",
            "4 connection strings, need 3",
        ),
        ("", "1 connection strings, need 3"),
        ("udpin:127.0.0.1:14550,serial:/dev/ttyUSB0,udpin:127.0.0.1:14570", "item 2"),
        ("udpin:127.0.0.1:14550,udpin:127.0.0.1:14560,udpin:127.0.0.1:99999", "port 99999 out of range"),
        ("udpin:127.0.0.1:14550,udpin:127.0.0.1,udpin:127.0.0.1:14570", "missing port"),
        ("udpin:127.0.0.1:14550,udpin:127.0.0.1:14550,udpin:127.0.0.1:14570", "repeats"),
        ("udpin:127.0.0.1:14550,,udpin:127.0.0.1:14570", "item 2"),
        ("udpout:999.1.1.1:14550,udpin:127.0.0.1:14560,udpin:127.0.0.1:14570", "not an IPv4 address"),
    ],
)
def test_bad_vehicles_give_one_clear_line_and_exit_2_before_any_socket(
    vehicles, expected, capsys, no_sockets
):
    code, err = _fly(capsys, "--vehicles", vehicles, "--mission", str(PAPER))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gcs-formation: error: ")
    assert expected in lines[0] and "--vehicles" in lines[0]


def test_the_mission_is_checked_first(tmp_path, capsys, no_sockets):
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("beta_deg = 90.0", "beta_deg = 190.0"))
    code, err = _fly(capsys, "--vehicles", "nonsense", "--mission", str(bad))
    assert code == 2
    assert "bad.toml" in err and "beta_deg" in err and "--vehicles" not in err


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("--rate", "0"), "--rate must be a positive number"),
        (("--rate", "2"), "too slow for the gains"),
        (("--rate", "nan"), "--rate must be a positive number"),
        (("--max-speed", "-1"), "--max-speed must be a positive number"),
        (("--connect-timeout", "0"), "--connect-timeout must be a positive number"),
    ],
)
def test_bad_rates_and_limits_are_refused(args, expected, capsys, no_sockets):
    code, err = _fly(capsys, "--vehicles", GOOD3, "--mission", str(PAPER), *args)
    assert code == 2 and expected in err


def _fly_process(vehicles: str, tmp_path, timeout_s: float) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "fly", "--vehicles", vehicles, "--mission", str(PAPER),
         "--log", str(tmp_path / "log"), "--connect-timeout", f"{timeout_s:g}"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    return r, time.monotonic() - t0


@pytest.mark.timeout(60)
def test_an_unreachable_vehicle_fails_preflight_within_the_timeout_and_nothing_arms(tmp_path):
    q = free_out_base()
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # bound, never answers (no ICMP either)
    silent.bind(("127.0.0.1", 0))
    dead = f"udpout:127.0.0.1:{silent.getsockname()[1]}"
    try:
        with SitlProcess(count=2, out_base=q) as sitl, Watcher(q, count=2) as watcher:
            r, wall = _fly_process(f"{sitl.udpout(0)},{sitl.udpout(1)},{dead}", tmp_path, 1.5)
            # 2 more simulated s (2 HEARTBEATs each at 1 Hz): an arming would show by then.
            watcher.wait_sim_time(watcher.sim_time_s((1, 2)) + 2.0, 10, "2 s more telemetry", (1, 2))
            views = dict(watcher.views)
    finally:
        silent.close()
    assert r.returncode == 4, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("gcs-formation: error: preflight: ")
    assert dead in last and "HEARTBEAT not seen within 1.5 s" in last and "nothing was armed" in last
    assert "R1" not in last and "R2" not in last  # only the vehicle that is missing is named
    assert wall < 1.5 + 8  # the timeout, plus starting Python
    assert all(v.armed is False and not v.armed_ever for v in views.values())


@pytest.mark.timeout(30)
def test_nobody_sending_to_a_listening_port_names_where_we_listen(tmp_path):
    r, _ = _fly_process(GOOD3, tmp_path, 1.0)
    assert r.returncode == 4
    last = r.stderr.strip().splitlines()[-1]
    assert "listening on 127.0.0.1:" in last and last.count("HEARTBEAT not seen") == 3
    assert last.endswith("nothing was armed")
