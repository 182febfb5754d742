"""Dependencies shared by the routes (``Annotated`` aliases, as in full-stack-fastapi-template).

Authentication writes who is calling into the request's audit record, so refused calls (401/403)
are audited with whatever identity could be established. Authorisation of a state-changing call
commits its audit row before the route acts; ``PatientReader`` marks a read of patient data for
the audit (see :mod:`clinic.api.audit`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from clinic.api.audit import READ_ONLY_METHODS, begin_action, mark_patient_read
from clinic.api.schemas import ErrorBody
from clinic.bus import ClinicBus
from clinic.config import Settings
from clinic.db import Database
from clinic.repositories import TokenRepo
from clinic.security import Permission, Role, allowed, parse_token, token_refusal, verify_secret
from clinic.service import SessionService
from clinic.telemetry import StreamQuota

__all__ = ["Clinic", "ClinicDep", "ServiceDep", "BusDep", "Caller", "require", "audit_note",
           "errors", "PatientReader"]


@dataclass
class Clinic:
    """What one app instance holds: settings, database, bus, the session service and the
    telemetry streams open per token."""

    settings: Settings
    db: Database
    bus: ClinicBus
    service: SessionService
    streams: StreamQuota


def _clinic(request: Request) -> Clinic:
    return request.app.state.clinic


ClinicDep = Annotated[Clinic, Depends(_clinic)]


def _service(clinic: ClinicDep) -> SessionService:
    return clinic.service


def _bus(clinic: ClinicDep) -> ClinicBus:
    return clinic.bus


ServiceDep = Annotated[SessionService, Depends(_service)]
BusDep = Annotated[ClinicBus, Depends(_bus)]

_bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer rhb_<id>_<secret>`; "
                     "create the first admin token with `rehab api create-admin-token`.")


@dataclass(frozen=True)
class Caller:
    token_id: str
    role: Role


def audit_note(request: Request, detail: str) -> None:
    """Attach a detail (e.g. the new state) to this request's audit row."""
    record = request.scope.get("clinic.audit")
    if record is not None:
        record["detail"] = detail


def _unauthorized(reason: str) -> HTTPException:
    return HTTPException(401, reason, headers={"WWW-Authenticate": "Bearer"})


def _authenticate(request: Request, clinic: ClinicDep,
                  credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> Caller:
    if credentials is None:
        raise _unauthorized("missing bearer token (Authorization: Bearer <token>)")
    parsed = parse_token(credentials.credentials)
    if parsed is None:
        raise _unauthorized("malformed bearer token")
    token_id, secret = parsed
    with clinic.db.connect() as conn:
        row = TokenRepo(conn).get(token_id)
    if row is None or not verify_secret(row["salt"], secret, row["hash"]):
        raise _unauthorized("unknown bearer token")
    record = request.scope.get("clinic.audit")
    if record is not None:
        record.update(token_id=token_id, role=row["role"])
    refusal = token_refusal(row, clinic.service.clock())
    if refusal is not None:
        raise _unauthorized(refusal)
    return Caller(token_id, Role(row["role"]))


CurrentCaller = Annotated[Caller, Depends(_authenticate)]


def require(permission: Permission):
    """A dependency that admits callers whose role holds ``permission`` (else 403)."""

    def check(caller: CurrentCaller, request: Request, clinic: ClinicDep) -> Caller:
        if not allowed(caller.role, permission):
            raise HTTPException(403, f"role '{caller.role.value}' may not {permission.value.replace('_', ' ')}")
        if request.method not in READ_ONLY_METHODS:
            begin_action(clinic.db, request.scope, clinic.service.clock())
        return caller

    return Annotated[Caller, Depends(check)]


Reader = require(Permission.READ)
Operator = require(Permission.RUN_SESSIONS)
Registrar = require(Permission.REGISTER_PEOPLE)
ModelManager = require(Permission.MANAGE_MODELS)
Stopper = require(Permission.PROTECTIVE_STOP)
Rearmer = require(Permission.REARM)
Admin = require(Permission.ADMIN)


def _patient_read(caller: Reader, request: Request) -> Caller:
    mark_patient_read(request.scope)
    return caller


#: A reader of patient data (sessions, trials, samples, exports, telemetry, patients): audited.
PatientReader = Annotated[Caller, Depends(_patient_read)]

_DESCRIPTIONS = {
    401: "Missing, malformed, unknown, expired or revoked bearer token.",
    403: "The token's role lacks the permission for this call.",
    404: "The resource named in the path does not exist.",
    409: "Refused by the session state machine, the device or the learner; `detail` says why.",
    429: "Too many telemetry streams open with this token; close one first.",
    503: "The device gateway or the learner did not answer in time, or the audit log cannot "
         "be written (the call was not performed).",
}


def errors(*codes: int) -> dict[int, dict]:
    """OpenAPI ``responses`` for the error codes a route can return (401 and 403 always)."""
    wanted = sorted({401, 403, *codes})
    return {code: {"model": ErrorBody, "description": _DESCRIPTIONS[code]} for code in wanted}
