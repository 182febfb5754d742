"""Recording every trial from the state stream, and each trial's verdict: stored or refused.

A trial is recorded from its ``trial_started`` to its ``trial_ended`` session event, every 1 kHz
sample of every ``StateBatch`` once. At its end it is stored as streamed when complete, else
repaired from the gateway's own record (``learner.device_records``); what cannot be kept is
refused with a reason. Either verdict is published as a ``RecordingEvent`` on
``{p}/learner/recordings`` once the file is on disk (or the refusal noted) and the trial is no
longer pending, so whoever acts on the event finds the ``trials`` op agreeing.

Finishing may wait on the gateway for seconds: it runs on the storing worker, never on zenoh's
callback thread. Catching up on trials the device kept while we were away is
``learner.catch_up``'s job; their verdicts are made here too (:meth:`Recorder.store_caught_up`).
"""

from __future__ import annotations

import logging
import re
import threading
import time

from learner.device_records import DeviceRecords
from learner.recording import RecordedTrial, RecordingRefused, RecordingStore, TrialRecording
from learner.workers import Worker
from wire import qos
from wire.keys import Keys
from wire.messages import DecodeCounters, RecordingEvent, SessionEvent, encode
from wire.state_batch import StateBatch

log = logging.getLogger("rehab.learner")

__all__ = ["Recorder", "RecordingEvents", "trial_uid"]

_UID_BAD = re.compile(r"[^A-Za-z0-9_-]")


def trial_uid(device_id: str, trial_id: int, started_ns: int) -> str:
    """A trial id unique across gateway restarts (the gateway's trial numbers restart at 1)."""
    return f"{_UID_BAD.sub('_', device_id)}-{trial_id}-{started_ns // 1_000_000}"


class RecordingEvents:
    """The ``RecordingEvent`` publisher (its own sequence numbers)."""

    def __init__(self, session, keys: Keys) -> None:
        self._pub = session.declare_publisher(keys.learner_recordings, **qos.SESSION.kwargs())
        self._seq = 0
        self._lock = threading.Lock()

    def stored(self, trial: RecordedTrial) -> None:
        self._tell("stored", trial.trial_uid, trial.device_id, trial.meta, trial.session_id,
                   trial.n_samples, trial.source)  # fmt: skip

    def refused(self, recording: TrialRecording, reason: str) -> None:
        self._tell("refused", recording.trial_uid, recording.device_id, recording.meta,
                   recording.session_id, reason=reason)  # fmt: skip

    def _tell(self, event: str, uid: str, device: str, meta: dict, session_id: str,
              n_samples: int = 0, source: str = "", reason: str = "") -> None:
        with self._lock:
            self._seq += 1
            seq = self._seq
        msg = RecordingEvent(seq=seq, stamp_ns=time.time_ns(), event=event, trial_uid=uid,
                             device_id=device, trial_id=int(meta.get("trial_id", 0)),
                             session_id=session_id, n_samples=n_samples, source=source,
                             reason=reason[:4096])  # fmt: skip
        try:
            self._pub.put(encode(msg))
        except Exception:  # noqa: BLE001 - closing: the trials op still answers for it
            log.info("recording event for %s not published (session closing)", uid)

    def undeclare(self) -> None:
        self._pub.undeclare()


