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
from clinic.db import Database
from clinic.repositories import SessionRepo, TrialRepo
from clinic.service import SessionService
from clinic.zenoh_bus import ZenohBus
from clinic.zenoh_trials import _Trial
from learner.recording import TrialRecording
from learner.service import LearnerService
from rehab.processes import wait_until
from wire.keys import Keys
from wire.messages import RecordingEvent, SessionEvent, encode

DEVICE, STARTED_NS = "hd2-1", 1_700_000_000_123_000_000
UID = wm.learner_uid(DEVICE, 3, STARTED_NS)


@pytest.fixture
def events(published) -> list[RecordingEvent]:
    """Every RecordingEvent published on the session (tests/adapters/conftest.py), decoded."""
    return published(Keys("rehab").learner_recordings, RecordingEvent)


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
        learner.recorder._finishing.add(UID)
        learner.recorder.finish(recording(), ended())
        event = first(events)
        assert (event.event, event.trial_uid, event.device_id, event.trial_id, event.session_id,
                event.n_samples, event.source) == ("stored", UID, DEVICE, 3, "s-1", 50, "stream")  # fmt: skip
        assert learner.store.header(UID)["n_samples"] == 50  # on disk before it was told
        assert not learner.recorder.pending(UID)  # and no longer "being stored"
    finally:
        learner.close()


def test_the_learner_tells_a_refusal_with_its_reason(session, events, tmp_path):
    learner = LearnerService(session, Keys("rehab"), tmp_path, specs={}, repair_timeout_s=0.1)
    try:
        learner.recorder.finish(recording(gap=True), ended())  # a gap, and no gateway to repair it from
        event = first(events)
        assert event.event == "refused" and event.trial_uid == UID
        assert "missing" in event.reason and event.reason == learner.recorder.refusals[UID]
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
    bus.learner._online = lambda: True
    bus.learner._ask = learner
    bus.trials._trials["t-1"] = _Trial(DEVICE, "s-1", "demonstration", device_trial_id=3, started_ns=STARTED_NS)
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


# -- a learner back: the REST service listens for what it caught up (no polling) -------------

LOST = "the learner went offline before it stored the recording (restart it and repeat the trial)"


def clinic_with_unrecorded_demonstration(tmp_path, started_ns: int | None = STARTED_NS) -> Database:
    """A real SQLite file holding demonstration t-1 (device hd2-1's trial #3), finished while
    no learner was there to confirm its recording."""
    db = Database(str(tmp_path / "clinic.sqlite3"))
    db.migrate()
    at = "2026-12-15T16:00:00.000Z"
    with db.transaction() as conn:
        conn.execute("INSERT INTO patients (patient_id, created_at) VALUES ('P-0001', ?)", (at,))
        conn.execute("INSERT INTO therapists (therapist_id, created_at) VALUES ('T-001', ?)", (at,))
        SessionRepo(conn).add({"session_id": "s-1", "task": "door", "patient_id": "P-0001",
                               "therapist_id": "T-001", "device_id": DEVICE, "state": "demonstrating",
                               "created_at": at})  # fmt: skip
        repo = TrialRepo(conn)
        repo.add({"trial_id": "t-1", "session_id": "s-1", "kind": "demonstration",
                  "person": "therapist", "impairment": None, "assist": False, "device_id": DEVICE,
                  "status": "running", "started_at": at})  # fmt: skip
        repo.set_device_trial_id("t-1", 3, started_ns)
        repo.end("t-1", "finished", "timeout", {}, at)
        repo.set_recording("t-1", False, LOST)
    return db


def recording_of(db: Database, trial_id: str = "t-1") -> tuple:
    with db.connect() as conn:
        row = TrialRepo(conn).get(trial_id)
    return row["recording_accepted"], row["recording_id"]


def caught_up(uid: str = UID) -> RecordingEvent:
    return RecordingEvent(seq=1, stamp_ns=1, event="stored", trial_uid=uid, device_id=DEVICE,
                          trial_id=3, session_id="s-1", n_samples=4000, source="device")


@pytest.fixture
def clinic(session, tmp_path):
    """(service, bus, learner, db): the REST service's SessionService on a real database and a
    ZenohBus whose learner answers 'trials' from a list (counted)."""
    learner = Learner()
    bus = ZenohBus(session)
    bus.learner._online = lambda: True
    bus.learner._ask = learner
    db = clinic_with_unrecorded_demonstration(tmp_path)
    service = SessionService(db, bus, min_demonstrations=3)
    yield service, bus, learner, db
    service.close()
    bus.close()
    db.close()


def test_a_learner_back_is_asked_once_and_its_caught_up_recording_taken_from_its_event(clinic, session):
    service, bus, learner, db = clinic
    bus.devices.set_alive("rehab/alive/learner/learner-1", True)  # it starts, and has caught up nothing yet
    service.drain()
    assert learner.asked == 1 and recording_of(db) == (0, None)  # the one catch-up question
    pub = session.declare_publisher(Keys("rehab").learner_recordings)
    pub.put(encode(caught_up()))  # it fetched the trial from the device's record and says so
    wait_until(lambda: recording_of(db) == (1, UID), 5.0, "the demonstration marked recorded")
    assert learner.asked == 1  # told, not polled


def test_a_recording_of_the_same_number_on_a_restarted_gateway_is_not_taken(clinic, session):
    service, bus, learner, db = clinic
    pub = session.declare_publisher(Keys("rehab").learner_recordings)
    other = wm.learner_uid(DEVICE, 3, STARTED_NS + 60_000_000_000)  # another record's #3
    pub.put(encode(caught_up(other)))
    pub.put(encode(caught_up()))
    wait_until(lambda: recording_of(db)[0] == 1, 5.0, "the demonstration marked recorded")
    assert recording_of(db) == (1, UID) and learner.asked == 0


def test_a_recording_caught_up_before_the_rest_service_listened_is_found_by_the_one_question(
        session, tmp_path):  # fmt: skip
    learner = Learner([{"trial_uid": UID, "device_id": DEVICE, "trial_id": 3, "n_samples": 4000}])
    bus = ZenohBus(session)
    bus.learner._online = lambda: True
    bus.learner._ask = learner
    bus.devices.set_alive("rehab/alive/learner/learner-1", True)  # online before the service starts
    db = clinic_with_unrecorded_demonstration(tmp_path)
    service = SessionService(db, bus, min_demonstrations=3)
    try:
        service.drain()
        assert recording_of(db) == (1, UID) and learner.asked == 1
    finally:
        service.close()
        bus.close()
        db.close()
