"""Patients and therapists, by pseudonymous id only (no names or other personal data)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response

from clinic.api.deps import (ClinicDep, PatientReader, Reader, Registrar, ServiceDep,
                             audit_note, errors)
from clinic.api.schemas import PatientCreate, PatientPublic, TherapistCreate, TherapistPublic
from clinic.repositories import PeopleRepo

router = APIRouter(tags=["people"])
Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=2**62)]
_PSEUDONYM_NOTE = ("Only a pseudonymous id is stored; any other field (name, birthdate...) is "
                   "refused with 422. Idempotent: 200 if the id already exists, 201 if created.")


@router.post("/patients", status_code=201, response_model=PatientPublic,
             responses={**errors(), 200: {"model": PatientPublic, "description": "Already registered."}},
             summary="Register a patient by pseudonymous id", description=_PSEUDONYM_NOTE)
def register_patient(body: PatientCreate, caller: Registrar, service: ServiceDep, request: Request,
                     response: Response) -> PatientPublic:
    row, created = service.register("patient", body.patient_id, caller.token_id)
    response.status_code = 201 if created else 200
    audit_note(request, f"patient {body.patient_id} {'created' if created else 'exists'}")
    return PatientPublic(patient_id=row["patient_id"], created_at=row["created_at"])


@router.get("/patients", response_model=list[PatientPublic], responses=errors(), summary="List patients")
def list_patients(caller: PatientReader, clinic: ClinicDep, limit: Limit = 100, offset: Offset = 0):
    with clinic.db.connect() as conn:
        return [PatientPublic(patient_id=r["patient_id"], created_at=r["created_at"])
                for r in PeopleRepo(conn, "patient").list(limit, offset)]


@router.get("/patients/{patient_id}", response_model=PatientPublic, responses=errors(404),
            summary="Get a patient")
def get_patient(patient_id: Annotated[str, Path(max_length=64)], caller: PatientReader,
                service: ServiceDep) -> PatientPublic:
    row = service.person("patient", patient_id)
    return PatientPublic(patient_id=row["patient_id"], created_at=row["created_at"])


@router.post("/therapists", status_code=201, response_model=TherapistPublic,
             responses={**errors(), 200: {"model": TherapistPublic, "description": "Already registered."}},
             summary="Register a therapist by pseudonymous id", description=_PSEUDONYM_NOTE)
def register_therapist(body: TherapistCreate, caller: Registrar, service: ServiceDep,
                       request: Request, response: Response) -> TherapistPublic:
    row, created = service.register("therapist", body.therapist_id, caller.token_id)
    response.status_code = 201 if created else 200
    audit_note(request, f"therapist {body.therapist_id} {'created' if created else 'exists'}")
    return TherapistPublic(therapist_id=row["therapist_id"], created_at=row["created_at"])


@router.get("/therapists", response_model=list[TherapistPublic], responses=errors(),
            summary="List therapists")
def list_therapists(caller: Reader, clinic: ClinicDep, limit: Limit = 100, offset: Offset = 0):
    with clinic.db.connect() as conn:
        return [TherapistPublic(therapist_id=r["therapist_id"], created_at=r["created_at"])
                for r in PeopleRepo(conn, "therapist").list(limit, offset)]


@router.get("/therapists/{therapist_id}", response_model=TherapistPublic, responses=errors(404),
            summary="Get a therapist")
def get_therapist(therapist_id: Annotated[str, Path(max_length=64)], caller: Reader,
                  service: ServiceDep) -> TherapistPublic:
    row = service.person("therapist", therapist_id)
    return TherapistPublic(therapist_id=row["therapist_id"], created_at=row["created_at"])

