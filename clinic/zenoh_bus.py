"""``ZenohBus`` — :class:`clinic.bus.ClinicBus` over the real system (``wire/`` on Zenoh).

What it declares on the session (``{p}`` = prefix):

* liveliness subscriber ``{p}/alive/**`` (history): gateways = devices online, learners, assists;
* subscribers ``{p}/device/*/status`` (DeviceStatus), ``{p}/device/*/fault`` (FaultEvent:
  watchdog / device faults between two statuses), ``{p}/device/*/session`` (SessionEvent),
  ``{p}/assist/*/status`` (the assist's counters: which model it holds per task),
  ``{p}/assist/*/status/performance`` (its per-trial TrialSummary), ``{p}/learner/recordings``
  (RecordingEvent: a trial's recording stored or refused — a demonstration's end waits for it
  instead of polling the learner, and asks the learner only every ``recording_retry_s`` in case
  the event was missed, e.g. published while this service was down) and ``{p}/learner/jobs``
  (JobEvent: a training job ended — its session leaves ``training`` on it; the learner's
  ``job`` op is asked only every ``job_retry_s`` and when a learner comes online, for an event
  missed);
* per telemetry stream, a subscriber on ``{p}/device/{dev}/state`` (undeclared when it closes).

Commands are ``wire.rpc.call`` requests to ``{p}/device/{dev}/control`` and
``{p}/learner/control``. A trial end is the gateway's ``trial_ended`` merged with the assist's
summary of the same trial: the two arrive independently, so the end waits briefly for the
summary, then asks the assist's queryable (``?trial_id=N``), then gives up and says so in the
metrics (``assist_summary_missing``). That work runs on a small worker pool, never on a zenoh
callback thread. Translations live in :mod:`clinic.wire_mapping`.

The bus is four parts by job, each its own object with only what it needs, readable and
testable alone: :class:`~clinic.zenoh_devices.DeviceDirectory` (liveliness, statuses, faults,
the device's control), :class:`~clinic.zenoh_trials.TrialCorrelator` (clinic ids against device
numbers, starts, stops, ends merged with the assist's summary),
:class:`~clinic.zenoh_learner.LearnerClient` (recordings, jobs, versions, samples) and
:class:`~clinic.zenoh_telemetry.TelemetryBridge` (state to server-sent events). ``ZenohBus``
builds them, declares the subscribers that feed them and forwards the ``ClinicBus`` methods.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator
from typing import Any

import zenoh

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic.zenoh_devices import DeviceDirectory
from clinic.zenoh_learner import LearnerClient
from clinic.zenoh_telemetry import TelemetryBridge
from clinic.zenoh_trials import TrialCorrelator
from wire.keys import Keys
from wire.messages import DecodeCounters

__all__ = ["ZenohBus"]


class ZenohBus:
    """The clinic's bus on a zenoh session (see the module docstring): ``devices``, ``trials``,
    ``learner`` and ``telemetry_bridge`` are its parts; this class wires them."""

    def __init__(self, session, keys_prefix: str = "rehab", *, timeout_s: float = 5.0,
                 summary_wait_s: float = 1.5, recording_timeout_s: float = 12.0,
                 recording_retry_s: float = 1.0, job_retry_s: float = 5.0,
                 owns_session: bool = False) -> None:  # fmt: skip
        self.session, self.keys = session, Keys(keys_prefix)
        self._owns_session = owns_session
        self.counters = {name: DecodeCounters() for name in ("status", "fault", "session", "assist", "state",
                                                             "recording", "job")}  # fmt: skip
        self.devices = DeviceDirectory(session, self.keys, timeout_s=timeout_s,
                                       status_counters=self.counters["status"],
                                       fault_counters=self.counters["fault"],
                                       trial_name=lambda device, number: self.trials.clinic_id(device, number))
        self.trials = TrialCorrelator(session, self.keys, self.devices, timeout_s=timeout_s,
                                      summary_wait_s=summary_wait_s, session_counters=self.counters["session"],
                                      assist_counters=self.counters["assist"])  # fmt: skip
        self.learner = LearnerClient(session, self.keys, self.devices, self.trials, timeout_s=timeout_s,
                                     recording_timeout_s=recording_timeout_s,
                                     recording_retry_s=recording_retry_s, job_retry_s=job_retry_s,
                                     recording_counters=self.counters["recording"],
                                     job_counters=self.counters["job"])  # fmt: skip
        self.telemetry_bridge = TelemetryBridge(session, self.keys, self.devices.device_status,
                                                self.counters["state"])
        self.devices.on_gateway_gone(self.telemetry_bridge.end_streams)
        self._stop = threading.Event()
        p = self.keys.prefix
        self._declared = [
            session.liveliness().declare_subscriber(f"{p}/alive/**", self.devices.on_alive, history=True),
            session.declare_subscriber(self.keys.all_devices("status"), self.devices.on_status),
            session.declare_subscriber(self.keys.all_devices("fault"), self.devices.on_fault),
            session.declare_subscriber(self.keys.all_devices("session"), self.trials.on_session),
            session.declare_subscriber(f"{p}/assist/*/status", self.trials.on_assist_status),
            session.declare_subscriber(self.keys.all_trial_summaries, self.trials.on_summary),
            session.declare_subscriber(self.keys.learner_recordings, self.learner.on_recording),
            session.declare_subscriber(self.keys.learner_jobs, self.learner.on_job),
        ]
        self.devices.prime_liveliness(f"{p}/alive/**", 1.0)

    @classmethod
    def from_args(cls, args, *, timeout_s: float = 5.0) -> "ZenohBus":
        """A bus on a new session from the network flags (``wire.network.add_network_arguments``)."""
        from wire.network import NetworkSettings

        settings = NetworkSettings.from_args(args).require_secure()
        return cls(settings.open_session(), settings.prefix, timeout_s=timeout_s, owns_session=True)

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        for entity in self._declared:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self.learner.close()
        self.trials.close()
        self.telemetry_bridge.close()
        if self._owns_session:
            self.session.close()

    # -- devices (clinic.zenoh_devices) --------------------------------------------------------
    def list_devices(self) -> list[busmod.DeviceInfo]:
        return self.devices.list_devices()

    def device_status(self, device_id: str) -> busmod.DeviceInfo:
        return self.devices.device_status(device_id)

    def device_history(self, device_id: str) -> sm.DeviceHistory | None:
        return self.devices.device_history(device_id)

    def protective_stop(self, device_id: str) -> busmod.DeviceInfo:
        return self.devices.protective_stop(device_id)

    def rearm(self, device_id: str) -> busmod.DeviceInfo:
        return self.devices.rearm(device_id)

    def on_device_lost(self, callback) -> None:
        self.devices.on_device_lost(callback)

    def on_learner_online(self, callback) -> None:
        self.devices.on_learner_online(callback)

    # -- trials (clinic.zenoh_trials) ----------------------------------------------------------
    def start_trial(self, device_id: str, request: busmod.TrialRequest) -> busmod.TrialRef:
        return self.trials.start_trial(device_id, request)

    def stop_trial(self, device_id: str, trial_id: str, device_trial_id: int | None = None,
                   device_started_ns: int | None = None) -> None:
        self.trials.stop_trial(device_id, trial_id, device_trial_id, device_started_ns)

    def on_trial_ended(self, callback: busmod.TrialEndedCallback) -> None:
        self.trials.on_trial_ended(callback)

    def forget_trial(self, trial_id: str) -> None:
        self.trials.forget_trial(trial_id)

    # -- the learner (clinic.zenoh_learner) ----------------------------------------------------
    def start_recording(self, device_id: str, session_id: str, trial_id: str) -> None:
        self.learner.start_recording(device_id, session_id, trial_id)

    def stop_recording(self, trial_id: str) -> busmod.RecordingResult:
        return self.learner.stop_recording(trial_id)

    def find_recording(self, trial_id: str, *, session_id: str, device_id: str,
                       device_trial_id: int | None,
                       device_started_ns: int | None = None) -> busmod.RecordingResult | None:
        return self.learner.find_recording(trial_id, session_id=session_id, device_id=device_id,
                                           device_trial_id=device_trial_id,
                                           device_started_ns=device_started_ns)  # fmt: skip

    def on_recording_stored(self, callback) -> None:
        self.learner.on_recording_stored(callback)

    def train(self, request: busmod.TrainRequest) -> str:
        return self.learner.train(request)

    def job_status(self, job_id: str) -> busmod.JobStatus:
        return self.learner.job_status(job_id)

    def on_job_ended(self, callback: busmod.JobEndedCallback) -> None:
        self.learner.on_job_ended(callback)

    def trial_samples(self, trial_id: str, *, session_id: str, device_id: str,
                      device_trial_id: int | None, recording_id: str | None,
                      rate_hz: float) -> busmod.TrialSamples:
        return self.learner.trial_samples(trial_id, session_id=session_id, device_id=device_id,
                                          device_trial_id=device_trial_id, recording_id=recording_id,
                                          rate_hz=rate_hz)  # fmt: skip

    def list_model_versions(self, task: str) -> list[busmod.ModelVersion]:
        return self.learner.list_model_versions(task)

    def get_model_version(self, task: str, version_id: str) -> busmod.ModelVersion:
        return self.learner.get_model_version(task, version_id)

    def model_profile(self, task: str, version_id: str) -> dict:
        return self.learner.model_profile(task, version_id)

    def promote(self, task: str, version_id: str) -> busmod.ModelVersion:
        return self.learner.promote(task, version_id)

    def rollback(self, task: str) -> busmod.ModelVersion:
        return self.learner.rollback(task)

    # -- telemetry (clinic.zenoh_telemetry) ----------------------------------------------------
    def telemetry(self, device_id: str, max_rate_hz: float) -> AsyncIterator[dict[str, Any]]:
        return self.telemetry_bridge.telemetry(device_id, max_rate_hz)
