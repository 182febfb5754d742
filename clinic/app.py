"""``create_app(settings, bus)`` — the FastAPI application factory.

Start-up work happens here, not in a lifespan hook, so an app that exists is an app whose
database is migrated and whose interrupted trials are recovered (see :mod:`clinic.session_trials`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI

from clinic.api import error_responses
from clinic.api.audit import AuditMiddleware, note_interrupted
from clinic.api.deps import Clinic
from clinic.api.routes import (audit, devices, export, health, models, people, screen, sessions,
                               tasks, tokens, trials)
from clinic.bus import ClinicBus
from clinic.config import Settings
from clinic.db import Database
from clinic.service import SessionService, utc_now
from clinic.telemetry import StreamQuota

__all__ = ["create_app", "API_VERSION"]

log = logging.getLogger("clinic")
API_VERSION = "1.0.0"

DESCRIPTION = """
Session control of the learning-from-demonstration rehabilitation robot, for clinical systems.

* **Sessions** follow a state machine: `created → demonstrating → training → trained →
  reproducing → completed`, and `aborted` from any non-terminal state. Refused transitions
  answer **409** with the reason. `allowed_actions` on a session lists what it accepts now.
* **Auth**: `Authorization: Bearer <token>`; roles `admin`, `therapist`, `integration`, `viewer`.
  Tokens expire (default 12 h, one clinical shift; `lifetime_s` when created); an admin rotates
  (POST /tokens/{id}/rotate) or revokes them. Expired and revoked tokens get **401**.
* **Audit**: every state-changing call and every read of patient data (sessions, trials,
  samples, exports, telemetry, patients) is written to the audit log (GET /audit, admin only),
  refused ones included, and committed before the response is sent; an action's row is
  committed before it acts. A token holds at most a few telemetry streams at once (**429**).
* **Safety**: POST /devices/{id}/protective-stop is a *software* protective stop. The robot's
  **hardware emergency stop is outside all software** and cannot be triggered, overridden or
  reset through this API.
* **Privacy**: patients and therapists are known by pseudonymous ids only (`P-001`, `T-001`);
  request bodies refuse any additional field.
* **Errors**: 4xx bodies carry `detail` saying what is wrong (422: a list of field errors).
* **The therapist's screen** is served at `/` (sign in with a token); its live plot opens the
  telemetry stream with a single-use stream ticket, since a browser's EventSource cannot send
  the Authorization header.
"""

TAGS = [
    {"name": "sessions", "description": "Create sessions and drive their state machine."},
    {"name": "trials", "description": "Trial metrics, stopping a trial, training jobs."},
    {"name": "models", "description": "Model versions held by the learner's registry."},
    {"name": "devices", "description": "Devices, protective stop / re-arm, telemetry."},
    {"name": "people", "description": "Pseudonymous patients and therapists."},
    {"name": "tasks", "description": "Rehabilitation tasks and their parameters."},
    {"name": "export", "description": "Session export as JSON or FHIR."},
    {"name": "tokens", "description": "Bearer tokens (admin)."},
    {"name": "audit", "description": "Audit log (admin)."},
    {"name": "health", "description": "Liveness."},
]


def create_app(settings: Settings, bus: ClinicBus, *, clock: Callable[[], str] = utc_now) -> FastAPI:
    """Build the app on ``bus``; migrates the database and recovers interrupted trials."""
    settings = settings.validated()
    db = Database(settings.db)
    db.migrate()
    service = SessionService(db, bus, min_demonstrations=settings.min_demonstrations, clock=clock,
                             device_lost_deadline_s=settings.device_lost_deadline_s)
    interrupted = note_interrupted(db)
    if interrupted:
        log.warning("%d audited action(s) were under way when the service stopped; marked "
                    "'interrupted' in the audit log (outcome 102)", interrupted)
    recovered = service.recover_after_restart()
    for trial in recovered:
        log.warning("trial %s of session %s was running when the service stopped: marked aborted "
                    "('service restarted')", trial["trial_id"], trial["session_id"])

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        service.close()
        db.close()

    app = FastAPI(title="Rehab LfD — session control", version=API_VERSION, description=DESCRIPTION,
                  openapi_tags=TAGS, lifespan=lifespan)
    app.state.clinic = Clinic(settings=settings, db=db, bus=bus, service=service,
                              streams=StreamQuota(settings.telemetry_streams_per_token))
    app.state.recovered_trials = [t["trial_id"] for t in recovered]
    error_responses.install(app)
    for module in (health, tokens, audit, people, tasks, devices, sessions, trials, models, export,
                   screen):
        app.include_router(module.router)
    app.add_middleware(AuditMiddleware, db=db, clock=clock)
    return app
