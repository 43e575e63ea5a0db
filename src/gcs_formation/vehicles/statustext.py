"""Joining MAVLink 2 STATUSTEXT chunks into the autopilot's whole message.

A text longer than the 50-character field is sent as chunks sharing a non-zero ``id``, with
``chunk_seq`` 0, 1, ...; a chunk shorter than 50 characters (a NUL in the field) is the last.
``id == 0`` (and every MAVLink 1 STATUSTEXT) is a message of its own. UDP may lose or reorder
chunks, so a gap is marked ``[...]`` rather than hidden, and a message whose last chunk never
comes is released, marked, after ``timeout_s`` (checked whenever another STATUSTEXT arrives) or
by ``flush``. Pure bookkeeping: times are passed in (monotonic s), no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["CHUNK_CHARS", "GAP", "StatusTextJoiner"]

CHUNK_CHARS = 50  # STATUSTEXT.text is char[50]
GAP = "[...]"  # stands where chunks were lost
MAX_PENDING = 8  # ids in reassembly at once; a flood of unfinished ids cannot grow memory
MAX_CHUNKS = 32  # chunks kept per id (1600 characters)


@dataclass(slots=True)
class _Pending:
    severity: int
    started_s: float
    chunks: dict[int, str] = field(default_factory=dict)
    last_seq: int | None = None  # known once the short chunk arrived

    def complete(self) -> bool:
        return self.last_seq is not None and len(self.chunks) == self.last_seq + 1

    def text(self) -> str:
        end = self.last_seq if self.last_seq is not None else max(self.chunks)
        parts = [self.chunks.get(seq, GAP) for seq in range(end + 1)]
        if self.last_seq is None:
            parts.append(GAP)  # the end never came
        return "".join(parts)


class StatusTextJoiner:
    """Feed every STATUSTEXT to ``add``; it returns the whole messages that are now complete,
    as ``(severity, text, first_s)`` in the order they completed, ``first_s`` being when their
    first chunk arrived (so a reason released late still dates from when it was sent). A chunk
    of an id that completed within ``timeout_s`` (a duplicated datagram) is ignored rather than
    starting a fragment."""

    def __init__(self, timeout_s: float = 2.0) -> None:
        self.timeout_s = timeout_s
        self._pending: dict[int, _Pending] = {}
        self._done: dict[int, float] = {}  # id -> when it completed (monotonic s)

    def add(
        self, severity: int, text: str, msg_id: int, chunk_seq: int, now_s: float
    ) -> list[tuple[int, str, float]]:
        """One received STATUSTEXT (``text`` as decoded, NUL-stripped) at monotonic ``now_s``."""
        out = self._expire(now_s)
        if msg_id == 0:
            out.append((severity, text, now_s))
            return out
        p = self._pending.get(msg_id)
        if p is None and now_s - self._done.get(msg_id, -math.inf) <= self.timeout_s:
            return out  # a late duplicate of a message already given out
        if p is None:
            if len(self._pending) >= MAX_PENDING:  # release the oldest, marked incomplete
                oldest = min(self._pending, key=lambda k: self._pending[k].started_s)
                q = self._pending.pop(oldest)
                out.append((q.severity, q.text(), q.started_s))
            p = self._pending[msg_id] = _Pending(severity, now_s)
        if chunk_seq < MAX_CHUNKS:
            p.chunks[chunk_seq] = text
            if len(text) < CHUNK_CHARS:
                p.last_seq = chunk_seq
        if p.complete() or (p.last_seq is None and len(p.chunks) >= MAX_CHUNKS):
            del self._pending[msg_id]
            self._done = {k: t for k, t in self._done.items() if now_s - t <= self.timeout_s}
            self._done[msg_id] = now_s
            out.append((p.severity, p.text(), p.started_s))
        return out

    def flush(self) -> list[tuple[int, str, float]]:
        """Every message still waiting for chunks, marked where they are missing."""
        out = [(p.severity, p.text(), p.started_s) for p in self._pending.values()]
        self._pending.clear()
        return out

    def _expire(self, now_s: float) -> list[tuple[int, str, float]]:
        stale = [k for k, p in self._pending.items() if now_s - p.started_s > self.timeout_s]
        return [(p.severity, p.text(), p.started_s) for p in (self._pending.pop(k) for k in stale)]
