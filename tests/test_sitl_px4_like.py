"""The PX4 flavour shows what PX4 SITL shows (issue 8 part 3): its port layout with the
first-peer lock, the SIH offboard velocity response, and its readiness sequence.

pymavlink clients on ephemeral ports of 127.0.0.1; every wait is a poll with a wall-clock
deadline, every figure is taken in simulated time (time_boot_ms).
"""

from __future__ import annotations

import cmath
import math
import time

import pytest
from test_sitl_mavlink_helpers import Client, M
from test_sitl_readiness import record

from sitl.harness import SitlThread
from sitl.launcher import LaunchError, Plan, build_parser
from sitl.readiness import PX4_NOT_READY, PX4_SIH

SPEEDUP = 10.0


def _udpin() -> tuple[Client, int]:
    """A ground station listening on an ephemeral port (the stand-in for 14550)."""
    c = Client(0, device="udpin:127.0.0.1:0")
    return c, c.conn.port.getsockname()[1]


def _px4_ports(remote: str) -> list[str]:
    return ["--ports", "px4", "--px4-port-base", "0", "--px4-remote", remote]


def _drain(c: Client) -> list:
    out = []
    while (m := c.conn.recv_match(blocking=False)) is not None:
        c._note(m)
        out.append(m)
    return out


def test_px4_ports_send_to_the_remote_then_lock_on_the_first_peer():
    pre, pre_port = _udpin()
    args = _px4_ports(f"127.0.0.1:{pre_port}")
    with pre, SitlThread(1, "px4", SPEEDUP, ready_delay_s=0.5, extra_args=args) as sitl:
        port = sitl.listen_ports[0]
        # Before anyone talks: telemetry goes to the remote address, from the vehicle's one port.
        hb = pre.wait_type("HEARTBEAT", timeout_s=5.0)
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4
        assert pre.conn.clients == {("127.0.0.1", port)}
        assert sitl.call(lambda: sitl.endpoints[0].peer) is None
        with Client(port) as first:  # talks first (a heartbeat), so becomes the partner
            first.wait_type("HEARTBEAT", timeout_s=5.0)
            peer = sitl.call(lambda: sitl.endpoints[0].peer)
            assert peer == ("127.0.0.1", first.conn.port.getsockname()[1])
            # The remote address gets nothing more once the peer locked (after what was in flight).
            first.wait_sim(0.3, timeout_s=5.0)
            _drain(pre)
            first.wait_sim(2.0, timeout_s=10.0)
            assert [m for m in _drain(pre) if m.get_srcSystem() == 1] == []
            with Client(port) as second:
                # The second peer's messages are handled (PX4 parses every datagram on its port),
                # but every reply and all telemetry still go to the first peer only.
                second.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
                first.wait_type("AUTOPILOT_VERSION", timeout_s=5.0)
                first.wait_sim(2.0, timeout_s=10.0)
                assert _drain(second) == []
                assert sitl.call(lambda: sitl.endpoints[0].peer) == peer
            assert sitl.call(lambda: sitl.endpoints[0].autopilot.counters.rx_bad) == 0


def test_px4_ports_remote_none_sends_nothing_until_a_peer_talks():
    with SitlThread(1, "px4", SPEEDUP, ready_delay_s=0.5, extra_args=_px4_ports("none")) as sitl:
        deadline = time.monotonic() + 5.0
        while sitl.call(lambda: sitl.autopilots[0].t_s) < 1.0 and time.monotonic() < deadline:
            pass
        assert sitl.call(lambda: sitl.autopilots[0].counters.tx_datagrams) == 0
        with Client(sitl.listen_ports[0]) as c:
            c.wait_type("HEARTBEAT", timeout_s=5.0)


