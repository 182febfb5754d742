"""Training jobs: a fit of the stored trials, added to the registry as a new version.

Jobs run one at a time on one daemon worker (a fit takes the CPU; jobs queue behind it as
``queued``, at most ``MAX_QUEUED``). A stop (SIGTERM) does not wait for a fit: a
ThreadPoolExecutor's threads are joined when the interpreter exits, so a stop during a fit
waited for the fit (seconds to minutes); a daemon thread is dropped at exit instead. What it may
be doing then is safe to drop: a fit (nothing on disk yet), never a commit — a version is
written only under :attr:`TrainingJobs.commit`, which the service's close takes, so a stop
either lets a commit under way finish or keeps the next from starting, never half of one.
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

log = logging.getLogger("rehab.learner")

__all__ = ["MAX_QUEUED", "TrainingJob", "TrainingJobs"]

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


class TrainingJobs:
    """Every job since the start, and the worker that runs them."""

    def __init__(self, store: RecordingStore, registry: ModelRegistry,
                 promote: Callable[[str, str], ModelVersion], stopping: threading.Event) -> None:  # fmt: skip
        """``promote(task, version_id)`` makes a new version current and announces it;
        ``stopping`` set means the learner is stopping: no fit is committed after it."""
        self.store, self.registry, self.promote, self.stopping = store, registry, promote, stopping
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
