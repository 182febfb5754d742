"""``FakeBus`` — an in-memory TEST DOUBLE of :class:`clinic.bus.ClinicBus`.

No device, no learner, no Zenoh: trials end when a test calls :meth:`FakeBus.finish_trial` (or after
``auto_finish_s`` when set, for trying the API by hand with ``rehab api --fake-bus``), training
jobs succeed after ``train_polls`` status polls, and telemetry is a synthetic sine. Never use it
to drive a real device.
"""

from __future__ import annotations

import asyncio
import hashlib
import math
import threading
from collections.abc import AsyncIterator, Iterable
from dataclasses import replace
from typing import Any

from clinic.state_machine import DeviceHistory
from clinic.bus import (
    DeviceInfo, DeviceUnavailable, JobStatus, ModelVersion, RecordingResult, Refused, TrainRequest,
    TrialEnded, TrialEndedCallback, TrialRef, TrialRequest, TrialSamples, UnknownDevice,
    UnknownModel,
)

__all__ = ["FakeBus", "DEFAULT_METRICS"]

DEFAULT_METRICS: dict[str, Any] = {
    "completed": True, "duration_s": 16.0, "n_samples": 16000, "force_rmse_n": 1.2,
    "in_band_fraction": 0.91, "mean_assist_n": 0.8, "peak_assist_n": 3.5, "patient_share": 0.74,
}


