"""The learner's catch-up (``learner.catch_up.CatchUp``) alone, with stand-ins for the device's
answers, the recorder and the worker: which kept trials it stores, and that a request while one
runs makes it look once more (the device may have listed before its latest trial ended)."""

from __future__ import annotations

from learner.catch_up import CatchUp
from learner.recorder import trial_uid

DEVICE = "hd2-1"


def _entry(trial_id: int, complete: bool = True, started_ns: int = 10_000_000) -> dict:
    return {"trial_id": trial_id, "started_ns": started_ns * trial_id, "complete": complete, "task": "door",
            "session_id": "s-1", "phase": "demonstration", "person": "therapist", "assist": False}


class _Records:
    def __init__(self, kept: list[dict]) -> None:
        self.kept_now, self.asked = kept, 0

    def kept(self, device: str) -> list[dict]:
        self.asked += 1
        return list(self.kept_now)


class _Store:
    def __init__(self, uids: list[str]) -> None:
        self.uids = uids

    def list(self) -> list[str]:
        return list(self.uids)


class _Recorder:
    def __init__(self, stored: list[str], pending: set[str]) -> None:
        self.store, self._pending, self.caught_up = _Store(stored), pending, []

    def pending(self, uid: str) -> bool:
        return uid in self._pending

    def store_caught_up(self, recording) -> None:
        self.caught_up.append((recording.trial_uid, recording.task, recording.meta["caught_up"]))
        self.store.uids.append(recording.trial_uid)


class _Worker:
    """Runs what it is given when the test says (``run_next``)."""

    def __init__(self) -> None:
        self.queued = []

    def submit(self, fn, *args) -> bool:
        self.queued.append((fn, args))
        return True

    def run_next(self) -> None:
        fn, args = self.queued.pop(0)
        fn(*args)


def uid(trial_id: int) -> str:
    return trial_uid(DEVICE, trial_id, 10_000_000 * trial_id)


def test_only_complete_trials_neither_stored_nor_pending_are_caught_up():
    records = _Records([_entry(1), _entry(2), _entry(3), _entry(4, complete=False), {"trial_id": "x"}])
    recorder = _Recorder(stored=[uid(1)], pending={uid(2)})
    CatchUp(records, recorder, _Worker()).once(DEVICE)
    assert recorder.caught_up == [(uid(3), "door", True)]


def test_a_request_while_a_catch_up_runs_makes_it_look_once_more():
    records, recorder, worker = _Records([_entry(1)]), _Recorder([], set()), _Worker()
    catch_up = CatchUp(records, recorder, worker)
    catch_up.first_sight(DEVICE)
    catch_up.first_sight(DEVICE)  # seen already: no second catch-up
    assert len(worker.queued) == 1

    def list_then_end_trial_2(device):  # trial 2 ends while the device is being listed (once)
        listed = _Records.kept(records, device)
        if records.asked == 1:
            catch_up.later(DEVICE)
            records.kept_now = [_entry(1), _entry(2)]
        return listed

    records.kept = list_then_end_trial_2
    worker.run_next()
    assert len(worker.queued) == 0  # ran again in the same task, not queued twice
    assert [u for u, _, _ in recorder.caught_up] == [uid(1), uid(2)] and records.asked == 2
    catch_up.later(DEVICE)  # idle again: a new request is queued
    assert len(worker.queued) == 1
