"""The learner service: the Zenoh adapter around recording, training and the model registry.

Subscribes to every device's session events and state; records each trial (gap-checked, and
repaired from the gateway's own record when the stream lost samples) and publishes each
verdict as a ``RecordingEvent`` (stored / refused) on ``{p}/learner/recordings``; trains model
versions as background jobs; announces the current version of each task; serves versions by
id. It talks to the other services only through Zenoh — never a shared filesystem.

Work off zenoh's callback threads runs on two bounded pools, never a thread per event: storing
and catching up trials (a few workers: a repair may wait on the gateway for seconds), and
training (one daemon worker, :class:`_Trainer`: a fit takes the CPU; jobs queue behind it as
``queued``). A stop (SIGTERM) does not wait for a fit: the fit is dropped with the process, and
a version is committed only under ``_commit``, which :meth:`LearnerService.close` takes, so a
stop either lets a commit under way finish or keeps the next from starting — never half of one.
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from learner.model_package import ModelPackage
from learner.recording import RecordedTrial, RecordingRefused, RecordingStore, TrialRecording
from learner.registry import ModelRegistry, ModelVersion, RegistryError
from learner.storage import sweep_temporaries
from learner.training import TrainingRefused, TrainingSpec, train_package
from wire import qos
from wire.keys import Keys
from wire.messages import (
    DecodeCounters,
    ModelAnnouncement,
    ModelBlob,
    RecordingEvent,
    ServiceStatus,
    SessionEvent,
    TrialRecord,
    encode,
)
from wire.model_signing import sign_model
from wire.rpc import PeerUnavailable, RemoteError, answering, call, serve_control
from wire.state_batch import StateBatch

log = logging.getLogger("rehab.learner")

__all__ = ["LearnerService", "TrainingJob"]

_UID_BAD = re.compile(r"[^A-Za-z0-9_-]")
CONTENT_TYPE = "application/x-rehab-model-package+msgpack"


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rehab-lfd")
    except PackageNotFoundError:
        return "unknown"


def trial_uid(device_id: str, trial_id: int, started_ns: int) -> str:
    """A trial id unique across gateway restarts (the gateway's trial numbers restart at 1)."""
    return f"{_UID_BAD.sub('_', device_id)}-{trial_id}-{started_ns // 1_000_000}"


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


class LearnerService:
    """Owns the learner's disk state and its Zenoh declarations; ``close()`` to stop."""

    def __init__(self, session, keys: Keys, data_dir: str | Path, specs: dict[str, TrainingSpec],
                 instance: str = "learner-1", repair_timeout_s: float = 5.0,
                 signing_key: Ed25519PrivateKey | None = None):  # fmt: skip
        """``signing_key`` signs every announcement and blob (``wire.model_signing``); without
        one they go out unsigned, which a verifying assist refuses."""
        self.session, self.keys, self.specs, self.instance = session, keys, specs, instance
        self.signing_key = signing_key
        if signing_key is None:
            log.warning("no model-signing key: models are announced UNSIGNED (assists that verify refuse them)")
        root = Path(data_dir)
        self.store = RecordingStore(root / "trials")
        self.registry = ModelRegistry(root / "models")
        self._sweep(root)
        for path in self.registry.sweep_orphans():
            log.warning("removed %s: a model package whose metadata was never written (a learner "
                        "killed while adding it; never listed)", path)
        self.repair_timeout_s = repair_timeout_s
        self.counters = {"state": DecodeCounters(), "session": DecodeCounters(), "control": DecodeCounters()}
        self.stats = {"trials_saved": 0, "trials_repaired": 0, "trials_refused": 0, "trials_caught_up": 0,
                      "jobs": 0}
        self.refusals: dict[str, str] = {}
        self._recordings: dict[str, TrialRecording] = {}  # device id -> trial in progress
        self._finishing: set[str] = set()  # trial uids ended, being stored (or refused)
        self._seen_devices: set[str] = set()  # devices whose kept trials were looked at
        self._catching_up: set[str] = set()  # devices being caught up now
        self._catch_up_again: set[str] = set()  # ... and asked again meanwhile
        self._jobs: dict[str, TrainingJob] = {}
        self._lock = threading.Lock()
        self._storing = ThreadPoolExecutor(max_workers=4, thread_name_prefix="learner-store")
        self._training = _Trainer()
        self._commit = threading.Lock()  # held while a version is written; close() takes it
        self._recording_seq = 0
        self._recording_pub = session.declare_publisher(keys.learner_recordings, **qos.SESSION.kwargs())
        self._announce_seq = 0
        self._announcers = {}
        self._declared = [
            session.declare_subscriber(keys.all_devices("session"), self._on_session),
            session.declare_subscriber(keys.all_devices("state"), self._on_state),
            session.declare_queryable(keys.learner_control, serve_control(self._handlers(), self.counters["control"])),
            session.declare_queryable(f"{keys.prefix}/models/*/versions/*", answering(self._on_version_query)),
            session.declare_queryable(f"{keys.prefix}/models/*/current", answering(self._on_current_query)),
            session.liveliness().declare_token(keys.alive("learner", instance)),
        ]
        self._status_pub = session.declare_publisher(f"{keys.prefix}/learner/{instance}/status", **qos.STATUS.kwargs())
        self._stop = threading.Event()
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

    # -- recording ---------------------------------------------------------------------------
    @staticmethod
    def _device_of(key: str) -> str:
        parts = key.split("/")
        return parts[parts.index("device") + 1]

    def _on_session(self, sample) -> None:
        event = self.counters["session"].try_decode(sample.payload.to_bytes(), SessionEvent)
        if event is None:
            return
        device = self._device_of(str(sample.key_expr))
        if event.event == "trial_started":
            uid = trial_uid(device, event.trial_id, event.stamp_ns)
            meta = {"trial_id": event.trial_id, "phase": event.phase, "person": event.person,
                    "assist": event.assist, "params": event.params, "started_ns": event.stamp_ns}
            with self._lock:
                unended = self._recordings.get(device)
                self._recordings[device] = TrialRecording(uid, event.task, device, event.session_id, meta)
            if unended is not None and unended.trial_uid != uid:
                # Its end never came (the gateway restarted, or the event was lost): say why it is
                # not kept — unless the device still has it, which the catch-up then fetches.
                self.stats["trials_refused"] += 1
                self.refusals[unended.trial_uid] = (
                    f"device_lost: {device} started trial {event.trial_id} before trial "
                    f"{unended.meta['trial_id']} ended (its gateway restarted, or the end was lost)")
                log.warning("trial %s not kept: %s", unended.trial_uid, self.refusals[unended.trial_uid])
                self._tell_refused(unended, self.refusals[unended.trial_uid])
                self._catch_up_later(device)
        elif event.event == "trial_ended":
            with self._lock:
                recording = self._recordings.pop(device, None)
                ours = recording is not None and recording.meta["trial_id"] == event.trial_id
                if ours:
                    self._finishing.add(recording.trial_uid)
            if ours:
                # Finishing may query the gateway: never do it on zenoh's callback thread.
                self._storing.submit(self._finish, recording, event)
            else:  # a trial that started before we did (or while we were down): fetch it
                self._catch_up_later(device)

    def _on_state(self, sample) -> None:
        device = self._device_of(str(sample.key_expr))
        if device not in self._seen_devices:
            self._seen_devices.add(device)
            self._catch_up_later(device)  # trials this device ended while we were down
        recording = self._recordings.get(device)
        if recording is None:
            return  # not recording this device: do not pay for decoding its 1 kHz stream
        batch = self.counters["state"].try_decode(sample.payload.to_bytes(), StateBatch)
        if batch is not None and recording.meta["trial_id"] == batch.trial_id:
            v = batch.values  # rows in wire.COLUMNS order: every sample since the last message
            for b in range(0, batch.n * 22, 22):
                recording.add(int(v[b]), v[b + 2], v[b + 3:b + 6], v[b + 6:b + 9], v[b + 9:b + 12],
                              v[b + 12:b + 15], v[b + 18:b + 21])  # fmt: skip

    def _finish(self, recording: TrialRecording, event: SessionEvent) -> None:
        metrics = dict(event.metrics)
        stored: RecordedTrial | None = None
        try:
            if recording.complete_for(metrics) and recording.n_samples > 0:
                trial = recording.finish(metrics)
            else:
                trial = recording.repaired(self._device_record(recording), metrics)
                self.stats["trials_repaired"] += 1
            self.store.save(trial)
            self.stats["trials_saved"] += 1
            stored = trial
        except RecordingRefused as exc:
            self.stats["trials_refused"] += 1
            self.refusals[recording.trial_uid] = str(exc)
            log.warning("trial refused: %s", exc)
        except OSError as exc:  # disk full, read-only, gone: say so; atomic_write left no file
            self.stats["trials_refused"] += 1
            self.refusals[recording.trial_uid] = f"trial {recording.trial_uid} could not be stored: {exc}"
            log.error("trial %s not stored: %s", recording.trial_uid, exc)
        finally:
            with self._lock:
                self._finishing.discard(recording.trial_uid)
        # told once no longer pending: whoever acts on the event finds the trials op agreeing
        if stored is not None:
            self._tell_stored(stored)
        else:
            self._tell_refused(recording, self.refusals[recording.trial_uid])

    # -- recording events --------------------------------------------------------------------
    def _tell(self, event: str, uid: str, device: str, meta: dict, session_id: str,
              n_samples: int = 0, source: str = "", reason: str = "") -> None:
        """Publish a RecordingEvent (after the trial's file is committed, or its refusal noted,
        and it is no longer pending)."""
        with self._lock:
            self._recording_seq += 1
            seq = self._recording_seq
        msg = RecordingEvent(seq=seq, stamp_ns=time.time_ns(), event=event, trial_uid=uid,
                             device_id=device, trial_id=int(meta.get("trial_id", 0)),
                             session_id=session_id, n_samples=n_samples, source=source,
                             reason=reason[:4096])  # fmt: skip
        try:
            self._recording_pub.put(encode(msg))
        except Exception:  # noqa: BLE001 - closing: the trials op still answers for it
            log.info("recording event for %s not published (session closing)", uid)

    def _tell_stored(self, trial: RecordedTrial) -> None:
        self._tell("stored", trial.trial_uid, trial.device_id, trial.meta, trial.session_id,
                   trial.n_samples, trial.source)  # fmt: skip

    def _tell_refused(self, recording: TrialRecording, reason: str) -> None:
        self._tell("refused", recording.trial_uid, recording.device_id, recording.meta,
                   recording.session_id, reason=reason)  # fmt: skip

    # -- catching up -------------------------------------------------------------------------
    def _catch_up_later(self, device: str) -> None:
        with self._lock:
            if device in self._catching_up:
                self._catch_up_again.add(device)  # it may have listed before this trial ended
                return
            self._catching_up.add(device)
        self._storing.submit(self._catch_up, device)

    def _catch_up(self, device: str) -> None:
        while True:
            try:
                self._catch_up_once(device)
            except Exception:  # noqa: BLE001 - a catch-up must never leave the device marked busy
                log.exception("catching up %s failed", device)
            with self._lock:
                if device not in self._catch_up_again:
                    self._catching_up.discard(device)
                    return
                self._catch_up_again.discard(device)

    def _catch_up_once(self, device: str) -> None:
        """Store the complete trials ``device`` still keeps that we have not (we were down, or
        started mid-trial), from the device's own record; each is a normal stored trial with
        ``source="device"`` and ``meta["caught_up"]``."""
        keys = self.keys.for_device(device)
        try:
            kept = call(self.session, keys.trials, "list", {}, self.repair_timeout_s)["trials"]
        except (PeerUnavailable, RemoteError, KeyError, TypeError) as exc:
            log.info("could not list the trials %s keeps: %s", device, exc)
            return
        stored = set(self.store.list())
        for entry in kept:
            try:
                uid = trial_uid(device, int(entry["trial_id"]), int(entry["started_ns"]))
            except (KeyError, TypeError, ValueError):
                continue
            if not entry.get("complete") or uid in stored or self._pending(uid):
                continue
            meta = {"trial_id": int(entry["trial_id"]), "phase": str(entry.get("phase", "")),
                    "person": str(entry.get("person", "")), "assist": bool(entry.get("assist")),
                    "params": {}, "started_ns": int(entry["started_ns"]), "caught_up": True}
            recording = TrialRecording(uid, str(entry.get("task", "")), device,
                                       str(entry.get("session_id", "")), meta)
            try:
                data, metrics = self._device_record(recording, with_metrics=True)
                trial = recording.repaired(data, metrics)
                self.store.save(trial)
                self.refusals.pop(uid, None)
                self.stats["trials_caught_up"] += 1
                log.info("caught up trial %s from %s's record", uid, device)
            except (RecordingRefused, OSError) as exc:
                self.refusals[uid] = str(exc)
                log.warning("trial not caught up: %s", exc)
                self._tell_refused(recording, str(exc))
            else:
                self._tell_stored(trial)

    def _pending(self, uid: str) -> bool:
        """True while ``uid`` is still being recorded or stored."""
        with self._lock:
            return uid in self._finishing or any(r.trial_uid == uid for r in self._recordings.values())

    def _device_record(self, recording: TrialRecording, with_metrics: bool = False):
        keys = self.keys.for_device(recording.device_id)
        trial_id = recording.meta["trial_id"]
        try:
            record: TrialRecord = call(self.session, keys.trial(trial_id), "get", {}, self.repair_timeout_s,
                                       payload_type=TrialRecord)
        except (PeerUnavailable, RemoteError) as exc:
            raise RecordingRefused(
                f"trial {recording.trial_uid}: {recording.missing} sample(s) missing in {recording.gaps} "
                f"gap(s) and the device record is unavailable ({exc})"
            ) from None
        rows = record.rows()
        cols = {name: i for i, name in enumerate(record.columns)}
        try:
            def vec(prefix: str):
                return rows[:, [cols[f"{prefix}_{axis}"] for axis in "xyz"]]
            data = {"seq": rows[:, cols["seq"]].astype("int64"), "trial_time_s": rows[:, cols["trial_time_s"]],
                    "position_m": vec("position_m"), "velocity_m_s": vec("velocity_m_s"),
                    "acceleration_m_s2": vec("acceleration_m_s2"), "force_n": vec("force_n"),
                    "assist_force_n": vec("assist_force_n")}
        except KeyError as exc:
            raise RecordingRefused(f"trial {recording.trial_uid}: device record lacks column {exc}") from None
        if record.dropped_rows:
            raise RecordingRefused(f"trial {recording.trial_uid}: the device record itself dropped "
                                   f"{record.dropped_rows} row(s)")
        return (data, dict(record.metrics)) if with_metrics else data

    # -- control -----------------------------------------------------------------------------
    def _handlers(self):
        return {
            "trials": self._op_trials,
            "trial_samples": self._op_trial_samples,
            "train": self._op_train,
            "job": self._op_job,
            "versions": self._op_versions,
            "version": self._op_version,
            "current": self._op_current,
            "promote": self._op_promote,
            "rollback": self._op_rollback,
            "status": lambda req, key: self._status_counters(),
            "model_profile": self._op_model_profile,
        }

    def _trial_summary(self, uid: str) -> dict:
        h = self.store.header(uid)
        meta = h.get("meta", {})
        return {"trial_uid": uid, "task": h["task"], "device_id": h["device_id"],
                "session_id": h["session_id"], "n_samples": h["n_samples"], "source": h["source"],
                "metrics": h["metrics"], **{k: meta.get(k) for k in ("trial_id", "phase", "person", "assist")}}

    def _op_trials(self, req, key) -> dict:
        session_id = req.params.get("session_id")
        out = []
        for uid in self.store.list():
            summary = self._trial_summary(uid)
            if session_id is None or summary["session_id"] == session_id:
                out.append(summary)
        return {"trials": out, "refused": dict(self.refusals)}

    def _op_trial_samples(self, req, key) -> dict:
        uid = str(req.params.get("trial_uid", ""))
        rate = float(req.params.get("rate_hz", 100.0))
        if not 1.0 <= rate <= 1000.0:
            raise ValueError(f"rate_hz must be within 1..1000; got {rate}")
        if self._pending(uid):  # the asker retries: never block zenoh's callback thread
            raise TimeoutError(f"the recording of trial {uid!r} is still being stored; retry shortly")
        try:
            trial = self.store.load(uid)
        except KeyError:
            if uid in self.refusals:
                raise LookupError(f"trial {uid!r} was not kept: {self.refusals[uid]}") from None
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

    def _op_train(self, req, key) -> dict:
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
        if p.get("n_components") is not None:
            from dataclasses import replace
            spec = replace(spec, n_components=int(p["n_components"]))
        job = TrainingJob(job_id=uuid.uuid4().hex[:16], task=task)
        self._jobs[job.job_id] = job
        self.stats["jobs"] += 1
        meta = {k: str(p[k]) for k in ("device_id", "therapist_id", "session_id") if k in p}
        self._training.submit(self._run_job, job, spec, uids, meta, bool(p.get("promote", False)))
        return job.as_dict()

    def _run_job(self, job: TrainingJob, spec: TrainingSpec, uids: list[str], meta: dict, promote: bool) -> None:
        def progress(fraction: float, message: str) -> None:
            job.progress, job.message = round(fraction, 3), message

        job.state = "running"
        try:
            trials: list[RecordedTrial] = [self.store.load(u) for u in uids]
            meta = {**meta, "software_version": _software_version(), "created_at": time.time()}
            package = train_package(trials, spec, meta, progress)
            with self._commit:
                if self._stop.is_set():  # the learner is stopping: its fit is not stored
                    job.state, job.message = "failed", "the learner stopped before storing the fit"
                    return
                version = self.registry.add(package, {**package.metadata})
                if promote:
                    self._promote(spec.task, version.version_id)
            job.version = version.as_dict()
            job.state, job.progress, job.message = "succeeded", 1.0, f"version {version.version} ({version.version_id[:12]})"
        except (TrainingRefused, RegistryError, KeyError, ValueError) as exc:
            job.state, job.message = "failed", str(exc)
        except Exception as exc:  # a job must always end with a state the API can show
            log.exception("training job %s crashed", job.job_id)
            job.state, job.message = "failed", f"internal error: {type(exc).__name__}: {exc}"

    def _op_job(self, req, key) -> dict:
        job = self._jobs.get(str(req.params.get("job_id", "")))
        if job is None:
            raise LookupError(f"no job {req.params.get('job_id')!r}")
        return job.as_dict()

    def _task(self, req) -> str:
        task = str(req.params.get("task", ""))
        if task not in self.specs:
            raise ValueError(f"unknown task {task!r}; expected one of {sorted(self.specs)}")
        return task

    def _op_versions(self, req, key) -> dict:
        task = self._task(req)
        current = self.registry.current(task)
        return {"task": task, "current": current.version_id if current else None,
                "versions": [v.as_dict() for v in self.registry.list(task)]}

    def _op_version(self, req, key) -> dict:
        try:
            return self.registry.get(self._task(req), str(req.params.get("version_id", ""))).as_dict()
        except RegistryError as exc:
            raise LookupError(str(exc)) from None

    def _op_current(self, req, key) -> dict:
        current = self.registry.current(self._task(req))
        return {"current": current.as_dict() if current else None}

    def _op_model_profile(self, req, key) -> dict:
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

    def _op_promote(self, req, key) -> dict:
        try:
            return self._promote(self._task(req), str(req.params.get("version_id", ""))).as_dict()
        except RegistryError as exc:
            raise LookupError(str(exc)) from None

    def _op_rollback(self, req, key) -> dict:
        task = self._task(req)
        try:
            with self._lock:
                version = self.registry.rollback(task)
        except RegistryError as exc:
            raise RuntimeError(str(exc)) from None
        self._announce(version)
        return version.as_dict()

    def _promote(self, task: str, version_id: str) -> ModelVersion:
        # Verify the stored bytes load as a model before announcing: never announce a bad one.
        ModelPackage.from_bytes(self.registry.package_bytes(task, version_id)).load_model()
        version = self.registry.promote(task, version_id)
        self._announce(version)
        return version

    # -- models on the wire ------------------------------------------------------------------
    def _signature(self, version: ModelVersion) -> bytes:
        # Signed when sent, with the key held now: a rotated key re-signs every version.
        if self.signing_key is None:
            return b""
        return sign_model(self.signing_key, version.task, version.version_id, version.version)

    def _announcement(self, version: ModelVersion) -> ModelAnnouncement:
        self._announce_seq += 1
        return ModelAnnouncement(
            seq=self._announce_seq, stamp_ns=time.time_ns(), task=version.task, model_id=version.version_id,
            version=version.version, size_bytes=version.size_bytes,
            n_components=int(version.metadata.get("n_components", 0)),
            created_at=float(version.metadata.get("created_at", 0.0)),
            key=self.keys.model_version(version.task, version.version_id), signature=self._signature(version))

    def _announce(self, version: ModelVersion) -> None:
        pub = self._announcers.get(version.task)
        if pub is None:
            pub = self.session.declare_publisher(self.keys.model_current(version.task), **qos.MODELS.kwargs())
            self._announcers[version.task] = pub
        pub.put(encode(self._announcement(version)))

    def _on_current_query(self, query) -> None:
        task = str(query.key_expr).split("/")[-2]
        if task == "*":
            tasks = self.registry.tasks()
        elif task in self.specs:
            tasks = [task]
        else:
            return
        for name in tasks:
            current = self.registry.current(name)
            if current is not None:
                query.reply(self.keys.model_current(name), encode(self._announcement(current)))

    def _on_version_query(self, query) -> None:
        parts = str(query.key_expr).split("/")
        task, version_id = parts[-3], parts[-1]
        try:
            version = self.registry.get(task, version_id)
            body = self.registry.package_bytes(task, version_id)
        except RegistryError:
            return  # not ours / unknown: no reply, the caller times out or asks elsewhere
        blob = ModelBlob(seq=version.version, stamp_ns=time.time_ns(), task=task, model_id=version_id,
                         version=version.version, content_type=CONTENT_TYPE, body=body,
                         signature=self._signature(version))  # fmt: skip
        query.reply(self.keys.model_version(task, version_id), encode(blob))

    # -- status ------------------------------------------------------------------------------
    def _status_counters(self) -> dict:
        return {**self.stats, "recording": {d: r.n_samples for d, r in list(self._recordings.items())},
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
        self._storing.shutdown(wait=False, cancel_futures=True)
        self._training.shutdown()
        if not self._commit.acquire(timeout=commit_wait_s):
            log.warning("a model version was still being written %.0f s after the stop", commit_wait_s)
        for entity in (*self._declared, self._recording_pub):
            try:
                entity.undeclare()
            except Exception:
                pass


class _Trainer:
    """One daemon thread running training jobs in order. A ThreadPoolExecutor's threads are
    joined when the interpreter exits, so a SIGTERM during a fit waited for the fit (seconds to
    minutes); a daemon thread is dropped at exit instead. What it may be doing then is safe to
    drop: a fit (nothing on disk yet), never a commit (see ``LearnerService._commit``)."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="learner-train", daemon=True)
        self._thread.start()

    def submit(self, fn, *args) -> None:
        if self._stopped:
            raise RuntimeError("the trainer is stopped")
        self._jobs.put((fn, args))

    def shutdown(self) -> None:
        """Drop the queued jobs; the one running (if any) runs on, unjoined."""
        self._stopped = True
        self._jobs.put(None)

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None and not self._stopped:
            fn, args = item
            try:
                fn(*args)
            except Exception:  # noqa: BLE001 - _run_job reports its own failures
                log.exception("training job crashed")
