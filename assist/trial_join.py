"""Joining a trial already running: an assist that started (or restarted) mid-trial, or whose
trial-start event is late or lost, asks the device what the trial is (its own record of it) and
sets it up as a start event would (worker thread)."""

from __future__ import annotations

import logging
from typing import Callable

from assist.model_fetch import ModelFetcher
from wire.keys import Keys
from wire.messages import TrialRecord
from wire.rpc import call
from wire.tasks import DEFAULT_CONTROLLER

log = logging.getLogger("rehab.assist")

__all__ = ["TrialJoin"]


class TrialJoin:
    """Looks up a running trial on the device and begins it (``begin`` as for a start event)."""

    def __init__(self, session, keys: Keys, timeout_s: float, current_trial: Callable[[], int],
                 fetcher: ModelFetcher, begin: Callable[[str, int, str, bool, str], None]) -> None:  # fmt: skip
        """``current_trial()``: the number of the trial set up last (the service owns it);
        ``begin(task, trial_id, session_id, assist_on, controller)`` sets a trial up."""
        self._session, self._keys, self._timeout_s = session, keys, timeout_s
        self._current_trial, self._fetcher, self._begin = current_trial, fetcher, begin

    def join(self, trial_id: int) -> None:
        """Join trial ``trial_id`` unless its start arrived meanwhile or it has ended: its task
        and assist flag come from the device's record; the record names no control law, so a
        joined trial runs the default one."""
        if trial_id == self._current_trial():
            return
        record = call(self._session, self._keys.trial(trial_id), "get", {}, self._timeout_s,
                      payload_type=TrialRecord)  # fmt: skip
        if record.complete or trial_id == self._current_trial():
            return  # it ended meanwhile, or its start event arrived after all
        if record.task not in self._fetcher.models:
            self._fetcher.fetch_current(record.task)
        log.info("joining trial %s (%s, assist %s) already in progress", trial_id, record.task, record.assist)
        self._begin(record.task, trial_id, record.session_id, record.assist, DEFAULT_CONTROLLER)
