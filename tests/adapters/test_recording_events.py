"""The learner tells when a trial's recording is stored or refused (RecordingEvent on
``{p}/learner/recordings``), and the REST service's bus waits for that instead of polling the
learner — asking it only as a fallback for an event it missed (issue 12).

In process: the learner and the bus share one zenoh peer session that connects nowhere (a
session delivers its own publications to its own subscribers); nothing leaves the process.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from clinic import wire_mapping as wm
from clinic.zenoh_bus import ZenohBus, _Trial
from learner.recording import TrialRecording
from learner.service import LearnerService
from rehab.processes import wait_until
from wire.keys import Keys
from wire.messages import RecordingEvent, SessionEvent, decode, encode
from wire.network import NetworkSettings

DEVICE, STARTED_NS = "hd2-1", 1_700_000_000_123_000_000
UID = wm.learner_uid(DEVICE, 3, STARTED_NS)


@pytest.fixture
def session():
    s = NetworkSettings(mode="peer", connect=(), insecure=True).open_session()
    yield s
    s.close()


@pytest.fixture
def events(session) -> list[RecordingEvent]:
    """Every RecordingEvent published on the session, decoded."""
    got: list[RecordingEvent] = []
    sub = session.declare_subscriber(Keys("rehab").learner_recordings,
                                     lambda s: got.append(decode(s.payload.to_bytes(), RecordingEvent)))
    yield got
    sub.undeclare()


def recording(uid: str = UID, n: int = 50, gap: bool = False) -> TrialRecording:
    rec = TrialRecording(uid, "door", DEVICE, "s-1", {"trial_id": 3, "started_ns": STARTED_NS})
    z = np.zeros(3)
    for i in range(n):
        if not (gap and i == 10):
            rec.add(i, i * 0.001, z, z, z, z, z)
    return rec


def ended() -> SessionEvent:
    return SessionEvent(seq=2, stamp_ns=STARTED_NS + 1, event="trial_ended", session_id="s-1", trial_id=3,
                        task="door", metrics={"end_reason": "timeout"})  # fmt: skip


def test_the_learner_tells_a_stored_recording_once_it_is_on_disk(session, events, tmp_path):
    learner = LearnerService(session, Keys("rehab"), tmp_path, specs={})
    try:
        learner._finishing.add(UID)
        learner._finish(recording(), ended())
        event = first(events)
        assert (event.event, event.trial_uid, event.device_id, event.trial_id, event.session_id,
                event.n_samples, event.source) == ("stored", UID, DEVICE, 3, "s-1", 50, "stream")  # fmt: skip
        assert learner.store.header(UID)["n_samples"] == 50  # on disk before it was told
        assert not learner._pending(UID)  # and no longer "being stored"
    finally:
        learner.close()


def test_the_learner_tells_a_refusal_with_its_reason(session, events, tmp_path):
    learner = LearnerService(session, Keys("rehab"), tmp_path, specs={}, repair_timeout_s=0.1)
    try:
        learner._finish(recording(gap=True), ended())  # a gap, and no gateway to repair it from
        event = first(events)
        assert event.event == "refused" and event.trial_uid == UID
        assert "missing" in event.reason and event.reason == learner.refusals[UID]
    finally:
        learner.close()


def first(events: list):
    return wait_until(lambda: events and events[0], 5.0, "the learner's recording event")


class Learner:
    """The bus's view of a learner: online, answering 'trials' from a list (counted)."""

    def __init__(self, summaries: list[dict] | None = None) -> None:
        self.summaries, self.asked = summaries or [], 0

    def __call__(self, op: str, params: dict, unknown=None) -> dict:
        assert op == "trials", op
        self.asked += 1
        return {"trials": list(self.summaries), "refused": {}}


def bus_with_trial(session, learner: Learner, retry_s: float) -> ZenohBus:
    bus = ZenohBus(session, recording_timeout_s=10.0, recording_retry_s=retry_s)
    bus._learner_online = lambda: True
    bus._learner = learner
    bus._trials["t-1"] = _Trial(DEVICE, "s-1", "demonstration", device_trial_id=3, started_ns=STARTED_NS)
    return bus


def publish_later(session, event: RecordingEvent, after_s: float = 0.2) -> threading.Timer:
    pub = session.declare_publisher(Keys("rehab").learner_recordings)
    timer = threading.Timer(after_s, lambda: pub.put(encode(event)))
    timer.start()
    return timer


def event(kind: str, reason: str = "") -> RecordingEvent:
    return RecordingEvent(seq=1, stamp_ns=1, event=kind, trial_uid=UID, device_id=DEVICE, trial_id=3,
                          session_id="s-1", n_samples=0 if reason else 4000,
                          source="" if reason else "stream", reason=reason)  # fmt: skip


def test_a_demonstration_end_waits_for_the_learner_event_without_asking(session):
    learner = Learner()
    bus = bus_with_trial(session, learner, retry_s=30.0)  # no fallback within the test
    try:
        timer = publish_later(session, event("stored"))
        result = bus.stop_recording("t-1")
        timer.join()
        assert result.accepted and result.recording_id == UID and result.n_samples == 4000
        assert learner.asked == 0  # told, not polled
    finally:
        bus.close()


def test_a_refusal_event_ends_the_wait_with_its_reason(session):
    learner = Learner()
    bus = bus_with_trial(session, learner, retry_s=30.0)
    try:
        timer = publish_later(session, event("refused", "trial hd2-1-3: 2 sample(s) missing"))
        result = bus.stop_recording("t-1")
        timer.join()
        assert not result.accepted and result.reason == "trial hd2-1-3: 2 sample(s) missing"
        assert learner.asked == 0
    finally:
        bus.close()


def test_a_missed_event_is_made_up_for_by_asking_the_learner(session):
    learner = Learner([{"trial_uid": UID, "device_id": DEVICE, "trial_id": 3, "n_samples": 4000}])
    bus = bus_with_trial(session, learner, retry_s=0.05)  # no event is ever published
    try:
        result = bus.stop_recording("t-1")
        assert result.accepted and result.recording_id == UID
        assert learner.asked >= 1
    finally:
        bus.close()
