"""Session control: the state machine applied to the database, commands sent through the bus.

:class:`SessionService` is the only place where a state change happens. Pattern for every command
that involves the bus: (1) check the rules and write the intended state in one ``BEGIN
IMMEDIATE`` transaction (concurrent requests serialise here), (2) call the bus outside any
transaction, (3) on a bus refusal, compensate — undo step 1 — and raise :class:`Conflict`.

It is split by job into parts that share one :class:`~clinic.session_support.SessionContext`
(database, bus, clocks, the one events worker that applies the bus's callbacks in arrival
order): :class:`~clinic.session_trials.TrialRuns` (start, stop and end of trials, their
samples, restart recovery), :class:`~clinic.session_recordings.RecordingChecks` (unconfirmed
demonstrations made good when a learner has their recording),
:class:`~clinic.session_device_loss.DeviceLoss` (trials of a lost device, issue 12) and
:class:`~clinic.session_training.Training` (training jobs, adopting a model, the model cache).
This module keeps people, sessions (create, read, complete, abort, export), builds the parts,
subscribes them to the bus and forwards their methods: the REST routes see one service.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic.db import Database
from clinic.errors import Invalid, NotFound
from clinic.repositories import JobRepo, ModelCacheRepo, PeopleRepo, SessionRepo, TrialRepo
from clinic.session_device_loss import DEFAULT_DEVICE_LOST_DEADLINE_S, DeviceLoss
from clinic.session_recordings import RecordingChecks
from clinic.session_support import SessionContext, bus_error, model_body, new_id, summaries, utc_now
from clinic.session_training import Training
from clinic.session_trials import TrialRuns
from clinic.tasks import TASKS, validate_parameters

__all__ = ["SessionService", "utc_now", "bus_error", "model_body", "DEFAULT_DEVICE_LOST_DEADLINE_S"]

log = logging.getLogger("clinic.service")


class SessionService:
    """Sessions, trials and training jobs over a :class:`Database` and a :class:`ClinicBus`."""

    def __init__(self, db: Database, bus: busmod.ClinicBus, *, min_demonstrations: int,
                 clock: Callable[[], str] = utc_now, device_lost_deadline_s: float | None = None,
                 reconcile_every_s: float = 0.25,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.db, self.bus, self.clock = db, bus, clock
        self.min_demonstrations = min_demonstrations
        self.ctx = SessionContext(db, bus, clock, monotonic,
                                  ThreadPoolExecutor(max_workers=1, thread_name_prefix="clinic-events"))
        self.trial_runs = TrialRuns(self.ctx)
        self.recordings = RecordingChecks(self.ctx)
        self.device_loss = DeviceLoss(self.ctx, device_lost_deadline_s=device_lost_deadline_s,
                                      reconcile_every_s=reconcile_every_s)
        self.training = Training(self.ctx, min_demonstrations=min_demonstrations, session_of=self.session)
        bus.on_trial_ended(self.trial_runs.on_trial_ended)
        on_job_ended = getattr(bus, "on_job_ended", None)  # optional (see clinic.bus)
        if on_job_ended is not None:
            on_job_ended(self.training.on_job_ended)
        on_learner_online = getattr(bus, "on_learner_online", None)  # optional (see clinic.bus)
        if on_learner_online is not None and getattr(bus, "find_recording", None) is not None:
            on_learner_online(self.recordings.on_learner_online)
        on_recording_stored = getattr(bus, "on_recording_stored", None)  # optional (clinic.bus)
        if on_recording_stored is not None:
            on_recording_stored(self.recordings.on_recording_stored)
        on_device_lost = getattr(bus, "on_device_lost", None)  # optional (see clinic.bus)
        if on_device_lost is not None and getattr(bus, "device_history", None) is not None:
            on_device_lost(self.device_loss.on_device_lost)

    @property
    def device_lost_deadline_s(self) -> float:
        return self.device_loss.device_lost_deadline_s

    def close(self) -> None:
        self.ctx.closing.set()
        self.device_loss.close()
        self.recordings.close()
        self.ctx.events.shutdown(wait=True, cancel_futures=False)

    def drain(self, timeout_s: float = 5.0) -> None:
        """Wait until every queued bus event and catch-up question has been applied (tests,
        shutdown)."""
        self.recordings.rechecks.submit(lambda: None).result(timeout=timeout_s)
        self.ctx.events.submit(lambda: None).result(timeout=timeout_s)

    # ---------------------------------------------------------------- people
    def register(self, kind: str, person_id: str, actor: str | None) -> tuple[dict, bool]:
        """Register a pseudonymous patient/therapist; (row, created?) — idempotent."""
        with self.db.transaction() as conn:
            repo = PeopleRepo(conn, kind)
            created = repo.add(person_id, self.clock(), actor)
            return repo.get(person_id), created

    def person(self, kind: str, person_id: str) -> dict:
        with self.db.connect() as conn:
            row = PeopleRepo(conn, kind).get(person_id)
        if row is None:
            raise NotFound(f"{kind} {person_id!r} is not registered")
        return row

    # ---------------------------------------------------------------- sessions
    def create_session(self, body: dict[str, Any]) -> dict:
        task = TASKS.get(body["task"])
        if task is None:
            raise Invalid(f"unknown task {body['task']!r}; known: {sorted(TASKS)}", field="task")
        parameters = validate_parameters(task, body.get("parameters") or {})
        try:
            self.bus.device_status(body["device_id"])
        except busmod.UnknownDevice as exc:
            raise Invalid(exc.reason, field="device_id") from None
        except busmod.BusError as exc:
            raise bus_error(exc) from None
        session = {"session_id": new_id("s"), "task": task.task_id, "state": sm.SessionState.CREATED.value,
                   "patient_id": body["patient_id"], "therapist_id": body["therapist_id"],
                   "device_id": body["device_id"], "parameters": parameters, "created_at": self.clock()}
        with self.db.transaction() as conn:
            for kind in ("patient", "therapist"):
                if PeopleRepo(conn, kind).get(body[f"{kind}_id"]) is None:
                    raise Invalid(f"{kind} {body[f'{kind}_id']!r} is not registered; "
                                  f"POST /{kind}s first", field=f"{kind}_id")
            SessionRepo(conn).add(session)
            return SessionRepo(conn).get(session["session_id"])

    def session(self, session_id: str) -> dict:
        with self.db.connect() as conn:
            row = SessionRepo(conn).get(session_id)
            jobs = JobRepo(conn).for_session(session_id) if row else []
        if row is None:
            raise NotFound(f"session {session_id!r} does not exist")
        if row["state"] == sm.SessionState.TRAINING:
            for job in jobs:
                if job["state"] in ("queued", "running"):
                    self.reconcile_job(job["job_id"])
            with self.db.connect() as conn:
                row = SessionRepo(conn).get(session_id)
        return row

    def sessions(self, **filters: Any) -> list[dict]:
        with self.db.connect() as conn:
            return SessionRepo(conn).list(**filters)

    def trials(self, session_id: str) -> list[dict]:
        self.session(session_id)
        with self.db.connect() as conn:
            return TrialRepo(conn).for_session(session_id)

    def trial(self, trial_id: str) -> dict:
        return self.ctx.trial(trial_id)

    # ---------------------------------------------------------------- the parts' methods
    def start_trial(self, session_id: str, kind: sm.TrialKind, body: dict[str, Any]) -> dict:
        return self.trial_runs.start_trial(session_id, kind, body)

    def stop_trial(self, trial_id: str) -> dict:
        return self.trial_runs.stop_trial(trial_id)

    def trial_samples(self, trial_id: str, rate_hz: float) -> dict:
        return self.trial_runs.trial_samples(trial_id, rate_hz)

    def on_trial_ended(self, event: busmod.TrialEnded) -> None:
        self.trial_runs.on_trial_ended(event)

    def recover_after_restart(self) -> list[dict]:
        return self.trial_runs.recover_after_restart()

    def on_learner_online(self) -> None:
        self.recordings.on_learner_online()

    def on_recording_stored(self, stored: busmod.RecordingStored) -> None:
        self.recordings.on_recording_stored(stored)

    def recheck_recordings(self) -> list[str]:
        return self.recordings.recheck_recordings()

    def on_device_lost(self, device_id: str) -> None:
        self.device_loss.on_device_lost(device_id)

    def reconcile_trials(self, now_s: float | None = None) -> dict[str, sm.Reconciliation]:
        return self.device_loss.reconcile_trials(now_s)

    def train(self, session_id: str, trial_ids: list[str] | None, promote: bool) -> dict:
        return self.training.train(session_id, trial_ids, promote)

    def job(self, job_id: str) -> dict:
        return self.training.job(job_id)

    def on_job_ended(self, status: busmod.JobStatus) -> None:
        self.training.on_job_ended(status)

    def reconcile_job(self, job_id: str, told: busmod.JobStatus | None = None) -> dict:
        return self.training.reconcile_job(job_id, told)

    def adopt_model(self, session_id: str, version_id: str) -> dict:
        return self.training.adopt_model(session_id, version_id)

    def cache_model(self, version: busmod.ModelVersion, body: dict) -> None:
        self.training.cache_model(version, body)

    # ---------------------------------------------------------------- ending
    def complete(self, session_id: str) -> dict:
        with self.db.transaction() as conn:
            session, trials = self.ctx.load(conn, session_id)
            new_state = sm.check_complete(sm.SessionState(session["state"]), summaries(trials))
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value,
                                     ended_at=self.clock())
            return SessionRepo(conn).get(session_id)

    def abort(self, session_id: str, reason: str) -> dict:
        """Abort from any non-terminal state; a running trial is aborted and its device told."""
        with self.db.transaction() as conn:
            session, trials = self.ctx.load(conn, session_id)
            new_state = sm.next_state(session["state"], sm.SessionEvent.ABORT)
            running = [t for t in trials if t["status"] == sm.TrialStatus.RUNNING]
            for trial in running:
                TrialRepo(conn).end(trial["trial_id"], sm.TrialStatus.ABORTED.value,
                                    f"session aborted: {reason}", {}, self.clock())
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value,
                                     ended_at=self.clock(), last_error=reason)
            row = SessionRepo(conn).get(session_id)
        for trial in running:
            self.ctx.stop_quietly(trial["device_id"], trial["trial_id"], trial.get("device_trial_id"),
                               trial.get("device_started_ns"))
        return row

    # ---------------------------------------------------------------- export
    def export(self, session_id: str) -> dict:
        """Session, trials with metrics, training jobs and the model version, as one document."""
        session = self.session(session_id)
        with self.db.connect() as conn:
            trials = TrialRepo(conn).for_session(session_id)
            jobs = JobRepo(conn).for_session(session_id)
            model = (ModelCacheRepo(conn).get(session["task"], session["model_version"])
                     if session["model_version"] else None)
        if session["model_version"] and model is None:
            try:
                model = model_body(self.bus.get_model_version(session["task"], session["model_version"]))
            except busmod.BusError:
                model = {"version_id": session["model_version"], "task": session["task"]}
        return {"schema": "rehab-clinic-session-export/1", "exported_at": self.clock(),
                "session": session, "trials": trials, "jobs": jobs, "model_version": model}
