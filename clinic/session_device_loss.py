"""Trials whose device was lost (issue 12): :class:`clinic.service.SessionService`'s
device-loss part.

When a bus offers ``device_history`` and ``on_device_lost`` (ZenohBus does), a loss of a
device's liveliness starts a reconciler thread that, every ``reconcile_every_s``, applies
:func:`clinic.state_machine.reconcile_trial` to the running trials of the lost devices: a trial
whose device came back without it (restarted gateway, or a status naming another trial) ends
``aborted`` with reason ``device_lost``; one whose device is not back within
``device_lost_deadline_s`` (env ``REHAB_API_DEVICE_LOST_DEADLINE_S``, default 30 s) ends
``aborted`` with reason ``interrupted``; a blip (the same gateway process still runs the trial)
changes nothing. The reason is also ``metrics['end_reason']``, as for device ends; a
demonstration ended so has its recording refused. The session keeps its state and accepts the
next trial, as after a service restart (which aborts running trials at start-up).
"""

from __future__ import annotations

import logging
import threading

from clinic import state_machine as sm
from clinic.repositories import TrialRepo
from clinic.session_support import SessionContext

__all__ = ["DEFAULT_DEVICE_LOST_DEADLINE_S", "DeviceLoss"]

#: How long a lost device may stay away before its running trial ends 'interrupted'.
DEFAULT_DEVICE_LOST_DEADLINE_S = 30.0

log = logging.getLogger("clinic.service")


class DeviceLoss:
    """The reconciler of running trials on lost devices (one thread, only while a loss is open)."""

    def __init__(self, ctx: SessionContext, *, device_lost_deadline_s: float | None,
                 reconcile_every_s: float) -> None:
        self.ctx, self.db, self.bus, self.clock = ctx, ctx.db, ctx.bus, ctx.clock
        self.device_lost_deadline_s = (DEFAULT_DEVICE_LOST_DEADLINE_S if device_lost_deadline_s is None
                                       else float(device_lost_deadline_s))
        self.reconcile_every_s = reconcile_every_s
        self._born = ctx.monotonic()
        self._reconcile_lock = threading.Lock()
        self._reconciler: threading.Thread | None = None
        self._losses = 0  # device losses reported by the bus (wakes/keeps the reconciler)

    def close(self) -> None:
        """Wait (5 s at most) for the reconciler; the context's closing flag must be set."""
        with self._reconcile_lock:
            reconciler = self._reconciler
        if reconciler is not None and reconciler is not threading.current_thread():
            reconciler.join(timeout=5.0)

    def on_device_lost(self, device_id: str) -> None:
        """Bus callback (any thread): a device lost its liveliness; reconcile until it settles."""
        with self._reconcile_lock:
            self._losses += 1
            if self.ctx.closing.is_set() or (self._reconciler is not None and self._reconciler.is_alive()):
                return
            self._reconciler = threading.Thread(target=self._reconcile_loop, daemon=True,
                                                name="clinic-reconcile")
            self._reconciler.start()
        log.info("device %s lost its liveliness: reconciling its running trials", device_id)

    def _reconcile_loop(self) -> None:
        while not self.ctx.closing.wait(self.reconcile_every_s):
            with self._reconcile_lock:
                losses = self._losses
            try:
                pending = self._reconcile_once(self.ctx.monotonic())[1]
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
        return self._reconcile_once(self.ctx.monotonic() if now_s is None else now_s)[0]

    def _reconcile_once(self, now_s: float) -> tuple[dict[str, sm.Reconciliation], bool]:
        history_of = getattr(self.bus, "device_history", None)
        if history_of is None:
            return {}, False
        with self.db.connect() as conn:
            running = TrialRepo(conn).running()
        decisions: dict[str, sm.Reconciliation] = {}
        pending = False
        histories: dict[str, sm.DeviceHistory | None] = {}
        since_of = self.ctx.since
        for trial in running:
            device = trial["device_id"]
            if device not in histories:
                histories[device] = history_of(device)
            history = histories[device]
            since = since_of.setdefault(trial["trial_id"], self._born)
            decision = sm.reconcile_trial(trial["device_trial_id"], since, history, now_s,
                                          self.device_lost_deadline_s)
            decisions[trial["trial_id"]] = decision
            if decision is sm.Reconciliation.BLIP:
                since_of[trial["trial_id"]] = history.lost_at_s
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
        self.ctx.since.pop(trial_id, None)
        if not applied:
            return  # its own end was applied meanwhile
        log.warning("trial %s of session %s ended '%s': %s", trial_id, trial["session_id"], reason,
                    detail)
        forget = getattr(self.bus, "forget_trial", None)
        if forget is not None:
            forget(trial_id)
        if decision is sm.Reconciliation.INTERRUPTED:
            # the device may come back still running it: ask it to stop (quietly: it is offline)
            self.ctx.events.submit(self.ctx.stop_quietly, trial["device_id"], trial_id,
                                   trial.get("device_trial_id"), trial.get("device_started_ns"))
