"""Publisher QoS per stream, chosen once here and used by every service.

Zenoh has no retransmission (``Reliability`` is only a marker); what matters is the priority
queue a message goes through, whether it may wait for batching (``express``) and what happens
when a queue is full (``CongestionControl``).

* ``state`` / ``command`` (1 kHz): ``express=True`` (no batching delay), ``REAL_TIME`` priority
  (its own queue, drained first), ``DROP`` under congestion. A sample that cannot be sent now is
  worthless a millisecond later — the next one supersedes it — and the 1 kHz loop must never
  block on the network. Receivers detect the gaps by ``seq``.
* ``fault``: ``BLOCK`` (a fault must not be dropped silently), ``INTERACTIVE_HIGH`` so it passes
  bulk traffic. Published from a worker thread, never from the 1 kHz loop, so BLOCK cannot stall
  the loop.
* ``session``: ``BLOCK``, ``INTERACTIVE_LOW``: trial boundaries define the learner's data set.
  The learner's own events (a recording stored / refused, a training job ended) go the same
  way: rare, and someone waits on each.
* ``control`` replies: ``BLOCK``, ``INTERACTIVE_LOW``.
* ``status``: ``BLOCK``, ``DATA_LOW`` (counters at ~2 Hz, from a worker thread).
* ``models``: ``BLOCK``, ``DATA`` (announcements and blobs; large, rare, must arrive).
* ``trial``: ``BLOCK``, ``DATA_LOW`` (record repair replies, possibly MBs: lowest priority so
  they never delay the 1 kHz streams).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import zenoh


@dataclass(frozen=True)
class StreamQos:
    """Publisher settings of one stream; ``kwargs()`` feeds ``declare_publisher``/``put``."""

    express: bool
    priority: zenoh.Priority
    congestion_control: zenoh.CongestionControl
    reliable: bool

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``session.declare_publisher`` / ``session.put``."""
        return {
            "express": self.express,
            "priority": self.priority,
            "congestion_control": self.congestion_control,
        }

    def reply_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``query.reply``."""
        return self.kwargs()


_P, _CC = zenoh.Priority, zenoh.CongestionControl

REALTIME = StreamQos(True, _P.REAL_TIME, _CC.DROP, reliable=False)
STATE = REALTIME
COMMAND = REALTIME
FAULT = StreamQos(True, _P.INTERACTIVE_HIGH, _CC.BLOCK, reliable=True)
SESSION = StreamQos(False, _P.INTERACTIVE_LOW, _CC.BLOCK, reliable=True)
CONTROL = StreamQos(False, _P.INTERACTIVE_LOW, _CC.BLOCK, reliable=True)
STATUS = StreamQos(False, _P.DATA_LOW, _CC.BLOCK, reliable=True)
MODELS = StreamQos(False, _P.DATA, _CC.BLOCK, reliable=True)
TRIAL = StreamQos(False, _P.DATA_LOW, _CC.BLOCK, reliable=True)

BY_STREAM: dict[str, StreamQos] = {
    "state": STATE,
    "command": COMMAND,
    "fault": FAULT,
    "session": SESSION,
    "control": CONTROL,
    "status": STATUS,
    "models": MODELS,
    "trial": TRIAL,
}


def declare_publisher(session: "zenoh.Session", key: str, stream: str) -> "zenoh.Publisher":
    """Declare a publisher on ``key`` with the QoS of ``stream`` (a key of ``BY_STREAM``)."""
    try:
        qos = BY_STREAM[stream]
    except KeyError:
        raise ValueError(f"unknown stream {stream!r}, expected one of {sorted(BY_STREAM)}") from None
    return session.declare_publisher(key, **qos.kwargs())
