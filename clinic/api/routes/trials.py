"""Trials (metrics, stop) and training jobs."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request

from clinic.api.deps import Operator, PatientReader, Reader, ServiceDep, audit_note, errors
from clinic.api.routes.sessions import trial_public
from clinic.api.schemas import JobPublic, TrialPublic, TrialSamplesPublic

router = APIRouter(tags=["trials"])
IdPath = Annotated[str, Path(max_length=64)]


@router.get("/trials/{trial_id}", response_model=TrialPublic, responses=errors(404),
            summary="Get a trial with its status and metrics")
def get_trial(trial_id: IdPath, caller: PatientReader, service: ServiceDep) -> TrialPublic:
    return trial_public(service.trial(trial_id))


@router.get("/trials/{trial_id}/samples", response_model=TrialSamplesPublic,
            responses=errors(404, 409, 503),
            summary="A finished trial's recorded time series (for figures)",
            description="Time, position, velocity, hand force and applied assist force of the "
                        "trial as the learner recorded it at 1 kHz, decimated to about `rate_hz` "
                        "(the answer's `rate_hz` is the actual rate). 404 if the learner holds no "
                        "recording of the trial, 409 while it runs, 503 if the learner does not "
                        "answer.")
def trial_samples(trial_id: IdPath, caller: PatientReader, service: ServiceDep,
                  rate_hz: Annotated[float, Query(ge=1, le=100, description=
                                     "Target sample rate, Hz (1..100)")] = 50.0) -> TrialSamplesPublic:
    return TrialSamplesPublic(**service.trial_samples(trial_id, rate_hz))


@router.post("/trials/{trial_id}/stop", status_code=202, response_model=TrialPublic,
             responses=errors(404, 409, 503),
             summary="Ask the device to stop a running trial",
             description="The trial becomes 'stopped' when the device reports its end.")
def stop_trial(trial_id: IdPath, caller: Operator, service: ServiceDep, request: Request) -> TrialPublic:
    trial = service.stop_trial(trial_id)
    audit_note(request, f"stop requested for {trial_id}")
    return trial_public(trial)


@router.get("/jobs/{job_id}", response_model=JobPublic, responses=errors(404),
            summary="Poll a training job (its end is applied to the session)")
def get_job(job_id: IdPath, caller: Reader, service: ServiceDep) -> JobPublic:
    return JobPublic(**service.job(job_id))
