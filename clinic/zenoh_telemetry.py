"""The telemetry bridge of :class:`clinic.zenoh_bus.ZenohBus`: a device's state stream to the REST
service's server-sent events, decimated, one bounded asyncio queue per open stream."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import AsyncIterator
from typing import Any, Callable

import zenoh

from clinic import bus as busmod
from clinic.telemetry import Decimator
from wire.keys import Keys
from wire.messages import DecodeCounters
from wire.state_batch import HapticState, StateBatch

__all__ = ["TelemetryBridge"]


class TelemetryBridge:
    """A device's state stream to the REST service's server-sent events: decimated,
    one bounded asyncio queue per open stream, ended when the device goes.

    ``device_status`` says whether the device is online (a stream of an offline one is empty);
    the bus calls :meth:`end_streams` when its gateway goes."""

    def __init__(self, session, keys: Keys, device_status: Callable[[str], busmod.DeviceInfo],
                 state_counters: DecodeCounters) -> None:  # fmt: skip
        self.session, self.keys, self.device_status = session, keys, device_status
        self.state_counters = state_counters
        self._lock = threading.Lock()
        self._streams: dict[str, list] = {}  # device -> [(loop, queue)] of open telemetry streams

    def close(self) -> None:
        for device in list(self._streams):
            self.end_streams(device)

    def end_streams(self, device_id: str) -> None:
        with self._lock:
            streams = self._streams.pop(device_id, [])
        for loop, queue in streams:
            _offer_threadsafe(loop, queue, None)

    async def telemetry(self, device_id: str, max_rate_hz: float) -> AsyncIterator[dict[str, Any]]:
        info = self.device_status(device_id)
        if not info.online:
            return
        loop, queue = asyncio.get_running_loop(), asyncio.Queue(maxsize=256)
        decimator, counters = Decimator(max_rate_hz), self.state_counters

        def on_state(sample) -> None:
            batch = counters.try_decode(sample.payload.to_bytes(), StateBatch)
            if batch is not None and decimator.keep(batch.stamp_ns):
                _offer_threadsafe(loop, queue, _state_dict(batch.state(-1)))

        with self._lock:
            self._streams.setdefault(device_id, []).append((loop, queue))
        subscriber = self.session.declare_subscriber(self.keys.for_device(device_id).state, on_state)
        try:
            while True:
                item = await queue.get()
                if item is None:
                    return
                yield item
        finally:
            try:
                subscriber.undeclare()
            except zenoh.ZError:
                pass
            with self._lock:
                streams = self._streams.get(device_id, [])
                if (loop, queue) in streams:
                    streams.remove((loop, queue))


def _state_dict(state: HapticState) -> dict[str, Any]:
    return {"stamp_ns": state.stamp_ns, "seq": state.seq, "device_time_s": state.device_time_s,
            "device_trial_id": state.trial_id, "trial_time_s": state.trial_time_s,
            "position_m": list(state.position_m), "velocity_m_s": list(state.velocity_m_s),
            "force_n": list(state.force_n), "applied_force_n": list(state.applied_force_n),
            "assist_force_n": list(state.assist_force_n), "flags": state.flags}


def _offer_threadsafe(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue, item) -> None:
    """Put ``item`` on an asyncio queue from another thread; a full queue drops its oldest."""
    def offer() -> None:
        if queue.full():
            queue.get_nowait()
        queue.put_nowait(item)

    try:
        loop.call_soon_threadsafe(offer)
    except RuntimeError:  # the loop is closed: the stream is gone
        pass
