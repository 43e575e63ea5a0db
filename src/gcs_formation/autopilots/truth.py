"""Record a simulator's ground truth beside a flight: HIL_STATE_QUATERNION from PX4 SIH.

PX4 SITL with SIH sends its simulated vehicle's true state (HIL_STATE_QUATERNION, ~25 Hz) from
UDP 19450+N to 127.0.0.1:19410+N (AUTOPILOTS.md). A ``TruthRecorder`` listens on those ports and
writes one CSV per vehicle (``unix_s,lat_deg,lon_deg,alt_m``, stamped with this computer's clock
at receipt: PX4 leaves ``time_usec`` 0 in this message), so that a flight's figures can be
computed from what the vehicles really did beside what their estimates said
(``gcs_formation.figures --truth`` maps the stamps onto each vehicle's clock with the flight's
tlog, which stamps every message the same way). Malformed datagrams are counted and dropped.
"""

from __future__ import annotations

import contextlib
import select
import socket
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_formation.errors import UserError

TRUTH_CSV_NAME = "truth.csv"
TRUTH_HEADER = "unix_s,lat_deg,lon_deg,alt_m\n"


class TruthRecorder:
    """One thread; ``ports[i]`` -> ``paths[i]``. ``start()``, ``stop()``, or use ``with``."""

    def __init__(self, ports: Sequence[int], paths: Sequence[Path | str]) -> None:
        if len(ports) != len(paths):
            raise ValueError(f"{len(ports)} ports for {len(paths)} files")
        self.ports = list(ports)
        self.paths = [Path(p) for p in paths]
        self.samples = [0] * len(self.ports)
        self.dropped = 0
        self._socks: list[socket.socket] = []
        self._files = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth recorder", daemon=True)

    def start(self) -> TruthRecorder:
        try:
            for port, path in zip(self.ports, self.paths, strict=True):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._socks.append(s)
                s.bind(("127.0.0.1", port))
                path.parent.mkdir(parents=True, exist_ok=True)
                f = open(path, "w", encoding="ascii")  # noqa: SIM115 - closed in stop()
                self._files.append(f)
                f.write(TRUTH_HEADER)
        except OSError as e:
            self.stop()
            raise UserError(f"ground truth: cannot listen on 127.0.0.1:{port} or write {path}: {e}") from None
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select(self._socks, [], [], 0.1)
            for s in ready:
                i = self._socks.index(s)
                parser = mavlink2.MAVLink(None)  # a datagram is whole: no state carried over
                parser.robust_parsing = True
                try:
                    msgs = parser.parse_buffer(s.recv(65536)) or []
                except Exception:  # any datagram the codec chokes on: counted, never the thread
                    self.dropped += 1
                    continue
                if not msgs:
                    self.dropped += 1  # a truncated frame
                    continue
                for m in msgs:
                    if m.get_type() == "HIL_STATE_QUATERNION":
                        t, lat, lon, alt = time.time(), m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
                        self._files[i].write(f"{t:.6f},{lat:.9f},{lon:.9f},{alt:.4f}\n")
                        self.samples[i] += 1
                    elif m.get_type() == "BAD_DATA":
                        self.dropped += 1

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()
        for f in self._files:
            with contextlib.suppress(OSError):
                f.close()

    def __enter__(self) -> TruthRecorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
