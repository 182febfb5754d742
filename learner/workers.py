"""A fixed set of worker threads with a bounded queue: the learner's work off zenoh's threads.

Zenoh's callback threads must never wait on a disk write, a gateway query or a fit, and the
learner must never start a thread per event: every trial end, catch-up and training job is a
task on a :class:`Worker`. Its queue is bounded, so a flood of events (a misbehaving gateway, an
API asking for a hundred fits) is refused at ``submit`` instead of growing without limit.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

log = logging.getLogger("rehab.learner")

__all__ = ["Worker"]


class Worker:
    """``threads`` threads running submitted calls in order; at most ``max_queued`` waiting.

    The threads are daemons: a worker never holds the interpreter at its exit (a learner whose
    start failed half-way must still exit, and a fit under way is not waited for: see
    ``learner.jobs``). ``shutdown(wait_s)`` lets the calls under way finish for that long.
    """

    def __init__(self, name: str, threads: int = 1, max_queued: int = 64) -> None:
        if threads < 1 or max_queued < 1:
            raise ValueError(f"a worker needs threads >= 1 and max_queued >= 1; got {threads}, {max_queued}")
        self.name, self.max_queued = name, max_queued
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._room = threading.BoundedSemaphore(max_queued)  # one per call waiting in the queue
        self._stopped = False
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True)
                         for i in range(threads)]  # fmt: skip
        for thread in self._threads:
            thread.start()

    def submit(self, fn: Callable, *args) -> bool:
        """Queue ``fn(*args)``; False (nothing queued) when the queue is full or the worker stopped."""
        if self._stopped or not self._room.acquire(blocking=False):
            return False
        self._calls.put((fn, args))
        return True

    def shutdown(self, wait_s: float = 0.0) -> bool:
        """Drop the queued calls; wait up to ``wait_s`` for the ones running (after that they run
        on, unjoined). True if every thread has ended."""
        self._stopped = True
        for _ in self._threads:
            self._calls.put(None)
        deadline = time.monotonic() + wait_s
        others = [thread for thread in self._threads if thread is not threading.current_thread()]
        for thread in others:
            thread.join(max(0.0, deadline - time.monotonic()))
        return not any(thread.is_alive() for thread in others)

    def _run(self) -> None:
        while (item := self._calls.get()) is not None:
            self._room.release()
            if self._stopped:
                continue  # dropped: only the shutdown's None ends the thread
            fn, args = item
            try:
                fn(*args)
            except Exception:  # noqa: BLE001 - a task's failure must not end the worker
                log.exception("%s: a task crashed", self.name)
