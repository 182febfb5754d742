"""The learner's worker (``learner.workers.Worker``): calls run in order on its threads, at most
``max_queued`` wait, a full queue refuses at ``submit``, and a shutdown drops what waits."""

from __future__ import annotations

import threading

import pytest

from learner.workers import Worker


def test_calls_run_in_order_and_a_full_queue_refuses_the_next():
    release, running, ran = threading.Event(), threading.Event(), []

    def block():
        running.set()
        release.wait(10)

    worker = Worker("test", threads=1, max_queued=2)
    try:
        assert worker.submit(block)
        assert running.wait(10)  # taken off the queue: two places free again
        assert worker.submit(ran.append, 1) and worker.submit(ran.append, 2)
        assert not worker.submit(ran.append, 3)  # full: refused, never run
        release.set()
        done = threading.Event()
        assert _submit_when_room(worker, done.set)
        assert done.wait(10)
        assert ran == [1, 2]
    finally:
        release.set()
        worker.shutdown()


def test_a_shutdown_drops_the_queued_calls_and_refuses_new_ones():
    release, running, ran = threading.Event(), threading.Event(), []

    def block():
        running.set()
        release.wait(10)

    worker = Worker("test", threads=1, max_queued=4)
    assert worker.submit(block) and running.wait(10)
    assert worker.submit(ran.append, 1)
    assert not worker.shutdown(wait_s=0.05)  # the call under way is still running
    assert not worker.submit(ran.append, 2)
    release.set()
    assert worker.shutdown(wait_s=10)  # it finished, and the queued one was dropped
    assert ran == []


def test_its_threads_never_hold_the_interpreter_at_exit():
    worker = Worker("test", threads=2, max_queued=1)
    try:
        assert all(thread.daemon for thread in worker._threads)
    finally:
        worker.shutdown()


def test_a_crashing_call_does_not_end_the_worker():
    done = threading.Event()
    worker = Worker("test", threads=1, max_queued=2)
    try:
        assert worker.submit(lambda: 1 / 0)
        assert _submit_when_room(worker, done.set) and done.wait(10)
    finally:
        worker.shutdown()


def test_a_worker_needs_a_thread_and_room():
    with pytest.raises(ValueError, match="threads >= 1"):
        Worker("test", threads=0)


def _submit_when_room(worker: Worker, fn) -> bool:
    event = threading.Event()
    for _ in range(1000):
        if worker.submit(fn):
            return True
        event.wait(0.01)
    return False
