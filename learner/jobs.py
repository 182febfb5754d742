"""Training jobs: a fit of the stored trials, added to the registry as a new version.

Jobs run one at a time on one daemon worker (a fit takes the CPU; jobs queue behind it as
``queued``, at most ``MAX_QUEUED``). A stop (SIGTERM) does not wait for a fit: a
ThreadPoolExecutor's threads are joined when the interpreter exits, so a stop during a fit
waited for the fit (seconds to minutes); a daemon thread is dropped at exit instead. What it may
be doing then is safe to drop: a fit (nothing on disk yet), never a commit — a version is
written only under :attr:`TrainingJobs.commit`, which the service's close takes, so a stop
either lets a commit under way finish or keeps the next from starting, never half of one.

A job's end is told once, when its state is final: :class:`JobEvents` publishes it as a
``JobEvent`` on ``{p}/learner/jobs`` (the REST service waits for it instead of polling the
``job`` op, which stays the answer for an event it missed).
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from dataclasses import dataclass, field, replace
from typing import Callable

from learner.recording import RecordedTrial, RecordingStore
from learner.registry import ModelRegistry, ModelVersion, RegistryError
from learner.training import TrainingRefused, TrainingSpec, train_package
from learner.workers import Worker
from wire import qos
from wire.keys import Keys
from wire.messages import JobEvent, encode

log = logging.getLogger("rehab.learner")

__all__ = ["MAX_QUEUED", "JobEvents", "TrainingJob", "TrainingJobs"]

#: Jobs that may wait behind the running fit; a ``train`` beyond them is refused (retry later).
MAX_QUEUED = 32


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rehab-lfd")
    except PackageNotFoundError:
        return "unknown"


@dataclass
class TrainingJob:
    """A training job's progress as the API polls it."""

    job_id: str
    task: str
    state: str = "queued"  # queued | running | succeeded | failed
    progress: float = 0.0
    message: str = ""
    version: dict | None = None
    created_at: float = field(default_factory=time.time)

    def as_dict(self) -> dict:
        return {"job_id": self.job_id, "task": self.task, "state": self.state, "progress": self.progress,
                "message": self.message, "version": self.version, "created_at": self.created_at}


class JobEvents:
    """The ``JobEvent`` publisher (its own sequence numbers): :meth:`ended` of a job whose
    state is final (succeeded or failed)."""

    def __init__(self, session, keys: Keys) -> None:
        self._pub = session.declare_publisher(keys.learner_jobs, **qos.SESSION.kwargs())
        self._seq = 0
        self._lock = threading.Lock()

    def ended(self, job: TrainingJob) -> None:
        with self._lock:
            self._seq += 1
            seq = self._seq
        succeeded = job.state == "succeeded"
        msg = JobEvent(seq=seq, stamp_ns=time.time_ns(), job_id=job.job_id, task=job.task,
                       state="succeeded" if succeeded else "failed",
                       version_id=str((job.version or {}).get("version_id", "")) if succeeded else "",
                       error="" if succeeded else (job.message or "training failed")[:4096])  # fmt: skip
        try:
            self._pub.put(encode(msg))
        except Exception:  # noqa: BLE001 - closing: the job op still answers for it
            log.info("job event for %s not published (session closing)", job.job_id)

    def undeclare(self) -> None:
        self._pub.undeclare()


class TrainingJobs:
    """Every job since the start, and the worker that runs them."""

    def __init__(self, store: RecordingStore, registry: ModelRegistry,
                 promote: Callable[[str, str], ModelVersion], stopping: threading.Event,
                 ended: Callable[[TrainingJob], None] | None = None) -> None:  # fmt: skip
        """``promote(task, version_id)`` makes a new version current and announces it;
        ``stopping`` set means the learner is stopping: no fit is committed after it;
        ``ended(job)`` is told each job whose state became final (``JobEvents.ended``)."""
        self.store, self.registry, self.promote, self.stopping = store, registry, promote, stopping
        self.ended = ended
        self.commit = threading.Lock()  # held while a version is written; the service's close takes it
        self._jobs: dict[str, TrainingJob] = {}
        self._worker = Worker("learner-train", threads=1, max_queued=MAX_QUEUED)

    @property
    def count(self) -> int:
        return len(self._jobs)

    def start(self, task: str, spec: TrainingSpec, uids: list[str], meta: dict, promote: bool,
              n_components: int | None = None) -> TrainingJob:  # fmt: skip
        """Queue ``task``'s fit of the stored trials ``uids`` with ``spec`` (its K replaced if
        ``n_components``); RuntimeError when ``MAX_QUEUED`` jobs wait already."""
        if n_components is not None:
            spec = replace(spec, n_components=int(n_components))
        job = TrainingJob(job_id=uuid.uuid4().hex[:16], task=task)
        if not self._worker.submit(self._run, job, spec, uids, meta, promote):
            raise RuntimeError(f"{MAX_QUEUED} training jobs are queued already (or the learner is "
                               "stopping); retry when one has ended")
        self._jobs[job.job_id] = job
        return job

    def get(self, job_id: str) -> TrainingJob | None:
        return self._jobs.get(job_id)

    def shutdown(self) -> None:
        """Drop the queued jobs; a fit under way runs on, unjoined (its commit is refused)."""
        self._worker.shutdown()

    def _run(self, job: TrainingJob, spec: TrainingSpec, uids: list[str], meta: dict, promote: bool) -> None:
        try:
            self._fit(job, spec, uids, meta, promote)
        finally:  # told after the state is final, so a fallback ``job`` question agrees with it
            if self.ended is not None and job.state in ("succeeded", "failed"):
                try:
                    self.ended(job)
                except Exception:  # noqa: BLE001 - the job's end stands; the job op still says it
                    log.exception("telling the end of job %s failed", job.job_id)

    def _fit(self, job: TrainingJob, spec: TrainingSpec, uids: list[str], meta: dict, promote: bool) -> None:
        def progress(fraction: float, message: str) -> None:
            job.progress, job.message = round(fraction, 3), message

        job.state = "running"
        try:
            trials: list[RecordedTrial] = [self.store.load(u) for u in uids]
            meta = {**meta, "software_version": _software_version(), "created_at": time.time()}
            package = train_package(trials, spec, meta, progress)
            with self.commit:
                if self.stopping.is_set():  # the learner is stopping: its fit is not stored
                    job.state, job.message = "failed", "the learner stopped before storing the fit"
                    return
                version = self.registry.add(package, {**package.metadata})
                if promote:
                    self.promote(spec.task, version.version_id)
            job.version = version.as_dict()
            job.state, job.progress, job.message = "succeeded", 1.0, f"version {version.version} ({version.version_id[:12]})"
        except (TrainingRefused, RegistryError, KeyError, ValueError) as exc:
            job.state, job.message = "failed", str(exc)
        except Exception as exc:  # a job must always end with a state the API can show
            log.exception("training job %s crashed", job.job_id)
            job.state, job.message = "failed", f"internal error: {type(exc).__name__}: {exc}"