def test_px4_port_layout_as_on_the_command_line():
    plan = Plan(build_parser().parse_args(["--flavour", "px4", "--ports", "px4"]))
    assert plan.listen == [("127.0.0.1", 18570 + i) for i in range(3)]
    assert plan.out == [("127.0.0.1", 14550)] * 3
    plan = Plan(build_parser().parse_args(["--flavour", "px4", "--ports", "px4", "--px4-port-base", "28570"]))
    assert plan.listen[2] == ("127.0.0.1", 28572)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--ports", "px4"], "needs --flavour px4"),
        (["--flavour", "px4", "--ports", "px4", "--gcs", "127.0.0.1:14550"], "--px4-remote"),
        (["--flavour", "px4", "--ports", "px4", "--px4-port-base", "65535"], "--px4-port-base"),
        (["--flavour", "px4", "--ports", "px4", "--px4-remote", "127.0.0.1:18571"], "both"),
        (["--flavour", "px4", "--ports", "px4", "--px4-remote", "nowhere"], "--px4-remote"),
    ],
)
def test_px4_port_options_are_checked(args, needle):
    with pytest.raises(LaunchError, match=needle):
        Plan(build_parser().parse_args(args))


# --------------------------------------------------------------------------- SIH response
OMEGA, SPEED = 0.5, 2.0  # the circle of docs/notes-px4.md: 2 m/s at 0.5 rad/s
LPN = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
FLY_SPEEDUP = 8.0


def _param(c: Client, name: str, value: float | None = None) -> float:
    """PARAM_SET (if ``value``) or PARAM_REQUEST_READ ``name``; its PARAM_VALUE (a float)."""
    if value is None:
        c.mav.param_request_read_send(1, 1, name.encode(), -1)
    else:
        c.mav.param_set_send(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
    pv = c.wait_type("PARAM_VALUE", lambda p: p.param_id == name, timeout_s=5.0)
    assert pv.param_type == M.MAV_PARAM_TYPE_REAL32
    return pv.param_value


def _circle(type_mask: int, params: dict[str, float] | None = None, drag_ff: bool = False):
    """Fly the circle in OFFBOARD on pymavlink setpoints; (amplitude, lag s) of the vehicle's
    LOCAL_POSITION_NED velocity against the command, over 5-20 s of simulated time."""
    args = ["--px4-response", "sih"]
    with (
        SitlThread(1, "px4", FLY_SPEEDUP, ready_delay_s=0.5, extra_args=args) as sitl,
        Client(sitl.listen_ports[0]) as c,
    ):
        for name, value in (params or {}).items():
            assert _param(c, name, value) == pytest.approx(value)
        k = _param(c, "SIH_KDV") / _param(c, "SIH_MASS") if drag_ff else 0.0
        assert c.set_message_interval(LPN, 20_000).result == M.MAV_RESULT_ACCEPTED
        c.wait_armable(10.0)
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        takeoff = c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), 0, 0, float("nan"))
        assert takeoff.result == M.MAV_RESULT_ACCEPTED
        c.wait_alt(2.5, 0.1, timeout_s=20.0)

        def send(tau: float) -> None:
            if tau < 0.0:
                v = a = (0.0, 0.0)
            else:
                s, co = math.sin(OMEGA * tau), math.cos(OMEGA * tau)
                v = (-SPEED * s, SPEED * co)  # north, east
                a = (-SPEED * OMEGA * co + k * v[0], -SPEED * OMEGA * s + k * v[1])
            c.target_local(type_mask, vel=(v[0], v[1], 0.0), acc=(a[0], a[1], 0.0))

        t0 = c.t_sim_s + 1.0  # zero-velocity setpoints first (OFFBOARD needs them streaming)
        send(-1.0)
        assert c.set_mode(6).result == M.MAV_RESULT_ACCEPTED
        samples, last_sent = [], -math.inf
        deadline = time.monotonic() + 60.0
        while c.t_sim_s < t0 + 20.0:
            assert time.monotonic() < deadline, "circle did not finish"
            if c.t_sim_s - last_sent >= 0.05:  # 20 Hz of simulated time
                last_sent = c.t_sim_s
                send(c.t_sim_s - t0)
            m = c.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.01)
            if m is not None:
                c._note(m)
                samples.append((m.time_boot_ms / 1000.0 - t0, complex(m.vx, m.vy)))
        assert sitl.call(lambda: sitl.autopilots[0].mode) == 6 << 16  # still OFFBOARD
    ratios = [
        v / complex(0.0, SPEED) / cmath.exp(1j * OMEGA * tau) for tau, v in samples if 5.0 <= tau <= 20.0
    ]
    assert len(ratios) > 500
    r = sum(ratios) / len(ratios)
    return abs(r), -cmath.phase(r) / OMEGA


