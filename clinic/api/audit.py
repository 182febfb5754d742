"""The audit log: a row for every state-changing call and every read of patient data, committed
before the response is sent; and a request id on every response.

A row is written at two moments, each in its own committed transaction:

* **before an action** — once the caller of a state-changing call is authenticated and
  authorised (the ``require`` dependency of :mod:`clinic.api.deps`), :func:`begin_action`
  commits a row with outcome 102 (*under way*) naming who, what and when. The action runs only
  after that commit, so a crash at any later point — between the change and the response
  included — leaves its record. Actions that change another process (protective stop, re-arm,
  promote) cannot share a database transaction with their change; this covers them too.
  If that row cannot be written the action is not performed (503).
* **before the response** — when the app sends ``http.response.start``, :class:`AuditMiddleware`
  sets the row's outcome (the status) and ``detail`` and commits, then lets the message go on.
  Calls refused before authorisation (401, 403, 422 of a state-changing method) and reads of
  patient data (routes taking ``PatientReader``, see :func:`mark_patient_read`) get their row
  inserted at this moment. Patient data is never served without its row: if it cannot be
  written the answer is 503 instead of the data. A telemetry stream is one read: one row when
  it opens, none per sample.

A row still at 102 after a restart is an action the service was performing when it stopped:
:func:`note_interrupted` marks it so at start-up (whether it took effect is in the resource's
own state). ``X-Request-ID`` is taken from the request when well formed, else generated, and
echoed on the response.
"""

from __future__ import annotations

import json
import logging
import re
import uuid
from collections.abc import Callable

import anyio

from clinic.db import Database
from clinic.repositories import AuditRepo

__all__ = ["AuditMiddleware", "AuditUnavailable", "begin_action", "mark_patient_read",
           "note_interrupted", "INTERRUPTED_NOTE", "READ_ONLY_METHODS"]

log = logging.getLogger("clinic.audit")
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
READ_ONLY_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
INTERRUPTED_NOTE = "interrupted: the service stopped before answering"


class AuditUnavailable(RuntimeError):
    """The audit row of a call could not be committed, so the call must not go ahead."""


def _record(scope) -> dict:
    return scope["clinic.audit"]


def _entry(scope, record: dict, at: str, outcome: int) -> dict:
    route = scope.get("route")
    return {"at": at, "request_id": record["request_id"], "token_id": record["token_id"],
            "role": record["role"], "method": scope["method"], "path": scope["path"][:512],
            "action": getattr(route, "name", None), "outcome": outcome,
            "detail": (record["detail"] or None) and str(record["detail"])[:1000]}


def begin_action(db: Database, scope, at: str) -> None:
    """Commit the *under way* row of a state-changing call (before it acts); raises
    :class:`AuditUnavailable` if it cannot be written."""
    record = _record(scope)
    if record["audit_id"] is not None:
        return
    try:
        with db.transaction() as conn:
            record["audit_id"] = AuditRepo(conn).add(_entry(scope, record, at, AuditRepo.UNDER_WAY))
    except Exception as exc:  # noqa: BLE001 - any failure means: no record, so no action
        log.exception("AUDIT WRITE FAILED before %s %s (request %s): action refused",
                      scope["method"], scope["path"], record["request_id"])
        raise AuditUnavailable(f"the audit log cannot be written ({type(exc).__name__}); "
                               "the action was not performed") from exc


def mark_patient_read(scope) -> None:
    """This call reads patient data: audit it like a state change (the query in ``detail``)."""
    record = _record(scope)
    record["patient_read"] = True
    query = scope.get("query_string", b"").decode("latin-1")
    if query and not record["detail"]:
        record["detail"] = f"?{query}"


def note_interrupted(db: Database) -> int:
    """Mark the rows a previous process left under way (start-up); returns how many."""
    with db.transaction() as conn:
        return AuditRepo(conn).mark_interrupted(INTERRUPTED_NOTE)


class AuditMiddleware:
    def __init__(self, app, db: Database, clock: Callable[[], str]) -> None:
        self.app, self.db, self.clock = app, db, clock

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope.get("headers") or ()).get(b"x-request-id", b"").decode("latin-1")
        request_id = given if _REQUEST_ID.match(given) else uuid.uuid4().hex
        record: dict = {"request_id": request_id, "token_id": None, "role": None, "detail": None,
                        "audit_id": None, "patient_read": False, "settled": False}
        scope["clinic.audit"] = record
        id_header = (b"x-request-id", request_id.encode())
        started = False

        async def send_audited(message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                await self._settle(scope, message["status"])  # committed before the first byte
                started = True
                message = {**message, "headers": [*message.get("headers", []), id_header]}
            await send(message)

        try:
            await self.app(scope, receive, send_audited)
        except AuditUnavailable as exc:
            if started:
                raise
            await _answer_503(send, str(exc), id_header)
        except Exception:
            # the outermost error handler answers 500 after this returns: settle the row first
            record["detail"] = record["detail"] or "internal error"
            if not started:
                await self._settle(scope, 500)
            raise

    async def _settle(self, scope, outcome: int) -> None:
        record = _record(scope)
        if record["settled"]:
            return
        record["settled"] = True
        if record["audit_id"] is None and scope["method"] in READ_ONLY_METHODS \
                and not record["patient_read"]:
            return
        try:
            await anyio.to_thread.run_sync(self._write, scope, outcome)
        except Exception as exc:
            log.exception("AUDIT WRITE FAILED for %s %s (request %s, outcome %s)",
                          scope["method"], scope["path"], record["request_id"], outcome)
            if record["patient_read"] and record["audit_id"] is None and outcome < 400:
                raise AuditUnavailable(f"the audit log cannot be written ({type(exc).__name__}); "
                                       "patient data is not served without its record") from exc
            # otherwise: a refusal disclosed nothing, and an action has its row under way

    def _write(self, scope, outcome: int) -> None:
        record = _record(scope)
        entry = _entry(scope, record, self.clock(), outcome)
        with self.db.transaction() as conn:
            repo = AuditRepo(conn)
            if record["audit_id"] is None:
                record["audit_id"] = repo.add(entry)
            else:
                repo.finish(record["audit_id"], outcome, entry["detail"], entry["action"])


async def _answer_503(send, detail: str, id_header: tuple[bytes, bytes]) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": 503, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
        id_header]})
    await send({"type": "http.response.body", "body": body})
