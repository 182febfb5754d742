"""Catching up: the complete trials a device still keeps that the learner has not stored.

The learner was down, or started mid-trial, or a trial's end was lost: the gateway's short
history of records still holds those trials. A device is looked at when its stream is first
seen and whenever the recorder says trials may have been missed; each trial found is stored
from the device's record by the recorder (a normal stored trial with ``source="device"`` and
``meta["caught_up"]``). One catch-up per device at a time; a request meanwhile runs it once
more afterwards (the device may have listed before its latest trial ended).
"""

from __future__ import annotations

import logging
import threading

from learner.device_records import DeviceRecords
from learner.recorder import Recorder, trial_uid
from learner.recording import TrialRecording
from learner.workers import Worker

log = logging.getLogger("rehab.learner")

__all__ = ["CatchUp"]


class CatchUp:
    """Schedules each device's catch-up on ``worker``; the verdicts are ``recorder``'s."""

    def __init__(self, device_records: DeviceRecords, recorder: Recorder, worker: Worker) -> None:
        self.device_records, self.recorder, self.worker = device_records, recorder, worker
        self._seen_devices: set[str] = set()  # devices whose kept trials were looked at
        self._running: set[str] = set()  # devices being caught up now
        self._again: set[str] = set()  # ... and asked again meanwhile
        self._lock = threading.Lock()

    def first_sight(self, device: str) -> None:
        """Called for every state message: a device seen for the first time is caught up on
        (trials it ended while we were down)."""
        if device not in self._seen_devices:
            self._seen_devices.add(device)
            self.later(device)

    def later(self, device: str) -> None:
        """Catch up on ``device`` on the worker (once more afterwards if one is under way)."""
        with self._lock:
            if device in self._running:
                self._again.add(device)  # it may have listed before this trial ended
                return
            self._running.add(device)
        if not self.worker.submit(self._run, device):
            log.warning("catching up %s skipped: the storing worker's queue is full", device)
            with self._lock:
                self._running.discard(device)
                self._again.discard(device)

    def _run(self, device: str) -> None:
        while True:
            try:
                self.once(device)
            except Exception:  # noqa: BLE001 - a catch-up must never leave the device marked busy
                log.exception("catching up %s failed", device)
            with self._lock:
                if device not in self._again:
                    self._running.discard(device)
                    return
                self._again.discard(device)

    def once(self, device: str) -> None:
        """Store each complete trial ``device`` keeps that is neither stored nor pending."""
        kept = self.device_records.kept(device)
        if not kept:
            return
        stored = set(self.recorder.store.list())
        for entry in kept:
            try:
                uid = trial_uid(device, int(entry["trial_id"]), int(entry["started_ns"]))
            except (KeyError, TypeError, ValueError):
                continue
            if not entry.get("complete") or uid in stored or self.recorder.pending(uid):
                continue
            meta = {"trial_id": int(entry["trial_id"]), "phase": str(entry.get("phase", "")),
                    "person": str(entry.get("person", "")), "assist": bool(entry.get("assist")),
                    "params": {}, "started_ns": int(entry["started_ns"]), "caught_up": True}
            recording = TrialRecording(uid, str(entry.get("task", "")), device,
                                       str(entry.get("session_id", "")), meta)
            self.recorder.store_caught_up(recording)
