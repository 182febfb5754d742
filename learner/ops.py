"""The learner's control queryable (``{p}/learner/control``): what the REST service asks.

Each op validates its request, asks the piece that knows (the recording store and the
recorder, the training jobs, the registry and its announcer) and answers a dict. A handler
never blocks zenoh's callback thread: a trial still being stored is answered TimeoutError
(the asker retries), a fit is queued as a job. Errors map to the reply's error text
(``wire.rpc.serve_control``): ValueError for a bad request, LookupError for an unknown thing.
"""

from __future__ import annotations

from typing import Callable

from learner.jobs import TrainingJobs
from learner.model_package import ModelPackage
from learner.recorder import Recorder
from learner.announcer import ModelAnnouncer
from learner.registry import ModelRegistry, RegistryError
from learner.training import TrainingSpec

__all__ = ["LearnerOps"]


class LearnerOps:
    """The handlers of every control op, by name (:meth:`handlers`)."""

    def __init__(self, recorder: Recorder, jobs: TrainingJobs, registry: ModelRegistry,
                 announcer: ModelAnnouncer, specs: dict[str, TrainingSpec],
                 status: Callable[[], dict]) -> None:  # fmt: skip
        self.recorder, self.store, self.jobs = recorder, recorder.store, jobs
        self.registry, self.announcer, self.specs, self.status = registry, announcer, specs, status

    def handlers(self) -> dict:
        return {
            "trials": self.trials,
            "trial_samples": self.trial_samples,
            "train": self.train,
            "job": self.job,
            "versions": self.versions,
            "version": self.version,
            "current": self.current,
            "promote": self.promote,
            "rollback": self.rollback,
            "status": lambda req, key: self.status(),
            "model_profile": self.model_profile,
        }

    # -- recorded trials -----------------------------------------------------------------------
    def _trial_summary(self, uid: str) -> dict:
        h = self.store.header(uid)
        meta = h.get("meta", {})
        return {"trial_uid": uid, "task": h["task"], "device_id": h["device_id"],
                "session_id": h["session_id"], "n_samples": h["n_samples"], "source": h["source"],
                "metrics": h["metrics"], **{k: meta.get(k) for k in ("trial_id", "phase", "person", "assist")}}

    def trials(self, req, key) -> dict:
        session_id = req.params.get("session_id")
        out = []
        for uid in self.store.list():
            summary = self._trial_summary(uid)
            if session_id is None or summary["session_id"] == session_id:
                out.append(summary)
        return {"trials": out, "refused": dict(self.recorder.refusals)}

    def trial_samples(self, req, key) -> dict:
        uid = str(req.params.get("trial_uid", ""))
        rate = float(req.params.get("rate_hz", 100.0))
        if not 1.0 <= rate <= 1000.0:
            raise ValueError(f"rate_hz must be within 1..1000; got {rate}")
        if self.recorder.pending(uid):  # the asker retries: never block zenoh's callback thread
            raise TimeoutError(f"the recording of trial {uid!r} is still being stored; retry shortly")
        try:
            trial = self.store.load(uid)
        except KeyError:
            if uid in self.recorder.refusals:
                raise LookupError(f"trial {uid!r} was not kept: {self.recorder.refusals[uid]}") from None
            raise LookupError(f"no recorded trial {uid!r}") from None
        native = (trial.n_samples - 1) / max(float(trial.trial_time_s[-1] - trial.trial_time_s[0]), 1e-9)
        step = max(1, int(round(native / rate)))
        sl = slice(None, None, step)
        return {"trial_uid": uid, "rate_hz": native / step, "trial_time_s": trial.trial_time_s[sl].tolist(),
                "position_m": trial.position_m[sl].tolist(), "force_n": trial.force_n[sl].tolist(),
                "velocity_m_s": trial.velocity_m_s[sl].tolist(),
                "acceleration_m_s2": trial.acceleration_m_s2[sl].tolist(),
                "assist_force_n": trial.assist_force_n[sl].tolist(), "metrics": trial.metrics,
                "meta": trial.meta, "task": trial.task, "session_id": trial.session_id}

    # -- training jobs -------------------------------------------------------------------------
    def train(self, req, key) -> dict:
        p = req.params
        task = str(p.get("task", ""))
        spec = self.specs.get(task)
        if spec is None:
            raise ValueError(f"unknown task {task!r}; expected one of {sorted(self.specs)}")
        uids = [str(u) for u in p.get("trial_uids", [])]
        if not uids:
            raise ValueError("train needs a non-empty list 'trial_uids'")
        missing = [u for u in uids if u not in set(self.store.list())]
        if missing:
            raise LookupError(f"unknown or refused trial(s): {missing}")
        meta = {k: str(p[k]) for k in ("device_id", "therapist_id", "session_id") if k in p}
        job = self.jobs.start(task, spec, uids, meta, bool(p.get("promote", False)), p.get("n_components"))
        return job.as_dict()

    def job(self, req, key) -> dict:
        job = self.jobs.get(str(req.params.get("job_id", "")))
        if job is None:
            raise LookupError(f"no job {req.params.get('job_id')!r}")
        return job.as_dict()

    # -- model versions ------------------------------------------------------------------------
    def _task(self, req) -> str:
        task = str(req.params.get("task", ""))
        if task not in self.specs:
            raise ValueError(f"unknown task {task!r}; expected one of {sorted(self.specs)}")
        return task

    def versions(self, req, key) -> dict:
        task = self._task(req)
        current = self.registry.current(task)
        return {"task": task, "current": current.version_id if current else None,
                "versions": [v.as_dict() for v in self.registry.list(task)]}

    def version(self, req, key) -> dict:
        try:
            return self.registry.get(self._task(req), str(req.params.get("version_id", ""))).as_dict()
        except RegistryError as exc:
            raise LookupError(str(exc)) from None

    def current(self, req, key) -> dict:
        current = self.registry.current(self._task(req))
        return {"current": current.as_dict() if current else None}

    def promote(self, req, key) -> dict:
        try:
            return self.announcer.promote(self._task(req), str(req.params.get("version_id", ""))).as_dict()
        except RegistryError as exc:
            raise LookupError(str(exc)) from None

    def rollback(self, req, key) -> dict:
        task = self._task(req)
        try:
            return self.announcer.rollback(task).as_dict()
        except RegistryError as exc:
            raise RuntimeError(str(exc)) from None

    def model_profile(self, req, key) -> dict:
        """What a model learnt, for a clinician's figures: E[r|t] ± σ on a time grid and, for a
        1-D task, the E[r|h,t] surface with its σ over the demonstrated (h, t) range (Fig. 2)."""
        from learner.model_profile import model_profile

        task = self._task(req)
        version_id = str(req.params.get("version_id") or "")
        if not version_id:
            current = self.registry.current(task)
            if current is None:
                raise LookupError(f"task {task!r} has no current model")
            version_id = current.version_id
        n = int(req.params.get("points", 120))
        if not 10 <= n <= 400:
            raise ValueError(f"points must be within 10..400; got {n}")
        try:
            package = ModelPackage.from_bytes(self.registry.package_bytes(task, version_id))
        except RegistryError as exc:
            raise LookupError(str(exc)) from None
        return {"task": task, "version_id": version_id, "axes": list(package.axes),
                **model_profile(package.load_model(), n)}
