"""tests/lossy_relay.py on real UDP sockets (127.0.0.1): the test plays both the station and the
vehicles with its own sockets; the relay runs as its own process (LossyRelayProcess)."""

from __future__ import annotations

import itertools
import json
import math
import os
import select
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time

import pytest
from lossy_relay import LossyRelayProcess

SCRIPT = LossyRelayProcess.SCRIPT


class Endpoint:
    """A UDP socket on 127.0.0.1 with a thread recording (payload, sender, monotonic receipt)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.got: list[tuple[bytes, tuple[str, int], float]] = []
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if r:
                data, addr = self.sock.recvfrom(65536)
                with self._cv:
                    self.got.append((data, addr, time.monotonic()))
                    self._cv.notify_all()

    def send(self, data: bytes, port: int) -> None:
        self.sock.sendto(data, ("127.0.0.1", port))

    def wait_count(self, n: int, timeout_s: float = 5.0) -> list:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while len(self.got) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"received {len(self.got)} of {n} datagrams in {timeout_s} s")
                self._cv.wait(left)
            return list(self.got)

    def payloads(self) -> list[bytes]:
        with self._cv:
            return [d for d, _, _ in self.got]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


@pytest.fixture
def endpoints():
    made: list[Endpoint] = []

    def make() -> Endpoint:
        made.append(Endpoint())
        return made[-1]

    yield make
    for e in made:
        e.close()


def counts(stats: dict, link: int, way: str) -> dict:
    return stats["links"][link - 1][way]


def settle(relay: LossyRelayProcess, link: int, way: str, received: int, timeout_s: float = 5.0) -> dict:
    """Stats once the relay has read ``received`` datagrams on ``link``/``way`` and none is pending."""
    deadline = time.monotonic() + timeout_s
    while True:
        s = relay.stats()
        c = counts(s, link, way)
        if c["received"] >= received and c["pending"] == 0:
            return s
        if time.monotonic() > deadline:
            raise AssertionError(f"relay did not settle at {received} received {link}/{way}: {c}")
        time.sleep(0.005)


def pump(
    relay, src: Endpoint, port: int, payloads: list[bytes], link: int, way: str, chunk: int = 100
) -> dict:
    """Send ``payloads`` to ``port`` in chunks, each once the relay has read the previous ones (no
    socket buffer overflows on a loaded machine); the stats after the last."""
    base = counts(relay.stats(), link, way)["received"]
    s: dict = {}
    for i in range(0, len(payloads), chunk):
        for p in payloads[i : i + chunk]:
            src.send(p, port)
        s = settle(relay, link, way, base + min(i + chunk, len(payloads)))
    return s


def seq(n: int, tag: bytes = b"") -> list[bytes]:
    return [tag + i.to_bytes(4, "big") for i in range(n)]


def assert_balanced(c: dict) -> None:
    assert c["received"] == c["forwarded"] + c["dropped"] + c["cut"] + c["unrouted"] + c["pending"], c


@pytest.mark.timeout(20)
def test_zero_loss_forwards_everything_both_ways_unchanged_malformed_or_not(endpoints):
    station, vehicle = endpoints(), endpoints()
    odd = [b"", b"\xfd" * 3, bytes(range(256)) * 30, b"\xfe\x09garbage"]  # not MAVLink, or broken
    up = odd + seq(400, b"up")
    with LossyRelayProcess([vehicle.port], seed=1) as relay:
        s = pump(relay, station, relay.ports[0], up, 1, "up")
        got = vehicle.wait_count(len(up))
        assert [d for d, _, _ in got] == up  # no jitter: in order, byte for byte
        assert {a for _, a, _ in got} == {("127.0.0.1", relay.via_ports[0])}
        down = odd + seq(300, b"dn")
        s = pump(relay, vehicle, relay.via_ports[0], down, 1, "down")
        assert station.wait_count(len(down)) and station.payloads() == down
        assert {a for _, a, _ in station.got} == {("127.0.0.1", relay.ports[0])}
    for way, n in (("up", len(up)), ("down", len(down))):
        c = counts(s, 1, way)
        assert (c["received"], c["forwarded"], c["dropped"], c["cut"], c["unrouted"]) == (n, n, 0, 0, 0), c
    assert relay.returncode == 0 and relay.final_stats["event"] == "exit"


@pytest.mark.timeout(20)
def test_loss_rate_is_near_the_setting_each_way_and_the_counters_match_what_arrives(endpoints):
    station, vehicle = endpoints(), endpoints()
    n = 2000
    with LossyRelayProcess([vehicle.port], loss_up=0.3, loss_down=0.1, seed=7) as relay:
        s = pump(relay, station, relay.ports[0], seq(n), 1, "up", chunk=200)
        up = counts(s, 1, "up")
        vehicle.wait_count(up["forwarded"])
        s = pump(relay, vehicle, relay.via_ports[0], seq(n), 1, "down", chunk=200)
        down = counts(s, 1, "down")
        station.wait_count(down["forwarded"])
        assert len(vehicle.got) == up["forwarded"] and len(station.got) == down["forwarded"]
    assert up["received"] == n and 0.25 <= up["dropped"] / n <= 0.35, up
    assert down["received"] == n and 0.06 <= down["dropped"] / n <= 0.14, down
    assert up["loss"] == 0.3 and down["loss"] == 0.1
    for c in (up, down):
        assert_balanced(c)
        assert c["cut"] == 0 and c["pending"] == 0
    # Independent draws: what got through is not a run of the first 70 %.
    kept = [int.from_bytes(d, "big") for d in vehicle.payloads()]
    assert kept == sorted(kept) and max(kept) > 0.95 * n


@pytest.mark.timeout(20)
def test_the_same_seed_drops_the_same_datagrams_and_another_seed_others(endpoints):
    kept = []
    for seed in (11, 11, 12):
        station, vehicle = endpoints(), endpoints()
        with LossyRelayProcess([vehicle.port], loss_up=0.5, seed=seed) as relay:
            s = pump(relay, station, relay.ports[0], seq(300), 1, "up")
            vehicle.wait_count(counts(s, 1, "up")["forwarded"])
        kept.append(vehicle.payloads())
    assert kept[0] == kept[1] and kept[0] != kept[2]


@pytest.mark.timeout(20)
def test_loss_one_drops_everything_and_the_loss_command_changes_it_in_flight(endpoints):
    station, vehicle = endpoints(), endpoints()
    with LossyRelayProcess([vehicle.port], loss_up=1.0, seed=3) as relay:
        s = pump(relay, station, relay.ports[0], seq(100), 1, "up")
        assert counts(s, 1, "up")["dropped"] == 100 and counts(s, 1, "up")["forwarded"] == 0
        relay.set_loss(1, 0.0, 0.0)
        s = pump(relay, station, relay.ports[0], seq(50, b"b"), 1, "up")
        assert vehicle.wait_count(50) and vehicle.payloads() == seq(50, b"b")
        assert relay.command("loss 1 1.5 0").startswith("error: ")  # not a probability
        assert relay.command("loss 9 0 0").startswith("error: no link 9")


@pytest.mark.timeout(20)
def test_jitter_delays_each_datagram_within_bounds_and_reorders_them(endpoints):
    station, vehicle = endpoints(), endpoints()
    n, jitter_ms, slack_ms = 200, 50.0, 100.0
    sent: dict[bytes, float] = {}
    with LossyRelayProcess([vehicle.port], jitter_ms=jitter_ms, seed=5) as relay:
        for p in seq(n):
            sent[p] = time.monotonic()
            station.send(p, relay.ports[0])
            time.sleep(0.001)
        got = vehicle.wait_count(n)
        s = settle(relay, 1, "up", n)
    delays_ms = [(t - sent[d]) * 1e3 for d, _, t in got]
    assert sorted(d for d, _, _ in got) == seq(n)  # every one, once
    assert max(delays_ms) <= jitter_ms + slack_ms, max(delays_ms)
    assert 12.0 <= statistics.median(delays_ms) <= 25.0 + slack_ms / 2, statistics.median(delays_ms)
    assert sum(d > 0.6 * jitter_ms for d in delays_ms) >= n // 5  # spread over 0..J, not a constant lag
    order = [int.from_bytes(d, "big") for d, _, _ in got]
    inversions = sum(a > b for a, b in itertools.pairwise(order))
    assert inversions >= n // 5, order  # sent 1 ms apart, delayed 0..50 ms: many overtake
    assert counts(s, 1, "up")["forwarded"] == n and s["jitter_ms"] == jitter_ms


@pytest.mark.timeout(20)
def test_time_scale_divides_the_jitter(endpoints):
    station, vehicle = endpoints(), endpoints()
    n = 100
    sent: dict[bytes, float] = {}
    with LossyRelayProcess([vehicle.port], jitter_ms=400.0, time_scale=10.0, seed=5) as relay:
        for p in seq(n):
            sent[p] = time.monotonic()
            station.send(p, relay.ports[0])
            time.sleep(0.001)
        got = vehicle.wait_count(n)
    delays_ms = [(t - sent[d]) * 1e3 for d, _, t in got]
    # 0..40 ms at 10x (median 20); unscaled it would be 0..400 ms, no jitter at all ~0.1 ms
    assert 8.0 <= statistics.median(delays_ms) <= 45.0, statistics.median(delays_ms)
    assert max(delays_ms) <= 40.0 + 100.0, max(delays_ms)


@pytest.mark.timeout(20)
def test_a_cut_drops_everything_on_its_link_for_its_duration_then_forwards_again(endpoints):
    station, v1, v2 = endpoints(), endpoints(), endpoints()
    with LossyRelayProcess([v1.port, v2.port], seed=2) as relay:
        pump(relay, station, relay.ports[0], seq(20, b"a"), 1, "up")  # the station is known now
        pump(relay, station, relay.ports[1], seq(20, b"a"), 2, "up")
        v1.wait_count(20)
        v2.wait_count(20)
        t_cmd = time.monotonic()
        relay.cut(1, 0.5)  # returns once in force
        s = pump(relay, station, relay.ports[0], seq(30, b"b"), 1, "up")
        s = pump(relay, v1, relay.via_ports[0], seq(30, b"b"), 1, "down")
        pump(relay, station, relay.ports[1], seq(30, b"b"), 2, "up")  # link 2 is not cut
        v2.wait_count(50)
        assert time.monotonic() - t_cmd < 0.5, "too slow to test within the cut"
        assert counts(s, 1, "up")["cut"] == 30 and counts(s, 1, "down")["cut"] == 30
        assert counts(s, 1, "up")["cut_now"] and not counts(s, 2, "up")["cut_now"]
        while counts(relay.stats(), 1, "up")["cut_now"]:
            assert time.monotonic() - t_cmd < 2.0, "the cut did not end"
            time.sleep(0.01)
        assert time.monotonic() - t_cmd >= 0.5  # started after the command was written
        s = pump(relay, station, relay.ports[0], seq(30, b"c"), 1, "up")
        pump(relay, v1, relay.via_ports[0], seq(30, b"c"), 1, "down")
        v1.wait_count(50)
        station.wait_count(30)
    assert v1.payloads() == seq(20, b"a") + seq(30, b"c")
    assert station.payloads() == seq(30, b"c")
    assert v2.payloads() == seq(20, b"a") + seq(30, b"b")
    c = counts(relay.final_stats, 1, "up")
    assert (c["received"], c["forwarded"], c["cut"]) == (80, 50, 30), c


@pytest.mark.timeout(20)
def test_a_cut_for_good_one_way_until_restored(endpoints):
    station, vehicle = endpoints(), endpoints()
    with LossyRelayProcess([vehicle.port], seed=2) as relay:
        pump(relay, station, relay.ports[0], seq(5, b"a"), 1, "up")
        relay.cut("all", math.inf, "down")  # the vehicle's telemetry stops, the uplink stays
        pump(relay, station, relay.ports[0], seq(10, b"b"), 1, "up")
        s = pump(relay, vehicle, relay.via_ports[0], seq(10, b"b"), 1, "down")
        assert counts(s, 1, "down")["cut"] == 10 and counts(s, 1, "up")["cut"] == 0
        relay.restore(1)
        pump(relay, vehicle, relay.via_ports[0], seq(10, b"c"), 1, "down")
        station.wait_count(10)
        vehicle.wait_count(15)
    assert station.payloads() == seq(10, b"c")


@pytest.mark.timeout(20)
def test_a_scheduled_cut_counts_from_the_first_datagram_and_says_when_it_starts_and_ends(endpoints):
    station, vehicle = endpoints(), endpoints()
    with LossyRelayProcess([vehicle.port], seed=2, cuts=("1:0.2:0.3",)) as relay:
        assert relay.events == []  # nothing has started: no datagram yet
        pump(relay, station, relay.ports[0], seq(5, b"a"), 1, "up")
        vehicle.wait_count(5)
        relay.wait_event("cut-start link=1 dir=both", timeout_s=3)
        s = pump(relay, station, relay.ports[0], seq(5, b"b"), 1, "up")
        relay.wait_event("cut-end link=1", timeout_s=3)
        pump(relay, station, relay.ports[0], seq(5, b"c"), 1, "up")
        vehicle.wait_count(10)
    assert counts(s, 1, "up")["cut"] == 5
    assert vehicle.payloads() == seq(5, b"a") + seq(5, b"c")
    start, end = (float(e.rpartition("t=")[2]) for e in relay.events)
    assert 0.25 <= end - start <= 0.6 and start >= relay.final_stats["first_datagram_t"] + 0.19


@pytest.mark.timeout(20)
def test_replies_go_to_the_stations_last_address_and_early_ones_are_unrouted(endpoints):
    a, b, vehicle = endpoints(), endpoints(), endpoints()
    with LossyRelayProcess([vehicle.port], seed=2) as relay:
        pump(relay, vehicle, relay.via_ports[0], [b"early"], 1, "down")  # no station yet
        pump(relay, a, relay.ports[0], [b"from a"], 1, "up")
        pump(relay, vehicle, relay.via_ports[0], [b"to a"], 1, "down")
        a.wait_count(1)
        pump(relay, b, relay.ports[0], [b"from b"], 1, "up")  # the station moved (new port)
        s = pump(relay, vehicle, relay.via_ports[0], [b"to b"], 1, "down")
        b.wait_count(1)
    assert a.payloads() == [b"to a"] and b.payloads() == [b"to b"]
    d = counts(s, 1, "down")
    assert (d["received"], d["forwarded"], d["unrouted"]) == (3, 2, 1)
    assert_balanced(d)


@pytest.mark.timeout(20)
def test_stats_json_and_sigterm_exit_cleanly_with_the_final_counters(endpoints):
    station, vehicle = endpoints(), endpoints()
    args = [sys.executable, str(SCRIPT), "--link", str(vehicle.port), "--loss-up", "0.5", "--seed", "4"]
    p = subprocess.Popen(
        args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        lines = [p.stdout.readline(), p.stdout.readline()]
        assert lines[0].startswith("link=1 listen=127.0.0.1:") and lines[1].startswith("relay ready links=1 ")
        fields = dict(w.split("=", 1) for w in lines[0].split())
        port = int(fields["listen"].rpartition(":")[2])
        for d in seq(200):
            station.send(d, port)
        deadline = time.monotonic() + 5
        while True:
            p.stdin.write("stats\n")
            p.stdin.flush()
            st = json.loads(p.stdout.readline())
            if counts(st, 1, "up")["received"] == 200 or time.monotonic() > deadline:
                break
        vehicle.wait_count(counts(st, 1, "up")["forwarded"])
        os.kill(p.pid, signal.SIGTERM)  # the process this test started, by its PID
        out, err = p.communicate(timeout=5)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0 and err == ""
    assert st["event"] == "stats" and st["seed"] == 4 and len(st["links"]) == 1
    link = st["links"][0]
    assert (link["link"], link["listen"], link["vehicle"]) == (1, port, f"127.0.0.1:{vehicle.port}")
    up = link["up"]
    assert set(up) == {"received", "forwarded", "dropped", "cut", "unrouted", "pending", "loss", "cut_now"}
    assert up["received"] == 200 and up["forwarded"] == len(vehicle.got) and up["loss"] == 0.5
    assert_balanced(up)
    final = json.loads(out.strip().splitlines()[-1])
    assert final["event"] == "exit" and final["links"][0]["up"]["received"] == 200


@pytest.mark.timeout(20)
def test_end_of_stdin_stops_it_with_exit_on_eof_and_bad_options_exit_2(endpoints):
    vehicle = endpoints()
    relay = LossyRelayProcess([vehicle.port]).start()
    relay.proc.stdin.close()
    assert relay.proc.wait(5) == 0
    relay.stop()
    assert relay.final_stats["event"] == "exit" and relay.stderr == ""
    for bad in (["--loss-up", "1.5"], ["--cut", "2:0:1"], ["--cut", "1:x:1"], ["--jitter-ms", "-1"]):
        r = subprocess.run(
            [sys.executable, str(SCRIPT), "--link", "1", *bad], capture_output=True, text=True, timeout=10
        )
        assert r.returncode == 2 and "error" in r.stderr, (bad, r.stderr)
