"""The seam between the REST service and the rest of the system: the :class:`ClinicBus` protocol.

The REST service never talks to Zenoh itself. Everything it needs from the device gateway and the
learner goes through one object implementing :class:`ClinicBus`: :class:`clinic.fake_bus.FakeBus`
(an in-memory test double) in the API tests, ``clinic.zenoh_bus.ZenohBus`` against ``wire/`` in
production. Methods are synchronous and bounded by the bus's own timeouts (the routes run in
FastAPI's thread pool); only the telemetry stream is asynchronous.

Mapping onto ``wire/`` (implemented by :class:`clinic.zenoh_bus.ZenohBus`, translations in
:mod:`clinic.wire_mapping`): liveliness ``{p}/alive/gateway/*`` and ``{p}/device/{dev}/status``
-> DeviceInfo; ``{p}/device/{dev}/control`` ops ``start_trial`` (TrialRequest -> gateway
TrialParams: task, person, impairment, seed, duration_s, phase=kind, assist, session_id,
controller, end_on_success = kind is reproduction; its reply's int ``trial_id`` ->
TrialRef.device_trial_id), ``stop_trial``, ``estop`` (= protective_stop), ``rearm``;
``{p}/device/{dev}/session`` ``trial_ended`` merged with the assist's per-trial summary
(``{p}/assist/{dev}/status/performance``) -> TrialEnded(device_trial_id=<int>, outcome from the
end reason, metrics = task metrics + assist measures); ``{p}/learner/control`` ops ``trials``
(recording verdicts), ``trial_samples``, ``train``, ``job``, ``versions``, ``version``,
``current``, ``promote``, ``rollback``; ``{p}/device/{dev}/state`` -> telemetry.

Failures are raised as :class:`BusError` subclasses so the REST layer can map them:

    BusError
    ├── UnknownDevice       the device id was never seen                  -> 404
    ├── DeviceUnavailable   known but offline / no answer                 -> 409 (503 for timeouts)
    ├── Refused             the device or learner refused, with a reason  -> 409
    ├── UnknownModel        no such model version / job                   -> 404
    └── BusTimeout          no answer within the bus's timeout            -> 503
        └── RecordingPending  the trial ended; its recording is still being stored -> 503
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

from wire.tasks import DEFAULT_CONTROLLER

__all__ = [
    "BusError", "UnknownDevice", "DeviceUnavailable", "Refused", "UnknownModel", "BusTimeout",
    "RecordingPending",
    "DeviceInfo", "LOOP_FIELDS", "TrialRequest", "TrialRef", "TrialEnded", "RecordingResult", "RecordingStored",
    "TrainRequest",
    "JobStatus", "ModelVersion", "TrialSamples", "ClinicBus", "TrialEndedCallback",
    "JobEndedCallback",
]


class BusError(Exception):
    """Base of every failure reported through the bus; ``reason`` is human-readable."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class UnknownDevice(BusError):
    """No device with this id has ever been seen."""


class DeviceUnavailable(BusError):
    """The device is known but offline or not answering."""


class Refused(BusError):
    """The device or learner refused the command (busy, protective stop, degenerate set...)."""


class UnknownModel(BusError):
    """No such model version, task registry or training job."""


class BusTimeout(BusError):
    """No answer within the bus's timeout."""


class RecordingPending(BusTimeout):
    """The trial has ended but the learner is still storing (or repairing) its recording."""


@dataclass(frozen=True)
class DeviceInfo:
    """A device as seen on the bus: liveliness plus its last published status."""

    device_id: str
    online: bool
    #: idle | running | protective_stop | fault | unknown
    state: str = "unknown"
    faults: tuple[str, ...] = ()
    current_trial_id: str | None = None
    kind: str = "unknown"  # e.g. "mujoco" or "hd2"
    last_seen_ns: int | None = None
    #: Loop health from the last status: the keys of :data:`LOOP_FIELDS` (None: no status yet).
    loop: dict[str, float] | None = None


#: The loop-health figures a device's status carries, as :attr:`DeviceInfo.loop` gives them.
LOOP_FIELDS = ("loop_rate_hz", "period_jitter_us", "max_lateness_us", "late_cycles",
               "skipped_cycles", "watchdog_trips", "commands_stale", "uptime_s")


