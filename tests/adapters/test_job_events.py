"""The learner tells when a training job ends (JobEvent on ``{p}/learner/jobs``), and the REST
service's bus hands that end on instead of polling the learner's ``job`` op — which it asks only
as a slow fallback, and once when a learner comes online (issue 13).

In process: the learner and the bus share one zenoh peer session that connects nowhere (a
session delivers its own publications to its own subscribers); nothing leaves the process.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from clinic import bus as busmod
from clinic.db import Database
from clinic.fake_bus import FakeBus
from clinic.repositories import JobRepo, SessionRepo, TrialRepo
from clinic.service import SessionService
from clinic.zenoh_bus import ZenohBus
from learner.main import default_training_specs
from learner.recording import TrialRecording
from learner.service import LearnerService
from rehab.processes import wait_until
from wire.keys import Keys
from wire.messages import JobEvent, encode

DEVICE = "hd2-1"


@pytest.fixture
def events(published) -> list[JobEvent]:
    """Every JobEvent published on the session (tests/adapters/conftest.py), decoded."""
    return published(Keys("rehab").learner_jobs, JobEvent)


@pytest.fixture
def learner(session, tmp_path):
    service = LearnerService(session, Keys("rehab"), tmp_path, specs=default_training_specs())
    yield service
    service.close()


def store_door_trials(learner: LearnerService, n: int) -> list[str]:
    """``n`` 1.5 s door demonstrations (a push along x against a force), stored as recorded."""
    uids = []
    for k in range(n):
        uid = f"{DEVICE}-{k + 1}-{1_700_000_000_000 + k}"
        rec = TrialRecording(uid, "door", DEVICE, "s-1", {"trial_id": k + 1})
        for i in range(1500):
            t = i * 0.001
            x = 0.05 * t * (1.0 + 0.05 * k)
            rec.add(i, t, (x, 0.0, 0.0), (0.05, 0.0, 0.0), (0.0, 0.0, 0.0),
                    (2.0 + np.sin(3.0 * t) + 0.1 * k, 0.0, 0.0))  # fmt: skip
        learner.store.save(rec.finish())
        uids.append(uid)
    return uids


def train(bus: ZenohBus, uids: list[str]) -> str:
    return bus.train(busmod.TrainRequest(session_id="s-1", task="door", device_id=DEVICE,
                                         therapist_id="T-001", trial_ids=tuple(f"t-{i}" for i in range(len(uids))),
                                         recording_ids=tuple(uids)))  # fmt: skip


def first(events: list, what: str = "the learner's job event"):
    return wait_until(lambda: events and events[0], 20.0, what)


def test_the_learner_tells_a_job_end_once_its_state_is_final(learner, events):
    uids = store_door_trials(learner, 2)
    job = learner.jobs.start("door", learner.specs["door"], uids, {}, promote=False)
    event = first(events)
    assert (event.job_id, event.task, event.state) == (job.job_id, "door", "succeeded")
    assert job.state == "succeeded" and event.version_id == job.version["version_id"] and not event.error
    refused = learner.jobs.start("door", learner.specs["door"], uids[:1], {}, promote=False)
    wait_until(lambda: len(events) == 2, 20.0, "the refused job's event")
    assert (events[1].job_id, events[1].state, events[1].version_id) == (refused.job_id, "failed", "")
    assert events[1].error == refused.message and "at least 2" in events[1].error
    assert len(events) == 2  # once each


def test_the_rest_side_learns_a_job_end_from_the_event_without_asking(session, learner):
    """The bus's fallback is 60 s away: only the learner's JobEvent can bring the end in time
    (fails if the learner stops publishing it: tried, by dropping TrainingJobs.ended)."""
    uids = store_door_trials(learner, 2)
    bus = ZenohBus(session, job_retry_s=60.0)
    asked: list[str] = []
    real_status = bus.learner.job_status
    bus.learner.job_status = lambda job_id: (asked.append(job_id), real_status(job_id))[1]
    ended: list[busmod.JobStatus] = []
    bus.on_job_ended(ended.append)
    try:
        job_id = train(bus, uids)
        status = wait_until(lambda: ended and ended[0], 20.0, "the job's end at the bus")
        assert (status.job_id, status.state) == (job_id, "succeeded")
        assert status.model_version == learner.jobs.get(job_id).version["version_id"]
        failed_id = train(bus, uids[:1])  # refused by the fit at once: may be told before train returns
        failed = wait_until(lambda: len(ended) == 2 and ended[1], 20.0, "the failed job's end")
        assert (failed.job_id, failed.state) == (failed_id, "failed") and "at least 2" in failed.error
        assert asked == []  # told, never polled
        assert len(ended) == 2
    finally:
        bus.close()


def test_a_missed_event_is_caught_by_the_slow_question(session):
    """No learner publishes here: the bus learns the end only by asking, every job_retry_s."""
    bus = ZenohBus(session, job_retry_s=0.3)
    answers = {"j-1": {"job_id": "j-1", "state": "running", "progress": 0.5, "message": "", "version": None}}
    bus.learner._ask = lambda op, params, unknown=None: (
        {"job_id": "j-1"} if op == "train" else dict(answers[params["job_id"]]))
    ended: list[busmod.JobStatus] = []
    bus.on_job_ended(ended.append)
    try:
        assert train(bus, ["u-1"]) == "j-1"
        answers["j-1"] = {"job_id": "j-1", "state": "succeeded", "progress": 1.0, "message": "v1",
                          "version": {"version_id": "ab" * 32}}
        status = wait_until(lambda: ended and ended[0], 10.0, "the fallback's answer")
        assert (status.state, status.model_version) == ("succeeded", "ab" * 32)
    finally:
        bus.close()


def test_a_learner_back_is_asked_once_about_each_watched_job(session):
    bus = ZenohBus(session, job_retry_s=60.0)
    asked: list[str] = []

    def ask(op, params, unknown=None):
        if op == "train":
            return {"job_id": "j-2"}
        asked.append(params["job_id"])
        raise unknown("no job 'j-2'") if unknown else busmod.UnknownModel("no job 'j-2'")

    bus.learner._ask = ask
    ended: list[busmod.JobStatus] = []
    bus.on_job_ended(ended.append)
    try:
        train(bus, ["u-1"])
        bus.learner._learner_online()  # what the directory calls when a learner's token appears
        status = wait_until(lambda: ended and ended[0], 10.0, "the restarted learner's answer")
        assert (status.job_id, status.state) == ("j-2", "failed") and "lost the job" in status.error
        assert asked == ["j-2"]
    finally:
        bus.close()


def test_an_event_of_a_job_not_started_here_is_not_handed_on(session):
    bus = ZenohBus(session, job_retry_s=60.0)
    ended: list[busmod.JobStatus] = []
    bus.on_job_ended(ended.append)
    told = threading.Event()
    sub = session.declare_subscriber(Keys("rehab").learner_jobs, lambda s: told.set())
    try:
        session.put(Keys("rehab").learner_jobs, encode(JobEvent(seq=1, stamp_ns=1, job_id="other", task="door",
                                                                state="failed", error="x")))
        assert told.wait(5.0)
        wait_until(lambda: bus.learner._ended_jobs.get("other"), 5.0, "the bus noting the event")
        assert ended == []
    finally:
        sub.undeclare()
        bus.close()


# -- the REST service applying a told end (clinic.service.SessionService) ----------------------
class TellingBus(FakeBus):
    """A FakeBus whose learner tells a job's end through ``on_job_ended`` — here before
    ``train`` returns, so before the service has stored the job's row (a job refused at once)."""

    def __init__(self) -> None:
        super().__init__((DEVICE,))
        self.ended_callbacks: list = []
        self.service: SessionService | None = None

    def on_job_ended(self, callback) -> None:
        self.ended_callbacks.append(callback)

    def train(self, request: busmod.TrainRequest) -> str:
        job_id = super().train(request)
        for callback in self.ended_callbacks:
            callback(busmod.JobStatus(job_id, "succeeded", 1.0, model_version="v-told"))
        self.service.drain()  # the told end is applied (and finds no row) before train returns
        return job_id


