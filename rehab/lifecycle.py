"""Process lifecycle shared by every service's `main`: stop cleanly on SIGINT or SIGTERM, and
keep the garbage collector's full passes off the 1 kHz path."""

from __future__ import annotations

import gc
import logging
import signal
import threading

__all__ = ["settle_heap", "stop_event"]

log = logging.getLogger("rehab.lifecycle")


def stop_event() -> threading.Event:
    """An Event set by SIGINT/SIGTERM (Ctrl-C, the supervisor, systemd): wait on it, then clean up."""
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def settle_heap(why: str) -> int:
    """Collect once, then move every object alive now out of the collector's reach (``gc.freeze``).

    A service's start-up (zenoh, NumPy, MuJoCo, a compiled model: ~10^5 objects) leaves a heap
    that every full (generation-2) pass walks again. Measured in the gateway and assist processes
    on this 2-core box: such passes came mid-trial, 57-204 ms each (under load) — far past a
    command's 12 ms hold, so each one was a watchdog trip and a drop of the patient's assist.
    Frozen objects are never walked again (nor freed: call this when what is alive is meant to
    stay — after start-up, after a model is installed). Returns the number frozen."""
    gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    log.debug("heap settled (%s): %d objects frozen", why, frozen)
    return frozen
