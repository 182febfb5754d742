"""Sessions: create, read, and the state machine's actions (each a POST on the session)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request

from clinic.api.deps import Operator, PatientReader, ServiceDep, audit_note, errors
from clinic.api.schemas import (AbortCreate, AdoptModel, DemonstrationCreate, JobPublic,
                                ReproductionCreate, SessionCreate, SessionPublic, TaskId,
                                TrainCreate, TrialPublic)
from clinic.state_machine import TRANSITIONS, SessionState, TrialKind

router = APIRouter(prefix="/sessions", tags=["sessions"])
SessionIdPath = Annotated[str, Path(max_length=64, examples=["s-0123456789ab"])]
_STATES = " → ".join(s.value for s in SessionState)


def session_public(row: dict) -> SessionPublic:
    actions = sorted({e.value for (s, e) in TRANSITIONS if s == row["state"]}
                     - {"training_succeeded", "training_failed"})
    return SessionPublic(**{k: row[k] for k in SessionPublic.model_fields if k != "allowed_actions"},
                         allowed_actions=actions)


def trial_public(row: dict) -> TrialPublic:
    return TrialPublic(**{k: row[k] for k in TrialPublic.model_fields})


@router.post("", status_code=201, response_model=SessionPublic, responses=errors(404, 503),
             summary="Create a session for a registered patient and therapist on a device",
             description=f"A new session is 'created'. States: {_STATES}. "
                         "422 if the patient/therapist is not registered or the device unknown.")
def create_session(body: SessionCreate, caller: Operator, service: ServiceDep,
                   request: Request) -> SessionPublic:
    row = service.create_session(body.model_dump())
    audit_note(request, f"session {row['session_id']} created")
    return session_public(row)


@router.get("", response_model=list[SessionPublic], responses=errors(), summary="List sessions")
def list_sessions(caller: PatientReader, service: ServiceDep,
                  state: SessionState | None = None,
                  patient_id: Annotated[str | None, Query(max_length=64)] = None,
                  task: TaskId | None = None,
                  limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                  offset: Annotated[int, Query(ge=0, le=2**62)] = 0) -> list[SessionPublic]:
    rows = service.sessions(state=state.value if state else None, patient_id=patient_id, task=task,
                            limit=limit, offset=offset)
    return [session_public(r) for r in rows]


@router.get("/{session_id}", response_model=SessionPublic, responses=errors(404),
            summary="Get a session (a finished training job is applied on read)")
def get_session(session_id: SessionIdPath, caller: PatientReader,
                service: ServiceDep) -> SessionPublic:
    return session_public(service.session(session_id))


@router.get("/{session_id}/trials", response_model=list[TrialPublic], responses=errors(404),
            summary="List the session's trials with their metrics")
def list_trials(session_id: SessionIdPath, caller: PatientReader,
                service: ServiceDep) -> list[TrialPublic]:
    return [trial_public(t) for t in service.trials(session_id)]


@router.post("/{session_id}/demonstrations", status_code=201, response_model=TrialPublic,
             responses=errors(404, 409, 503),
             summary="Start a demonstration trial (the learner records it)",
             description="Allowed while 'created' (the session becomes 'demonstrating') or "
                         "'demonstrating', with no other trial running on the session or device.")
def start_demonstration(session_id: SessionIdPath, body: DemonstrationCreate, caller: Operator,
                        service: ServiceDep, request: Request) -> TrialPublic:
    trial = service.start_trial(session_id, TrialKind.DEMONSTRATION, body.model_dump())
    audit_note(request, f"trial {trial['trial_id']} started")
    return trial_public(trial)


@router.post("/{session_id}/reproductions", status_code=201, response_model=TrialPublic,
             responses=errors(404, 409, 503),
             summary="Start a patient (reproduction) trial, assisted or not",
             description="Allowed while 'trained' (the session becomes 'reproducing') or "
                         "'reproducing'. With assist on, the session's model version is used.")
def start_reproduction(session_id: SessionIdPath, body: ReproductionCreate, caller: Operator,
                       service: ServiceDep, request: Request) -> TrialPublic:
    trial = service.start_trial(session_id, TrialKind.REPRODUCTION, body.model_dump())
    audit_note(request, f"trial {trial['trial_id']} started")
    return trial_public(trial)


@router.post("/{session_id}/train", status_code=202, response_model=JobPublic,
             responses=errors(404, 409, 503),
             summary="Train the model on the session's demonstrations (returns a job to poll)",
             description="Needs 'demonstrating', no running trial and at least the configured "
                         "number of finished demonstrations with accepted recordings. The session "
                         "is 'training' until GET /jobs/{id} reports the end: 'trained' with the "
                         "new model version, or back to 'demonstrating' with the learner's reason.")
def train(session_id: SessionIdPath, body: TrainCreate, caller: Operator, service: ServiceDep,
          request: Request) -> JobPublic:
    job = service.train(session_id, body.trial_ids, body.promote)
    audit_note(request, f"job {job['job_id']} on {len(job['trial_ids'])} trials")
    return JobPublic(**job)


@router.post("/{session_id}/model", response_model=SessionPublic, responses=errors(404, 409, 503),
             summary="Use an existing model version instead of demonstrating",
             description="Only from 'created'; the session becomes 'trained'.")
def adopt_model(session_id: SessionIdPath, body: AdoptModel, caller: Operator, service: ServiceDep,
                request: Request) -> SessionPublic:
    row = service.adopt_model(session_id, body.version_id)
    audit_note(request, f"adopted model {row['model_version']}")
    return session_public(row)


@router.post("/{session_id}/complete", response_model=SessionPublic, responses=errors(404, 409),
             summary="Complete the session ('trained' or 'reproducing', no trial running)")
def complete(session_id: SessionIdPath, caller: Operator, service: ServiceDep,
             request: Request) -> SessionPublic:
    row = service.complete(session_id)
    audit_note(request, "completed")
    return session_public(row)


@router.post("/{session_id}/abort", response_model=SessionPublic, responses=errors(404, 409),
             summary="Abort the session from any non-terminal state",
             description="A running trial is marked aborted and its device is asked to stop it.")
def abort(session_id: SessionIdPath, caller: Operator, service: ServiceDep, request: Request,
          body: AbortCreate | None = None) -> SessionPublic:
    reason = (body or AbortCreate()).reason
    row = service.abort(session_id, reason)
    audit_note(request, f"aborted: {reason}")
    return session_public(row)
