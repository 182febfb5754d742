"""What the parts of :class:`clinic.service.SessionService` share: the context they act in
(database, bus, clocks, the one worker that applies the bus's events in arrival order) and the
small helpers every part uses (ids, JSON-safe metrics, a bus failure as the service's error)."""

from __future__ import annotations

import logging
import math
import secrets
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic.db import Database
from clinic.errors import Conflict, NotFound, Unavailable
from clinic.repositories import SessionRepo, TrialRepo

__all__ = ["SessionContext", "utc_now", "new_id", "json_safe", "bus_error", "summaries", "model_body"]

log = logging.getLogger("clinic.service")  # the service and its parts log as one, as before the split


def utc_now() -> str:
    """Wall-clock UTC time as ISO 8601 (the default clock of the service)."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def new_id(prefix: str) -> str:
    return f"{prefix}-{secrets.token_hex(6)}"


def json_safe(value: Any) -> Any:
    """Metrics as stored: non-finite floats become None (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def bus_error(exc: busmod.BusError) -> Exception:
    """Map a bus failure to the service's error classes."""
    if isinstance(exc, busmod.UnknownDevice | busmod.UnknownModel):
        return NotFound(exc.reason)
    if isinstance(exc, busmod.BusTimeout):
        return Unavailable(exc.reason)
    return Conflict(exc.reason)


def summaries(trials: list[dict]) -> list[sm.TrialSummary]:
    """The state machine's view of a session's trial rows."""
    return [sm.TrialSummary(t["trial_id"], sm.TrialKind(t["kind"]), sm.TrialStatus(t["status"]),
                            t["recording_accepted"]) for t in trials]


def model_body(version: busmod.ModelVersion) -> dict:
    """A model version as JSON (the API's ModelVersionPublic shape)."""
    return {"version_id": version.version_id, "task": version.task, "created_ns": version.created_ns,
            "current": version.current, "device_id": version.device_id,
            "therapist_id": version.therapist_id, "trial_ids": list(version.trial_ids),
            "n_components": version.n_components, "metadata": json_safe(dict(version.metadata))}


@dataclass
class SessionContext:
    """The database and bus every part acts on, the clocks, the one worker thread that applies
    the bus's events in arrival order (so a bus callback returns at once), and the closing flag.
    ``since`` is each running trial's start or last blip (``monotonic``): written by the trials
    part, read by the device-loss reconciler."""

    db: Database
    bus: busmod.ClinicBus
    clock: Callable[[], str]
    monotonic: Callable[[], float]
    events: ThreadPoolExecutor
    closing: threading.Event = field(default_factory=threading.Event)
    since: dict[str, float] = field(default_factory=dict)

    def submit(self, fn, *args, executor: ThreadPoolExecutor | None = None) -> None:
        """Queue ``fn(*args)`` on the events worker (or ``executor``); dropped when closing."""
        try:
            (executor or self.events).submit(fn, *args)
        except RuntimeError:  # closing
            pass

    def load(self, conn, session_id: str) -> tuple[dict, list[dict]]:
        """A session's row and its trials' rows; NotFound if there is no such session."""
        row = SessionRepo(conn).get(session_id)
        if row is None:
            raise NotFound(f"session {session_id!r} does not exist")
        return row, TrialRepo(conn).for_session(session_id)

    def trial(self, trial_id: str) -> dict:
        with self.db.connect() as conn:
            row = TrialRepo(conn).get(trial_id)
        if row is None:
            raise NotFound(f"trial {trial_id!r} does not exist")
        return row

    def stop_quietly(self, device_id: str, trial_id: str, device_trial_id: int | None = None,
                     device_started_ns: int | None = None) -> None:
        """Ask a device to stop a trial the service ended already (a failure is only logged)."""
        try:
            self.bus.stop_trial(device_id, trial_id, device_trial_id, device_started_ns)
        except busmod.BusError as exc:
            log.warning("could not stop recovered trial %s on %s: %s", trial_id, device_id, exc)
