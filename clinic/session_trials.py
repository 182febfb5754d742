"""Trials of :class:`clinic.service.SessionService`: starting one on the session's device,
stopping it, applying its end when the bus reports it, its recorded samples, and restart
recovery.

A start follows the service's pattern: check the rules and write the running trial in one
``BEGIN IMMEDIATE`` transaction, call the bus outside it, and on a bus refusal undo the write.
Trial ends arrive from the bus on any thread; they are queued to the context's one events worker
so the bus callback returns at once and ends are applied in arrival order.

Restart recovery (decided): a trial still ``running`` when the service starts is marked
``aborted`` with reason ``service restarted`` (its result can no longer be trusted to be
recorded), and its device is asked to stop it; the *session keeps its state*, so earlier finished
demonstrations stay usable and the therapist simply repeats the interrupted trial.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic.errors import Conflict
from clinic.repositories import SessionRepo, TrialRepo
from clinic.session_support import SessionContext, bus_error, json_safe, new_id, summaries
from wire.tasks import DEFAULT_CONTROLLER

__all__ = ["TrialRuns"]

log = logging.getLogger("clinic.service")


class TrialRuns:
    """Start, stop and end trials; their samples; the trials a previous process left running."""

    def __init__(self, ctx: SessionContext) -> None:
        self.ctx, self.db, self.bus, self.clock = ctx, ctx.db, ctx.bus, ctx.clock

    def start_trial(self, session_id: str, kind: sm.TrialKind, body: dict[str, Any]) -> dict:
        """Start a demonstration or reproduction trial on the session's device."""
        trial_id = new_id("t")
        with self.db.transaction() as conn:
            session, trials = self.ctx.load(conn, session_id)
            check = (sm.check_start_demonstration if kind is sm.TrialKind.DEMONSTRATION
                     else sm.check_start_reproduction)
            new_state = check(sm.SessionState(session["state"]), summaries(trials))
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
        self.ctx.since[trial_id] = self.ctx.monotonic()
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
            self.ctx.since.pop(trial_id, None)
            self._undo_start(session, trial_id, kind)
            raise bus_error(exc) from None
        if ref.device_trial_id is not None:
            with self.db.transaction() as conn:
                TrialRepo(conn).set_device_trial_id(trial_id, ref.device_trial_id,
                                                    ref.device_started_ns)
        return self.ctx.trial(trial_id)

    def trial_samples(self, trial_id: str, rate_hz: float) -> dict:
        """A finished trial's recorded time series from the learner, at about ``rate_hz``."""
        trial = self.ctx.trial(trial_id)
        if trial["status"] == sm.TrialStatus.RUNNING:
            raise Conflict(f"trial {trial_id} is still running; its recording is stored when it ends")
        try:
            samples = self.bus.trial_samples(
                trial_id, session_id=trial["session_id"], device_id=trial["device_id"],
                device_trial_id=trial["device_trial_id"], recording_id=trial.get("recording_id"),
                rate_hz=rate_hz)
        except busmod.BusError as exc:
            raise bus_error(exc) from None
        return {**json_safe(dataclasses.asdict(samples)), "n_samples": len(samples.time_s),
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
        trial = self.ctx.trial(trial_id)
        if trial["status"] != sm.TrialStatus.RUNNING:
            raise Conflict(f"trial {trial_id} is not running (status '{trial['status']}')")
        try:
            self.bus.stop_trial(trial["device_id"], trial_id, trial.get("device_trial_id"),
                                trial.get("device_started_ns"))
        except busmod.BusError as exc:
            raise bus_error(exc) from None
        return self.ctx.trial(trial_id)

    def on_trial_ended(self, event: busmod.TrialEnded) -> None:
        """Bus callback (any thread): queue the event for the worker."""
        self.ctx.events.submit(self._apply_trial_ended, event)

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
                                          json_safe(dict(event.metrics)), self.clock())
            trial = TrialRepo(conn).get(event.trial_id)
        self.ctx.since.pop(event.trial_id, None)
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

    def recover_after_restart(self) -> list[dict]:
        """Abort trials left running by a previous process (see the module docstring)."""
        with self.db.transaction() as conn:
            left = TrialRepo(conn).running()
            for trial in left:
                TrialRepo(conn).end(trial["trial_id"], sm.TrialStatus.ABORTED.value,
                                    "service restarted", {}, self.clock())
        for trial in left:
            self.ctx.events.submit(self.ctx.stop_quietly, trial["device_id"], trial["trial_id"],
                                   trial.get("device_trial_id"), trial.get("device_started_ns"))
        return left
