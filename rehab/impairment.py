"""Which bytes of a forwarded link are released when (pure: time is an argument, randomness
comes from an injected generator).

A user-space stand-in for ``tc netem``, which these kernels lack (docs: NETWORK_TESTING.md).
:mod:`rehab.link_proxy` reads a chunk from one side, pushes it into a :class:`DelayLine` with
the time it arrived, and writes to the other side whatever :meth:`DelayLine.due` hands back.
One line per direction of one TCP connection. A TCP stream cannot reorder or lose bytes, so:

* **delay and jitter**: a chunk is due at ``arrival + delay + U(-jitter, +jitter)`` (never
  before it arrived) and never before the chunk ahead of it (first in, first out);
* **"loss"**: with probability ``stall_rate`` a chunk is held ``retransmit_s`` longer — what a
  lost segment costs a TCP stream (its retransmission, everything behind it waiting);
* **partition**: nothing is due until :meth:`DelayLine.heal`; what arrived meanwhile is held
  (counted) and due at the heal, as after the retransmission that gets through. A connection
  closed meanwhile is dropped with what it held (:meth:`DelayLine.discard`, counted).

An empty chunk is the end of the stream (the reader saw EOF): it queues like data.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, fields

__all__ = ["Impairment", "Chunk", "LineCounters", "DelayLine"]


@dataclass(frozen=True)
class Impairment:
    """What one direction of a link suffers. Times in s."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    stall_rate: float = 0.0
    retransmit_s: float = 0.2

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s", "retransmit_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 <= value <= 60):
                raise ValueError(f"{name}={value!r} must be a number of seconds in [0, 60]")
        if not (isinstance(self.stall_rate, (int, float)) and 0.0 <= self.stall_rate <= 1.0):
            raise ValueError(f"stall_rate={self.stall_rate!r} must be in [0, 1]")

    def describe(self) -> str:
        parts = [f"delay {self.delay_s * 1e3:g} ms"]
        if self.jitter_s:
            parts.append(f"jitter ±{self.jitter_s * 1e3:g} ms")
        if self.stall_rate:
            parts.append(f"{self.stall_rate:.1%} of chunks held {self.retransmit_s * 1e3:g} ms")
        return ", ".join(parts)


@dataclass
class Chunk:
    """Bytes read at ``arrival_s``, due at ``release_s`` (``data`` b"": end of stream)."""

    data: bytes
    arrival_s: float
    release_s: float
    stalled: bool = False


@dataclass
class LineCounters:
    """What a line (or a sum of lines) did. Bytes exclude the end-of-stream markers."""

    chunks_in: int = 0
    bytes_in: int = 0
    chunks_out: int = 0
    bytes_out: int = 0
    bytes_held_max: int = 0  # most bytes queued at once
    bytes_partitioned: int = 0  # arrived while partitioned (held until the heal)
    bytes_discarded: int = 0  # dropped with their closed connection
    stalls: int = 0  # chunks held for a retransmission
    planned_delay_max_s: float = 0.0  # longest release - arrival scheduled

    def add(self, other: "LineCounters") -> "LineCounters":
        """Sum ``other`` into this one (maxima take the larger); returns self."""
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            setattr(self, f.name, max(a, b) if f.name.endswith("_max") or f.name.endswith("_max_s")
                    else a + b)  # fmt: skip
        return self


class DelayLine:
    """One direction of one connection: chunks in with their arrival time, out when due."""

    def __init__(self, impairment: Impairment | None = None, rng: random.Random | None = None,
                 partitioned: bool = False) -> None:  # fmt: skip
        self.impairment = impairment or Impairment()
        self.rng = rng if rng is not None else random.Random(0)
        self.partitioned = partitioned
        self.counters = LineCounters()
        self._queue: deque[Chunk] = deque()
        self._queued_bytes = 0
        self._last_release_s = -math.inf

    @property
    def queued_bytes(self) -> int:
        return self._queued_bytes

    def set_impairment(self, impairment: Impairment) -> None:
        """Applies to chunks pushed from now on (queued ones keep their times)."""
        self.impairment = impairment

    def push(self, now_s: float, data: bytes) -> Chunk:
        """Queue ``data`` read at ``now_s``; returns the chunk with its release time."""
        imp, c = self.impairment, self.counters
        release = now_s + imp.delay_s
        if imp.jitter_s:
            release += self.rng.uniform(-imp.jitter_s, imp.jitter_s)
        stalled = bool(data) and imp.stall_rate > 0 and self.rng.random() < imp.stall_rate
        if stalled:
            release += imp.retransmit_s
            c.stalls += 1
        release = max(release, now_s, self._last_release_s)  # never early, never overtaking
        self._last_release_s = release
        chunk = Chunk(bytes(data), now_s, release, stalled)
        self._queue.append(chunk)
        if data:
            c.chunks_in += 1
            c.bytes_in += len(data)
            self._queued_bytes += len(data)
            c.bytes_held_max = max(c.bytes_held_max, self._queued_bytes)
            if self.partitioned:
                c.bytes_partitioned += len(data)
        return chunk

    def due(self, now_s: float) -> list[Chunk]:
        """The chunks to write at ``now_s``, in order (none while partitioned)."""
        out: list[Chunk] = []
        if self.partitioned:
            return out
        q, c = self._queue, self.counters
        while q and q[0].release_s <= now_s:
            chunk = q.popleft()
            out.append(chunk)
            if chunk.data:
                c.chunks_out += 1
                c.bytes_out += len(chunk.data)
                self._queued_bytes -= len(chunk.data)
                c.planned_delay_max_s = max(c.planned_delay_max_s, chunk.release_s - chunk.arrival_s)
        return out

    def next_release_s(self) -> float | None:
        """When the next chunk is due (None: nothing queued, or partitioned)."""
        if self.partitioned or not self._queue:
            return None
        return self._queue[0].release_s

    def partition(self) -> None:
        """Hold everything from now on."""
        self.partitioned = True

    def heal(self, now_s: float) -> None:
        """Release again: held chunks are due at ``now_s`` (or at their own time if later)."""
        self.partitioned = False
        for chunk in self._queue:
            chunk.release_s = max(chunk.release_s, now_s)
        self._last_release_s = max(self._last_release_s, now_s)

    def discard(self) -> int:
        """Drop everything queued (its connection is gone); returns the bytes dropped."""
        dropped = self._queued_bytes
        self.counters.bytes_discarded += dropped
        self._queue.clear()
        self._queued_bytes = 0
        return dropped

    @property
    def ended(self) -> bool:
        """True once the end of the stream was pushed (the reader saw EOF)."""
        return any(not chunk.data for chunk in self._queue)
