"""The assist's per-trial summaries: one TrialSummary published when a trial it assisted ends,
the last ones kept and served to a query (``?trial_id=N`` for one), bad queries counted."""

from __future__ import annotations

import logging
import time

import zenoh

from assist.controller import PreparedModel
from assist.hot_path import AssistedTrial
from assist.performance import TrialPerformance
from wire.messages import ControlRequest, DecodeCounters, SessionEvent, TrialSummary, encode
from wire.rpc import reply_bytes

log = logging.getLogger("rehab.assist")

__all__ = ["SummaryPublisher"]


class SummaryPublisher:
    """Publishes and keeps this assist's trial summaries (``seq``: its summaries, counted)."""

    #: How many summaries a query can still get (a REST service that was away asks for them).
    KEPT = 50

    def __init__(self, publisher, instance: str, counters: DecodeCounters) -> None:
        """``counters``: the decode counters of the queries (a bad one is counted there)."""
        self._publisher, self._instance, self.counters = publisher, instance, counters
        self._seq = 0
        self.kept: list[TrialSummary] = []

    def publish(self, event: SessionEvent, trial: AssistedTrial, perf: TrialPerformance,
                prepared: PreparedModel | None) -> None:  # fmt: skip
        """The summary of ``trial``, which ``event`` ended, measured by ``perf`` with ``prepared``."""
        self._seq += 1
        summary = TrialSummary(
            self._seq, time.time_ns(), self._instance, trial_id=event.trial_id,
            session_id=event.session_id, task=event.task, assist=trial.assist_on, controller=trial.law,
            model_version=prepared.version if prepared else 0,
            model_id=prepared.model_id if prepared else "", **perf.summary())
        self.kept = (self.kept + [summary])[-self.KEPT:]
        self._publisher.put(encode(summary))

    def on_query(self, query) -> None:
        """Reply with the kept per-trial summaries (``?trial_id=N`` for one); bad requests are counted."""
        counters = self.counters
        payload = query.payload
        if payload is not None and len(payload.to_bytes()) > 0:
            # The query takes no payload; an empty one or a ControlRequest is tolerated.
            if counters.try_decode(payload.to_bytes(), ControlRequest) is None:
                self._reply_error(query, f"invalid request: {counters.last_error}")
                return
        wanted = str(query.parameters.get("trial_id") or "") if query.parameters else ""
        if wanted and not wanted.isdigit():
            counters.reject("invalid_value", f"trial_id={wanted!r} is not a positive integer")
            self._reply_error(query, f"trial_id={wanted!r} is not a positive integer")
            return
        counters.accepted += 1
        for summary in list(self.kept):
            if not wanted or str(summary.trial_id) == wanted:
                query.reply(query.key_expr, encode(summary))

    @staticmethod
    def _reply_error(query, error: str) -> None:
        try:
            query.reply(query.key_expr, reply_bytes("performance", ok=False, error=error))
        except zenoh.ZError as exc:
            log.warning("performance reply failed: %s", exc)
