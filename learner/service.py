"""The learner service: wires recording, catch-up, training jobs and the model registry to Zenoh.

Subscribes to every device's session events and state; records each trial and publishes its
verdict (``learner.recorder``), catches up on trials a device kept while we were away
(``learner.catch_up``, asking the gateway through ``learner.device_records``), trains model
versions as jobs and publishes each one's end (``learner.jobs``), answers the control ops
(``learner.ops``), announces the current version of each task and serves versions by id
(``learner.announcer``). It talks to the other services only through Zenoh — never a shared
filesystem.

Work off zenoh's callback threads runs on two bounded workers (``learner.workers``), never a
thread per event: storing and catching up trials (a few threads: a repair may wait on the
gateway for seconds) and training (one thread: a fit takes the CPU). A stop (SIGTERM) lets a
trial being stored finish (bounded), does not wait for a fit, and lets a version being written
finish (``learner.jobs``).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from learner.announcer import CONTENT_TYPE, ModelAnnouncer
from learner.catch_up import CatchUp
from learner.device_records import DeviceRecords
from learner.jobs import JobEvents, TrainingJob, TrainingJobs
from learner.ops import LearnerOps
from learner.recorder import Recorder, RecordingEvents, trial_uid
from learner.recording import RecordingStore
from learner.registry import ModelRegistry
from learner.storage import sweep_temporaries
from learner.training import TrainingSpec
from learner.workers import Worker
from wire import qos
from wire.keys import Keys
from wire.messages import DecodeCounters, ServiceStatus, SessionEvent, encode
from wire.rpc import answering, serve_control

log = logging.getLogger("rehab.learner")

__all__ = ["CONTENT_TYPE", "LearnerService", "TrainingJob", "trial_uid"]

#: Trial ends and catch-ups that may wait for a storing thread (each device has at most one of each).
STORING_QUEUE = 64


def device_of(key: str) -> str:
    """The device id in a ``{p}/device/{dev}/...`` key."""
    parts = key.split("/")
    return parts[parts.index("device") + 1]


class LearnerService:
    """Owns the learner's disk state and its Zenoh declarations; ``close()`` to stop."""

    def __init__(self, session, keys: Keys, data_dir: str | Path, specs: dict[str, TrainingSpec],
                 instance: str = "learner-1", repair_timeout_s: float = 5.0,
                 signing_key: Ed25519PrivateKey | None = None):  # fmt: skip
        """``signing_key`` signs every announcement and blob (``wire.model_signing``); without
        one they go out unsigned, which a verifying assist refuses."""
        self.session, self.keys, self.specs, self.instance = session, keys, specs, instance
        if signing_key is None:
            log.warning("no model-signing key: models are announced UNSIGNED (assists that verify refuse them)")
        root = Path(data_dir)
        self.store = RecordingStore(root / "trials")
        self.registry = ModelRegistry(root / "models")
        self._sweep(root)
        for path in self.registry.sweep_orphans():
            log.warning("removed %s: a model package whose metadata was never written (a learner "
                        "killed while adding it; never listed)", path)
        self.counters = {"state": DecodeCounters(), "session": DecodeCounters(), "control": DecodeCounters()}
        self.repair_timeout_s = repair_timeout_s
        self._stop = threading.Event()
        self._storing = Worker("learner-store", threads=4, max_queued=STORING_QUEUE)
        device_records = DeviceRecords(session, keys, repair_timeout_s)
        self.events = RecordingEvents(session, keys)
        self.recorder = Recorder(self.store, device_records, self.events, self._storing, self.counters["state"])
        self.catch_up = CatchUp(device_records, self.recorder, self._storing)
        self.announcer = ModelAnnouncer(session, keys, self.registry, specs, signing_key)
        self.job_events = JobEvents(session, keys)
        self.jobs = TrainingJobs(self.store, self.registry, self.announcer.promote, self._stop,
                                 ended=self.job_events.ended)
        self.ops = LearnerOps(self.recorder, self.jobs, self.registry, self.announcer, specs, self._status_counters)
        self._declared = [
            session.declare_subscriber(keys.all_devices("session"), self._on_session),
            session.declare_subscriber(keys.all_devices("state"), self._on_state),
            session.declare_queryable(keys.learner_control, serve_control(self.ops.handlers(), self.counters["control"])),
            session.declare_queryable(f"{keys.prefix}/models/*/versions/*", answering(self.announcer.on_version_query)),
            session.declare_queryable(f"{keys.prefix}/models/*/current", answering(self.announcer.on_current_query)),
            session.liveliness().declare_token(keys.alive("learner", instance)),
        ]
        self._status_pub = session.declare_publisher(f"{keys.prefix}/learner/{instance}/status", **qos.STATUS.kwargs())
        self._status_thread = threading.Thread(target=self._status_loop, name="learner-status", daemon=True)
        self._status_thread.start()

    @staticmethod
    def _sweep(root: Path) -> None:
        """A learner SIGKILLed inside a write leaves its temporary file (never a listed trial or
        version: those appear only when complete): remove them before this learner writes."""
        folders = [root / "trials", root / "models" / "current",
                   *(p for p in (root / "models" / "versions").iterdir() if p.is_dir())]  # fmt: skip
        for folder in folders:
            for path in sweep_temporaries(folder):
                log.warning("removed %s, left by a learner killed while writing it", path)

    # -- the bus's callbacks (zenoh's threads) -------------------------------------------------
    def _on_session(self, sample) -> None:
        event = self.counters["session"].try_decode(sample.payload.to_bytes(), SessionEvent)
        if event is None:
            return
        device = device_of(str(sample.key_expr))
        if self.recorder.on_session(device, event):
            self.catch_up.later(device)

    def _on_state(self, sample) -> None:
        device = device_of(str(sample.key_expr))
        self.catch_up.first_sight(device)  # trials this device ended while we were down
        if self.recorder.recording(device):  # else do not pay for its payload's copy
            self.recorder.on_state(device, sample.payload.to_bytes())

    # -- status --------------------------------------------------------------------------------
    def _status_counters(self) -> dict:
        return {**self.recorder.stats, "jobs": self.jobs.count, "recording": self.recorder.in_progress(),
                "rejected": {k: c.snapshot() for k, c in self.counters.items()}}

    def _status_loop(self) -> None:
        seq = 0
        while not self._stop.wait(1.0):
            seq += 1
            status = ServiceStatus(seq, time.time_ns(), "learner", self.instance, self._status_counters())
            try:
                self._status_pub.put(encode(status))
            except Exception:  # the session may be closing
                return

    def close(self, commit_wait_s: float = 30.0) -> None:
        """Stop: queued work dropped, a fit under way abandoned (its thread is a daemon), a
        version being written let finish (``commit_wait_s`` at most) and no later one begun."""
        if self._stop.is_set():
            return  # closed already
        self._stop.set()
        # A trial being stored is let finish (a repair waits on the gateway at most the repair
        # timeout); one cut short leaves no file (atomic writes) and the gateway's record, which
        # the next start catches up from.
        if not self._storing.shutdown(wait_s=self.repair_timeout_s + 2.0):
            log.warning("a trial was still being stored %.0f s after the stop", self.repair_timeout_s + 2.0)
        self.jobs.shutdown()
        if not self.jobs.commit.acquire(timeout=commit_wait_s):
            log.warning("a model version was still being written %.0f s after the stop", commit_wait_s)
        for entity in (*self._declared, self.events, self.job_events):
            try:
                entity.undeclare()
            except Exception:
                pass
