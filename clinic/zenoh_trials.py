"""The trial correlator of :class:`clinic.zenoh_bus.ZenohBus`: the clinic's trial ids against the
device's numbers and record starts, trial starts and stops, and each trial's end merged with the
assist's summary of it."""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import zenoh

from clinic import bus as busmod
from clinic import wire_mapping as wm
from clinic.zenoh_devices import DeviceDirectory, chunk_after
from wire.keys import Keys
from wire.messages import DecodeCounters, ServiceStatus, SessionEvent, TrialSummary

log = logging.getLogger("clinic.zenoh_bus")

__all__ = ["TrialCorrelator"]


@dataclass
class _Trial:
    device_id: str
    session_id: str
    kind: str
    device_trial_id: int | None = None
    started_ns: int | None = None  # the gateway's trial_started stamp (the learner's uid uses it)
    record_ns: int | None = None  # the same, from the start's reply (only then the stop names it)


class TrialCorrelator:
    """Trials: clinic ids against the device's numbers and record starts, starts and stops, and
    each trial's end merged with the assist's summary of it.

    Fed by the bus's subscribers (:meth:`on_session`, :meth:`on_assist_status`,
    :meth:`on_summary`); starts and stops go through ``devices`` (the device's control). A
    trial's end waits briefly for the assist's summary, so it is delivered on a worker of its
    own, never on zenoh's callback thread.
    """

    def __init__(self, session, keys: Keys, devices: DeviceDirectory, *, timeout_s: float,
                 summary_wait_s: float, session_counters: DecodeCounters,
                 assist_counters: DecodeCounters) -> None:  # fmt: skip
        self.session, self.keys, self.devices = session, keys, devices
        self.timeout_s, self.summary_wait_s = timeout_s, summary_wait_s
        self.session_counters, self.assist_counters = session_counters, assist_counters
        self._lock = threading.RLock()
        self._summary_arrived = threading.Condition(self._lock)
        self._trials: dict[str, _Trial] = {}  # clinic trial id -> what the bus knows of it
        self._by_number: dict[tuple[str, int], str] = {}  # (device, device no.) -> clinic id
        self._started: dict[tuple[str, int], tuple[str, int]] = {}  # -> (session_id, stamp_ns)
        self._summaries: OrderedDict[tuple[str, int, str], dict] = OrderedDict()
        self._assist_models: dict[str, dict] = {}  # device -> {task: {"model_id", "version"}}
        self._trial_callbacks: list[busmod.TrialEndedCallback] = []
        self._workers = ThreadPoolExecutor(max_workers=2, thread_name_prefix="zenoh-bus")

    def close(self) -> None:
        self._workers.shutdown(wait=False, cancel_futures=True)

    # -- what the learner client needs ---------------------------------------------------------
    def clinic_id(self, device_id: str, device_trial_id: int) -> str | None:
        """The clinic's trial that device number ``device_trial_id`` is (None: not ours)."""
        with self._lock:
            return self._by_number.get((device_id, device_trial_id))

    def expect_demonstration(self, trial_id: str, device_id: str, session_id: str) -> None:
        """A demonstration whose recording will be asked for (before its start is sent)."""
        with self._lock:
            self._trials[trial_id] = _Trial(device_id, session_id, "demonstration")

    def known(self, trial_id: str) -> tuple[_Trial | None, str | None]:
        """What the bus knows of ``trial_id`` and the learner's recording id of it (None: not
        yet known — the device's number or its start stamp is missing)."""
        with self._lock:
            trial = self._trials.get(trial_id)
            return trial, (self._uid(trial) if trial else None)

    def _uid(self, trial: _Trial) -> str | None:
        if trial.device_trial_id is None:
            return None
        if trial.started_ns is None:
            started = self._started.get((trial.device_id, trial.device_trial_id))
            if started is not None and started[0] == trial.session_id:
                trial.started_ns = started[1]
        if trial.started_ns is None:
            return None
        return wm.learner_uid(trial.device_id, trial.device_trial_id, trial.started_ns)

    # -- the bus's subscribers -----------------------------------------------------------------
    def on_assist_status(self, sample) -> None:
        msg = self.assist_counters.try_decode(sample.payload.to_bytes(), ServiceStatus)
        if msg is not None and isinstance(msg.counters.get("models"), dict):
            with self._lock:
                self._assist_models[chunk_after(sample.key_expr, "assist")] = msg.counters["models"]

    def on_summary(self, sample) -> None:
        msg = self.assist_counters.try_decode(sample.payload.to_bytes(), TrialSummary)
        if msg is not None:
            self._keep_summary(chunk_after(sample.key_expr, "assist"), msg.measures())

    def _keep_summary(self, device_id: str, summary: dict) -> None:
        try:
            key = (device_id, int(summary["trial_id"]), str(summary.get("session_id", "")))
        except (KeyError, TypeError, ValueError):
            return
        with self._lock:
            self._summaries[key] = summary
            while len(self._summaries) > 256:
                self._summaries.popitem(last=False)
            self._summary_arrived.notify_all()

    def on_session(self, sample) -> None:
        event = self.session_counters.try_decode(sample.payload.to_bytes(), SessionEvent)
        if event is None:
            return
        device_id = chunk_after(sample.key_expr, "device")
        if event.event == "trial_started":
            with self._lock:
                self._started[(device_id, event.trial_id)] = (event.session_id, event.stamp_ns)
                # a new trial with this number (gateway restarted): an old summary is not its own
                self._summaries.pop((device_id, event.trial_id, event.session_id), None)
                clinic_id = self._by_number.get((device_id, event.trial_id))
                if clinic_id in self._trials:
                    self._trials[clinic_id].started_ns = event.stamp_ns
        elif event.event == "trial_ended":
            self.devices.note_trial_ended(device_id, event.trial_id, event.stamp_ns)
            try:
                self._workers.submit(self._deliver_end, device_id, event)
            except RuntimeError:  # closing
                pass

    # -- a trial's end -------------------------------------------------------------------------
    def _assist_summary(self, device_id: str, event: SessionEvent) -> tuple[dict | None, str]:
        key = (device_id, event.trial_id, event.session_id)
        assist_online = self.devices.assist_online(device_id)
        with self._lock:
            if not assist_online and key not in self._summaries:
                return None, f"no assist service online for device {device_id!r}"
            self._summary_arrived.wait_for(lambda: key in self._summaries, self.summary_wait_s)
            if key in self._summaries:
                return self._summaries[key], ""
        selector = f"{self.keys.for_device(device_id).trial_summaries}?trial_id={event.trial_id}"
        try:
            for reply in self.session.get(selector, timeout=min(1.0, self.timeout_s)):
                if reply.ok is None:
                    continue
                msg = self.assist_counters.try_decode(reply.ok.payload.to_bytes(), TrialSummary)
                if msg is not None and msg.session_id == event.session_id:
                    self._keep_summary(device_id, msg.measures())
        except zenoh.ZError as exc:
            log.warning("assist performance query failed: %s", exc)
        with self._lock:
            found = self._summaries.get(key)
        return found, "" if found else "the assist service sent no performance summary of the trial"

    def _deliver_end(self, device_id: str, event: SessionEvent) -> None:
        summary, missing = self._assist_summary(device_id, event)
        metrics = wm.merge_metrics(event.metrics, summary, missing)
        end_reason = str(event.metrics.get("end_reason", ""))
        with self._lock:
            clinic_id = self._by_number.get((device_id, event.trial_id), "")
            known = self._trials.get(clinic_id)
            if known is None or known.session_id != event.session_id:
                clinic_id = ""
            callbacks = list(self._trial_callbacks)
        ended = busmod.TrialEnded(device_id=device_id, trial_id=clinic_id,
                                  outcome=wm.outcome_of(end_reason), reason=end_reason,
                                  metrics=metrics, ended_ns=event.stamp_ns,
                                  device_trial_id=event.trial_id)
        for callback in callbacks:
            try:
                callback(ended)
            except Exception:  # noqa: BLE001 - one bad callback must not lose the end for others
                log.exception("trial-ended callback failed")

    def on_trial_ended(self, callback: busmod.TrialEndedCallback) -> None:
        with self._lock:
            self._trial_callbacks.append(callback)

    def forget_trial(self, trial_id: str) -> None:
        """Drop what the bus knows of a trial the clinic ended itself (its device was lost)."""
        with self._lock:
            trial = self._trials.pop(trial_id, None)
            if trial is not None and trial.device_trial_id is not None \
                    and self._by_number.get((trial.device_id, trial.device_trial_id)) == trial_id:
                del self._by_number[(trial.device_id, trial.device_trial_id)]

    # -- starts and stops ----------------------------------------------------------------------
    def _check_assist(self, device_id: str, request: busmod.TrialRequest) -> None:
        """An assisted trial needs an assist service holding the session's model version."""
        if not self.devices.assist_online(device_id):
            raise busmod.Refused(f"no assist service is online for device {device_id!r}; start "
                                 f"`rehab assist --device-id {device_id}` or run without assist")
        if not request.model_version:
            return
        deadline = time.monotonic() + min(3.0, self.timeout_s)
        while True:  # after a promotion the assist needs a moment to fetch the model
            with self._lock:
                held = self._assist_models.get(device_id, {}).get(request.task)
                reported = device_id in self._assist_models
            held_id = held.get("model_id") if isinstance(held, dict) else None
            if held_id == request.model_version or (held is None and not reported):
                return  # holds it, or has not reported yet (it fetches the current one itself)
            if time.monotonic() > deadline:
                raise busmod.Refused(
                    f"the assist service of {device_id!r} uses {request.task} model "
                    f"{str(held_id)[:12] if held_id else '(none)'}, not the session's "
                    f"{request.model_version[:12]}; promote the session's version first "
                    f"(POST /models/{request.task}/promote)")
            time.sleep(0.05)

    def start_trial(self, device_id: str, request: busmod.TrialRequest) -> busmod.TrialRef:
        self.devices.device_status(device_id)
        if request.assist:
            self._check_assist(device_id, request)
        result = self.devices.control(device_id, "start_trial", wm.start_trial_params(request))
        number = int(result.get("trial_id", 0)) or None
        # a gateway that says when its record started takes that in a stop (older ones do not)
        record_ns = result.get("started_ns")
        record_ns = record_ns if type(record_ns) is int and record_ns >= 1 and number else None
        with self._lock:
            trial = self._trials.setdefault(request.trial_id, _Trial(device_id, request.session_id,
                                                                     request.kind))
            trial.device_trial_id, trial.record_ns = number, record_ns
            if record_ns is not None:
                trial.started_ns = record_ns
            if number is not None:
                self._by_number[(device_id, number)] = request.trial_id
                started = self._started.get((device_id, number))
                if started is not None and started[0] == request.session_id:
                    trial.started_ns = started[1]
        return busmod.TrialRef(device_id=device_id, trial_id=request.trial_id,
                               started_ns=time.time_ns(), device_trial_id=number,
                               device_started_ns=record_ns)

    def stop_trial(self, device_id: str, trial_id: str, device_trial_id: int | None = None,
                   device_started_ns: int | None = None) -> None:
        with self._lock:
            trial = self._trials.get(trial_id)
        if trial is not None and device_trial_id in (None, trial.device_trial_id):
            device_trial_id = trial.device_trial_id
            device_started_ns = device_started_ns or trial.record_ns
        info = self.devices.device_status(device_id)
        if trial is not None and trial.device_trial_id is not None and \
                info.current_trial_id not in (trial_id, None) and info.online:
            return  # the device runs another trial now: this one has ended already
        # Named by its number (and its record's start) when known, so the device ignores a stop
        # that reaches it after it has moved on, or restarted and numbered a new trial the same
        # (unknown only if the start's reply never came: then the running one).
        params = {} if device_trial_id is None else {"trial_id": int(device_trial_id)}
        if device_trial_id is not None and device_started_ns is not None:
            params["started_ns"] = int(device_started_ns)
        self.devices.control(device_id, "stop_trial", params)