@dataclass(frozen=True)
class TrialRequest:
    """What the device gateway needs to run one trial. ``trial_id`` is the clinic's id and is
    echoed in every event about the trial."""

    trial_id: str
    session_id: str
    task: str  # a name of the task catalogue, wire.tasks.TASK_NAMES
    kind: Literal["demonstration", "reproduction"]
    #: Simulator person preset ("therapist", "patient-1", "patient-2", "healthy", ...).
    person: str
    #: Simulator impairment level in [0, 1]; None = the preset's own.
    impairment: float | None
    assist: bool
    #: Model version the assist service should use (reproductions with assist on).
    model_version: str | None = None
    duration_s: float | None = None
    #: Simulator seed (None: the device picks); recorded with the trial.
    seed: int | None = None
    parameters: dict[str, Any] = field(default_factory=dict)
    #: Assist control law, one of wire.tasks.CONTROLLERS (the adaptive PID or the fixed-gain baseline).
    controller: str = DEFAULT_CONTROLLER


@dataclass(frozen=True)
class TrialRef:
    """The device's acknowledgement of a started trial. ``device_trial_id`` is the device's own
    number for it (the gateway numbers trials 1, 2, ...), stored so ends can be matched later;
    ``device_started_ns`` the start of the gateway's record of it (None from a gateway that does
    not say), which with the number names that one trial across gateway restarts."""

    device_id: str
    trial_id: str
    started_ns: int
    device_trial_id: int | None = None
    device_started_ns: int | None = None


@dataclass(frozen=True)
class TrialEnded:
    """A trial's end as the device reports it (the gateway's session event).

    Give the clinic's ``trial_id`` if the bus knows it, else ``""`` and ``device_trial_id``: the
    service then finds the running trial of ``device_id`` with that device number."""

    device_id: str
    trial_id: str
    outcome: Literal["finished", "stopped", "aborted"]
    reason: str = ""
    #: Flat JSON-able metrics, e.g. completed, force_rmse_n, in_band_fraction, mean_assist_n,
    #: peak_assist_n, patient_share, duration_s, n_samples.
    metrics: dict[str, Any] = field(default_factory=dict)
    ended_ns: int = 0
    device_trial_id: int | None = None


@dataclass(frozen=True)
class RecordingResult:
    """The learner's verdict on one recorded demonstration."""

    trial_id: str
    accepted: bool
    reason: str = ""
    n_samples: int = 0
    #: The learner's id of the stored recording ("" if none); kept to train on it later.
    recording_id: str = ""