class Recorder:
    """The trials being recorded (one per device), their verdicts, and why each refused one was.

    ``on_session`` and ``on_state`` are called from zenoh's callback threads; the end of a trial
    is finished on ``worker``.
    """

    def __init__(self, store: RecordingStore, device_records: DeviceRecords, events: RecordingEvents,
                 worker: Worker, state_counters: DecodeCounters) -> None:  # fmt: skip
        self.store, self.device_records, self.events = store, device_records, events
        self.worker, self.state_counters = worker, state_counters
        self.stats = {"trials_saved": 0, "trials_repaired": 0, "trials_refused": 0, "trials_caught_up": 0}
        self.refusals: dict[str, str] = {}  # trial uid -> why it was not kept
        self._recordings: dict[str, TrialRecording] = {}  # device id -> trial in progress
        self._finishing: set[str] = set()  # trial uids ended, being stored (or refused)
        self._lock = threading.Lock()

    # -- the stream (zenoh's threads) ----------------------------------------------------------
    def on_session(self, device: str, event: SessionEvent) -> bool:
        """Start or end ``device``'s recording; True when trials may have been missed (a start
        before the last trial's end, an end of a trial not recorded): the device's kept trials
        are then worth a look (``learner.catch_up``)."""
        if event.event == "trial_started":
            return self._start(device, event)
        if event.event == "trial_ended":
            return self._end(device, event)
        return False

    def _start(self, device: str, event: SessionEvent) -> bool:
        uid = trial_uid(device, event.trial_id, event.stamp_ns)
        meta = {"trial_id": event.trial_id, "phase": event.phase, "person": event.person,
                "assist": event.assist, "params": event.params, "started_ns": event.stamp_ns}
        with self._lock:
            unended = self._recordings.get(device)
            self._recordings[device] = TrialRecording(uid, event.task, device, event.session_id, meta)
        if unended is None or unended.trial_uid == uid:
            return False
        # Its end never came (the gateway restarted, or the event was lost): say why it is not
        # kept — unless the device still has it, which the catch-up then fetches.
        self._refuse(unended, f"device_lost: {device} started trial {event.trial_id} before trial "
                              f"{unended.meta['trial_id']} ended (its gateway restarted, or the end was lost)")
        return True

    def _end(self, device: str, event: SessionEvent) -> bool:
        with self._lock:
            recording = self._recordings.pop(device, None)
            ours = recording is not None and recording.meta["trial_id"] == event.trial_id
            if ours:
                self._finishing.add(recording.trial_uid)
        if not ours:  # a trial that started before we did (or while we were down): fetch it
            return True
        # Finishing may query the gateway: never do it on zenoh's callback thread.
        if not self.worker.submit(self.finish, recording, event):
            with self._lock:
                self._finishing.discard(recording.trial_uid)
            self._refuse(recording, f"trial {recording.trial_uid} not stored: the learner already has "
                                    f"{self.worker.max_queued} trial(s) waiting to be stored")
        return False

    def recording(self, device: str) -> bool:
        """True while a trial of ``device`` is being recorded (its stream is worth decoding)."""
        return device in self._recordings

    def on_state(self, device: str, payload: bytes) -> None:
        """Add a state message's samples to ``device``'s recording (if it is of its trial)."""
        recording = self._recordings.get(device)
        if recording is None:
            return  # not recording this device: do not pay for decoding its 1 kHz stream
        batch = self.state_counters.try_decode(payload, StateBatch)
        if batch is not None and recording.meta["trial_id"] == batch.trial_id:
            v = batch.values  # rows in wire.COLUMNS order: every sample since the last message
            for b in range(0, batch.n * 22, 22):
                recording.add(int(v[b]), v[b + 2], v[b + 3:b + 6], v[b + 6:b + 9], v[b + 9:b + 12],
                              v[b + 12:b + 15], v[b + 18:b + 21])  # fmt: skip

    # -- verdicts (the storing worker) ---------------------------------------------------------
    def finish(self, recording: TrialRecording, event: SessionEvent) -> None:
        """Store the ended trial (repaired from the device's record if the stream lost samples)
        or refuse it; then tell which."""
        metrics = dict(event.metrics)
        stored: RecordedTrial | None = None
        try:
            if recording.complete_for(metrics) and recording.n_samples > 0:
                trial = recording.finish(metrics)
            else:
                trial = recording.repaired(self.device_records.record(recording), metrics)
                self.stats["trials_repaired"] += 1
            self.store.save(trial)
            self.stats["trials_saved"] += 1
            stored = trial
        except RecordingRefused as exc:
            self.stats["trials_refused"] += 1
            self.refusals[recording.trial_uid] = str(exc)
            log.warning("trial refused: %s", exc)
        except OSError as exc:  # disk full, read-only, gone: say so; atomic_write left no file
            self.stats["trials_refused"] += 1
            self.refusals[recording.trial_uid] = f"trial {recording.trial_uid} could not be stored: {exc}"
            log.error("trial %s not stored: %s", recording.trial_uid, exc)
        finally:
            with self._lock:
                self._finishing.discard(recording.trial_uid)
        # told once no longer pending: whoever acts on the event finds the trials op agreeing
        if stored is not None:
            self.events.stored(stored)
        else:
            self.events.refused(recording, self.refusals[recording.trial_uid])

    def store_caught_up(self, recording: TrialRecording) -> None:
        """Store a trial the device kept and we had not, from its record (``source="device"``),
        or note why not; then tell which."""
        try:
            data, metrics = self.device_records.record(recording, with_metrics=True)
            trial = recording.repaired(data, metrics)
            self.store.save(trial)
            self.refusals.pop(recording.trial_uid, None)
            self.stats["trials_caught_up"] += 1
            log.info("caught up trial %s from %s's record", recording.trial_uid, recording.device_id)
        except (RecordingRefused, OSError) as exc:
            self.refusals[recording.trial_uid] = str(exc)
            log.warning("trial not caught up: %s", exc)
            self.events.refused(recording, str(exc))
        else:
            self.events.stored(trial)

    def _refuse(self, recording: TrialRecording, reason: str) -> None:
        self.stats["trials_refused"] += 1
        self.refusals[recording.trial_uid] = reason
        log.warning("trial %s not kept: %s", recording.trial_uid, reason)
        self.events.refused(recording, reason)

    # -- what the ops ask ----------------------------------------------------------------------
    def pending(self, uid: str) -> bool:
        """True while ``uid`` is still being recorded or stored."""
        with self._lock:
            return uid in self._finishing or any(r.trial_uid == uid for r in self._recordings.values())

    def in_progress(self) -> dict[str, int]:
        """Samples recorded so far of each device's trial in progress."""
        return {d: r.n_samples for d, r in list(self._recordings.items())}
