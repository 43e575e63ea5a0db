"""`gcs-formation px4-sitl` and `Px4Sitl` against a fake PX4 build (no real PX4).

The fake build (tmp_path) has what the launcher checks for: bin/px4, etc/init.d-posix/rcS and
the SIH quadrotor's airframe. Its bin/px4 is a fake (`launcher_helpers.fake_autopilot`): it
records its argv, cwd, pid, its PX4_* environment and whether it found a parameters.bson in
fake-record.json in its working directory, writes a parameters.bson and a dataman there (as PX4
does), and sleeps until SIGTERM; FAKE_MODE_N (N: its -i) =exitC or =stubborn makes instance N
misbehave.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from launcher_helpers import LauncherCli, fake_autopilot
from test_fly_helpers import PAPER, until

from gcs_formation.autopilots import Px4Sitl, SitlExitedEarly
from gcs_formation.autopilots import px4 as px4_mod
from gcs_formation.autopilots.common import mission_homes
from gcs_formation.autopilots.px4 import (
    DEFAULT_HOME,
    DEFAULT_HOME_NAME,
    check_instances,
    float32_bound_enu_m,
    float32_home,
)
from gcs_formation.cli import main as cli_main
from gcs_formation.errors import UserError
from gcs_formation.frames import LocalTangentPlane
from gcs_formation.mission import load_mission

PAPER_START_ENU = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0]])  # paper.toml
FAKE = fake_autopilot(
    'sys.argv[sys.argv.index("-i") + 1]',
    """rec = {
    "argv": sys.argv, "cwd": os.getcwd(), "pid": os.getpid(),
    "env": {k: v for k, v in os.environ.items() if k.startswith("PX4_")},
    "found": sorted(f for f in ("parameters.bson", "parameters_backup.bson", "dataman") if os.path.exists(f)),
}
with open("fake-record.json", "w") as f:
    json.dump(rec, f)
