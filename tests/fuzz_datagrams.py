"""Hostile datagrams for a MAVLink endpoint, and a process that sends them (127.0.0.1 only).

Kinds, in the shares of ``WEIGHTS``:

* ``random``: random bytes, 0-300 long, half of them starting with a MAVLink 2 magic byte;
* ``truncated``: a valid frame cut short;
* ``oversized``: 0.3-4 kB (2 %: 30-60 kB) of random bytes or of valid foreign frames back to back;
* ``foreign``: CRC-valid MAVLink 2 frames of random messages (random ids of the dialect, random
  payloads) from system ids outside ``--avoid`` (the vehicles'), unsigned;
* ``forged``: CRC-valid frames of random messages from any system id, the vehicles' included,
  unsigned or signed with a wrong key (what signing must stop).

    python tests/fuzz_datagrams.py --ports P1,P2,P3 --count 100000 --seconds 15 [--kinds ...]

prints one JSON line with what it sent per kind when done (or on SIGTERM).
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import random
import signal
import socket
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav2
from pymavlink.generator.mavcrc import x25crc

KINDS = ("random", "truncated", "oversized", "foreign", "forged")
# Shares of a stream: an oversized datagram costs a parser ~40 others (it is mostly frames).
WEIGHTS = {"random": 15, "truncated": 15, "oversized": 1, "foreign": 19, "forged": 19}
_MSG_IDS = sorted(mav2.mavlink_map)
_WRONG_KEY = hashlib.sha256(b"not the key").digest()


def _frame(rng: random.Random, sysid: int, *, sign: bool = False) -> bytes:
    """A CRC-valid MAVLink 2 frame of a random message with a random payload."""
    msg_id = rng.choice(_MSG_IDS)
    cls = mav2.mavlink_map[msg_id]
    size = cls.unpacker.size
    n = rng.randint(1, size) if size else 0  # MAVLink 2 truncates trailing zeros: any length
    payload = rng.randbytes(n)
    flags = 0x01 if sign else 0
    header = bytes([0xFD, n, flags, 0, rng.randrange(256), sysid, rng.randrange(256)]) + msg_id.to_bytes(
        3, "little"
    )
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    frame = header + payload + crc.crc.to_bytes(2, "little")
    if sign:
        link_id, ts = rng.randrange(256), rng.randrange(1 << 48)
        body = frame + bytes([link_id]) + ts.to_bytes(6, "little")
        frame = body + hashlib.sha256(_WRONG_KEY + body).digest()[:6]
    return frame


def datagram(rng: random.Random, kind: str, avoid: frozenset[int]) -> bytes:
    """One hostile datagram of ``kind``; ``avoid``: system ids that ``foreign`` never uses."""
    if kind == "random":
        data = rng.randbytes(rng.randint(0, 300))
        return (b"\xfd" + data[1:]) if data and rng.random() < 0.5 else data
    if kind == "truncated":
        f = _frame(rng, rng.randint(1, 255))
        return f[: rng.randint(1, len(f) - 1)] if len(f) > 1 else b""
    if kind == "oversized":  # over any MAVLink frame (280 bytes); now and then near UDP's limit
        big = rng.random() < 0.02
        if rng.random() < 0.5:
            return rng.randbytes(rng.randint(30000, 60000) if big else rng.randint(300, 4000))
        out = bytearray()
        limit = 30000 if big else rng.randint(300, 4000)
        while len(out) < limit:
            out += _frame(rng, rng.choice([s for s in range(1, 256) if s not in avoid]))
        return bytes(out)
    if kind == "foreign":
        sysid = rng.choice([s for s in range(1, 256) if s not in avoid])
        return _frame(rng, sysid)
    if kind == "forged":
        return _frame(rng, rng.randint(1, 255), sign=rng.random() < 0.5)
    raise ValueError(f"unknown kind {kind!r}; choose from {', '.join(KINDS)}")


async def fuzz_during(
    task: asyncio.Future, station, ports: list[int], args: list[str], *, finish: bool = True
) -> dict:
    """Once ``station`` has opened its three links, this script in a child process sends its
    fuzz (``args``: --count, --seconds, --kinds ...) to ``ports`` while ``task`` (the flight)
    runs. When the flight is over: wait for the fuzz to end (``finish``) or stop it (by its
    PID). Returns the fuzz's JSON report; the flight's outcome stays in ``task``."""
    while len(station.links) < 3 and not task.done():
        await asyncio.sleep(0.01)  # polling for the sockets, not a synchronisation
    proc = await asyncio.create_subprocess_exec(
        sys.executable, str(Path(__file__).resolve()), "--ports", ",".join(map(str, ports)), *args,
        stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        await asyncio.wait({task})
    finally:
        if not finish and proc.returncode is None:
            proc.terminate()
        out, _ = await asyncio.wait_for(proc.communicate(), 60)
    return json.loads(out.decode().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ports", required=True, help="comma-separated UDP ports on 127.0.0.1")
    p.add_argument("--count", type=int, default=100_000)
    p.add_argument("--seconds", type=float, default=10.0, help="spread them over this long (0: flat out)")
    p.add_argument("--kinds", default=",".join(KINDS[:4]), help=f"comma-separated, of {', '.join(KINDS)}")
    p.add_argument("--avoid", default="1,2,3", help="system ids 'foreign' never uses (the vehicles')")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    ports = [int(x) for x in a.ports.split(",")]
    chosen = a.kinds.split(",")
    for k in chosen:
        if k not in KINDS:
            p.error(f"--kinds: unknown {k!r}")
    kinds = [k for k in chosen for _ in range(WEIGHTS[k])]  # one cycle of the weighted pattern
    avoid = frozenset(int(x) for x in a.avoid.split(",") if x)
    rng = random.Random(a.seed)
    sent = dict.fromkeys(chosen, 0)
    stop = False

    def on_term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    print("fuzz ready", flush=True)
    t0 = time.monotonic()
    for i in range(a.count):
        if stop:
            break
        if a.seconds > 0:
            due = t0 + a.seconds * i / a.count
            wait = due - time.monotonic()
            if wait > 0.002:
                time.sleep(wait)  # pacing the stream, not a synchronisation
        kind = kinds[i % len(kinds)]
        try:
            s.sendto(datagram(rng, kind, avoid), ("127.0.0.1", ports[i % len(ports)]))
        except OSError:
            continue  # e.g. ENOBUFS, or a port that is not open (ICMP): the fuzz goes on
        sent[kind] += 1
    print(json.dumps({"sent": sent, "total": sum(sent.values()), "seconds": round(time.monotonic() - t0, 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
