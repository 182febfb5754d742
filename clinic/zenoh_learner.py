"""The learner client of :class:`clinic.zenoh_bus.ZenohBus`: recordings (the learner's
RecordingEvents, and the fallback question), training jobs (its JobEvents, and the fallback
question), model versions, a trial's samples."""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict

from clinic import bus as busmod
from clinic import wire_mapping as wm
from clinic.zenoh_devices import DeviceDirectory
from clinic.zenoh_trials import TrialCorrelator
from wire.keys import Keys
from wire.messages import DecodeCounters, JobEvent, RecordingEvent
from wire.rpc import PeerUnavailable, RemoteError, call

log = logging.getLogger("clinic.zenoh_bus")

__all__ = ["LearnerClient"]


class LearnerClient:
    """The learner: recordings (its RecordingEvents, the fallback question), training jobs
    (its JobEvents, handed on from a thread of their own; the fallback question), model
    versions and a trial's samples.

    Fed by the bus's subscribers on ``{p}/learner/recordings`` (:meth:`on_recording`) and
    ``{p}/learner/jobs`` (:meth:`on_job`); asks the
    learner's control queryable; knows which learner is online from ``devices`` and a trial's
    device number and start from ``trials``.
    """

    def __init__(self, session, keys: Keys, devices: DeviceDirectory, trials: TrialCorrelator, *,
                 timeout_s: float, recording_timeout_s: float, recording_retry_s: float,
                 job_retry_s: float, recording_counters: DecodeCounters,
                 job_counters: DecodeCounters) -> None:  # fmt: skip
        self.session, self.keys, self.devices, self.trials = session, keys, devices, trials
        self.timeout_s, self.recording_timeout_s = timeout_s, recording_timeout_s
        self.recording_retry_s, self.job_retry_s = recording_retry_s, job_retry_s
        self.recording_counters, self.job_counters = recording_counters, job_counters
        self._lock = threading.RLock()
        self._recording_arrived = threading.Condition(self._lock)
        self._recording_events: OrderedDict[str, RecordingEvent] = OrderedDict()  # by trial uid
        self._trial_of_uid: dict[str, str] = {}  # the learner's recording id -> clinic trial id
        self._stored_callbacks: list = []  # (RecordingStored) -> None, when the learner says so
        self._job_callbacks: list[busmod.JobEndedCallback] = []
        self._watched_jobs: set[str] = set()  # started through this bus, end not yet handed on
        self._ended_jobs: OrderedDict[str, busmod.JobStatus] = OrderedDict()  # told, by job id
        self._due_jobs: list[busmod.JobStatus] = []  # ends for the callbacks (on the job thread)
        self._ask_jobs = False  # a learner came (back) online: ask once about every watched job
        self._jobs_changed = threading.Condition(self._lock)
        self._stop = threading.Event()
        devices.on_learner_online(self._learner_online)
        self._job_thread = threading.Thread(target=self._watch_jobs, name="zenoh-bus-jobs", daemon=True)
        self._job_thread.start()

    def close(self) -> None:
        with self._lock:
            self._stop.set()
            self._jobs_changed.notify_all()

    def _online(self) -> bool:
        return self.devices.learners_online()

    def on_recording(self, sample) -> None:
        event = self.recording_counters.try_decode(sample.payload.to_bytes(), RecordingEvent)
        if event is None:
            return
        with self._lock:
            self._recording_events[event.trial_uid] = event
            self._recording_events.move_to_end(event.trial_uid)
            while len(self._recording_events) > 512:
                self._recording_events.popitem(last=False)
            self._recording_arrived.notify_all()
        if event.event != "stored":
            return
        stored = busmod.RecordingStored(event.device_id, event.trial_id, event.session_id,
                                        event.trial_uid, event.n_samples, event.source,
                                        wm.uid_started_ms(event.trial_uid))
        with self._lock:
            callbacks = list(self._stored_callbacks)
        for callback in callbacks:
            try:
                callback(stored)
            except Exception:  # noqa: BLE001 - one bad callback must not lose it for others
                log.exception("recording-stored callback failed")

    def on_recording_stored(self, callback) -> None:
        """``callback(RecordingStored)`` (any thread, must return quickly) for each recording
        the learner says it stored (its RecordingEvent on ``{p}/learner/recordings``)."""
        with self._lock:
            self._stored_callbacks.append(callback)

    def _ask(self, op: str, params: dict, unknown: type[busmod.BusError] = busmod.UnknownModel) -> dict:
        try:
            return call(self.session, self.keys.learner_control, op, params, self.timeout_s)
        except PeerUnavailable:
            raise busmod.BusTimeout(f"the learner did not answer {op!r} within {self.timeout_s} s") from None
        except RemoteError as exc:
            if exc.error.startswith("ValueError: unknown task"):
                raise busmod.UnknownModel(exc.error.partition(": ")[2]) from None
            raise wm.bus_error_of(exc.error, unknown) from None

    def start_recording(self, device_id: str, session_id: str, trial_id: str) -> None:
        if not self._online():
            self.devices.prime_liveliness(self.keys.alive_any("learner"), 0.5)
            if not self._online():
                raise busmod.Refused("no learner service is online: the demonstration would not be recorded")
        self.trials.expect_demonstration(trial_id, device_id, session_id)

    def stop_recording(self, trial_id: str) -> busmod.RecordingResult:
        trial, uid = self.trials.known(trial_id)
        if trial is None or trial.device_trial_id is None:
            return busmod.RecordingResult(trial_id, False, "the trial never started on the device")
        deadline = time.monotonic() + self.recording_timeout_s
        ask_at = time.monotonic() + self.recording_retry_s  # the learner's event usually comes first
        while True:
            if not self._online():
                return busmod.RecordingResult(trial_id, False, "the learner went offline before it "
                                              "stored the recording (restart it and repeat the trial)")
            with self._lock:
                told = self._recording_told(trial_id, uid, trial.device_id, trial.device_trial_id)
            if told is not None:
                return told
            now = time.monotonic()
            if now >= ask_at:  # the fallback: an event missed (or published before we listened)
                ask_at = now + self.recording_retry_s
                answer = self._ask("trials", {"session_id": trial.session_id})
                found = self._recording_in(trial_id, answer.get("trials", []), uid, trial.device_id,
                                           trial.device_trial_id)
                if found is not None:
                    return found
                refused = answer.get("refused", {})
                if uid is not None and uid in refused:
                    return busmod.RecordingResult(trial_id, False, str(refused[uid]), recording_id="")
            if now > deadline:
                raise busmod.BusTimeout(f"the learner stored no recording of trial {trial_id} "
                                        f"within {self.recording_timeout_s} s")
            with self._lock:
                if self._recording_told(trial_id, uid, trial.device_id, trial.device_trial_id) is None:
                    self._recording_arrived.wait(max(0.0, min(ask_at, deadline) - now))

    def _recording_told(self, trial_id: str, uid: str | None, device_id: str,
                        device_trial_id: int) -> busmod.RecordingResult | None:
        """The verdict the learner's RecordingEvents gave on ``trial_id`` (caller holds the lock):
        a stored one found by :meth:`_recording_in`'s rule, or a refusal of its uid."""
        events = list(self._recording_events.values())
        stored = [{"trial_uid": e.trial_uid, "device_id": e.device_id, "trial_id": e.trial_id,
                   "n_samples": e.n_samples} for e in events if e.event == "stored"]  # fmt: skip
        found = self._recording_in(trial_id, stored, uid, device_id, device_trial_id)
        if found is not None:
            return found
        refusal = self._recording_events.get(uid) if uid is not None else None
        if refusal is not None and refusal.event == "refused":
            return busmod.RecordingResult(trial_id, False, refusal.reason, recording_id="")
        return None

    def find_recording(self, trial_id: str, *, session_id: str, device_id: str,
                       device_trial_id: int | None,
                       device_started_ns: int | None = None) -> busmod.RecordingResult | None:
        """The learner's recording of a finished trial if it holds one now (one question, no
        waiting): e.g. a demonstration it caught up from the device's record after a restart.
        ``device_started_ns`` (the start of the gateway's record) names it exactly."""
        if device_trial_id is None:
            return None
        uid = self.trials.known(trial_id)[1]
        if uid is None and device_started_ns is not None:
            uid = wm.learner_uid(device_id, device_trial_id, device_started_ns)
        return self._recording_in(trial_id, self._ask("trials", {"session_id": session_id}).get("trials", []),
                                  uid, device_id, device_trial_id)

    def _recording_in(self, trial_id: str, summaries: list, uid: str | None, device_id: str,
                      device_trial_id: int) -> busmod.RecordingResult | None:
        """The recording of ``trial_id`` among the learner's ``summaries``: the one named ``uid``
        if we know its name, else the newest of that device and trial number (a gateway's
        numbers restart with it, so the name wins when there is one)."""
        if uid is not None:
            matches = [s for s in summaries if s.get("trial_uid") == uid]
        else:
            matches = [s for s in summaries
                       if s.get("device_id") == device_id and s.get("trial_id") == device_trial_id]
        if not matches:
            return None
        best = max(matches, key=lambda s: int(str(s["trial_uid"]).rsplit("-", 1)[-1]))
        recording_id = str(best["trial_uid"])
        with self._lock:
            self._trial_of_uid[recording_id] = trial_id
        return busmod.RecordingResult(trial_id, True, "", int(best.get("n_samples", 0)),
                                      recording_id=recording_id)

    def train(self, request: busmod.TrainRequest) -> str:
        given = list(request.recording_ids) + [""] * len(request.trial_ids)
        with self._lock:
            by_trial = {t: u for u, t in self._trial_of_uid.items()}
        uids = [u or by_trial.get(t, "") for u, t in zip(given, request.trial_ids)]
        missing = [t for t, u in zip(request.trial_ids, uids) if not u]
        if missing:
            raise busmod.Refused(f"trial(s) {missing} have no recording known to the learner")
        job = self._ask("train", {"task": request.task, "trial_uids": uids,
                                      "device_id": request.device_id, "session_id": request.session_id,
                                      "therapist_id": request.therapist_id, "promote": False},
                            unknown=busmod.Refused)
        job_id = str(job["job_id"])
        with self._lock:
            told = self._ended_jobs.get(job_id)  # a job that failed at once may be told first
            if told is not None:
                self._due_jobs.append(told)
                self._jobs_changed.notify_all()
            else:
                self._watched_jobs.add(job_id)
        return job_id

    def job_status(self, job_id: str) -> busmod.JobStatus:
        return wm.job_status(self._ask("job", {"job_id": job_id}))

    def on_job_ended(self, callback: busmod.JobEndedCallback) -> None:
        """Called (from the bus's job thread) once when a job started through this bus ends."""
        with self._lock:
            self._job_callbacks.append(callback)

    def on_job(self, sample) -> None:
        """The learner's JobEvent on ``{p}/learner/jobs`` (a zenoh thread): a job ended."""
        event = self.job_counters.try_decode(sample.payload.to_bytes(), JobEvent)
        if event is None:
            return
        status = wm.job_ended(event)
        with self._lock:
            self._ended_jobs[event.job_id] = status
            self._ended_jobs.move_to_end(event.job_id)
            while len(self._ended_jobs) > 512:
                self._ended_jobs.popitem(last=False)
            if event.job_id in self._watched_jobs:
                self._watched_jobs.discard(event.job_id)
                self._due_jobs.append(status)
                self._jobs_changed.notify_all()

    def _learner_online(self) -> None:
        """A learner came online: one question about each watched job (its end may have been
        published while we were not listening; a restarted learner no longer knows the job)."""
        with self._lock:
            if self._watched_jobs:
                self._ask_jobs = True
                self._jobs_changed.notify_all()

    def _watch_jobs(self) -> None:
        """Hands each job's end to the callbacks: told by the learner's JobEvent. The slow
        question every ``job_retry_s`` (5 s) is only the fallback for an event missed (published
        while this service was not subscribed, or lost with a learner's session); the learner
        coming online asks at once."""
        ask_at = time.monotonic() + self.job_retry_s
        while True:
            with self._lock:
                while (not self._stop.is_set() and not self._due_jobs and not self._ask_jobs
                       and time.monotonic() < ask_at):
                    self._jobs_changed.wait(max(0.0, ask_at - time.monotonic()))
                if self._stop.is_set():
                    return
                due, self._due_jobs = self._due_jobs, []
                ask = self._ask_jobs or time.monotonic() >= ask_at
                self._ask_jobs = False
                asked = list(self._watched_jobs) if ask else []
                callbacks = list(self._job_callbacks)
            if ask:
                ask_at = time.monotonic() + self.job_retry_s
            for job_id in asked:
                try:
                    status = self.job_status(job_id)
                except busmod.UnknownModel as exc:
                    status = busmod.JobStatus(job_id, "failed", 1.0, error=f"learner lost the job: {exc.reason}")
                except busmod.BusError:
                    continue  # the learner is not answering now: keep watching
                if status.state in ("succeeded", "failed"):
                    with self._lock:
                        if job_id not in self._watched_jobs:
                            continue  # its event came meanwhile and was handed on
                        self._watched_jobs.discard(job_id)
                    due.append(status)
            for status in due:
                for callback in callbacks:
                    try:
                        callback(status)
                    except Exception:  # noqa: BLE001
                        log.exception("job-ended callback failed")

    def _versions(self, task: str) -> list[busmod.ModelVersion]:
        answer = self._ask("versions", {"task": task})
        with self._lock:
            known = dict(self._trial_of_uid)
        versions = [wm.model_version(v, answer.get("current"), known) for v in answer.get("versions", [])]
        return sorted(versions, key=lambda v: v.metadata.get("version", 0), reverse=True)

    def list_model_versions(self, task: str) -> list[busmod.ModelVersion]:
        return self._versions(task)

    def get_model_version(self, task: str, version_id: str) -> busmod.ModelVersion:
        for version in self._versions(task):
            if version.version_id == version_id:
                return version
        raise busmod.UnknownModel(f"no model version {version_id!r} for task {task!r}")

    def model_profile(self, task: str, version_id: str) -> dict:
        return self._ask("model_profile", {"task": task, "version_id": version_id})

    def promote(self, task: str, version_id: str) -> busmod.ModelVersion:
        entry = self._ask("promote", {"task": task, "version_id": version_id})
        return wm.model_version(entry, entry["version_id"], dict(self._trial_of_uid))

    def rollback(self, task: str) -> busmod.ModelVersion:
        entry = self._ask("rollback", {"task": task}, unknown=busmod.Refused)
        return wm.model_version(entry, entry["version_id"], dict(self._trial_of_uid))

    def trial_samples(self, trial_id: str, *, session_id: str, device_id: str,
                      device_trial_id: int | None, recording_id: str | None,
                      rate_hz: float) -> busmod.TrialSamples:
        uid = recording_id or None
        if uid is None:
            uid = self.trials.known(trial_id)[1]
        if uid is None:
            matches = [s["trial_uid"] for s in self._ask("trials", {"session_id": session_id})["trials"]
                       if s.get("device_id") == device_id and s.get("trial_id") == device_trial_id]
            uid = max(matches, key=lambda u: int(u.rsplit("-", 1)[-1])) if matches else None
        if uid is None:
            raise busmod.UnknownModel(f"the learner holds no recording of trial {trial_id}")
        # A trial that just ended may still be being stored (or repaired from the gateway's record,
        # up to the learner's repair timeout): retry within the bus timeout rather than answer 404.
        deadline = time.monotonic() + self.timeout_s + 5.0
        while True:
            try:
                data = self._ask("trial_samples", {"trial_uid": uid, "rate_hz": float(rate_hz)})
                break
            except busmod.RecordingPending:
                now = time.monotonic()
                if now >= deadline:
                    raise
                with self._lock:  # stored (or refused) is announced: ask again then, or after a while
                    if uid not in self._recording_events:
                        self._recording_arrived.wait(min(self.recording_retry_s, deadline - now))
        return busmod.TrialSamples(
            trial_id=trial_id, rate_hz=float(data["rate_hz"]), time_s=data["trial_time_s"],
            position_m=data["position_m"], velocity_m_s=data["velocity_m_s"], force_n=data["force_n"],
            assist_force_n=data["assist_force_n"], recording_id=uid,
            source=str(data.get("source", "")))
