"""`gcs-formation arducopter-sitl` and `ArduCopterSitl` against a fake `arducopter` (no real binary).

The fake (`launcher_helpers.fake_autopilot`, written into tmp_path) records its argv, cwd and pid
in fake-argv.json in its working directory and sleeps until SIGTERM; FAKE_MODE_N=exitC or
=stubborn makes instance N misbehave.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from launcher_helpers import LauncherCli, fake_autopilot
from test_fly_helpers import PAPER, free_out_base, until

from gcs_formation.autopilots import ArduCopterSitl, SitlExitedEarly
from gcs_formation.autopilots.common import DEFAULT_HOME, attach_coordinate_values, mission_homes
from gcs_formation.cli import main as cli_main
from gcs_formation.errors import UserError
from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mission import load_mission

PAPER_START_ENU = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0]])  # paper.toml
FAKE = fake_autopilot(
    '[a[2:] for a in sys.argv if a.startswith("-I")][0]',
    """with open("fake-argv.json", "w") as f:
    json.dump({"argv": sys.argv, "cwd": os.getcwd(), "pid": os.getpid()}, f)""",
    "PANIC: fake failure of instance ",
)
LINE = re.compile(
    r"^ArduCopter SITL vehicle sysid=(?P<sysid>\d+) instance=(?P<instance>\d+) pid=(?P<pid>\d+) "
    r"home=(?P<home>\S+) out=(?P<out>\S+) workdir=(?P<workdir>\S+) log=(?P<log>\S+)$"
)


@pytest.fixture
def tree(tmp_path) -> Path:
    """An ArduPilot-like tree: ardupilot/build/sitl/bin/arducopter (the fake) + copter.parm."""
    root = tmp_path / "ardupilot"
    binary = root / "build" / "sitl" / "bin" / "arducopter"
    binary.parent.mkdir(parents=True)
    binary.write_text(FAKE)
    binary.chmod(0o755)
    parm = root / "Tools" / "autotest" / "default_params" / "copter.parm"
    parm.parent.mkdir(parents=True)
    parm.write_text("FRAME_CLASS 1\n")
    return root


def _binary(tree: Path) -> Path:
    return tree / "build" / "sitl" / "bin" / "arducopter"


def _parm(tree: Path) -> Path:
    return tree / "Tools" / "autotest" / "default_params" / "copter.parm"


def _records(workdirs) -> list[dict]:
    until(lambda: all((Path(w) / "fake-argv.json").exists() for w in workdirs), 10, "the fakes' argv files")
    time.sleep(0.05)  # written and closed
    return [json.loads((Path(w) / "fake-argv.json").read_text()) for w in workdirs]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _home_enu(home: str, origin=DEFAULT_HOME) -> np.ndarray:
    lat, lon, alt, heading = (float(v) for v in home.split(","))
    assert heading == 0.0
    return LocalTangentPlane(*origin).to_enu(lat, lon, alt)


def test_each_instance_runs_the_exact_command_line_at_its_start_position_in_its_own_workdir(tree, tmp_path):
    plan = mission_homes(load_mission(PAPER), 3)
    assert plan.origin == DEFAULT_HOME and plan.notes == []
    q = free_out_base()
    work = tmp_path / "run"
    sitl = ArduCopterSitl(_binary(tree), None, plan.homes, 2.0, work, q, 7)
    assert sitl.vehicles_arg == f"udpin:127.0.0.1:{q},udpin:127.0.0.1:{q + 10},udpin:127.0.0.1:{q + 20}"
    assert sitl.fly_command("configs/paper.toml") == (
        f"gcs-formation fly --vehicles {sitl.vehicles_arg} --mission configs/paper.toml"
    )
    with sitl:
        pids = list(sitl.pids)
        records = _records(sitl.workdirs)
        assert all(not _gone(p) for p in pids)
    for i, rec in enumerate(records):
        argv = rec["argv"]
        assert argv[9] == argv[argv.index("--home") + 1]
        assert argv == [
            str(_binary(tree)), "--model", "quad", "--speedup", "2", f"-I{7 + i}", "--sysid", str(i + 1),
            "--home", argv[9], "--defaults", str(_parm(tree)),
            "--serial0", f"udpclient:127.0.0.1:{q + 10 * i}", "--serial1", "none:", "--serial2", "none:",
        ]  # fmt: skip
        # The home, projected back with the frame fly builds, is the mission's start position.
        assert np.linalg.norm(_home_enu(argv[9]) - PAPER_START_ENU[i]) <= 1e-3
        assert rec["cwd"] == str(work.absolute() / str(i)) and rec["pid"] == pids[i]
        log = (work / str(i) / "arducopter.log").read_text()
        assert f"fake arducopter instance {7 + i} starting" in log and "fake stderr line" in log
        assert (work / str(i) / "got-sigterm").exists()  # stopped by SIGTERM to its PID
    assert sitl.group.returncodes == [0, 0, 0]
    assert all(_gone(p) for p in pids)


def test_the_world_origin_is_the_missions_origin_else_home_and_both_is_an_error(tmp_path):
    origin = (47.397742, 8.545594, 488.0)
    text = PAPER.read_text() + "\n[origin]\nlat_deg = {}\nlon_deg = {}\nalt_m = {}\n".format(*origin)
    mission_file = tmp_path / "with-origin.toml"
    mission_file.write_text(text)
    plan = mission_homes(load_mission(mission_file), 2)
    assert plan.origin == origin and len(plan.homes) == 2
    for h, x in zip(plan.homes, PAPER_START_ENU, strict=False):
        assert np.linalg.norm(LocalTangentPlane(*origin).to_enu(*h) - x) <= 1e-6
    with pytest.raises(UserError, match=r"--home: .*has an \[origin\]"):
        mission_homes(load_mission(mission_file), 3, (-35.0, 149.0, 584.0))
    home = (-35.36, 149.17, 584.0)
    plan = mission_homes(load_mission(PAPER), 3, home)
    assert plan.origin == home and plan.homes[0] == pytest.approx(home, abs=1e-8)


def test_a_mission_whose_r1_is_not_at_the_origin_says_fly_will_see_shifted_starts(tmp_path):
    shifted = tmp_path / "shifted.toml"
    shifted.write_text(PAPER.read_text().replace("r1_enu_m = [0.0, 0.0, 0.0]", "r1_enu_m = [1.0, 0.0, 0.0]"))
    plan = mission_homes(load_mission(shifted), 3)
    assert len(plan.notes) == 1 and "R1's home" in plan.notes[0] and "(1, 0, 0)" in plan.notes[0]


def test_stop_sigkills_an_instance_that_ignores_sigterm_after_the_grace_period(tree, tmp_path, monkeypatch):
    monkeypatch.setenv("FAKE_MODE_1", "stubborn")
    homes = mission_homes(load_mission(PAPER), 3).homes
    sitl = ArduCopterSitl(_binary(tree), None, homes, workdir=tmp_path / "run", out_base=free_out_base())
    sitl.group.stop_grace_s = 0.5
    sitl.start()
    _records(sitl.workdirs)
    pids = sitl.pids
    t0 = time.monotonic()
    codes = sitl.stop()
    assert codes == [0, -signal.SIGKILL, 0] and time.monotonic() - t0 < 3.0
    assert sitl.group.signalled == ["SIGTERM", "SIGKILL", "SIGTERM"]
    assert all(_gone(p) for p in pids)


def test_an_instance_that_exits_at_start_is_reported_with_its_log_and_the_others_are_stopped(
    tree, tmp_path, monkeypatch
):
    monkeypatch.setenv("FAKE_MODE_1", "exit3")
    homes = mission_homes(load_mission(PAPER), 3).homes
    sitl = ArduCopterSitl(_binary(tree), None, homes, workdir=tmp_path / "run", out_base=free_out_base())
    with pytest.raises(SitlExitedEarly) as info:
        sitl.start(settle_s=5.0)
    e = info.value
    assert e.label == "ArduCopter instance 1 (sysid 2)" and e.returncode == 3 and e.pid == sitl.pids[1]
    assert e.log_path == (tmp_path / "run" / "1" / "arducopter.log").absolute()
    assert "PANIC: fake failure of instance 1" in e.tail and "PANIC" in str(e) and "code 3" in str(e)
    assert all(_gone(p) for p in sitl.pids)  # start() stopped the others


def test_poll_reports_an_instance_that_exits_while_running(tree, tmp_path, monkeypatch):
    monkeypatch.setenv("FAKE_MODE_2", "exit7")
    monkeypatch.setenv("FAKE_EXIT_AFTER", "0.5")
    homes = mission_homes(load_mission(PAPER), 3).homes
    sitl = ArduCopterSitl(_binary(tree), None, homes, workdir=tmp_path / "run", out_base=free_out_base())
    with sitl:
        sitl.poll()  # all running
        deadline = time.monotonic() + 10
        while True:
            try:
                sitl.poll()
            except SitlExitedEarly as e:
                assert e.label == "ArduCopter instance 2 (sysid 3)" and e.returncode == 7
                assert "PANIC: fake failure of instance 2" in e.tail
                break
            assert time.monotonic() < deadline, "poll() never reported the exit"
            time.sleep(0.05)
    assert [c for c in sitl.group.returncodes] == [0, 0, 7]


class _Cli(LauncherCli):
    """`python -m gcs_formation.cli arducopter-sitl ...` as a user runs it; stdout read line by line."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        super().__init__("arducopter-sitl", *args, env=env)

    def until_fly_line(self) -> tuple[list[dict], str, str]:
        """(vehicle lines, ready line, fly command line)."""
        vehicles, ready = [], ""
        while True:
            line = self.next_line()
            if line.startswith("ArduCopter SITL fly command: "):
                return vehicles, ready, line.removeprefix("ArduCopter SITL fly command: ")
            if line.startswith("ArduCopter SITL ready"):
                ready = line
                continue
            m = LINE.match(line)
            assert m, f"unparseable line {line!r}"
            vehicles.append(m.groupdict())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_command_prints_a_line_per_instance_runs_until_a_signal_and_stops_each_by_pid(tree, tmp_path, sig):
    q = free_out_base()
    work = tmp_path / "run"
    # --home as typed (a southern latitude after a space); --defaults found next to the binary.
    cli = _Cli(
        "--binary", str(_binary(tree)), "--mission", str(PAPER), "--workdir", str(work),
        "--out-base", str(q), "--instance-base", "7", "--home", "-35.36,149.17,584",
    )  # fmt: skip
    try:
        vehicles, ready, fly = cli.until_fly_line()
        pids = [int(v["pid"]) for v in vehicles]
        records = _records([v["workdir"] for v in vehicles])
        assert all(not _gone(p) for p in pids)
    finally:
        cli.proc.send_signal(sig)
        code, err = cli.finish()
    assert code == 0, err
    assert [v["sysid"] for v in vehicles] == ["1", "2", "3"]
    assert [v["instance"] for v in vehicles] == ["7", "8", "9"]
    assert [v["out"] for v in vehicles] == [f"127.0.0.1:{q + 10 * i}" for i in range(3)]
    assert [v["workdir"] for v in vehicles] == [str(work.absolute() / str(i)) for i in range(3)]
    assert [v["log"] for v in vehicles] == [f"{work.absolute()}/{i}/arducopter.log" for i in range(3)]
    assert vehicles[0]["home"] == "-35.360000000,149.170000000,584.0000"
    assert ready.startswith("ArduCopter SITL ready count=3 speedup=1 instance_base=7 ")
    assert fly == (
        f"gcs-formation fly --vehicles udpin:127.0.0.1:{q},udpin:127.0.0.1:{q + 10},udpin:127.0.0.1:{q + 20} "
        f"--mission {PAPER}"
    )
    for i, (v, rec) in enumerate(zip(vehicles, records, strict=True)):
        assert rec["pid"] == pids[i] and rec["argv"][rec["argv"].index("--defaults") + 1] == str(_parm(tree))
        assert rec["argv"][rec["argv"].index("--home") + 1] == v["home"] + ",0"
        origin = (-35.36, 149.17, 584.0)
        assert np.linalg.norm(_home_enu(v["home"] + ",0", origin) - PAPER_START_ENU[i]) <= 1e-3
        assert (Path(v["workdir"]) / "got-sigterm").exists()
    assert all(_gone(p) for p in pids)
    assert err.count("stopped with SIGTERM (code 0)") == 3 and "Traceback" not in err


