"""Demonstrations whose recording no learner confirmed, made good when the learner has them
(:class:`clinic.service.SessionService`'s recordings part).

A demonstration that ended while no learner confirmed its recording may be held by a learner
later: one it caught up from the device's record after a restart. Two ways in: the learner's
"recording stored" events (applied on the events worker), and one catch-up question when a
learner comes online (on a worker of its own, so trial ends never queue behind it; it asks the
learner once per unconfirmed demonstration, each bounded).
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor

from clinic import bus as busmod
from clinic.repositories import TrialRepo
from clinic.session_support import SessionContext

__all__ = ["RecordingChecks"]

log = logging.getLogger("clinic.service")


class RecordingChecks:
    """Marks an unconfirmed demonstration recorded when the learner says (or, asked, shows) it
    holds its recording."""

    _UNCONFIRMED = "%learner%"  # the reasons stop_recording / on_trial_ended give without a learner

    def __init__(self, ctx: SessionContext) -> None:
        self.ctx, self.db, self.bus = ctx, ctx.db, ctx.bus
        self.rechecks = ThreadPoolExecutor(max_workers=1, thread_name_prefix="clinic-recheck")

    def close(self) -> None:
        self.rechecks.shutdown(wait=False, cancel_futures=True)

    def on_learner_online(self) -> None:
        """Bus callback (any thread): a learner came online. A demonstration that ended while
        no learner confirmed its recording may be held by it already (caught up before this
        service listened, e.g. across an api restart): ask once, on its own worker (trial
        ends do not wait for it). What it catches up from the device's record later it tells
        (:meth:`on_recording_stored`)."""
        if not self.ctx.closing.is_set():
            self.ctx.submit(self._recheck_quietly, executor=self.rechecks)

    def on_recording_stored(self, stored: busmod.RecordingStored) -> None:
        """Bus callback (any thread): the learner stored a recording. If it is that of a
        demonstration whose recording was not confirmed, mark it recorded (event worker)."""
        if not self.ctx.closing.is_set():
            self.ctx.submit(self._apply_recording_stored, stored)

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
