"""A FHIR R4-shaped view of a session export (pure): a ``collection`` Bundle holding one
``Device``, one ``Procedure`` for the session and one ``Observation`` per trial metric.

Patients and therapists appear only as pseudonymous identifiers (no ``Patient`` resource); the
receiving system maps them to its own records.
"""

from __future__ import annotations

from typing import Any

from clinic.tasks import TASKS

__all__ = ["session_bundle", "SYSTEM"]

SYSTEM = "urn:rehab-lfd"
_PROCEDURE_STATUS = {"completed": "completed", "aborted": "stopped", "created": "preparation"}
_OBSERVATION_STATUS = {"finished": "final", "running": "preliminary"}
# "Robot-assisted rehabilitation: door opening", ...: from the clinic's task catalogue's titles.
_TASK_TEXT = {task_id: f"Robot-assisted rehabilitation: {task.title.lower()}"
              for task_id, task in TASKS.items()}


def _unit(metric: str) -> tuple[str, str]:
    """(UCUM code, human unit) from the metric's name suffix."""
    if metric.endswith("_n"):
        return "N", "N"
    if metric.endswith("_s"):
        return "s", "s"
    if metric.endswith(("_fraction", "_share")):
        return "1", "ratio"
    return "1", "count" if metric.startswith("n_") else "1"


def _ident(kind: str, value: str) -> dict[str, Any]:
    return {"identifier": {"system": f"{SYSTEM}:{kind}", "value": value}}


def _observation(session: dict, trial: dict, metric: str, value: Any) -> dict[str, Any]:
    obs: dict[str, Any] = {
        "resourceType": "Observation",
        "id": f"{trial['trial_id']}-{metric.replace('_', '-')}"[:64],
        "status": _OBSERVATION_STATUS.get(trial["status"], "cancelled"),
        "code": {"coding": [{"system": f"{SYSTEM}:metric", "code": metric}], "text": metric},
        "subject": _ident("patient", session["patient_id"]),
        "partOf": [{"reference": f"Procedure/{session['session_id']}"}],
        "device": {"reference": f"Device/{session['device_id']}"},
        "effectiveDateTime": trial["ended_at"] or trial["started_at"],
        "component": [
            {"code": {"text": "trial kind"}, "valueString": trial["kind"]},
            {"code": {"text": "person preset"}, "valueString": trial["person"]},
            {"code": {"text": "assist"}, "valueBoolean": bool(trial["assist"])},
        ],
    }
    if isinstance(value, bool):
        obs["valueBoolean"] = value
    elif isinstance(value, int | float):
        code, unit = _unit(metric)
        obs["valueQuantity"] = {"value": value, "unit": unit, "system": "http://unitsofmeasure.org",
                                "code": code}
    elif value is None:
        obs["dataAbsentReason"] = {"text": "not a finite number"}
    else:
        obs["valueString"] = str(value)
    return obs


def session_bundle(export: dict[str, Any]) -> dict[str, Any]:
    """The FHIR Bundle for a :meth:`SessionService.export` document."""
    session = export["session"]
    device = {"resourceType": "Device", "id": session["device_id"],
              "identifier": [{"system": f"{SYSTEM}:device", "value": session["device_id"]}],
              "type": {"text": "haptic rehabilitation robot"}}
    period = {"start": session["created_at"]}
    if session["ended_at"]:
        period["end"] = session["ended_at"]
    procedure = {
        "resourceType": "Procedure", "id": session["session_id"],
        "status": _PROCEDURE_STATUS.get(session["state"], "in-progress"),
        "code": {"coding": [{"system": f"{SYSTEM}:task", "code": session["task"]}],
                 "text": _TASK_TEXT.get(session["task"], session["task"])},
        "subject": _ident("patient", session["patient_id"]),
        "performer": [{"actor": _ident("therapist", session["therapist_id"])}],
        "performedPeriod": period,
        "focalDevice": [{"manipulated": {"reference": f"Device/{session['device_id']}"}}],
        "note": [{"text": f"model version: {session['model_version'] or 'none'}; "
                          f"state: {session['state']}"}],
    }
    observations = [_observation(session, trial, metric, value)
                    for trial in export["trials"] for metric, value in sorted(trial["metrics"].items())]
    entries = [device, procedure, *observations]
    return {"resourceType": "Bundle", "type": "collection", "timestamp": export["exported_at"],
            "entry": [{"fullUrl": f"{SYSTEM}:{r['resourceType']}/{r['id']}", "resource": r}
                      for r in entries]}