@pytest.mark.parametrize("after_s", [0.0, 2.0])  # during the start-up check, and later
def test_command_reports_an_instance_that_exits_by_itself_and_stops_the_others(tree, tmp_path, after_s):
    cli = _Cli(
        "--binary", str(_binary(tree)), "--mission", str(PAPER), "--workdir", str(tmp_path / "run"),
        "--out-base", str(free_out_base()), "--instance-base", "7",
        env={"FAKE_MODE_9": "exit3", "FAKE_EXIT_AFTER": str(after_s)},
    )  # fmt: skip
    code, err = cli.finish()
    assert code == 1, err
    assert "arducopter-sitl: error: ArduCopter instance 9 (sysid 3) exited by itself (code 3) " in err
    assert "PANIC: fake failure of instance 9" in err
    for i in (0, 1):  # the others: stopped by SIGTERM
        assert (tmp_path / "run" / str(i) / "got-sigterm").exists()
    assert err.count("stopped with SIGTERM (code 0)") == 2 and err.count("had exited by itself (code 3)") == 1
    assert "Traceback" not in err


def test_help_shows_the_usage():
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "arducopter-sitl", "--help"],
        capture_output=True, text=True, timeout=20,
    )  # fmt: skip
    assert r.returncode == 0
    assert "usage: gcs-formation arducopter-sitl [-h] --binary BINARY" in r.stdout
    assert "--instance-base" in r.stdout


