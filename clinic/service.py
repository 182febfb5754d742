"""Session control: the state machine applied to the database, commands sent through the bus.

:class:`SessionService` is the only place where a state change happens. Pattern for every command
that involves the bus: (1) check the rules and write the intended state in one ``BEGIN
IMMEDIATE`` transaction (concurrent requests serialise here), (2) call the bus outside any
transaction, (3) on a bus refusal, compensate — undo step 1 — and raise :class:`Conflict`.

Trial ends arrive from the bus on any thread; they are queued to one worker thread so the bus
callback returns at once and updates are applied in arrival order.

Restart recovery (decided): a trial still ``running`` when the service starts is marked
``aborted`` with reason ``service restarted`` (its result can no longer be trusted to be
recorded), and its device is asked to stop it; the *session keeps its state*, so earlier finished
demonstrations stay usable and the therapist simply repeats the interrupted trial. A session in
``training`` stays there and is reconciled with the learner's job on the next read.

Device loss (issue 12): when a bus offers ``device_history`` and ``on_device_lost`` (ZenohBus
does), a loss of a device's liveliness starts a reconciler thread that, every
``reconcile_every_s``, applies :func:`clinic.state_machine.reconcile_trial` to the running
trials of the lost devices: a trial whose device came back without it (restarted gateway, or a
status naming another trial) ends ``aborted`` with reason ``device_lost``; one whose device is
not back within ``device_lost_deadline_s`` (env ``REHAB_API_DEVICE_LOST_DEADLINE_S``, default
30 s) ends ``aborted`` with reason ``interrupted``; a blip (the same gateway process still runs
the trial) changes nothing. The reason is also ``metrics['end_reason']``, as for device ends; a
demonstration ended so has its recording refused. The session keeps its state and accepts the
next trial, as after a service restart (which aborts running trials at start-up, see above).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Any

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic.db import Database
from clinic.errors import Conflict, Invalid, NotFound, Unavailable
from clinic.repositories import JobRepo, ModelCacheRepo, PeopleRepo, SessionRepo, TrialRepo
from clinic.tasks import TASKS, validate_parameters
from wire.tasks import DEFAULT_CONTROLLER

__all__ = ["SessionService", "utc_now", "DEFAULT_DEVICE_LOST_DEADLINE_S"]

#: How long a lost device may stay away before its running trial ends 'interrupted'.
DEFAULT_DEVICE_LOST_DEADLINE_S = 30.0


log = logging.getLogger("clinic.service")


def utc_now() -> str:
    """Wall-clock UTC time as ISO 8601 (the default clock of the service)."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _new_id(prefix: str) -> str:
    return f"{prefix}-{secrets.token_hex(6)}"


def _json_safe(value: Any) -> Any:
    """Metrics as stored: non-finite floats become None (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def bus_error(exc: busmod.BusError) -> Exception:
    """Map a bus failure to the service's error classes."""
    if isinstance(exc, busmod.UnknownDevice | busmod.UnknownModel):
        return NotFound(exc.reason)
    if isinstance(exc, busmod.BusTimeout):
        return Unavailable(exc.reason)
    return Conflict(exc.reason)


def _summaries(trials: list[dict]) -> list[sm.TrialSummary]:
    return [sm.TrialSummary(t["trial_id"], sm.TrialKind(t["kind"]), sm.TrialStatus(t["status"]),
                            t["recording_accepted"]) for t in trials]


