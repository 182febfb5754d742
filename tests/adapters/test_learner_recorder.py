"""The recorder (``learner.recorder.Recorder``) alone, on a real recording store and stand-ins
for the bus: a trial end is finished on the storing worker, and one the worker has no room for
is refused with a reason and told — never dropped silently, never left "being stored"."""

from __future__ import annotations

import numpy as np

from learner.recorder import Recorder, trial_uid
from learner.recording import RecordingStore
from wire.messages import DecodeCounters, SessionEvent


class _Events:
    def __init__(self) -> None:
        self.told: list[tuple] = []

    def stored(self, trial) -> None:
        self.told.append(("stored", trial.trial_uid))

    def refused(self, recording, reason: str) -> None:
        self.told.append(("refused", recording.trial_uid, reason))


class _Worker:
    def __init__(self, room: bool) -> None:
        self.room, self.max_queued, self.calls = room, 64, []

    def submit(self, fn, *args) -> bool:
        if self.room:
            self.calls.append((fn, args))
        return self.room


def _event(kind: str, trial_id: int = 3, stamp_ns: int = 5_000_000) -> SessionEvent:
    return SessionEvent(seq=1, stamp_ns=stamp_ns, event=kind, session_id="s-1", trial_id=trial_id,
                        task="door", metrics={"completed": True} if kind == "trial_ended" else {})  # fmt: skip


def _record_a_trial(recorder: Recorder) -> str:
    assert recorder.on_session("hd2-1", _event("trial_started")) is False
    rec = recorder._recordings["hd2-1"]
    z = np.zeros(3)
    for i in range(20):
        rec.add(i, i * 0.001, z, z, z, z, z)
    return rec.trial_uid


def test_a_trial_end_is_finished_on_the_worker_then_stored_and_told(tmp_path):
    events, worker = _Events(), _Worker(room=True)
    recorder = Recorder(RecordingStore(tmp_path), None, events, worker, DecodeCounters())
    uid = _record_a_trial(recorder)
    assert recorder.on_session("hd2-1", _event("trial_ended", stamp_ns=9_000_000)) is False
    assert recorder.pending(uid) and not events.told  # queued, not done on the caller's thread
    ((fn, args),) = worker.calls
    fn(*args)
    assert events.told == [("stored", uid)] and recorder.store.list() == [uid] and not recorder.pending(uid)


def test_a_trial_end_the_worker_has_no_room_for_is_refused_and_told(tmp_path):
    events = _Events()
    recorder = Recorder(RecordingStore(tmp_path), None, events, _Worker(room=False), DecodeCounters())
    uid = _record_a_trial(recorder)
    recorder.on_session("hd2-1", _event("trial_ended", stamp_ns=9_000_000))
    ((verdict, told_uid, reason),) = events.told
    assert (verdict, told_uid) == ("refused", uid) and "waiting to be stored" in reason
    assert recorder.refusals[uid] == reason and recorder.stats["trials_refused"] == 1
    assert not recorder.pending(uid) and recorder.store.list() == []


def test_an_end_of_a_trial_not_recorded_asks_for_a_catch_up(tmp_path):
    recorder = Recorder(RecordingStore(tmp_path), None, _Events(), _Worker(room=True), DecodeCounters())
    assert recorder.on_session("hd2-1", _event("trial_ended", trial_id=7)) is True
    assert trial_uid("hd 2", 7, 5_000_000) == "hd_2-7-5"