def clinic_with_two_demonstrations(tmp_path) -> Database:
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
        for n in (1, 2):
            repo.add({"trial_id": f"t-{n}", "session_id": "s-1", "kind": "demonstration",
                      "person": "therapist", "impairment": None, "assist": False, "device_id": DEVICE,
                      "status": "running", "started_at": at})  # fmt: skip
            repo.end(f"t-{n}", "finished", "timeout", {}, at)
            repo.set_recording(f"t-{n}", True, "", f"rec-{n}")
    return db


def test_an_end_told_before_the_job_was_stored_is_applied_without_asking(tmp_path):
    """Fails without SessionService._apply_early_end (the session stays 'training': tried)."""
    bus, db = TellingBus(), clinic_with_two_demonstrations(tmp_path)
    service = SessionService(db, bus, min_demonstrations=2)
    bus.service = service
    try:
        job = service.train("s-1", None, promote=False)
        service.drain()
        with db.connect() as conn:
            session, stored = SessionRepo(conn).get("s-1"), JobRepo(conn).get(job["job_id"])
        assert (session["state"], session["model_version"]) == ("trained", "v-told")
        assert (stored["state"], stored["model_version"]) == ("succeeded", "v-told")
        assert bus.jobs[job["job_id"]]["polls"] == 0  # told, never asked
    finally:
        service.close()
        db.close()
