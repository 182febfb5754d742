"""The assist's ServiceStatus: its counters, the trial it is set up for and assisting, the
model it holds per task, how it verifies models, and its decode rejections (~2 Hz)."""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable, Mapping

from assist.controller import PreparedModel
from assist.hot_path import AssistedTrial, CommandLoop
from wire.messages import DecodeCounters, ServiceStatus, encode

log = logging.getLogger("rehab.assist")

__all__ = ["publish_status", "status_counters"]


def status_counters(stats: dict, trial: AssistedTrial, loop: CommandLoop, models: Mapping[str, PreparedModel],
                    verification: str, counters: Mapping[str, DecodeCounters]) -> dict:  # fmt: skip
    """The status's counters (``cycle_us_sum`` reported as ``cycle_us_mean``): ``trial`` is the
    trial set up last, ``assisting`` the one the hot path runs."""
    stats = dict(stats)
    cycles = max(stats["cycles"], 1)
    stats["cycle_us_mean"] = stats.pop("cycle_us_sum") / cycles
    running = loop.running
    prepared = running.controller.model if running.trial_id else None
    return {**stats, "trial_id": trial.trial_id, "task": trial.task,
            "assisting": {"trial_id": running.trial_id, "task": running.task,
                          "model_version": prepared.version if prepared else 0},
            "models": {t: {"version": m.version, "model_id": m.model_id} for t, m in list(models.items())},
            "model_verification": verification,
            "rejected": {k: c.snapshot() for k, c in counters.items()}}  # fmt: skip


def publish_status(publisher, instance: str, counters: Callable[[], dict], period_s: float,
                   stop: threading.Event) -> None:  # fmt: skip
    """Publish a ServiceStatus every ``period_s`` until ``stop`` (a thread's target)."""
    seq = 0
    while not stop.wait(period_s):
        seq += 1
        try:
            publisher.put(encode(ServiceStatus(seq, time.time_ns(), "assist", instance, counters())))
        except Exception as exc:  # noqa: BLE001 - one failed report must not end the reports
            if stop.is_set():
                return
            log.warning("status not published: %s", exc)