def _bad_cases(tree: Path, tmp: Path) -> list[tuple[list[str], str]]:
    b, m = str(_binary(tree)), str(PAPER)
    plain = tmp / "plain"
    plain.write_text("#!/bin/sh\n")
    lone = tmp / "bin" / "arducopter"
    lone.parent.mkdir()
    shutil.copy(_binary(tree), lone)
    bad_mission = tmp / "bad.toml"
    bad_mission.write_text(PAPER.read_text().replace("end_s = 20.0", "end_s = -1.0"))
    with_origin = tmp / "origin.toml"
    with_origin.write_text(PAPER.read_text() + "\n[origin]\nlat_deg = 47.0\nlon_deg = 8.0\nalt_m = 488.0\n")
    return [
        (["--binary", str(tmp / "nope"), "--mission", m], f"--binary: no such file: '{tmp / 'nope'}'"),
        (["--binary", str(tmp), "--mission", m], "is a directory, not an executable"),
        (["--binary", str(plain), "--mission", m], "is not executable"),
        (["--binary", b, "--defaults", str(tmp / "none.parm"), "--mission", m], "--defaults: no such file"),
        (["--binary", str(lone), "--mission", m], "--defaults: not given, and no Tools/autotest/default_p"),
        (["--binary", b, "--mission", str(tmp / "missing.toml")], "missing.toml"),
        (["--binary", b, "--mission", str(bad_mission)], "end_s"),
        (["--binary", b, "--mission", m, "--home", "-35.36,149.17"], "--home: expected LAT,LON,ALT"),
        (["--binary", b, "--mission", m, "--home", "91,0,0"], "--home: latitude 91.0"),
        (["--binary", b, "--mission", str(with_origin), "--home", "1,2,3"], "has an [origin]"),
        (["--binary", b, "--mission", m, "--count", "4"], "--count: 4 not in 1..3"),
        (["--binary", b, "--mission", m, "--speedup", "0"], "--speedup"),
        (["--binary", b, "--mission", m, "--out-base", "65520"], "--out-base: 65520 (+10 x 2) not in 1.."),
        (["--binary", b, "--mission", m, "--instance-base", "254"], "--instance-base: 254 (+2)"),
        (  # instance 7's RC input port is 5501 + 70
            ["--binary", b, "--mission", m, "--out-base", "5551", "--instance-base", "7"],
            "port 5571 (where vehicle 3 sends) is also ArduPilot instance 7's RC input (UDP) port",
        ),
    ]


