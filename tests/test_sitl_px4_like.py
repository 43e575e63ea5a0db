"""The PX4 flavour shows what PX4 SITL shows (issue 8 part 3): its port layout with the
first-peer lock, the SIH offboard velocity response, and its readiness sequence.

pymavlink clients on ephemeral ports of 127.0.0.1; every wait is a poll with a wall-clock
deadline, every figure is taken in simulated time (time_boot_ms).
"""

from __future__ import annotations

import time

import pytest
from test_sitl_mavlink_helpers import Client, M

from sitl.harness import SitlThread
from sitl.launcher import LaunchError, Plan, build_parser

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