class SessionService:
    """Sessions, trials and training jobs over a :class:`Database` and a :class:`ClinicBus`."""

    def __init__(self, db: Database, bus: busmod.ClinicBus, *, min_demonstrations: int,
                 clock: Callable[[], str] = utc_now, device_lost_deadline_s: float | None = None,
                 reconcile_every_s: float = 0.25,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.db, self.bus, self.clock = db, bus, clock
        self.min_demonstrations = min_demonstrations
        self.device_lost_deadline_s = (DEFAULT_DEVICE_LOST_DEADLINE_S if device_lost_deadline_s is None
                                       else float(device_lost_deadline_s))
        self.reconcile_every_s, self.monotonic = reconcile_every_s, monotonic
        self._events = ThreadPoolExecutor(max_workers=1, thread_name_prefix="clinic-events")
        # the catch-up question to a learner back: on its own worker, so trial ends never queue
        # behind it (it asks the learner once per unconfirmed demonstration, each bounded)
        self._rechecks = ThreadPoolExecutor(max_workers=1, thread_name_prefix="clinic-recheck")
        self._born = monotonic()
        self._since: dict[str, float] = {}  # running trial -> its start or last blip (monotonic)
        self._reconcile_lock = threading.Lock()
        self._reconciler: threading.Thread | None = None
        self._losses = 0  # device losses reported by the bus (wakes/keeps the reconciler)
        self._closing = threading.Event()
        bus.on_trial_ended(self.on_trial_ended)
        on_job_ended = getattr(bus, "on_job_ended", None)  # optional (see clinic.bus)
        self._told_job_ends = on_job_ended is not None
        self._early_ends: dict[str, busmod.JobStatus] = {}  # told before train() stored the row
        if on_job_ended is not None:
            on_job_ended(self.on_job_ended)
        on_learner_online = getattr(bus, "on_learner_online", None)  # optional (see clinic.bus)
        if on_learner_online is not None and getattr(bus, "find_recording", None) is not None:
            on_learner_online(self.on_learner_online)
        on_recording_stored = getattr(bus, "on_recording_stored", None)  # optional (clinic.bus)
        if on_recording_stored is not None:
            on_recording_stored(self.on_recording_stored)
        on_device_lost = getattr(bus, "on_device_lost", None)  # optional (see clinic.bus)
        if on_device_lost is not None and getattr(bus, "device_history", None) is not None:
            on_device_lost(self.on_device_lost)

    def close(self) -> None:
        self._closing.set()
        with self._reconcile_lock:
            reconciler = self._reconciler
        if reconciler is not None and reconciler is not threading.current_thread():
            reconciler.join(timeout=5.0)
        self._rechecks.shutdown(wait=False, cancel_futures=True)
        self._events.shutdown(wait=True, cancel_futures=False)

    def drain(self, timeout_s: float = 5.0) -> None:
        """Wait until every queued bus event and catch-up question has been applied (tests,
        shutdown)."""
        self._rechecks.submit(lambda: None).result(timeout=timeout_s)
        self._events.submit(lambda: None).result(timeout=timeout_s)

    # ---------------------------------------------------------------- people
    def register(self, kind: str, person_id: str, actor: str | None) -> tuple[dict, bool]:
        """Register a pseudonymous patient/therapist; (row, created?) — idempotent."""
        with self.db.transaction() as conn:
            repo = PeopleRepo(conn, kind)
            created = repo.add(person_id, self.clock(), actor)
            return repo.get(person_id), created

    def person(self, kind: str, person_id: str) -> dict:
        with self.db.connect() as conn:
            row = PeopleRepo(conn, kind).get(person_id)
        if row is None:
            raise NotFound(f"{kind} {person_id!r} is not registered")
        return row

    # ---------------------------------------------------------------- sessions
    def create_session(self, body: dict[str, Any]) -> dict:
        task = TASKS.get(body["task"])
        if task is None:
            raise Invalid(f"unknown task {body['task']!r}; known: {sorted(TASKS)}", field="task")
        parameters = validate_parameters(task, body.get("parameters") or {})
        try:
            self.bus.device_status(body["device_id"])
        except busmod.UnknownDevice as exc:
            raise Invalid(exc.reason, field="device_id") from None
        except busmod.BusError as exc:
            raise bus_error(exc) from None
        session = {"session_id": _new_id("s"), "task": task.task_id, "state": sm.SessionState.CREATED.value,
                   "patient_id": body["patient_id"], "therapist_id": body["therapist_id"],
                   "device_id": body["device_id"], "parameters": parameters, "created_at": self.clock()}
        with self.db.transaction() as conn:
            for kind in ("patient", "therapist"):
                if PeopleRepo(conn, kind).get(body[f"{kind}_id"]) is None:
                    raise Invalid(f"{kind} {body[f'{kind}_id']!r} is not registered; "
                                  f"POST /{kind}s first", field=f"{kind}_id")
            SessionRepo(conn).add(session)
            return SessionRepo(conn).get(session["session_id"])

    def session(self, session_id: str) -> dict:
        with self.db.connect() as conn:
            row = SessionRepo(conn).get(session_id)
            jobs = JobRepo(conn).for_session(session_id) if row else []
        if row is None:
            raise NotFound(f"session {session_id!r} does not exist")
        if row["state"] == sm.SessionState.TRAINING:
            for job in jobs:
                if job["state"] in ("queued", "running"):
                    self.reconcile_job(job["job_id"])
            with self.db.connect() as conn:
                row = SessionRepo(conn).get(session_id)
        return row

    def sessions(self, **filters: Any) -> list[dict]:
        with self.db.connect() as conn:
            return SessionRepo(conn).list(**filters)

    def trials(self, session_id: str) -> list[dict]:
        self.session(session_id)
        with self.db.connect() as conn:
            return TrialRepo(conn).for_session(session_id)

    def trial(self, trial_id: str) -> dict:
        with self.db.connect() as conn:
            row = TrialRepo(conn).get(trial_id)
        if row is None:
            raise NotFound(f"trial {trial_id!r} does not exist")
        return row

    def _load(self, conn, session_id: str) -> tuple[dict, list[dict]]:
        row = SessionRepo(conn).get(session_id)
        if row is None:
            raise NotFound(f"session {session_id!r} does not exist")
        return row, TrialRepo(conn).for_session(session_id)

    # ---------------------------------------------------------------- trials
    def start_trial(self, session_id: str, kind: sm.TrialKind, body: dict[str, Any]) -> dict:
        """Start a demonstration or reproduction trial on the session's device."""
        trial_id = _new_id("t")
        with self.db.transaction() as conn:
            session, trials = self._load(conn, session_id)
            check = (sm.check_start_demonstration if kind is sm.TrialKind.DEMONSTRATION
                     else sm.check_start_reproduction)
            new_state = check(sm.SessionState(session["state"]), _summaries(trials))
            busy = TrialRepo(conn).running(session["device_id"])
            if busy:
                raise Conflict(f"device {session['device_id']!r} is busy with trial "
                               f"{busy[0]['trial_id']} of session {busy[0]['session_id']}")
            assist = bool(body.get("assist", False)) and kind is sm.TrialKind.REPRODUCTION
            controller = str(body.get("controller") or DEFAULT_CONTROLLER) if assist else None
            trial = {"trial_id": trial_id, "session_id": session_id, "kind": kind.value,
                     "person": body["person"], "impairment": body.get("impairment"),
                     "assist": assist, "model_version": session["model_version"] if assist else None,
                     "device_id": session["device_id"], "status": sm.TrialStatus.RUNNING.value,
                     "started_at": self.clock(), "seed": body.get("seed"),
                     "controller": controller}
            TrialRepo(conn).add(trial)
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value)
        self._since[trial_id] = self.monotonic()
        request = busmod.TrialRequest(
            trial_id=trial_id, session_id=session_id, task=session["task"], kind=kind.value,
            person=trial["person"], impairment=trial["impairment"], assist=assist,
            model_version=trial["model_version"], duration_s=session["parameters"].get("duration_s"),
            seed=trial["seed"], parameters=session["parameters"],
            controller=controller or DEFAULT_CONTROLLER)
        try:
            if kind is sm.TrialKind.DEMONSTRATION:
                self.bus.start_recording(session["device_id"], session_id, trial_id)
            ref = self.bus.start_trial(session["device_id"], request)
        except busmod.BusError as exc:
            self._since.pop(trial_id, None)
            self._undo_start(session, trial_id, kind)
            raise bus_error(exc) from None
        if ref.device_trial_id is not None:
            with self.db.transaction() as conn:
                TrialRepo(conn).set_device_trial_id(trial_id, ref.device_trial_id,
                                                    ref.device_started_ns)
        return self.trial(trial_id)

    def trial_samples(self, trial_id: str, rate_hz: float) -> dict:
        """A finished trial's recorded time series from the learner, at about ``rate_hz``."""
        trial = self.trial(trial_id)
        if trial["status"] == sm.TrialStatus.RUNNING:
            raise Conflict(f"trial {trial_id} is still running; its recording is stored when it ends")
        try:
            samples = self.bus.trial_samples(
                trial_id, session_id=trial["session_id"], device_id=trial["device_id"],
                device_trial_id=trial["device_trial_id"], recording_id=trial.get("recording_id"),
                rate_hz=rate_hz)
        except busmod.BusError as exc:
            raise bus_error(exc) from None
        return {**_json_safe(dataclasses.asdict(samples)), "n_samples": len(samples.time_s),
                "session_id": trial["session_id"], "kind": trial["kind"]}

    def _undo_start(self, session: dict, trial_id: str, kind: sm.TrialKind) -> None:
        if kind is sm.TrialKind.DEMONSTRATION:
            try:
                self.bus.stop_recording(trial_id)
            except busmod.BusError:
                log.warning("could not cancel the recording of refused trial %s", trial_id)
        with self.db.transaction() as conn:
            conn.execute("DELETE FROM trials WHERE trial_id = ?", (trial_id,))
            SessionRepo(conn).update(session["session_id"], self.clock(), state=session["state"])

    def stop_trial(self, trial_id: str) -> dict:
        trial = self.trial(trial_id)
        if trial["status"] != sm.TrialStatus.RUNNING:
            raise Conflict(f"trial {trial_id} is not running (status '{trial['status']}')")
        try:
            self.bus.stop_trial(trial["device_id"], trial_id, trial.get("device_trial_id"),
                                trial.get("device_started_ns"))
        except busmod.BusError as exc:
            raise bus_error(exc) from None
        return self.trial(trial_id)

    def on_trial_ended(self, event: busmod.TrialEnded) -> None:
        """Bus callback (any thread): queue the event for the worker."""
        self._events.submit(self._apply_trial_ended, event)

    def _resolve(self, event: busmod.TrialEnded) -> busmod.TrialEnded | None:
        """The event with the clinic's trial id (looked up by the device's number if needed)."""
        if event.trial_id or event.device_trial_id is None:
            return event
        for attempt in range(20):  # the start's reply may still be being written
            with self.db.connect() as conn:
                row = TrialRepo(conn).running_by_device_number(event.device_id, event.device_trial_id)
            if row is not None:
                return dataclasses.replace(event, trial_id=row["trial_id"])
            time.sleep(0.05)
        log.warning("end of device %s trial #%s matches no running trial", event.device_id,
                    event.device_trial_id)
        return None

    def _apply_trial_ended(self, event: busmod.TrialEnded) -> None:
        event = self._resolve(event)
        if event is None:
            return
        status = {"finished": sm.TrialStatus.FINISHED, "stopped": sm.TrialStatus.STOPPED}.get(
            event.outcome, sm.TrialStatus.ABORTED)
        with self.db.transaction() as conn:
            applied = TrialRepo(conn).end(event.trial_id, status.value, event.reason,
                                          _json_safe(dict(event.metrics)), self.clock())
            trial = TrialRepo(conn).get(event.trial_id)
        self._since.pop(event.trial_id, None)
        if not applied:
            log.warning("ignoring end of trial %s (not running here: %s)", event.trial_id,
                        trial["status"] if trial else "unknown")
            return
        if trial["kind"] == sm.TrialKind.DEMONSTRATION:
            recording_id = None
            try:
                result = self.bus.stop_recording(event.trial_id)
                accepted, reason = result.accepted, result.reason
                recording_id = result.recording_id or None
            except busmod.BusError as exc:
                accepted, reason = False, f"learner did not confirm the recording: {exc.reason}"
            with self.db.transaction() as conn:
                TrialRepo(conn).set_recording(event.trial_id, accepted, reason, recording_id)

    # ---------------------------------------------------------------- learner back
    _UNCONFIRMED = "%learner%"  # the reasons stop_recording / on_trial_ended give without a learner

    def on_learner_online(self) -> None:
        """Bus callback (any thread): a learner came online. A demonstration that ended while
        no learner confirmed its recording may be held by it already (caught up before this
        service listened, e.g. across an api restart): ask once, on its own worker (trial
        ends do not wait for it). What it catches up from the device's record later it tells
        (:meth:`on_recording_stored`)."""
        if not self._closing.is_set():
            self._submit(self._recheck_quietly, executor=self._rechecks)

    def on_recording_stored(self, stored: busmod.RecordingStored) -> None:
        """Bus callback (any thread): the learner stored a recording. If it is that of a
        demonstration whose recording was not confirmed, mark it recorded (event worker)."""
        if not self._closing.is_set():
            self._submit(self._apply_recording_stored, stored)

    def _submit(self, fn, *args, executor: ThreadPoolExecutor | None = None) -> None:
        try:
            (executor or self._events).submit(fn, *args)
        except RuntimeError:  # closing
            pass

    def _apply_recording_stored(self, stored: busmod.RecordingStored) -> None:
        with self.db.connect() as conn:
            # the newest few: a gateway keeps only its last trials (gateway --keep-trials)
            candidates = TrialRepo(conn).unrecorded_demonstrations(self._UNCONFIRMED, limit=10)
        for trial in candidates:
            if stored.names(trial["device_id"], trial["device_trial_id"], trial["session_id"],
                            trial.get("device_started_ns")):
                self._mark_recovered(trial["trial_id"], stored.recording_id)
                return

    def _mark_recovered(self, trial_id: str, recording_id: str) -> None:
        with self.db.transaction() as conn:
            TrialRepo(conn).set_recording(trial_id, True, "recovered by the learner from the "
                                          "device's record after the learner restarted",
                                          recording_id or None)
        log.info("demonstration %s: recording %s recovered", trial_id, recording_id)

    def recheck_recordings(self) -> list[str]:
        """Once: every unconfirmed demonstration the learner now holds is marked recorded;
        returns their ids."""
        with self.db.connect() as conn:
            candidates = TrialRepo(conn).unrecorded_demonstrations(self._UNCONFIRMED, limit=10)
        found = []
        for trial in candidates:
            try:
                result = self.bus.find_recording(trial["trial_id"], session_id=trial["session_id"],
                                                 device_id=trial["device_id"],
                                                 device_trial_id=trial["device_trial_id"],
                                                 device_started_ns=trial.get("device_started_ns"))
            except busmod.BusError as exc:
                log.info("could not re-check the recording of %s: %s", trial["trial_id"], exc.reason)
                continue
            if result is None or not result.accepted:
                continue
            self._mark_recovered(trial["trial_id"], result.recording_id)
            found.append(trial["trial_id"])
        return found

    def _recheck_quietly(self) -> None:
        try:
            self.recheck_recordings()
        except Exception:  # noqa: BLE001 - the learner's events, or its next start, make up for it
            log.exception("re-checking recordings failed")

    # ---------------------------------------------------------------- device loss
    def on_device_lost(self, device_id: str) -> None:
        """Bus callback (any thread): a device lost its liveliness; reconcile until it settles."""
        with self._reconcile_lock:
            self._losses += 1
            if self._closing.is_set() or (self._reconciler is not None and self._reconciler.is_alive()):
                return
            self._reconciler = threading.Thread(target=self._reconcile_loop, daemon=True,
                                                name="clinic-reconcile")
            self._reconciler.start()
        log.info("device %s lost its liveliness: reconciling its running trials", device_id)

    def _reconcile_loop(self) -> None:
        while not self._closing.wait(self.reconcile_every_s):
            with self._reconcile_lock:
                losses = self._losses
            try:
                pending = self._reconcile_once(self.monotonic())[1]
            except Exception:  # noqa: BLE001 - keep reconciling; a database hiccup passes
                log.exception("reconciling trials of lost devices failed")
                pending = True
            with self._reconcile_lock:
                if not pending and losses == self._losses:
                    self._reconciler = None
                    return

    def reconcile_trials(self, now_s: float | None = None) -> dict[str, sm.Reconciliation]:
        """Apply :func:`clinic.state_machine.reconcile_trial` to every running trial once; ends
        the lost ones. Returns each running trial's decision (the reconciler calls this)."""
        return self._reconcile_once(self.monotonic() if now_s is None else now_s)[0]

    def _reconcile_once(self, now_s: float) -> tuple[dict[str, sm.Reconciliation], bool]:
        history_of = getattr(self.bus, "device_history", None)
        if history_of is None:
            return {}, False
        with self.db.connect() as conn:
            running = TrialRepo(conn).running()
        decisions: dict[str, sm.Reconciliation] = {}
        pending = False
        histories: dict[str, sm.DeviceHistory | None] = {}
        for trial in running:
            device = trial["device_id"]
            if device not in histories:
                histories[device] = history_of(device)
            history = histories[device]
            since = self._since.setdefault(trial["trial_id"], self._born)
            decision = sm.reconcile_trial(trial["device_trial_id"], since, history, now_s,
                                          self.device_lost_deadline_s)
            decisions[trial["trial_id"]] = decision
            if decision is sm.Reconciliation.BLIP:
                self._since[trial["trial_id"]] = history.lost_at_s
                log.info("trial %s kept: device %s came back still running it", trial["trial_id"],
                         device)
            elif decision in (sm.Reconciliation.DEVICE_LOST, sm.Reconciliation.INTERRUPTED):
                self._end_lost(trial, decision, history, now_s)
            elif history is not None and history.lost_at_s is not None and history.lost_at_s > since:
                pending = True  # lost, not decided yet
        return decisions, pending

    def _end_lost(self, trial: dict, decision: sm.Reconciliation, history: sm.DeviceHistory,
                  now_s: float) -> None:
        trial_id, reason = trial["trial_id"], decision.value
        if decision is sm.Reconciliation.DEVICE_LOST:
            detail = (f"device {trial['device_id']} lost its liveliness and came back without "
                      f"trial #{trial['device_trial_id']} running")
        else:
            detail = (f"device {trial['device_id']} lost its liveliness and was not back within "
                      f"{self.device_lost_deadline_s:g} s")
        metrics = {"end_reason": reason, "end_detail": detail,
                   "device_away_s": round(max(0.0, now_s - history.lost_at_s), 3)}
        with self.db.transaction() as conn:
            applied = TrialRepo(conn).end(trial_id, sm.TrialStatus.ABORTED.value, reason, metrics,
                                          self.clock())
            if applied and trial["kind"] == sm.TrialKind.DEMONSTRATION:
                TrialRepo(conn).set_recording(trial_id, False, f"{reason}: {detail}; repeat the "
                                              "demonstration")
        self._since.pop(trial_id, None)
        if not applied:
            return  # its own end was applied meanwhile
        log.warning("trial %s of session %s ended '%s': %s", trial_id, trial["session_id"], reason,
                    detail)
        forget = getattr(self.bus, "forget_trial", None)
        if forget is not None:
            forget(trial_id)
        if decision is sm.Reconciliation.INTERRUPTED:
            # the device may come back still running it: ask it to stop (quietly: it is offline)
            self._events.submit(self._stop_quietly, trial["device_id"], trial_id,
                                trial.get("device_trial_id"), trial.get("device_started_ns"))

    def recover_after_restart(self) -> list[dict]:
        """Abort trials left running by a previous process (see the module docstring)."""
        with self.db.transaction() as conn:
            left = TrialRepo(conn).running()
            for trial in left:
                TrialRepo(conn).end(trial["trial_id"], sm.TrialStatus.ABORTED.value,
                                    "service restarted", {}, self.clock())
        for trial in left:
            self._events.submit(self._stop_quietly, trial["device_id"], trial["trial_id"],
                                trial.get("device_trial_id"), trial.get("device_started_ns"))
        return left

    def _stop_quietly(self, device_id: str, trial_id: str, device_trial_id: int | None = None,
                      device_started_ns: int | None = None) -> None:
        try:
            self.bus.stop_trial(device_id, trial_id, device_trial_id, device_started_ns)
        except busmod.BusError as exc:
            log.warning("could not stop recovered trial %s on %s: %s", trial_id, device_id, exc)

    # ---------------------------------------------------------------- training and models
    def train(self, session_id: str, trial_ids: list[str] | None, promote: bool) -> dict:
        with self.db.transaction() as conn:
            session, trials = self._load(conn, session_id)
            new_state, picked = sm.check_train(sm.SessionState(session["state"]), _summaries(trials),
                                               self.min_demonstrations, trial_ids)
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value, last_error=None)
        recordings = {t["trial_id"]: t.get("recording_id") or "" for t in trials}
        request = busmod.TrainRequest(session_id=session_id, task=session["task"],
                                      device_id=session["device_id"],
                                      therapist_id=session["therapist_id"], trial_ids=tuple(picked),
                                      parameters=session["parameters"],
                                      recording_ids=tuple(recordings.get(t, "") for t in picked))
        try:
            job_id = self.bus.train(request)
        except busmod.BusError as exc:
            with self.db.transaction() as conn:
                SessionRepo(conn).update(session_id, self.clock(), state=session["state"],
                                         last_error=exc.reason)
            raise bus_error(exc) from None
        with self.db.transaction() as conn:
            JobRepo(conn).add(job_id, session_id, picked, promote, self.clock())
            added = JobRepo(conn).get(job_id)
        if self._told_job_ends:  # after the row exists, on the worker that applies ends: see there
            self._events.submit(self._apply_early_end, job_id)
        return added

    def job(self, job_id: str) -> dict:
        return self.reconcile_job(job_id)

    def on_job_ended(self, status: busmod.JobStatus) -> None:
        """Bus callback (any thread): a job ended; apply it to its session without a client poll."""
        self._events.submit(self._reconcile_quietly, status.job_id, status)

    def _reconcile_quietly(self, job_id: str, told: busmod.JobStatus | None = None) -> None:
        try:
            self.reconcile_job(job_id, told)
        except NotFound:
            # a job this database never stored (another API instance started it), or one whose end
            # was told before train() stored its row: kept for _apply_early_end
            if told is not None:
                self._early_ends[job_id] = told
                while len(self._early_ends) > 64:
                    self._early_ends.pop(next(iter(self._early_ends)))
        except Exception:  # noqa: BLE001 - the worker must survive; the next read retries
            log.exception("applying the end of job %s failed", job_id)

    def _apply_early_end(self, job_id: str) -> None:
        """A job that ended at once (e.g. refused by the fit) may be told before train() stored
        its row; both run on the one events worker, so this, queued after the row, applies it."""
        told = self._early_ends.pop(job_id, None)
        if told is not None:
            self._reconcile_quietly(job_id, told)

    def reconcile_job(self, job_id: str, told: busmod.JobStatus | None = None) -> dict:
        """Apply an unfinished job's end to its session once: the end ``told`` by the bus, else
        the learner's answer now."""
        with self.db.connect() as conn:
            job = JobRepo(conn).get(job_id)
        if job is None:
            raise NotFound(f"job {job_id!r} does not exist")
        if job["state"] in ("succeeded", "failed"):
            return job
        if told is not None and told.state in ("succeeded", "failed"):
            status = told
        else:
            try:
                status = self.bus.job_status(job_id)
            except busmod.UnknownModel as exc:
                status = busmod.JobStatus(job_id, "failed", 1.0, error=f"learner lost the job: {exc.reason}")
            except busmod.BusError as exc:
                log.warning("job %s: learner not answering: %s", job_id, exc)
                return job
        with self.db.transaction() as conn:
            job = JobRepo(conn).get(job_id)
            if job["state"] in ("succeeded", "failed"):
                return job  # another request applied it meanwhile
            JobRepo(conn).update(job_id, self.clock(), state=status.state, progress=status.progress,
                                 model_version=status.model_version, error=status.error)
            session = SessionRepo(conn).get(job["session_id"])
            if status.state in ("succeeded", "failed") and session["state"] == sm.SessionState.TRAINING:
                if status.state == "succeeded":
                    SessionRepo(conn).update(session["session_id"], self.clock(),
                                             state=sm.next_state(session["state"], "training_succeeded").value,
                                             model_version=status.model_version)
                else:
                    SessionRepo(conn).update(session["session_id"], self.clock(),
                                             state=sm.next_state(session["state"], "training_failed").value,
                                             last_error=status.error)
            job = JobRepo(conn).get(job_id)
        if status.state == "succeeded" and job["promote"] and status.model_version:
            try:
                self.bus.promote(session["task"], status.model_version)
            except busmod.BusError as exc:
                with self.db.transaction() as conn:
                    JobRepo(conn).update(job_id, self.clock(), error=f"trained, but promotion "
                                         f"failed: {exc.reason}")
                job = self.reconcile_job(job_id)
        return job

    def adopt_model(self, session_id: str, version_id: str) -> dict:
        """Use an existing version ('current' = the task's current one) without demonstrating."""
        session = self.session(session_id)
        sm.next_state(session["state"], sm.SessionEvent.ADOPT_MODEL)
        try:
            if version_id == "current":
                current = [v for v in self.bus.list_model_versions(session["task"]) if v.current]
                if not current:
                    raise Conflict(f"task {session['task']!r} has no current model version")
                version_id = current[0].version_id
            else:
                self.bus.get_model_version(session["task"], version_id)
        except busmod.BusError as exc:
            raise bus_error(exc) from None
        with self.db.transaction() as conn:
            session, _ = self._load(conn, session_id)
            new_state = sm.next_state(session["state"], sm.SessionEvent.ADOPT_MODEL)
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value,
                                     model_version=version_id)
            return SessionRepo(conn).get(session_id)

    def cache_model(self, version: busmod.ModelVersion, body: dict) -> None:
        with self.db.transaction() as conn:
            ModelCacheRepo(conn).put(version.task, version.version_id, body, self.clock())

    # ---------------------------------------------------------------- ending
    def complete(self, session_id: str) -> dict:
        with self.db.transaction() as conn:
            session, trials = self._load(conn, session_id)
            new_state = sm.check_complete(sm.SessionState(session["state"]), _summaries(trials))
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value,
                                     ended_at=self.clock())
            return SessionRepo(conn).get(session_id)

    def abort(self, session_id: str, reason: str) -> dict:
        """Abort from any non-terminal state; a running trial is aborted and its device told."""
        with self.db.transaction() as conn:
            session, trials = self._load(conn, session_id)
            new_state = sm.next_state(session["state"], sm.SessionEvent.ABORT)
            running = [t for t in trials if t["status"] == sm.TrialStatus.RUNNING]
            for trial in running:
                TrialRepo(conn).end(trial["trial_id"], sm.TrialStatus.ABORTED.value,
                                    f"session aborted: {reason}", {}, self.clock())
            SessionRepo(conn).update(session_id, self.clock(), state=new_state.value,
                                     ended_at=self.clock(), last_error=reason)
            row = SessionRepo(conn).get(session_id)
        for trial in running:
            self._stop_quietly(trial["device_id"], trial["trial_id"], trial.get("device_trial_id"),
                               trial.get("device_started_ns"))
        return row

    # ---------------------------------------------------------------- export
    def export(self, session_id: str) -> dict:
        """Session, trials with metrics, training jobs and the model version, as one document."""
        session = self.session(session_id)
        with self.db.connect() as conn:
            trials = TrialRepo(conn).for_session(session_id)
            jobs = JobRepo(conn).for_session(session_id)
            model = (ModelCacheRepo(conn).get(session["task"], session["model_version"])
                     if session["model_version"] else None)
        if session["model_version"] and model is None:
            try:
                model = model_body(self.bus.get_model_version(session["task"], session["model_version"]))
            except busmod.BusError:
                model = {"version_id": session["model_version"], "task": session["task"]}
        return {"schema": "rehab-clinic-session-export/1", "exported_at": self.clock(),
                "session": session, "trials": trials, "jobs": jobs, "model_version": model}


def model_body(version: busmod.ModelVersion) -> dict:
    """A model version as JSON (the API's ModelVersionPublic shape)."""
    return {"version_id": version.version_id, "task": version.task, "created_ns": version.created_ns,
            "current": version.current, "device_id": version.device_id,
            "therapist_id": version.therapist_id, "trial_ids": list(version.trial_ids),
            "n_components": version.n_components, "metadata": _json_safe(dict(version.metadata))}
