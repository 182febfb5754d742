"""Dependencies shared by the routes (``Annotated`` aliases, as in full-stack-fastapi-template).

Authentication writes who is calling into the request's audit record, so refused calls (401/403)
are audited with whatever identity could be established. Authorisation of a state-changing call
commits its audit row before the route acts; ``PatientReader`` marks a read of patient data for
the audit (see :mod:`clinic.api.audit`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated
from urllib.parse import urlencode

from fastapi import Depends, HTTPException, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from clinic.api.audit import READ_ONLY_METHODS, begin_action, mark_patient_read
from clinic.api.schemas import ErrorBody
from clinic.bus import ClinicBus
from clinic.config import Settings
from clinic.db import Database
from clinic.repositories import TokenRepo
from clinic.security import Permission, Role, allowed, parse_token, token_refusal, verify_secret
from clinic.service import SessionService
from clinic.stream_tickets import StreamTickets, TicketRefused
from clinic.telemetry import StreamQuota

__all__ = ["Clinic", "ClinicDep", "ServiceDep", "BusDep", "Caller", "require", "audit_note",
           "errors", "PatientReader", "StreamReader"]


@dataclass
class Clinic:
    """What one app instance holds: settings, database, bus, the session service, the
    telemetry streams open per token and the unused stream tickets."""

    settings: Settings
    db: Database
    bus: ClinicBus
    service: SessionService
    streams: StreamQuota
    tickets: StreamTickets = field(default_factory=StreamTickets)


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

def _ticket_caller(request: Request, clinic: Clinic, ticket: str) -> Caller:
    try:
        grant = clinic.tickets.redeem(ticket, request.path_params.get("device_id", ""),
                                      time.monotonic())
    except TicketRefused as exc:
        raise _unauthorized(exc.reason) from None
    with clinic.db.connect() as conn:
        row = TokenRepo(conn).get(grant.token_id)
    if row is None:
        raise _unauthorized(f"the token of this stream ticket ({grant.token_id}) no longer exists")
    record = request.scope.get("clinic.audit")
    if record is not None:
        # the query with the ticket's public id in place of the ticket itself
        query = [(k, f"id-{grant.ticket_id}" if k == "ticket" else v)
                 for k, v in request.query_params.multi_items()]
        record.update(token_id=grant.token_id, role=row["role"], detail=f"?{urlencode(query)}")
    refusal = token_refusal(row, clinic.service.clock())
    if refusal is not None:  # revoked or expired since the ticket was issued
        raise _unauthorized(refusal)
    return Caller(grant.token_id, Role(row["role"]))


def _stream_reader(request: Request, clinic: ClinicDep,
                   credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
                   ticket: Annotated[str | None, Query(max_length=64, description=
                                     "A stream ticket (POST /devices/{device_id}/telemetry/"
                                     "tickets) in place of the Authorization header, for a "
                                     "browser's EventSource: single use, this device, 30 s."
                                     )] = None) -> Caller:
    if ticket is not None:
        caller = _ticket_caller(request, clinic, ticket)
    else:
        caller = _authenticate(request, clinic, credentials)
    if not allowed(caller.role, Permission.READ):
        raise HTTPException(403, f"role '{caller.role.value}' may not read")
    mark_patient_read(request.scope)
    return caller


#: A reader of a telemetry stream, by bearer token or by a stream ticket (audited as a patient
#: read; the ticket itself is never written to the audit log).
StreamReader = Annotated[Caller, Depends(_stream_reader)]

_DESCRIPTIONS = {
    401: "Missing, malformed, unknown, expired or revoked bearer token (or stream ticket).",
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