for name in ("parameters.bson", "dataman"):
    with open(name, "w") as f:
        f.write("written by the fake px4 instance " + inst)""",
    "ERROR [px4] fake failure of instance ",
)
OWN_PX4_VARS = {
    "PX4_SYS_AUTOSTART", "PX4_SIMULATOR", "PX4_SIM_MODEL", "PX4_HOME_LAT", "PX4_HOME_LON", "PX4_HOME_ALT",
    "PX4_PARAM_MAV_SYS_ID",
}  # fmt: skip


@pytest.fixture
def build(tmp_path) -> Path:
    """A PX4-like build directory: PX4-Autopilot/build/px4_sitl_default with the fake bin/px4."""
    b = tmp_path / "PX4-Autopilot" / "build" / "px4_sitl_default"
    (b / "bin").mkdir(parents=True)
    (b / "bin" / "px4").write_text(FAKE)
    (b / "bin" / "px4").chmod(0o755)
    airframes = b / "etc" / "init.d-posix" / "airframes"
    airframes.mkdir(parents=True)
    (b / "etc" / "init.d-posix" / "rcS").write_text("#!/bin/sh\n")
    (airframes / "10040_sihsim_quadx").write_text("#!/bin/sh\n")
    return b


@pytest.fixture(autouse=True)
def _no_inherited_px4_vars(monkeypatch):
    for k in list(os.environ):
        if k.startswith("PX4_") or k.startswith("FAKE_"):
            monkeypatch.delenv(k)


def free_instance_base(count: int = 3) -> int:
    """An instance base N in 100..240 that no px4 runs as and whose ports are free (real PX4
    instances on this machine use low numbers)."""
    rng = random.Random()
    for _ in range(100):
        n = rng.randrange(100, 240)
        try:
            check_instances(n, count)
        except UserError:
            continue
        return n
    raise AssertionError("no free PX4 instance base in 100..240")


def _tree(root: Path) -> dict[str, float]:
    return {str(p.relative_to(root)): p.stat().st_mtime for p in root.rglob("*")}


def _records(workdirs) -> list[dict]:
    until(lambda: all((Path(w) / "fake-record.json").exists() for w in workdirs), 10, "the fakes' records")
    time.sleep(0.05)  # written and closed
    return [json.loads((Path(w) / "fake-record.json").read_text()) for w in workdirs]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _home_enu(env: dict, origin=DEFAULT_HOME) -> np.ndarray:
    lat, lon, alt = (float(env[k]) for k in ("PX4_HOME_LAT", "PX4_HOME_LON", "PX4_HOME_ALT"))
    return LocalTangentPlane(*origin).to_enu(lat, lon, alt)


def test_float32_homes_are_what_px4_keeps_and_the_bound_is_half_a_float32_step():
    home = (47.397742, 8.545594, 488.0)
    used = float32_home(home)
    assert all(float(np.float32(u)) == u for u in used) and used[2] == 488.0
    assert used[0] != home[0]  # 47.397742 is no float32
    bound = float32_bound_enu_m(home)  # ~2^-19 deg of latitude, 2^-21 deg of longitude
    assert bound == pytest.approx(
        [2**-21 * 111319.5 * np.cos(np.radians(47.397742)), 2**-19 * 111133, 0], abs=2e-3
    )
    offset = LocalTangentPlane(*home).to_enu(*used)
    assert np.all(np.abs(offset) <= bound + 1e-9)
    # PX4's default home, in PX4's own float (SIH_LOC_LAT0 = 47.397742f): 0.016 m east, 0.136 m north.
    assert np.round(offset, 3).tolist() == [0.016, 0.136, 0.0]


def test_each_instance_runs_px4_in_its_own_run_directory_with_the_sih_environment(build, tmp_path):
    plan = mission_homes(load_mission(PAPER), 3, default_home=DEFAULT_HOME, default_name=DEFAULT_HOME_NAME)
    assert plan.origin == DEFAULT_HOME and plan.origin_source == "PX4's default home (Zurich)"
    n = free_instance_base()
    work = tmp_path / "run"
    before = _tree(build)
    sitl = Px4Sitl(build, plan.homes, 1.0, work, n)
    ports = [18570 + n + i for i in range(3)]
    assert sitl.vehicles_arg == ",".join(f"udpout:127.0.0.1:{p}" for p in ports)
    assert sitl.fly_command("configs/paper.toml") == (
        f"gcs-formation fly --vehicles {sitl.vehicles_arg} --mission configs/paper.toml"
    )
    assert sitl.stale == []
    with sitl:
        pids = list(sitl.pids)
        records = _records(sitl.workdirs)
        assert all(not _gone(p) for p in pids)
        line = sitl.vehicle_line(1)
    offsets = sitl.home_offsets_enu()
    bound = float32_bound_enu_m(DEFAULT_HOME)
    for i, rec in enumerate(records):
        wd = str(work.absolute() / str(i))
        assert rec["argv"] == [
            str(build / "bin" / "px4"),
            "-i",
            str(n + i),
            "-d",
            "-w",
            wd,
            str(build / "etc"),
        ]
        assert rec["cwd"] == wd and rec["pid"] == pids[i] and rec["found"] == []
        env = rec["env"]
        assert set(env) == OWN_PX4_VARS  # no PX4_SIM_SPEED_FACTOR at speed-up 1
        assert env["PX4_SYS_AUTOSTART"] == "10040" and env["PX4_SIMULATOR"] == "sihsim"
        assert env["PX4_SIM_MODEL"] == "sihsim_quadx" and env["PX4_PARAM_MAV_SYS_ID"] == str(i + 1)
        # The home is given as PX4 will keep it (float32, exactly) ...
        for k in ("PX4_HOME_LAT", "PX4_HOME_LON", "PX4_HOME_ALT"):
            assert float(np.float32(float(env[k]))) == float(env[k])
        # ... and, projected back with the frame fly builds, is the mission's start position
        # within the float32 quantisation, off by exactly the offset the launcher reports.
        enu = _home_enu(env)
        assert np.all(np.abs(enu - PAPER_START_ENU[i]) <= bound + 1e-6)
        assert np.allclose(enu - PAPER_START_ENU[i], offsets[i], atol=1e-6)
        log = (work / str(i) / "px4.log").read_text()
        assert f"fake px4 instance {n + i} starting" in log and "fake stderr line" in log
        assert (work / str(i) / "got-sigterm").exists()  # stopped by SIGTERM to its PID
    assert sitl.group.returncodes == [0, 0, 0]
    assert all(_gone(p) for p in pids)
    assert _tree(build) == before  # nothing written into the build tree
    assert f"sysid=2 instance={n + 1} pid={pids[1]} " in line and f"port=127.0.0.1:{ports[1]} " in line
    assert f"truth=127.0.0.1:{19451 + n}->127.0.0.1:{19411 + n} " in line


def test_fly_sees_the_paper_triangle_as_px4_keeps_it():
    homes = mission_homes(load_mission(PAPER), 3, default_home=DEFAULT_HOME).homes
    sitl = Px4Sitl.__new__(Px4Sitl)  # only the geometry: no build, no instance checks
    sitl.homes, sitl.homes_used, sitl.fly_origin = homes, [float32_home(h) for h in homes], None
    starts = sitl.fly_starts_enu()  # around R1's home as PX4 keeps it
    assert np.round(starts, 3).tolist() == [[0, 0, 0], [2.952, 0, 0], [0, 2.969, 0]]
    sitl.fly_origin = DEFAULT_HOME  # a mission whose [origin] is PX4's default home
    assert np.allclose(sitl.fly_starts_enu(), PAPER_START_ENU + sitl.home_offsets_enu(), atol=1e-6)


def test_every_start_has_fresh_parameters_in_a_reused_run_directory(build, tmp_path):
    homes = mission_homes(load_mission(PAPER), 3, default_home=DEFAULT_HOME).homes
    work = tmp_path / "run"
    with Px4Sitl(build, homes, workdir=work, instance_base=free_instance_base()) as first:
        _records(first.workdirs)
    (work / "1" / "parameters_backup.bson").write_text("stale backup")
    for wd in first.workdirs:
        (wd / "fake-record.json").unlink()
    again = Px4Sitl(build, homes, workdir=work, instance_base=free_instance_base())
    names = sorted((p.parent.name, p.name) for p in again.stale)
    assert names == sorted(
        [(str(i), f) for i in range(3) for f in ("parameters.bson", "dataman")]
        + [("1", "parameters_backup.bson")]
    )
    assert (work / "0" / "parameters.bson").exists()  # listed, not removed before start()
    with again:
        records = _records(again.workdirs)
    assert [r["found"] for r in records] == [[], [], []]  # the stale files were gone at its start
    assert (work / "0" / "px4.log").read_text().count("fake px4 instance") == 1  # a new log


def test_own_variables_replace_inherited_ones_and_a_users_px4_params_pass_through(build, tmp_path):
    homes = mission_homes(load_mission(PAPER), 1, default_home=DEFAULT_HOME).homes
    env = {
        **os.environ, "PX4_SIM_MODEL": "gz_x500", "PX4_SIM_SPEED_FACTOR": "9", "PX4_HOME_LAT": "1",
        "PX4_PARAM_MPC_XY_VEL_MAX": "5",
    }  # fmt: skip
    sitl = Px4Sitl(
        build, homes, 2.0, tmp_path / "run", free_instance_base(1), params={"COM_RC_IN_MODE": 1}, env=env
    )
    with sitl:
        (rec,) = _records(sitl.workdirs)
    e = rec["env"]
    assert e["PX4_SIM_MODEL"] == "sihsim_quadx" and e["PX4_SIM_SPEED_FACTOR"] == "2"
    assert float(e["PX4_HOME_LAT"]) == pytest.approx(47.397742, abs=1e-5)
    assert e["PX4_PARAM_MPC_XY_VEL_MAX"] == "5" and e["PX4_PARAM_COM_RC_IN_MODE"] == "1"
    sitl1 = Px4Sitl(build, homes, 1.0, tmp_path / "run1", free_instance_base(1), env=env)
    assert "PX4_SIM_SPEED_FACTOR" not in sitl1.envs[0]  # an inherited one is not passed on at 1


def test_stop_sigkills_an_instance_that_ignores_sigterm_after_the_grace_period(build, tmp_path, monkeypatch):
    n = free_instance_base()
    monkeypatch.setenv(f"FAKE_MODE_{n + 1}", "stubborn")
    homes = mission_homes(load_mission(PAPER), 3, default_home=DEFAULT_HOME).homes
    sitl = Px4Sitl(build, homes, workdir=tmp_path / "run", instance_base=n, stop_grace_s=0.5)
    sitl.start()
    _records(sitl.workdirs)
    pids = sitl.pids
    t0 = time.monotonic()
    assert sitl.stop() == [0, -signal.SIGKILL, 0] and time.monotonic() - t0 < 3.0
    assert sitl.group.signalled == ["SIGTERM", "SIGKILL", "SIGTERM"]
    assert all(_gone(p) for p in pids)


def test_an_instance_that_exits_at_start_is_reported_with_its_log_and_the_others_are_stopped(
    build, tmp_path, monkeypatch
):
    n = free_instance_base()
    monkeypatch.setenv(f"FAKE_MODE_{n + 1}", "exit1")
    homes = mission_homes(load_mission(PAPER), 3, default_home=DEFAULT_HOME).homes
    sitl = Px4Sitl(build, homes, workdir=tmp_path / "run", instance_base=n)
    with pytest.raises(SitlExitedEarly) as info:
        sitl.start(settle_s=5.0)
    e = info.value
    assert e.label == f"PX4 instance {n + 1} (sysid 2)" and e.returncode == 1 and e.pid == sitl.pids[1]
    assert e.log_path == (tmp_path / "run" / "1" / "px4.log").absolute()
    assert f"ERROR [px4] fake failure of instance {n + 1}" in e.tail and "code 1" in str(e)
    assert all(_gone(p) for p in sitl.pids)  # start() stopped the others


class _Cli(LauncherCli):
    """`python -m gcs_formation.cli px4-sitl ...` as a user runs it; stdout read line by line."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        super().__init__("px4-sitl", *args, env=env)

    def until_fly_line(self) -> tuple[list[dict], dict, str]:
        """(vehicle lines as key=value dicts, the ready line's, the fly command)."""
        vehicles, ready = [], {}
        while True:
            line = self.next_line()
            head, _, rest = line.partition(": ")
            if head == "PX4 SITL fly command":
                return vehicles, ready, rest
            for prefix, target in (("PX4 SITL vehicle ", "v"), ("PX4 SITL ready ", "r")):
                if line.startswith(prefix):
                    fields = dict(kv.split("=", 1) for kv in line.removeprefix(prefix).split(" "))
                    vehicles.append(fields) if target == "v" else ready.update(fields)
                    break
            else:
                raise AssertionError(f"unexpected line {line!r}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_command_prints_a_line_per_instance_runs_until_a_signal_and_stops_each_by_pid(build, tmp_path, sig):
    n = free_instance_base()
    work = tmp_path / "run"
    (work / "2").mkdir(parents=True)
    (work / "2" / "parameters.bson").write_text("stale")
    home = (-35.36, 149.17, 584.0)
    # --home as typed (a southern latitude after a space).
    cli = _Cli(
        "--build", str(build), "--mission", str(PAPER), "--workdir", str(work), "--instance-base", str(n),
        "--home", "-35.36,149.17,584",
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
    assert [v["instance"] for v in vehicles] == [str(n + i) for i in range(3)]
    assert [v["port"] for v in vehicles] == [f"127.0.0.1:{18570 + n + i}" for i in range(3)]
    assert [v["workdir"] for v in vehicles] == [str(work.absolute() / str(i)) for i in range(3)]
    assert [v["log"] for v in vehicles] == [f"{work.absolute()}/{i}/px4.log" for i in range(3)]
    assert vehicles[0]["home"] == "-35.360000000,149.170000000,584.0000"
    assert ready["count"] == "3" and ready["speedup"] == "1" and ready["instance_base"] == str(n)
    assert ready["origin"] == vehicles[0]["home"] and ready["workdir"] == str(work.absolute())
    assert fly == (
        f"gcs-formation fly --vehicles {','.join(f'udpout:127.0.0.1:{18570 + n + i}' for i in range(3))} "
        f"--mission {PAPER}"
    )
    bound = float32_bound_enu_m(home)
    worst = 0.0
    for i, (v, rec) in enumerate(zip(vehicles, records, strict=True)):
        assert rec["pid"] == pids[i] and rec["found"] == []  # the stale parameters.bson: removed
        used = tuple(float(rec["env"][k]) for k in ("PX4_HOME_LAT", "PX4_HOME_LON", "PX4_HOME_ALT"))
        assert v["home_used"] == ",".join(f"{x:.9f}" if k < 2 else f"{x:.4f}" for k, x in enumerate(used))
        offset = np.array([float(x) for x in v["float32_offset_enu_m"].split(",")])
        enu = _home_enu(rec["env"], home)
        assert np.all(np.abs(enu - PAPER_START_ENU[i]) <= bound + 1e-6)
        assert np.allclose(enu - PAPER_START_ENU[i], offset, atol=6e-4)  # printed to 1 mm
        start = np.array([float(x) for x in v["fly_start_enu_m"].split(",")])
        assert np.allclose(start, LocalTangentPlane(*_used(records[0])).to_enu(*used), atol=6e-4)
        worst = max(worst, float(np.linalg.norm(offset)))
        assert (Path(v["workdir"]) / "got-sigterm").exists()
    assert float(ready["float32_offset_max_m"]) == pytest.approx(worst, abs=2e-3)
    assert all(_gone(p) for p in pids)
    assert f"removing parameters.bson of a previous run from {work.absolute() / '2'}" in err
    assert err.count("stopped with SIGTERM (code 0)") == 3 and "Traceback" not in err


def _used(rec: dict) -> tuple[float, float, float]:
    return tuple(float(rec["env"][k]) for k in ("PX4_HOME_LAT", "PX4_HOME_LON", "PX4_HOME_ALT"))


@pytest.mark.parametrize("after_s", [0.0, 2.0])  # during the start-up check, and later
def test_command_reports_an_instance_that_exits_by_itself_and_stops_the_others(build, tmp_path, after_s):
    n = free_instance_base()
    cli = _Cli(
        "--build", str(build), "--mission", str(PAPER), "--workdir", str(tmp_path / "run"),
        "--instance-base", str(n), env={f"FAKE_MODE_{n + 2}": "exit3", "FAKE_EXIT_AFTER": str(after_s)},
    )  # fmt: skip
    code, err = cli.finish()
    assert code == 1, err
    assert f"px4-sitl: error: PX4 instance {n + 2} (sysid 3) exited by itself (code 3) " in err
    assert f"ERROR [px4] fake failure of instance {n + 2}" in err
    # The others: stopped by SIGTERM to their PIDs. An instance may get it before its interpreter
    # has set up the fake's handler (after_s 0: instance 3 exits at once), then it dies of it.
    assert err.count("stopped with SIGTERM") == 2 and err.count("had exited by itself (code 3)") == 1
    if after_s > 0:
        for i in (0, 1):
            assert (tmp_path / "run" / str(i) / "got-sigterm").exists()
    assert "Traceback" not in err


def test_help_shows_the_usage():
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "px4-sitl", "--help"],
        capture_output=True, text=True, timeout=20,
    )  # fmt: skip
    assert r.returncode == 0
    assert "usage: gcs-formation px4-sitl [-h] --build BUILD --mission MISSION" in r.stdout
    assert "--instance-base" in r.stdout and "47.397742,8.545594,488" in r.stdout


