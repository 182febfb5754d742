"""Telemetry for a clinician's screen: decimation by sample time, SSE framing, and the bound on
the streams a token holds open (pure)."""

from __future__ import annotations

import json
import math
import threading
from typing import Any

__all__ = ["Decimator", "sse_event", "sse_comment", "StreamQuota"]


class Decimator:
    """Keep a sample only if at least ``1/rate_hz`` (sample time) passed since the last kept one.

    Works on the samples' own ``stamp_ns``, so a burst after a network stall is thinned the same
    way as a steady stream; a stamp going backwards (device restart) resets the decimator.
    """

    def __init__(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number; got {rate_hz}")
        self.period_ns = int(1e9 / rate_hz)
        self._last_ns: int | None = None

    def keep(self, stamp_ns: int) -> bool:
        if self._last_ns is None or stamp_ns < self._last_ns or stamp_ns - self._last_ns >= self.period_ns:
            self._last_ns = stamp_ns
            return True
        return False


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def sse_event(data: dict[str, Any], event: str = "state", event_id: int | None = None) -> str:
    """One Server-Sent Event carrying ``data`` as JSON (non-finite floats become null)."""
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {event}\ndata: {json.dumps(_finite(data), separators=(',', ':'))}\n\n"


def sse_comment(text: str) -> str:
    """An SSE comment line (keep-alive)."""
    return f": {text}\n\n"


class StreamQuota:
    """At most ``per_token`` streams open at once per token id; a released slot is free again."""

    def __init__(self, per_token: int) -> None:
        if per_token < 1:
            raise ValueError(f"per_token must be at least 1; got {per_token}")
        self.per_token = per_token
        self._open: dict[str, int] = {}
        self._lock = threading.Lock()

    def acquire(self, token_id: str) -> bool:
        """Take a slot for ``token_id``; False (nothing taken) if all of its slots are in use."""
        with self._lock:
            n = self._open.get(token_id, 0)
            if n >= self.per_token:
                return False
            self._open[token_id] = n + 1
            return True

    def release(self, token_id: str) -> None:
        """Give back a slot taken by :meth:`acquire` (exactly once per successful acquire)."""
        with self._lock:
            n = self._open.get(token_id, 0)
            if n <= 1:
                self._open.pop(token_id, None)
            else:
                self._open[token_id] = n - 1

    def open_streams(self, token_id: str) -> int:
        with self._lock:
            return self._open.get(token_id, 0)
