"""Session export: the whole session as JSON, or as a FHIR-shaped Bundle."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path

from clinic.api.deps import PatientReader, ServiceDep, errors
from clinic.fhir import session_bundle

router = APIRouter(prefix="/sessions", tags=["export"])
SessionIdPath = Annotated[str, Path(max_length=64)]


@router.get("/{session_id}/export", response_model=dict[str, Any], responses=errors(404),
            summary="Export a session: session, trials with metrics, jobs, model version (JSON)")
def export_session(session_id: SessionIdPath, caller: PatientReader,
                   service: ServiceDep) -> dict[str, Any]:
    return service.export(session_id)


@router.get("/{session_id}/export/fhir", response_model=dict[str, Any], responses=errors(404),
            summary="Export a session as a FHIR R4 Bundle (Procedure, Observation per metric, Device)")
def export_fhir(session_id: SessionIdPath, caller: PatientReader,
                service: ServiceDep) -> dict[str, Any]:
    return session_bundle(service.export(session_id))
