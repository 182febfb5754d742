"""Requests to a service and its replies, and what a non-device service reports.

``ControlRequest``/``ControlReply`` are the request/reply of every control queryable
(:mod:`wire.rpc`); ``ServiceStatus`` the low-rate counters of the assist and the learner;
``TrialSummary`` the assist's measures of one trial against the therapist's model;
``RecordingEvent`` the learner's verdict on a trial's recording; ``JobEvent`` the end of one of
its training jobs. Map messages
(:mod:`wire.map_codec`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from wire.codec import _float, _uint
from wire.errors import InvalidValue, WrongKind
from wire.map_codec import Checker, MapMessage, _bool, _dict, _enum, _optional, _str
from wire.tasks import CONTROLLERS

__all__ = ["ControlReply", "ControlRequest", "JobEvent", "RecordingEvent", "ServiceStatus", "TrialSummary"]


@dataclass(frozen=True)
class ControlRequest(MapMessage):
    """A request to a control queryable: ``op`` names it, ``params`` carries its arguments."""

    seq: int
    stamp_ns: int
    op: str
    params: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "control_request"
    MAX_BYTES: ClassVar[int] = 64 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {"op": _str(64), "params": _dict}


@dataclass(frozen=True)
class ControlReply(MapMessage):
    """The reply to a ControlRequest: ``ok`` or an ``error`` message; ``result`` data."""

    seq: int
    stamp_ns: int
    op: str
    ok: bool
    error: str = ""
    result: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "control_reply"
    MAX_BYTES: ClassVar[int] = 1024 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "op": _str(64),
        "ok": _bool,
        "error": _str(4096),
        "result": _dict,
    }


@dataclass(frozen=True)
class ServiceStatus(MapMessage):
    """Counters of a non-device service (assist, learner), published at a low rate."""

    seq: int
    stamp_ns: int
    service: str
    instance: str
    counters: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "service_status"
    MAX_BYTES: ClassVar[int] = 64 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "service": _str(64),
        "instance": _str(128),
        "counters": _dict,
    }


@dataclass(frozen=True)
class RecordingEvent(MapMessage):
    """The learner's verdict on one trial's recording: ``stored`` (``n_samples``, ``source``:
    stream / repaired / device) or ``refused`` (``reason``). Whoever waits for a recording
    listens for it instead of polling the learner; the learner's ``trials`` op stays the
    fallback for an event missed."""

    seq: int
    stamp_ns: int
    event: str  # 'stored' | 'refused'
    trial_uid: str
    device_id: str
    trial_id: int  # the gateway's trial number
    session_id: str = ""
    n_samples: int = 0
    source: str = ""
    reason: str = ""

    KIND: ClassVar[str] = "recording_event"
    MAX_BYTES: ClassVar[int] = 16 * 1024
    EVENTS: ClassVar[tuple[str, ...]] = ("stored", "refused")
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "event": _enum(*EVENTS),
        "trial_uid": _str(256),
        "device_id": _str(128),
        "trial_id": _uint,
        "session_id": _str(128),
        "n_samples": _uint,
        "source": _str(32),
        "reason": _str(4096),
    }


@dataclass(frozen=True)
class JobEvent(MapMessage):
    """The end of one of the learner's training jobs: ``succeeded`` (``version_id``, the new
    version in the registry) or ``failed`` (``error``, why). Published once, when the job's
    state is final; whoever started the job listens for it instead of polling the learner's
    ``job`` op, which stays the fallback for an event missed. The states are the job's own
    (``learner.jobs.TrainingJob.state``, ``clinic.bus.JobStatus.state``)."""

    seq: int
    stamp_ns: int
    job_id: str
    task: str
    state: str  # 'succeeded' | 'failed'
    version_id: str = ""
    error: str = ""

    KIND: ClassVar[str] = "job_event"
    MAX_BYTES: ClassVar[int] = 8 * 1024
    STATES: ClassVar[tuple[str, ...]] = ("succeeded", "failed")
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "job_id": _str(64),
        "task": _str(128),
        "state": _enum(*STATES),
        "version_id": _str(128),
        "error": _str(4096),
    }

    def __post_init__(self) -> None:
        # a succeeded job names its version and a failed one says why: the receiver shows both
        if not self.job_id:
            raise ValueError("job_id is empty")
        if self.state == "succeeded" and (not self.version_id or self.error):
            raise ValueError("a succeeded job names its version_id and has no error")
        if self.state == "failed" and (not self.error or self.version_id):
            raise ValueError("a failed job says why (error) and names no version_id")


@dataclass(frozen=True)
class TrialSummary(MapMessage):
    """The assist's measures of one trial against the therapist's model, sent when it ends.

    Published on ``{p}/assist/{dev}/status/performance`` and served there on request
    (``?trial_id=N``). ``seq`` counts the sender's summaries; ``instance`` is the assist that
    measured it. The measures are those of ``assist.performance.TrialPerformance`` (forces in
    N, fractions in [0, 1]); a measure against the model is None when there was none.

    An assist from before this message sent a ``ServiceStatus`` with the trial's number in
    ``seq`` and these fields in ``counters``: :meth:`from_service_status` maps one, checking
    every field as this message's own decoder does.
    """

    seq: int
    stamp_ns: int
    instance: str
    trial_id: int
    session_id: str
    task: str
    assist: bool
    controller: str
    model_version: int
    model_id: str
    samples: int
    force_rmse_n: float | None
    in_band_fraction: float | None
    patient_force_rmse_n: float | None
    patient_in_band_fraction: float | None
    mean_assist_n: float
    peak_assist_n: float
    patient_share: float

    KIND: ClassVar[str] = "trial_summary"
    MAX_BYTES: ClassVar[int] = 8 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "instance": _str(128),
        "trial_id": _uint,
        "session_id": _str(128),
        "task": _str(128),
        "assist": _bool,
        "controller": _enum(*CONTROLLERS),
        "model_version": _uint,
        "model_id": _str(128),
        "samples": _uint,
        "force_rmse_n": _optional(_float),
        "in_band_fraction": _optional(_float),
        "patient_force_rmse_n": _optional(_float),
        "patient_in_band_fraction": _optional(_float),
        "mean_assist_n": _float,
        "peak_assist_n": _float,
        "patient_share": _float,
    }
    #: The fields that say which trial and model were measured; the rest are the measures.
    IDENTITY: ClassVar[tuple[str, ...]] = ("trial_id", "session_id", "task", "assist", "controller",
                                           "model_version", "model_id")

    @classmethod
    def _from_wire(cls, payload):
        try:
            return super()._from_wire(payload)
        except WrongKind as exc:
            try:  # an assist from before this message sent its summary as a ServiceStatus
                legacy = ServiceStatus._from_wire(payload)
            except WrongKind:
                raise exc from None
            return cls.from_service_status(legacy)

    def measures(self) -> dict:
        """Identity and measures as one plain dict (not ``seq``, ``stamp_ns``, ``instance``)."""
        return {name: getattr(self, name) for name in self.SCHEMA if name != "instance"}

    @classmethod
    def from_service_status(cls, status: ServiceStatus) -> "TrialSummary":
        """The summary an older assist sent as a ServiceStatus; DecodeError if it is not one.

        Its ``seq`` was the trial's number, not a count of summaries: the mapped one has 0.
        """
        if status.service != "assist":
            raise InvalidValue(f"a ServiceStatus of service {status.service!r} is not an assist's trial summary")
        fields_ = {**status.counters, "seq": 0, "stamp_ns": status.stamp_ns, "instance": status.instance}
        return cls._from_fields(fields_)