class FakeBus:
    """In-memory stand-in for the gateway(s) and the learner (test double)."""

    def __init__(self, devices: Iterable[str] = ("sim-1",), *, train_polls: int = 1,
                 auto_finish_s: float | None = None, telemetry_samples: int | None = None,
                 clock_ns=None) -> None:
        self._lock = threading.RLock()
        self._clock_ns = clock_ns or (lambda: 0)
        self.devices: dict[str, DeviceInfo] = {
            d: DeviceInfo(device_id=d, online=True, state="idle", kind="fake") for d in devices}
        self.trials: dict[str, TrialRequest] = {}  # running, by trial id
        self.started: list[TrialRequest] = []  # every start, in order
        self.recordings: dict[str, str] = {}  # trial id -> device id
        self.recorded: set[str] = set()  # trial ids whose recording the "learner" holds
        self.rejected_recordings: dict[str, str] = {}  # trial id -> reason, set by tests
        self.jobs: dict[str, dict[str, Any]] = {}
        self.fail_next_training: str | None = None
        self.models: dict[str, list[ModelVersion]] = {}
        self.current: dict[str, list[str]] = {}  # task -> history of current ids, last is current
        self.calls: list[tuple[str, Any]] = []
        self.stops: list[tuple[str, int | None, int | None]] = []  # (trial, device no., started_ns)
        self._callbacks: list[TrialEndedCallback] = []
        self.histories: dict[str, DeviceHistory] = {}  # set by tests (see lose_device)
        self._lost_callbacks: list = []
        self.train_polls = train_polls
        self.auto_finish_s = auto_finish_s
        self.telemetry_samples = telemetry_samples
        self.closed = False

    # lifecycle
    def close(self) -> None:
        self.closed = True

    # devices
    def list_devices(self) -> list[DeviceInfo]:
        with self._lock:
            return sorted(self.devices.values(), key=lambda d: d.device_id)

    def device_status(self, device_id: str) -> DeviceInfo:
        with self._lock:
            if device_id not in self.devices:
                raise UnknownDevice(f"device {device_id!r} has never been seen on the bus")
            return self.devices[device_id]

    def device_history(self, device_id: str) -> DeviceHistory | None:
        with self._lock:
            if device_id not in self.devices:
                return None
            return self.histories.get(device_id, DeviceHistory(online=self.devices[device_id].online))

    def on_device_lost(self, callback) -> None:
        with self._lock:
            self._lost_callbacks.append(callback)

    def set_history(self, device_id: str, history: DeviceHistory) -> None:
        """Tests: the device's liveliness history (times on the service's ``monotonic``); a new
        loss is reported to the ``on_device_lost`` callbacks."""
        with self._lock:
            old = self.histories.get(device_id)
            self.histories[device_id] = history
            self.devices[device_id] = replace(self.devices[device_id], online=history.online)
            callbacks = list(self._lost_callbacks)
        if history.lost_at_s is not None and (old is None or old.lost_at_s != history.lost_at_s):
            for callback in callbacks:
                callback(device_id)

    def restart_device(self, device_id: str) -> None:
        """Test hook: the device's process restarted (its running trial is gone, no end sent)."""
        with self._lock:
            self.trials.pop(self.devices[device_id].current_trial_id or "", None)
            self.devices[device_id] = replace(self.devices[device_id], state="idle",
                                              current_trial_id=None)

    def set_online(self, device_id: str, online: bool) -> None:
        """Test hook: liveliness of a device."""
        with self._lock:
            self.devices[device_id] = replace(self.device_status(device_id), online=online)

    def start_trial(self, device_id: str, request: TrialRequest) -> TrialRef:
        with self._lock:
            dev = self.device_status(device_id)
            if not dev.online:
                raise DeviceUnavailable(f"device {device_id!r} is offline")
            if dev.state != "idle":
                raise Refused(f"device {device_id!r} is {dev.state}"
                              + (f" (trial {dev.current_trial_id})" if dev.current_trial_id else ""))
            self.devices[device_id] = replace(dev, state="running", current_trial_id=request.trial_id)
            self.trials[request.trial_id] = request
            self.started.append(request)
            self.calls.append(("start_trial", request.trial_id))
        if self.auto_finish_s is not None:
            timer = threading.Timer(self.auto_finish_s, self._auto_finish, args=(request.trial_id,))
            timer.daemon = True
            timer.start()
        started_ns = self._clock_ns()
        return TrialRef(device_id=device_id, trial_id=request.trial_id, started_ns=started_ns,
                        device_trial_id=len(self.started), device_started_ns=started_ns)

    def _auto_finish(self, trial_id: str) -> None:
        if trial_id in self.trials:
            self.finish_trial(trial_id)

    def stop_trial(self, device_id: str, trial_id: str, device_trial_id: int | None = None,
                   device_started_ns: int | None = None) -> None:
        self.calls.append(("stop_trial", trial_id))
        self.stops.append((trial_id, device_trial_id, device_started_ns))
        if trial_id in self.trials:
            self.finish_trial(trial_id, outcome="stopped", reason="stopped on request", metrics={})

    def finish_trial(self, trial_id: str, metrics: dict[str, Any] | None = None,
                     outcome: str = "finished", reason: str = "",
                     by_device_number: bool = False) -> TrialEnded:
        """Test hook: the device reports the end of a running trial."""
        with self._lock:
            request = self.trials.pop(trial_id)
            device_id = next(d for d, info in self.devices.items()
                             if info.current_trial_id == trial_id)
            dev = self.devices[device_id]
            state = "idle" if dev.state == "running" else dev.state
            self.devices[device_id] = replace(dev, state=state, current_trial_id=None)
            callbacks = list(self._callbacks)
        if metrics is None:
            metrics = dict(DEFAULT_METRICS, assist=request.assist)
        number = next(i for i, r in enumerate(self.started, 1) if r.trial_id == trial_id)
        event = TrialEnded(device_id=device_id, trial_id="" if by_device_number else trial_id,
                           outcome=outcome, reason=reason, metrics=metrics,
                           ended_ns=self._clock_ns(), device_trial_id=number)
        for callback in callbacks:
            callback(event)
        return event

    def protective_stop(self, device_id: str) -> DeviceInfo:
        with self._lock:
            dev = self.device_status(device_id)
            if not dev.online:
                raise DeviceUnavailable(f"device {device_id!r} is offline")
            running = dev.current_trial_id
            self.devices[device_id] = replace(dev, state="protective_stop")
            self.calls.append(("protective_stop", device_id))
        if running is not None and running in self.trials:
            self.finish_trial(running, outcome="aborted", reason="protective stop", metrics={})
        return self.device_status(device_id)

    def rearm(self, device_id: str) -> DeviceInfo:
        with self._lock:
            dev = self.device_status(device_id)
            if not dev.online:
                raise DeviceUnavailable(f"device {device_id!r} is offline")
            if dev.faults:
                raise Refused(f"device {device_id!r} has active faults: {', '.join(dev.faults)}")
            if dev.state == "protective_stop":
                self.devices[device_id] = replace(dev, state="idle")
            self.calls.append(("rearm", device_id))
            return self.devices[device_id]

    def on_trial_ended(self, callback: TrialEndedCallback) -> None:
        with self._lock:
            self._callbacks.append(callback)

    # learner
    def start_recording(self, device_id: str, session_id: str, trial_id: str) -> None:
        with self._lock:
            self.recordings[trial_id] = device_id
            self.calls.append(("start_recording", trial_id))

    def stop_recording(self, trial_id: str) -> RecordingResult:
        with self._lock:
            self.recordings.pop(trial_id, None)
            self.calls.append(("stop_recording", trial_id))
            if trial_id in self.rejected_recordings:
                return RecordingResult(trial_id, False, self.rejected_recordings[trial_id], 0)
            self.recorded.add(trial_id)
            return RecordingResult(trial_id, True, "", 16000, recording_id=f"rec-{trial_id}")

    def train(self, request: TrainRequest) -> str:
        with self._lock:
            if not request.trial_ids:
                raise Refused("no trials to train on")
            digest = hashlib.sha256("|".join((request.task, *request.trial_ids)).encode()).hexdigest()
            job_id = f"job-{len(self.jobs) + 1}"
            self.jobs[job_id] = {"request": request, "polls": 0, "version": digest[:16],
                                 "fail": self.fail_next_training}
            self.fail_next_training = None
            self.calls.append(("train", job_id))
            return job_id

    def job_status(self, job_id: str) -> JobStatus:
        with self._lock:
            if job_id not in self.jobs:
                raise UnknownModel(f"no training job {job_id!r}")
            job = self.jobs[job_id]
            job["polls"] += 1
            if job["polls"] <= self.train_polls - 1:
                return JobStatus(job_id, "running", progress=job["polls"] / self.train_polls)
            if job["fail"]:
                return JobStatus(job_id, "failed", progress=1.0, error=job["fail"])
            request: TrainRequest = job["request"]
            versions = self.models.setdefault(request.task, [])
            if not any(v.version_id == job["version"] for v in versions):
                versions.insert(0, ModelVersion(
                    version_id=job["version"], task=request.task, created_ns=self._clock_ns(),
                    device_id=request.device_id, therapist_id=request.therapist_id,
                    trial_ids=request.trial_ids, n_components=4, metadata={"fake": True}))
            return JobStatus(job_id, "succeeded", progress=1.0, model_version=job["version"])

    def trial_samples(self, trial_id: str, *, session_id: str, device_id: str,
                      device_trial_id: int | None, recording_id: str | None,
                      rate_hz: float) -> TrialSamples:
        """A synthetic 16 s minimum-jerk pull for any trial that ran (the real learner records
        reproductions too); UnknownModel for a trial this bus never started."""
        with self._lock:
            self.calls.append(("trial_samples", trial_id))
            if not any(r.trial_id == trial_id for r in self.started):
                raise UnknownModel(f"the learner holds no recording of trial {trial_id}")
        n = max(2, int(16.0 * rate_hz) + 1)
        time_s = [i / rate_hz for i in range(n)]
        x = [0.15 * (10 * u**3 - 15 * u**4 + 6 * u**5) for u in (min(t / 12.0, 1.0) for t in time_s)]
        return TrialSamples(
            trial_id=trial_id, rate_hz=float(rate_hz), time_s=time_s,
            position_m=[[v, 0.0, 0.0] for v in x],
            velocity_m_s=[[0.0, 0.0, 0.0] for _ in x],
            force_n=[[4.0 + 40.0 * v, 0.0, 0.0] for v in x],
            assist_force_n=[[0.0, 0.0, 0.0] for _ in x],
            recording_id=recording_id or f"rec-{trial_id}", source="fake")

    def _with_current(self, version: ModelVersion) -> ModelVersion:
        history = self.current.get(version.task, [])
        return replace(version, current=bool(history) and history[-1] == version.version_id)

    def list_model_versions(self, task: str) -> list[ModelVersion]:
        with self._lock:
            return [self._with_current(v) for v in self.models.get(task, [])]

    def get_model_version(self, task: str, version_id: str) -> ModelVersion:
        with self._lock:
            for version in self.models.get(task, []):
                if version.version_id == version_id:
                    return self._with_current(version)
            raise UnknownModel(f"no model version {version_id!r} for task {task!r}")

    def model_profile(self, task: str, version_id: str) -> dict:
        self.get_model_version(task, version_id)
        grid = [i * 0.5 for i in range(33)]
        return {"task": task, "version_id": version_id, "axes": [0], "time_s": grid,
                "mean_n": [[min(t, 8.0)] for t in grid], "std_n": [[0.3] for _ in grid]}

    def promote(self, task: str, version_id: str) -> ModelVersion:
        with self._lock:
            self.get_model_version(task, version_id)
            self.current.setdefault(task, []).append(version_id)
            return self.get_model_version(task, version_id)

    def rollback(self, task: str) -> ModelVersion:
        with self._lock:
            history = self.current.get(task, [])
            if len(history) < 2:
                raise Refused(f"task {task!r} has no previous current version to roll back to")
            history.pop()
            return self.get_model_version(task, history[-1])

    def add_model_version(self, version: ModelVersion, current: bool = False) -> None:
        """Test hook: a version trained elsewhere."""
        with self._lock:
            self.models.setdefault(version.task, []).insert(0, version)
            if current:
                self.current.setdefault(version.task, []).append(version.version_id)

    # telemetry
    async def telemetry(self, device_id: str, max_rate_hz: float) -> AsyncIterator[dict[str, Any]]:
        self.device_status(device_id)
        period_s = 1.0 / max(1.0, 1000.0)  # the fake "device" publishes at 1 kHz
        n = 0
        while self.telemetry_samples is None or n < self.telemetry_samples:
            t = n * period_s
            yield {"stamp_ns": int(t * 1e9), "seq": n, "position_m": [0.1 * math.sin(t)],
                   "velocity_m_s": [0.1 * math.cos(t)], "force_n": [2.0 * math.sin(t)],
                   "assist_force_n": [0.0]}
            n += 1
            if n % 50 == 0:
                await asyncio.sleep(0.05)  # ~1 kHz on average without a sleep per sample
