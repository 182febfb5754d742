"""Translation between ``wire/`` payloads and the :mod:`clinic.bus` types (pure: no zenoh, no clock).

:class:`clinic.zenoh_bus.ZenohBus` does the I/O and calls these; they are what decides how a
gateway end reason becomes an outcome, how the task metrics and the assist's per-trial summary
become one flat metrics dict, and how the learner's registry and job dicts (and its JobEvent) become
:class:`~clinic.bus.ModelVersion` / :class:`~clinic.bus.JobStatus`.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any

from clinic import bus as busmod
from wire.tasks import CONTROLLERS  # the assist's control laws a trial can ask for

if TYPE_CHECKING:
    from wire.service_messages import JobEvent

__all__ = [
    "CONTROLLERS", "outcome_of", "start_trial_params", "merge_metrics", "device_state",
    "model_version", "job_status", "job_ended", "learner_uid", "bus_error_of",
]

_OUTCOMES = {"success": "finished", "timeout": "finished", "stopped": "stopped"}

#: Identity fields of the assist's summary that the clinic's trial row already holds.
_SUMMARY_IDENTITY = ("trial_id", "session_id", "task", "assist")
#: Summary fields renamed so they cannot be mistaken for the clinic's own columns.
_SUMMARY_RENAMES = {"model_version": "assist_model_version", "model_id": "assist_model_id",
                    "samples": "assist_samples"}
_UID_BAD = re.compile(r"[^A-Za-z0-9_-]")


def outcome_of(end_reason: str) -> str:
    """The clinic outcome of a gateway end reason: success/timeout -> finished, stopped ->
    stopped, anything else (estop, device_fault, ...) -> aborted."""
    return _OUTCOMES.get(end_reason, "aborted")


def start_trial_params(request: busmod.TrialRequest) -> dict[str, Any]:
    """The gateway's ``start_trial`` params for a clinic trial request.

    Demonstrations run their full duration (``end_on_success=False``: the paper records whole
    ~16 s door / ~6 s cake demonstrations); reproductions end on success.
    """
    controller = request.controller
    if controller not in CONTROLLERS:
        raise busmod.Refused(f"controller {controller!r} must be one of {CONTROLLERS}")
    params: dict[str, Any] = {
        "task": request.task, "phase": request.kind, "assist": bool(request.assist),
        "session_id": request.session_id, "end_on_success": request.kind == "reproduction",
        "controller": controller,
    }
    for name in ("person", "impairment", "seed", "duration_s"):
        value = getattr(request, name)
        if value is not None:
            params[name] = value
    return params


def merge_metrics(task_metrics: dict[str, Any], summary: dict[str, Any] | None,
                  missing_reason: str = "") -> dict[str, Any]:
    """One flat metrics dict: the gateway's task metrics plus the assist's per-trial measures.

    ``summary`` is the assist's ``TrialSummary.measures()`` for the trial (None if it never came:
    then ``assist_summary_missing`` says why). ``n_samples`` mirrors the device's row count.
    """
    metrics = dict(task_metrics)
    if "n_rows" in metrics:
        metrics.setdefault("n_samples", metrics["n_rows"])
    if summary is None:
        metrics["assist_summary_missing"] = missing_reason or "no performance summary"
        return metrics
    for key, value in summary.items():
        if key in _SUMMARY_IDENTITY:
            continue
        metrics[_SUMMARY_RENAMES.get(key, key)] = value
    return metrics


def device_state(online: bool, estop_latched: bool, device_trial: int, faults: tuple[str, ...]) -> str:
    """idle | running | protective_stop | fault | unknown, from liveliness and the last status."""
    if not online:
        return "unknown"
    if estop_latched:
        return "protective_stop"
    if "device" in faults:
        return "fault"
    return "running" if device_trial else "idle"


def _created_ns(meta: dict[str, Any]) -> int:
    created = meta.get("created_at")
    return int(float(created) * 1e9) if isinstance(created, int | float) else 0


def model_version(entry: dict[str, Any], current_id: str | None,
                  trial_of_uid: dict[str, str] | None = None) -> busmod.ModelVersion:
    """A learner registry entry (``ModelVersion.as_dict()``) as a clinic ModelVersion.

    ``trial_ids`` are the clinic's trial ids where this bus knows them (``trial_of_uid``), else
    the learner's recording ids; the learner's own list is kept in ``metadata['recording_ids']``.
    """
    uids = [str(u) for u in entry.get("trials", [])]
    known = trial_of_uid or {}
    metadata = {k: v for k, v in entry.items()
                if k not in ("version_id", "task", "device_id", "therapist_id", "trials")}
    metadata["recording_ids"] = uids
    k = entry.get("n_components")
    return busmod.ModelVersion(
        version_id=str(entry["version_id"]), task=str(entry["task"]), created_ns=_created_ns(entry),
        current=entry["version_id"] == current_id, device_id=entry.get("device_id"),
        therapist_id=entry.get("therapist_id"), trial_ids=tuple(known.get(u, u) for u in uids),
        n_components=int(k) if isinstance(k, int) else None, metadata=metadata)


def job_status(job: dict[str, Any]) -> busmod.JobStatus:
    """A learner job dict ({job_id, state, progress, message, version}) as a JobStatus."""
    state = job.get("state")
    if state not in ("queued", "running", "succeeded", "failed"):
        state = "failed"
    version = job.get("version") or {}
    message = str(job.get("message") or "")
    return busmod.JobStatus(
        job_id=str(job["job_id"]), state=state, progress=float(job.get("progress") or 0.0),
        model_version=version.get("version_id") if state == "succeeded" else None,
        error=(message or "training failed") if state == "failed" else None, message=message)


def job_ended(event: JobEvent) -> busmod.JobStatus:
    """The learner's JobEvent (a job ended) as the JobStatus its ``job`` op would answer."""
    succeeded = event.state == "succeeded"
    return busmod.JobStatus(job_id=event.job_id, state="succeeded" if succeeded else "failed", progress=1.0,
                            model_version=event.version_id if succeeded else None,
                            error=None if succeeded else (event.error or "training failed"),
                            message="" if succeeded else event.error)


def learner_uid(device_id: str, device_trial_id: int, started_ns: int) -> str:
    """The learner's recording id of a trial (``learner.recorder.trial_uid``, restated here so the
    clinic depends on the wire, not on the learner's code)."""
    return f"{_UID_BAD.sub('_', device_id)}-{device_trial_id}-{started_ns // 1_000_000}"


def uid_started_ms(uid: str) -> int | None:
    """The record's start (ms) in a learner uid made by :func:`learner_uid`, or None."""
    tail = str(uid).rsplit("-", 1)[-1]
    return int(tail) if tail.isdigit() else None


def bus_error_of(error: str, unknown: type[busmod.BusError] = busmod.UnknownModel) -> busmod.BusError:
    """A remote ``ok=False`` reply ("<Type>: <message>") as a bus error: a ``LookupError`` (the
    learner's "no such job/version/trial") is ``unknown``, everything else a refusal."""
    kind, _, message = error.partition(": ")
    if kind in ("LookupError", "KeyError"):
        return unknown(message or error)
    if kind == "TimeoutError":  # the learner is still storing it: 503, worth a retry
        return busmod.RecordingPending(message or error)
    return busmod.Refused(message if kind.endswith("Error") and message else error)