@pytest.fixture
def held_lock(tmp_path, monkeypatch):
    """Instance N's lock file held by another process, as a running px4 holds /tmp/px4_lock-N
    (the test's copy of the path: LOCK_FILE points into tmp_path)."""
    monkeypatch.setattr(px4_mod, "LOCK_FILE", str(tmp_path / "px4_lock-{}"))
    n = free_instance_base()
    path = tmp_path / f"px4_lock-{n + 1}"
    holder = subprocess.Popen(
        [
            sys.executable, "-c",
            "import fcntl, sys, time; f = open(sys.argv[1], 'w'); fcntl.lockf(f, fcntl.LOCK_EX); "
            "print('locked', flush=True); time.sleep(60)", str(path),
        ],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        yield n, holder.pid
    finally:
        holder.kill()
        holder.wait()


def test_an_instance_number_a_px4_already_runs_as_is_refused(build, tmp_path, held_lock, capsys):
    n, pid = held_lock
    args = ["px4-sitl", "--build", str(build), "--mission", str(PAPER), "--instance-base", str(n)]
    assert cli_main([*args, "--workdir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"gcs-formation: error: --instance-base {n}: PX4 instance {n + 1} is already running (pid {pid} "
        f"holds {tmp_path / f'px4_lock-{n + 1}'}); choose another --instance-base"
    )
    assert not (tmp_path / "run").exists()


def _partial_build(root: Path, *, executable: bool = True, rcs: bool = True) -> Path:
    """A build directory with bin/px4 (executable or not) and, if ``rcs``, etc/init.d-posix/rcS
    but no airframes."""
    (root / "bin").mkdir(parents=True)
    (root / "bin" / "px4").write_text("#!/bin/sh\n")
    (root / "bin" / "px4").chmod(0o755 if executable else 0o644)
    if rcs:
        (root / "etc" / "init.d-posix").mkdir(parents=True)
        (root / "etc" / "init.d-posix" / "rcS").write_text("#!/bin/sh\n")
    return root


def _bad_cases(build: Path, tmp: Path) -> list[tuple[list[str], str]]:
    b, m = str(build), str(PAPER)
    bare = tmp / "bare"
    (bare / "bin").mkdir(parents=True)
    no_rcs = _partial_build(tmp / "no-rcs", rcs=False)
    plain = _partial_build(tmp / "plain", executable=False)
    no_sih = _partial_build(tmp / "no-sih")
    bad_mission = tmp / "bad.toml"
    bad_mission.write_text(PAPER.read_text().replace("end_s = 20.0", "end_s = -1.0"))
    with_origin = tmp / "origin.toml"
    with_origin.write_text(PAPER.read_text() + "\n[origin]\nlat_deg = 47.0\nlon_deg = 8.0\nalt_m = 488.0\n")
    return [
        (["--build", str(tmp / "nope"), "--mission", m], f"--build: no such directory: '{tmp / 'nope'}'"),
        (["--build", f"{b}/bin/px4", "--mission", m],
          f"not a directory: give the build directory; for this binary: --build {b}"),
        (["--build", str(bare), "--mission", m], "--build: no bin/px4 in"),
        (["--build", str(plain), "--mission", m], "is not executable"),
        (["--build", str(no_rcs), "--mission", m], "--build: no etc/init.d-posix/rcS in"),
        (["--build", str(no_sih), "--mission", m], "no SIH quadrotor airframe etc/init.d-posix/"),
        (["--build", b, "--mission", str(tmp / "missing.toml")], "missing.toml"),
        (["--build", b, "--mission", str(bad_mission)], "end_s"),
        (["--build", b, "--mission", m, "--home", "47.39,8.54"], "--home: expected LAT,LON,ALT"),
        (["--build", b, "--mission", m, "--home", "91,0,0"], "--home: latitude 91.0"),
        (["--build", b, "--mission", str(with_origin), "--home", "1,2,3"], "has an [origin]"),
        (["--build", b, "--mission", m, "--count", "4"], "--count: 4 not in 1..3"),
        (["--build", b, "--mission", m, "--speedup", "0"], "--speedup"),
        (["--build", b, "--mission", m, "--instance-base", "-1"], "--instance-base: -1 (+2) not in 0..249"),
        (["--build", b, "--mission", m, "--instance-base", "248"], "--instance-base: 248 (+2) not in 0..249"),
    ]  # fmt: skip


def test_bad_input_fails_with_one_line_exit_2_and_starts_nothing(build, tmp_path, capsys):
    n = free_instance_base()
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 18570 + n + 2))
    cases = [
        *_bad_cases(build, tmp_path),
        (
            ["--build", str(build), "--mission", str(PAPER), "--instance-base", str(n)],
            f"--instance-base {n}: UDP port {18572 + n} (PX4 instance {n + 2}'s GCS link) is taken",
        ),
    ]
    try:
        for args, needle in cases:
            work = tmp_path / "run"
            assert cli_main(["px4-sitl", *args, "--workdir", str(work)]) == 2, args
            out, err = capsys.readouterr()
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert len(lines) == 1 and lines[0].startswith("gcs-formation: error: "), (args, err)
            assert needle in lines[0], (args, lines[0])
            assert out == "" and not work.exists(), args
    finally:
        taken.close()