def test_sih_response_velocity_and_acceleration_setpoints_as_measured_on_px4_sih():
    amp, lag = _circle(3079)
    print(f"3079 defaults: amplitude {amp:.3f}, lag {lag:.3f} s (PX4 SIH: 0.67, 0.30 s)")
    assert 0.55 <= amp <= 0.8
    assert 0.15 <= lag <= 0.5


def test_sih_response_velocity_only_setpoints_lag_more():
    amp, lag = _circle(3527)
    print(f"3527 defaults: amplitude {amp:.3f}, lag {lag:.3f} s (PX4 SIH: 0.72, 0.81 s)")
    assert 0.55 <= amp <= 0.85
    assert 0.5 <= lag <= 1.1


def test_sih_response_with_the_drag_fed_forward_and_p_acc_4_tracks_the_circle():
    amp, lag = _circle(3079, {"MPC_XY_VEL_P_ACC": 4.0}, drag_ff=True)
    print(
        f"3079 drag fed forward, MPC_XY_VEL_P_ACC 4: amplitude {amp:.3f}, lag {lag:.3f} s "
        "(PX4 SIH: 1.02, 0.08 s)"
    )
    assert amp > 0.9
    assert -0.05 <= lag <= 0.2


def test_px4_flavour_always_accepts_mpc_xy_vel_p_acc_and_sih_parameters_come_with_the_option():
    with SitlThread(1, "px4", SPEEDUP) as sitl, Client(sitl.listen_ports[0]) as c:
        assert _param(c, "MPC_XY_VEL_P_ACC") == pytest.approx(1.8)
        assert _param(c, "MPC_XY_VEL_P_ACC", 4.0) == pytest.approx(4.0)
        c.mav.param_request_read_send(1, 1, b"SIH_KDV", -1)
        c.wait_sim(0.5, timeout_s=5.0)
        assert "PARAM_VALUE" not in c.last or c.last["PARAM_VALUE"].param_id != "SIH_KDV"
    with (
        SitlThread(1, "px4", SPEEDUP, extra_args=["--px4-response", "sih"]) as sitl,
        Client(sitl.listen_ports[0]) as c,
    ):
        for name, default in (("SIH_KDV", 1.0), ("SIH_MASS", 1.0), ("MPC_XY_VEL_P_ACC", 1.8)):
            assert _param(c, name) == pytest.approx(default)
        assert _param(c, "SIH_KDV", 0.1) == pytest.approx(0.1)
    with pytest.raises(LaunchError, match="needs --flavour px4"):
        Plan(build_parser().parse_args(["--px4-response", "sih"]))


# --------------------------------------------------------------------------- readiness
PX4_LOITER = (4 << 16) | (3 << 24)
PREFLIGHT = ["Preflight Fail: GPS fix too low", "Preflight Fail: height estimate not stable", PX4_NOT_READY]


def _timed(tl) -> list[tuple[float, object]]:
    """The messages that carry the vehicle's time (time_boot_ms, or GPS_RAW_INT's time_usec)."""
    return [(t, m) for t, m in tl.msgs if hasattr(m, "time_boot_ms") or m.get_type() == "GPS_RAW_INT"]