def test_bad_input_fails_with_one_line_exit_2_and_starts_nothing(tree, tmp_path, capsys):
    for args, needle in _bad_cases(tree, tmp_path):
        work = tmp_path / "run"
        assert cli_main(["arducopter-sitl", *args, "--workdir", str(work)]) == 2, args
        out, err = capsys.readouterr()
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("gcs-formation: error: "), (args, err)
        assert needle in lines[0], (args, lines[0])
        assert out == "" and not work.exists(), args


def test_coordinate_values_are_attached_as_in_the_bundled_sitl():
    from sitl.launcher import attach_coordinate_values as sitl_attach

    cases = [
        ["--home", "-35.3,149.1,584", "--count", "2"],
        ["--home", "-.5,1,2"],
        ["--home", "35.3,-149.1,584"],
        ["--home", "--count", "2"],
        ["--speedup", "-1", "--home"],
        ["--", "--home", "-1,2,3"],
        ["--homes", "-1,2,3;4,5,6"],
    ]
    expected = [
        ["--home=-35.3,149.1,584", "--count", "2"],
        ["--home=-.5,1,2"],
        ["--home", "35.3,-149.1,584"],
        ["--home", "--count", "2"],
        ["--speedup", "-1", "--home"],
        ["--", "--home", "-1,2,3"],
        ["--homes", "-1,2,3;4,5,6"],  # not an option of arducopter-sitl
    ]
    for argv, want in zip(cases, expected, strict=True):
        assert attach_coordinate_values(argv) == want
        assert sitl_attach(argv, ("--home",)) == want  # the two copies agree


def test_a_plan_of_several_formations_gets_an_instance_per_vehicle_at_its_start_position(tree, tmp_path):
    from gcs_formation.mission import load_flight_plan

    showcase = load_flight_plan(PAPER.parent / "showcase.toml")
    plan = mission_homes(showcase, None)  # the default count: every vehicle of every formation
    assert len(plan.homes) == 9 and plan.notes == []
    o = showcase.origin
    assert plan.origin == (o.lat_deg, o.lon_deg, o.alt_m)
    plane = LocalTangentPlane(*plan.origin)
    for (lat, lon, alt), p in zip(plan.homes, showcase.initial_positions_enu, strict=True):
        np.testing.assert_allclose(plane.to_enu(lat, lon, alt), p, atol=1e-6)
    q = free_out_base()
    sitl = ArduCopterSitl(_binary(tree), None, plan.homes, 1.0, tmp_path / "run", q, 0)
    assert sitl.vehicles_arg.count("udpin:") == 9
    with pytest.raises(UserError, match=r"--count: 10 not in 1\.\.9"):
        mission_homes(showcase, 10)