@dataclass(frozen=True)
class RecordingStored:
    """The learner says it stored a trial's recording (also one it caught up from the device's
    record after it restarted). A bus may offer ``on_recording_stored(callback)`` (optional):
    the REST service then marks a demonstration recorded when told, instead of asking."""

    device_id: str
    device_trial_id: int
    session_id: str
    recording_id: str  # the learner's trial uid
    n_samples: int
    source: str = ""  # "stream" or "device" (caught up)
    #: The start of the gateway's record of the trial, in ms (None if the bus cannot say): with
    #: the number it tells a trial from one of the same number on a restarted gateway.
    device_started_ms: int | None = None

    def names(self, device_id: str, device_trial_id: int | None, session_id: str,
              device_started_ns: int | None) -> bool:
        """Whether this is the recording of that trial (``device_started_ns`` as stored from
        its TrialRef; where either side does not know the start, number and session decide)."""
        if (device_id, device_trial_id, session_id) != (self.device_id, self.device_trial_id,
                                                        self.session_id):  # fmt: skip
            return False
        return (device_started_ns is None or self.device_started_ms is None
                or device_started_ns // 1_000_000 == self.device_started_ms)


@dataclass(frozen=True)
class TrainRequest:
    """Fit a model for ``task`` on the recorded ``trial_ids``."""

    session_id: str
    task: str
    device_id: str
    therapist_id: str
    trial_ids: tuple[str, ...]
    parameters: dict[str, Any] = field(default_factory=dict)
    #: The learner's recording ids of ``trial_ids`` (same order; "" where unknown).
    recording_ids: tuple[str, ...] = ()


@dataclass(frozen=True)
class JobStatus:
    """A training job's progress."""

    job_id: str
    state: Literal["queued", "running", "succeeded", "failed"]
    progress: float = 0.0  # 0..1
    model_version: str | None = None  # set when succeeded
    error: str | None = None  # set when failed
    message: str = ""


@dataclass(frozen=True)
class ModelVersion:
    """One immutable, content-addressed model version held by the learner's registry."""

    version_id: str
    task: str
    created_ns: int
    current: bool = False
    device_id: str | None = None
    therapist_id: str | None = None
    trial_ids: tuple[str, ...] = ()
    n_components: int | None = None  # K
    metadata: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TrialSamples:
    """A recorded trial's time series, decimated: ``time_s`` (n,) s from the trial's start and
    (n, 3) arrays in the device's base frame (``force_n`` is the hand's force on the robot,
    ``assist_force_n`` the assistance actually applied)."""

    trial_id: str
    rate_hz: float
    time_s: list[float]
    position_m: list[list[float]]
    velocity_m_s: list[list[float]]
    force_n: list[list[float]]
    assist_force_n: list[list[float]]
    recording_id: str = ""
    source: str = ""


TrialEndedCallback = Callable[[TrialEnded], None]
JobEndedCallback = Callable[[JobStatus], None]


@runtime_checkable
class ClinicBus(Protocol):
    """Everything the REST service asks of the device gateway(s) and the learner."""

    # lifecycle ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Release the bus's resources (idempotent)."""

    # devices (gateway) -------------------------------------------------------------------------
    def list_devices(self) -> list[DeviceInfo]:
        """Every device seen (liveliness), online or not."""

    def device_status(self, device_id: str) -> DeviceInfo:
        """One device's status; raises UnknownDevice."""

    def start_trial(self, device_id: str, request: TrialRequest) -> TrialRef:
        """Ask the device to run a trial; raises DeviceUnavailable, Refused."""

    def stop_trial(self, device_id: str, trial_id: str, device_trial_id: int | None = None,
                   device_started_ns: int | None = None) -> None:
        """Stop a running trial (its TrialEnded still arrives, outcome 'stopped'). The device
        stops only the trial of that number and record start (``device_trial_id`` and
        ``device_started_ns`` of its TrialRef, else those this bus knows): never another that
        started since, also not one of the same number on a restarted gateway."""

    def protective_stop(self, device_id: str) -> DeviceInfo:
        """Software protective stop: zero assistance, hold; running trial ends 'aborted'."""

    def rearm(self, device_id: str) -> DeviceInfo:
        """Leave protective stop; refused while a fault is active."""

    def on_trial_ended(self, callback: TrialEndedCallback) -> None:
        """Register the callback for TrialEnded events. It may be called from any thread and
        must return quickly (the service queues the work)."""

    # learner -----------------------------------------------------------------------------------
    def start_recording(self, device_id: str, session_id: str, trial_id: str) -> None:
        """Ask the learner to record the device's state stream for this demonstration trial."""

    def stop_recording(self, trial_id: str) -> RecordingResult:
        """End the recording and return the learner's verdict on it."""

    def train(self, request: TrainRequest) -> str:
        """Start a training job; returns its job id. Raises Refused for a degenerate set."""

    def job_status(self, job_id: str) -> JobStatus:
        """Progress of a training job; raises UnknownModel for an unknown job."""

    def trial_samples(self, trial_id: str, *, session_id: str, device_id: str,
                      device_trial_id: int | None, recording_id: str | None,
                      rate_hz: float) -> TrialSamples:
        """A finished trial's recorded time series at about ``rate_hz``; UnknownModel if the
        learner holds no recording of it."""

    def list_model_versions(self, task: str) -> list[ModelVersion]:
        """All versions for a task, newest first."""

    def get_model_version(self, task: str, version_id: str) -> ModelVersion:
        """One version's metadata; raises UnknownModel."""

    def model_profile(self, task: str, version_id: str) -> dict:
        """What a version learnt, for figures: ``time_s`` (n,), ``mean_n``/``std_n`` (n, p) of
        E[r | t], ``axes``, and for a 1-D task a ``surface`` of E[r | h, t]; UnknownModel."""

    def promote(self, task: str, version_id: str) -> ModelVersion:
        """Make a version current for the task (announced on the bus)."""

    def rollback(self, task: str) -> ModelVersion:
        """Make the previously current version current again; Refused if there is none."""

    # Optional: ``on_job_ended(callback: JobEndedCallback)`` — a bus that watches the jobs it
    # started calls back when one ends, so a session leaves 'training' without client polling.
    # Optional: ``device_history(device_id) -> clinic.state_machine.DeviceHistory | None`` — the
    # device's last liveliness loss and the statuses around it, times on ``time.monotonic()``. A
    # bus that has it lets the service end trials whose device was lost (``device_lost`` when
    # it came back without the trial, ``interrupted`` when it did not come back in time).

    # telemetry ---------------------------------------------------------------------------------
    def telemetry(self, device_id: str, max_rate_hz: float) -> AsyncIterator[dict[str, Any]]:
        """Async iterator of state samples (JSON-able dicts with at least ``stamp_ns``), at most
        ``max_rate_hz``; ends when the device goes away. Closing it unsubscribes."""
