"""Training and models of :class:`clinic.service.SessionService`: a session's training job
(started through the bus, its end applied to the session once), adopting an existing model
version, and the cache of model versions an export shows.

A job's end reaches the session three ways, all applied once by :meth:`Training.reconcile_job`:
told by the bus (``on_job_ended``: the learner's JobEvent, see
:class:`clinic.zenoh_learner.LearnerClient`), or asked of the learner when a client reads the
job or its session still ``training``. A session in ``training`` across a restart of this
service stays there and is reconciled with the learner's job on the next read.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic.errors import Conflict, NotFound
from clinic.repositories import JobRepo, ModelCacheRepo, SessionRepo
from clinic.session_support import SessionContext, bus_error, summaries

__all__ = ["Training"]

log = logging.getLogger("clinic.service")


class Training:
    """Training jobs and model versions of sessions. ``session_of(session_id)`` is the
    service's session read (it reconciles a session still training)."""

    def __init__(self, ctx: SessionContext, *, min_demonstrations: int,
                 session_of: Callable[[str], dict]) -> None:
        self.ctx, self.db, self.bus, self.clock = ctx, ctx.db, ctx.bus, ctx.clock
        self.min_demonstrations, self.session_of = min_demonstrations, session_of
        # a bus that tells job ends (optional, see clinic.bus) has this part's on_job_ended
        self._told_job_ends = getattr(ctx.bus, "on_job_ended", None) is not None
        self._early_ends: dict[str, busmod.JobStatus] = {}  # told before train() stored the row

    def train(self, session_id: str, trial_ids: list[str] | None, promote: bool) -> dict:
        with self.db.transaction() as conn:
            session, trials = self.ctx.load(conn, session_id)
            new_state, picked = sm.check_train(sm.SessionState(session["state"]), summaries(trials),
                                               self.min_demonstrations, trial_ids)
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value, last_error=None)
        recordings = {t["trial_id"]: t.get("recording_id") or "" for t in trials}
        request = busmod.TrainRequest(session_id=session_id, task=session["task"],
                                      device_id=session["device_id"],
                                      therapist_id=session["therapist_id"], trial_ids=tuple(picked),
                                      parameters=session["parameters"],
                                      recording_ids=tuple(recordings.get(t, "") for t in picked))
        try:
            job_id = self.bus.train(request)
        except busmod.BusError as exc:
            with self.db.transaction() as conn:
                SessionRepo(conn).update(session_id, self.clock(), state=session["state"],
                                         last_error=exc.reason)
            raise bus_error(exc) from None
        with self.db.transaction() as conn:
            JobRepo(conn).add(job_id, session_id, picked, promote, self.clock())
            added = JobRepo(conn).get(job_id)
        if self._told_job_ends:  # after the row exists, on the worker that applies ends: see there
            self.ctx.events.submit(self._apply_early_end, job_id)
        return added

    def job(self, job_id: str) -> dict:
        return self.reconcile_job(job_id)

    def on_job_ended(self, status: busmod.JobStatus) -> None:
        """Bus callback (any thread): a job ended; apply it to its session without a client poll."""
        self.ctx.events.submit(self._reconcile_quietly, status.job_id, status)

    def _reconcile_quietly(self, job_id: str, told: busmod.JobStatus | None = None) -> None:
        try:
            self.reconcile_job(job_id, told)
        except NotFound:
            # a job this database never stored (another API instance started it), or one whose end
            # was told before train() stored its row: kept for _apply_early_end
            if told is not None:
                self._early_ends[job_id] = told
                while len(self._early_ends) > 64:
                    self._early_ends.pop(next(iter(self._early_ends)))
        except Exception:  # noqa: BLE001 - the worker must survive; the next read retries
            log.exception("applying the end of job %s failed", job_id)

    def _apply_early_end(self, job_id: str) -> None:
        """A job that ended at once (e.g. refused by the fit) may be told before train() stored
        its row; both run on the one events worker, so this, queued after the row, applies it."""
        told = self._early_ends.pop(job_id, None)
        if told is not None:
            self._reconcile_quietly(job_id, told)

    def reconcile_job(self, job_id: str, told: busmod.JobStatus | None = None) -> dict:
        """Apply an unfinished job's end to its session once: the end ``told`` by the bus, else
        the learner's answer now."""
        with self.db.connect() as conn:
            job = JobRepo(conn).get(job_id)
        if job is None:
            raise NotFound(f"job {job_id!r} does not exist")
        if job["state"] in ("succeeded", "failed"):
            return job
        if told is not None and told.state in ("succeeded", "failed"):
            status = told
        else:
            try:
                status = self.bus.job_status(job_id)
            except busmod.UnknownModel as exc:
                status = busmod.JobStatus(job_id, "failed", 1.0, error=f"learner lost the job: {exc.reason}")
            except busmod.BusError as exc:
                log.warning("job %s: learner not answering: %s", job_id, exc)
                return job
        with self.db.transaction() as conn:
            job = JobRepo(conn).get(job_id)
            if job["state"] in ("succeeded", "failed"):
                return job  # another request applied it meanwhile
            JobRepo(conn).update(job_id, self.clock(), state=status.state, progress=status.progress,
                                 model_version=status.model_version, error=status.error)
            session = SessionRepo(conn).get(job["session_id"])
            if status.state in ("succeeded", "failed") and session["state"] == sm.SessionState.TRAINING:
                if status.state == "succeeded":
                    SessionRepo(conn).update(session["session_id"], self.clock(),
                                             state=sm.next_state(session["state"], "training_succeeded").value,
                                             model_version=status.model_version)
                else:
                    SessionRepo(conn).update(session["session_id"], self.clock(),
                                             state=sm.next_state(session["state"], "training_failed").value,
                                             last_error=status.error)
            job = JobRepo(conn).get(job_id)
        if status.state == "succeeded" and job["promote"] and status.model_version:
            try:
                self.bus.promote(session["task"], status.model_version)
            except busmod.BusError as exc:
                with self.db.transaction() as conn:
                    JobRepo(conn).update(job_id, self.clock(), error=f"trained, but promotion "
                                         f"failed: {exc.reason}")
                job = self.reconcile_job(job_id)
        return job

    def adopt_model(self, session_id: str, version_id: str) -> dict:
        """Use an existing version ('current' = the task's current one) without demonstrating."""
        session = self.session_of(session_id)
        sm.next_state(session["state"], sm.SessionEvent.ADOPT_MODEL)
        try:
            if version_id == "current":
                current = [v for v in self.bus.list_model_versions(session["task"]) if v.current]
                if not current:
                    raise Conflict(f"task {session['task']!r} has no current model version")
                version_id = current[0].version_id
            else:
                self.bus.get_model_version(session["task"], version_id)
        except busmod.BusError as exc:
            raise bus_error(exc) from None
        with self.db.transaction() as conn:
            session, _ = self.ctx.load(conn, session_id)
            new_state = sm.next_state(session["state"], sm.SessionEvent.ADOPT_MODEL)
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value,
                                     model_version=version_id)
            return SessionRepo(conn).get(session_id)

    def cache_model(self, version: busmod.ModelVersion, body: dict) -> None:
        with self.db.transaction() as conn:
            ModelCacheRepo(conn).put(version.task, version.version_id, body, self.clock())