def test_px4_readiness_on_the_wire_in_px4_sitl_order_and_times():
    p = PX4_SIH
    assert (p.boot_s, p.gps_fix_s, p.origin_s, p.position_s) == (1.5, 2.5, 3.5, 6.5)
    with SitlThread(1, "px4", 10.0, readiness="px4") as sitl:
        tl = record(sitl.listen_ports[0], p.position_s + 1.5, mode=PX4_LOITER, arm_every_s=0.5)
    # Nothing before boot; the HEARTBEAT first, then the start-up "Preflight Fail" texts.
    assert tl.msgs[0][1].get_type() == "HEARTBEAT"
    timed = _timed(tl)
    assert p.boot_s <= timed[0][0] <= p.boot_s + 0.25  # the first stream due after the HEARTBEAT
    texts = [m.text for _, m in tl.of("STATUSTEXT")]
    assert texts[: len(PREFLIGHT)] == PREFLIGHT
    # HOME_POSITION at the GPS fix, GLOBAL_POSITION_INT only once the position is valid.
    home_t = tl.first("HOME_POSITION")
    assert p.gps_fix_s - 0.05 <= home_t <= p.gps_fix_s + 1.05  # 1 Hz stream
    assert not [t for t, m in tl.of("HOME_POSITION") if t < p.gps_fix_s - 1e-6]
    gpi = tl.of("GLOBAL_POSITION_INT")
    assert p.origin_s - 1e-6 <= gpi[0][0] <= p.origin_s + 0.1
    assert all(m.lat != 0 and m.lon != 0 for _, m in gpi)
    assert home_t < gpi[0][0]
    # SYS_STATUS pre-arm healthy, "Ready for takeoff!" and arming at the position stage.
    prearm = tl.first(
        "SYS_STATUS", lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    )
    assert p.position_s - 0.05 <= prearm <= p.position_s + 0.45  # 2.5 Hz stream
    assert not [
        t
        for t, m in tl.of("SYS_STATUS")
        if t < p.position_s - 0.05 and m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    ]
    assert "Ready for takeoff!" in texts and texts.index("Ready for takeoff!") > len(PREFLIGHT) - 1
    refused = [a for a in tl.attempts if a.result == M.MAV_RESULT_TEMPORARILY_REJECTED]
    accepted = [a.t_s for a in tl.attempts if a.result == M.MAV_RESULT_ACCEPTED]
    assert refused and all(a.t_s < p.position_s + 0.05 for a in refused)
    assert all(a.texts and a.texts[0].startswith("Preflight Fail: ") for a in refused)
    assert any("GPS fix too low" in x for a in refused for x in a.texts)  # the early reasons too
    assert accepted and p.position_s <= accepted[0] <= p.position_s + 0.6


def test_px4_run_prearm_checks_answers_with_preflight_fail_reasons():
    with SitlThread(1, "px4", 2.0, readiness="px4") as sitl, Client(sitl.listen_ports[0]) as c:
        c.wait_type("SYS_STATUS", timeout_s=10.0)  # booted (1.5 s), before the GPS fix (2.5 s)
        c.texts.clear()
        ack = c.command(M.MAV_CMD_RUN_PREARM_CHECKS)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert c.t_sim_s < PX4_SIH.gps_fix_s - 0.2
        c.wait_type("STATUSTEXT", lambda m: m.text == PX4_NOT_READY, timeout_s=5.0)
        assert c.texts[-3:] == PREFLIGHT  # the reasons of that moment, in order
        c.wait_type("STATUSTEXT", lambda m: m.text == "Ready for takeoff!", timeout_s=10.0)
        c.texts.clear()
        assert c.command(M.MAV_CMD_RUN_PREARM_CHECKS).result == M.MAV_RESULT_ACCEPTED
        c.wait_sim(0.5, timeout_s=5.0)
        assert not [t for t in c.texts if t.startswith("Preflight Fail")]
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED


def test_px4_readiness_profile_options():
    assert Plan(build_parser().parse_args(["--flavour", "px4", "--readiness", "px4"])).readiness == PX4_SIH
    for args, needle in (
        (["--readiness", "px4"], "needs --flavour px4"),
        (["--flavour", "px4", "--readiness", "px4", "--ready-delay", "3"], "fast only"),
    ):
        with pytest.raises(LaunchError, match=needle):
            Plan(build_parser().parse_args(args))
