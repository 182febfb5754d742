"""``ZenohBus`` — :class:`clinic.bus.ClinicBus` over the real system (``wire/`` on Zenoh).

What it declares on the session (``{p}`` = prefix):

* liveliness subscriber ``{p}/alive/**`` (history): gateways = devices online, learners, assists;
* subscribers ``{p}/device/*/status`` (DeviceStatus), ``{p}/device/*/fault`` (FaultEvent:
  watchdog / device faults between two statuses), ``{p}/device/*/session`` (SessionEvent),
  ``{p}/assist/*/status`` (the assist's counters: which model it holds per task),
  ``{p}/assist/*/status/performance`` (its per-trial TrialSummary) and ``{p}/learner/recordings``
  (RecordingEvent: a trial's recording stored or refused — a demonstration's end waits for it
  instead of polling the learner, and asks the learner only every ``recording_retry_s`` in case
  the event was missed, e.g. published while this service was down);
* per telemetry stream, a subscriber on ``{p}/device/{dev}/state`` (undeclared when it closes).

Commands are ``wire.rpc.call`` requests to ``{p}/device/{dev}/control`` and
``{p}/learner/control``. A trial end is the gateway's ``trial_ended`` merged with the assist's
summary of the same trial: the two arrive independently, so the end waits briefly for the
summary, then asks the assist's queryable (``?trial_id=N``), then gives up and says so in the
metrics (``assist_summary_missing``). That work runs on a small worker pool, never on a zenoh
callback thread. Translations live in :mod:`clinic.wire_mapping`.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import zenoh

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic import wire_mapping as wm
from clinic.telemetry import Decimator
from wire.errors import InvalidIdError
from wire.keys import Keys, validate_id
from wire.state_batch import HapticState, StateBatch
from wire.messages import (DecodeCounters, DeviceStatus, FaultEvent, RecordingEvent, ServiceStatus,
                           SessionEvent, StateFlags, TrialSummary)
from wire.rpc import PeerUnavailable, RemoteError, call

__all__ = ["ZenohBus"]

log = logging.getLogger("clinic.zenoh_bus")

#: Faults shown on a device while active (limits that act for a cycle are counters, not faults).
_FAULT_BITS = ((int(StateFlags.WATCHDOG_TRIPPED), "watchdog"), (int(StateFlags.DEVICE_FAULT), "device"))
_FAULT_NAMES = {name for _, name in _FAULT_BITS}


@dataclass
class _Device:
    online: bool = False
    status: DeviceStatus | None = None
    last_seen_ns: int | None = None
    estop_override: tuple[bool, int] | None = None  # (latched, at_ns) until a newer status
    faults: dict[str, tuple[bool, int]] = field(default_factory=dict)  # FaultEvent reason -> (active, stamp)
    # The last trial_ended (device trial no., gateway stamp): a status older than it that still
    # names that trial is out of date (statuses come at ~2 Hz, the end event at once).
    ended: tuple[int, int] | None = None
    # Liveliness history (time.monotonic()): the last loss and the statuses around it.
    last: sm.StatusSample | None = None  # latest status received
    lost_at: float | None = None
    regained_at: float | None = None
    before: sm.StatusSample | None = None  # last status before the loss
    after: sm.StatusSample | None = None  # latest status since it came back


@dataclass
class _Trial:
    device_id: str
    session_id: str
    kind: str
    device_trial_id: int | None = None
    started_ns: int | None = None  # the gateway's trial_started stamp (the learner's uid uses it)
    record_ns: int | None = None  # the same, from the start's reply (only then the stop names it)


@dataclass
class _Live:
    """Who is online, by liveliness token: gateways (devices), learners, assists (by device)."""

    learners: set[str] = field(default_factory=set)
    assists: set[str] = field(default_factory=set)


class ZenohBus:
    """The clinic's bus on a zenoh session (see the module docstring)."""

    def __init__(self, session, keys_prefix: str = "rehab", *, timeout_s: float = 5.0,
                 summary_wait_s: float = 1.5, recording_timeout_s: float = 12.0,
                 recording_retry_s: float = 1.0, job_poll_s: float = 0.5,
                 owns_session: bool = False) -> None:  # fmt: skip
        self.session, self.keys = session, Keys(keys_prefix)
        self.timeout_s, self.summary_wait_s = timeout_s, summary_wait_s
        self.recording_timeout_s, self.job_poll_s = recording_timeout_s, job_poll_s
        self.recording_retry_s = recording_retry_s
        self._owns_session = owns_session
        self.counters = {name: DecodeCounters() for name in ("status", "fault", "session", "assist", "state",
                                                             "recording")}  # fmt: skip
        self._lock = threading.RLock()
        self._summary_arrived = threading.Condition(self._lock)
        self._recording_arrived = threading.Condition(self._lock)
        self._recording_events: OrderedDict[str, RecordingEvent] = OrderedDict()  # by trial uid
        self._devices: dict[str, _Device] = {}
        self._live = _Live()
        self._trials: dict[str, _Trial] = {}  # clinic trial id -> what the bus knows of it
        self._by_number: dict[tuple[str, int], str] = {}  # (device, device no.) -> clinic id
        self._started: dict[tuple[str, int], tuple[str, int]] = {}  # -> (session_id, stamp_ns)
        self._summaries: OrderedDict[tuple[str, int, str], dict] = OrderedDict()
        self._assist_models: dict[str, dict] = {}  # device -> {task: {"model_id", "version"}}
        self._trial_of_uid: dict[str, str] = {}
        self._trial_callbacks: list[busmod.TrialEndedCallback] = []
        self._job_callbacks: list[busmod.JobEndedCallback] = []
        self._lost_callbacks: list = []  # (device_id) -> None, on a gateway's liveliness loss
        self._learner_callbacks: list = []  # () -> None, when a learner comes online
        self._stored_callbacks: list = []  # (RecordingStored) -> None, when the learner says so
        self._watched_jobs: set[str] = set()
        self._streams: dict[str, list] = {}  # device -> [(loop, queue)] of open telemetry streams
        self._workers = ThreadPoolExecutor(max_workers=2, thread_name_prefix="zenoh-bus")
        self._stop = threading.Event()
        p = self.keys.prefix
        self._declared = [
            session.liveliness().declare_subscriber(f"{p}/alive/**", self._on_alive, history=True),
            session.declare_subscriber(self.keys.all_devices("status"), self._on_status),
            session.declare_subscriber(self.keys.all_devices("fault"), self._on_fault),
            session.declare_subscriber(self.keys.all_devices("session"), self._on_session),
            session.declare_subscriber(f"{p}/assist/*/status", self._on_assist_status),
            session.declare_subscriber(self.keys.all_trial_summaries, self._on_summary),
            session.declare_subscriber(self.keys.learner_recordings, self._on_recording),
        ]
        self._prime_liveliness(f"{p}/alive/**", 1.0)
        self._job_thread = threading.Thread(target=self._watch_jobs, name="zenoh-bus-jobs", daemon=True)
        self._job_thread.start()

    @classmethod
    def from_args(cls, args, *, timeout_s: float = 5.0) -> "ZenohBus":
        """A bus on a new session from the network flags (``wire.network.add_network_arguments``)."""
        from wire.network import NetworkSettings

        settings = NetworkSettings.from_args(args).require_secure()
        return cls(settings.open_session(), settings.prefix, timeout_s=timeout_s, owns_session=True)

    # ---------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        for entity in self._declared:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self._workers.shutdown(wait=False, cancel_futures=True)
        for device in list(self._streams):
            self._end_streams(device)
        if self._owns_session:
            self.session.close()

    # ---------------------------------------------------------------- subscriptions
    @staticmethod
    def _chunk_after(key: str, marker: str) -> str:
        parts = str(key).split("/")
        return parts[parts.index(marker) + 1] if marker in parts[:-1] else ""

    def _set_alive(self, key: str, alive: bool) -> None:
        parts = str(key).split("/")
        service, instance = parts[-2], parts[-1]
        lost = learner_back = False
        with self._lock:
            if service == "gateway":
                dev = self._devices.setdefault(instance, _Device())
                now = time.monotonic()
                if dev.online and not alive:
                    dev.lost_at, dev.regained_at, dev.before, dev.after = now, None, dev.last, None
                    lost = True
                elif alive and not dev.online and dev.lost_at is not None:
                    dev.regained_at = now
                dev.online = alive
            elif service in ("learner", "assist"):
                group = self._live.learners if service == "learner" else self._live.assists
                learner_back = service == "learner" and alive and instance not in group
                (group.add if alive else group.discard)(instance)
        if service == "learner" and learner_back:
            for callback in self._callbacks(self._learner_callbacks):
                try:
                    callback()
                except Exception:  # noqa: BLE001
                    log.exception("learner-online callback failed")
        if service == "gateway" and lost:
            self._device_lost(instance)
        if service == "gateway" and not alive:
            self._end_streams(instance)

    def _on_alive(self, sample) -> None:
        self._set_alive(str(sample.key_expr), sample.kind != zenoh.SampleKind.DELETE)

    def _prime_liveliness(self, key: str, timeout_s: float) -> None:
        """Read the tokens present now (the history subscriber delivers them asynchronously)."""
        try:
            for reply in self.session.liveliness().get(key, timeout=timeout_s):
                if reply.ok is not None:
                    self._set_alive(str(reply.ok.key_expr), True)
        except zenoh.ZError as exc:
            log.warning("liveliness query %s failed: %s", key, exc)

    def _on_status(self, sample) -> None:
        status = self.counters["status"].try_decode(sample.payload.to_bytes(), DeviceStatus)
        if status is not None:
            sample = sm.StatusSample(int(status.trial_id), float(status.uptime_s), time.monotonic())
            lost = False
            with self._lock:
                dev = self._devices.setdefault(status.device_id, _Device())
                dev.status, dev.last_seen_ns = status, time.time_ns()
                if dev.online and dev.last is not None and sm.gateway_restarted(dev.last, sample) \
                        and not (dev.lost_at is not None and dev.last.at_s <= dev.lost_at):
                    # restarted without its liveliness loss being seen here: one loss, now over
                    dev.lost_at, dev.regained_at, dev.before = sample.at_s - 1e-6, sample.at_s, dev.last
                    lost = True
                if dev.online and dev.regained_at is not None:
                    dev.after = sample
                dev.last = sample
            if lost:
                self._device_lost(status.device_id)

    def _on_fault(self, sample) -> None:
        event = self.counters["fault"].try_decode(sample.payload.to_bytes(), FaultEvent)
        if event is not None and event.reason in _FAULT_NAMES:
            with self._lock:
                dev = self._devices.setdefault(self._chunk_after(sample.key_expr, "device"), _Device())
                dev.faults[event.reason] = (event.active, event.stamp_ns)

    def _on_assist_status(self, sample) -> None:
        msg = self.counters["assist"].try_decode(sample.payload.to_bytes(), ServiceStatus)
        if msg is not None and isinstance(msg.counters.get("models"), dict):
            with self._lock:
                self._assist_models[self._chunk_after(sample.key_expr, "assist")] = msg.counters["models"]

    def _on_summary(self, sample) -> None:
        msg = self.counters["assist"].try_decode(sample.payload.to_bytes(), TrialSummary)
        if msg is not None:
            self._keep_summary(self._chunk_after(sample.key_expr, "assist"), msg.measures())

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

    def _on_recording(self, sample) -> None:
        event = self.counters["recording"].try_decode(sample.payload.to_bytes(), RecordingEvent)
        if event is None:
            return
        with self._lock:
            self._recording_events[event.trial_uid] = event
            self._recording_events.move_to_end(event.trial_uid)
            while len(self._recording_events) > 512:
                self._recording_events.popitem(last=False)
            self._recording_arrived.notify_all()
        if event.event != "stored":
            return
        stored = busmod.RecordingStored(event.device_id, event.trial_id, event.session_id,
                                        event.trial_uid, event.n_samples, event.source,
                                        wm.uid_started_ms(event.trial_uid))
        for callback in self._callbacks(self._stored_callbacks):
            try:
                callback(stored)
            except Exception:  # noqa: BLE001 - one bad callback must not lose it for others
                log.exception("recording-stored callback failed")

    def _on_session(self, sample) -> None:
        event = self.counters["session"].try_decode(sample.payload.to_bytes(), SessionEvent)
        if event is None:
            return
        device_id = self._chunk_after(sample.key_expr, "device")
        if event.event == "trial_started":
            with self._lock:
                self._started[(device_id, event.trial_id)] = (event.session_id, event.stamp_ns)
                # a new trial with this number (gateway restarted): an old summary is not its own
                self._summaries.pop((device_id, event.trial_id, event.session_id), None)
                clinic_id = self._by_number.get((device_id, event.trial_id))
                if clinic_id in self._trials:
                    self._trials[clinic_id].started_ns = event.stamp_ns
        elif event.event == "trial_ended":
            with self._lock:
                self._devices.setdefault(device_id, _Device()).ended = (event.trial_id, event.stamp_ns)
            try:
                self._workers.submit(self._deliver_end, device_id, event)
            except RuntimeError:  # closing
                pass

    # ---------------------------------------------------------------- trial ends
    def _assist_summary(self, device_id: str, event: SessionEvent) -> tuple[dict | None, str]:
        key = (device_id, event.trial_id, event.session_id)
        with self._lock:
            if device_id not in self._live.assists and key not in self._summaries:
                return None, f"no assist service online for device {device_id!r}"
            self._summary_arrived.wait_for(lambda: key in self._summaries, self.summary_wait_s)
            if key in self._summaries:
                return self._summaries[key], ""
        selector = f"{self.keys.for_device(device_id).trial_summaries}?trial_id={event.trial_id}"
        try:
            for reply in self.session.get(selector, timeout=min(1.0, self.timeout_s)):
                if reply.ok is None:
                    continue
                msg = self.counters["assist"].try_decode(reply.ok.payload.to_bytes(), TrialSummary)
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

    # ---------------------------------------------------------------- devices
    def _info(self, device_id: str, dev: _Device) -> busmod.DeviceInfo:
        status = dev.status
        latched = bool(status.estop_latched) if status else False
        if dev.estop_override is not None and (status is None or status.stamp_ns < dev.estop_override[1]):
            latched = dev.estop_override[0]
        # Active faults: the last status's flags, overridden by any newer FaultEvent.
        flags, status_ns = (status.flags, status.stamp_ns) if status else (0, 0)
        faults = tuple(name for bit, name in _FAULT_BITS
                       if (dev.faults[name][0] if name in dev.faults and dev.faults[name][1] > status_ns
                           else flags & bit))
        device_trial = status.trial_id if status else 0
        if device_trial and dev.ended is not None and dev.ended[0] == device_trial \
                and status.stamp_ns < dev.ended[1]:  # fmt: skip
            device_trial = 0  # it ended after that status was sent (both stamps: the gateway's clock)
        current = None
        if device_trial:
            current = self._by_number.get((device_id, device_trial)) or f"device-trial-{device_trial}"
        kind = str(status.extra.get("device_kind", "unknown")) if status else "unknown"
        loop = {name: getattr(status, name) for name in busmod.LOOP_FIELDS} if status else None
        return busmod.DeviceInfo(device_id=device_id, online=dev.online,
                                 state=wm.device_state(dev.online, latched, device_trial, faults),
                                 faults=faults, current_trial_id=current, kind=kind,
                                 last_seen_ns=dev.last_seen_ns, loop=loop)

    def on_device_lost(self, callback) -> None:
        """``callback(device_id)`` (any thread, must return quickly) when a gateway's liveliness
        is lost, or a restart is seen in its status without that loss having been seen."""
        with self._lock:
            self._lost_callbacks.append(callback)

    def on_learner_online(self, callback) -> None:
        """``callback()`` (any thread, must return quickly) when a learner's liveliness token
        appears (a learner started, or came back after a crash); once at once if one is online
        already (this REST service started after it: what it caught up meanwhile was told to
        no one)."""
        with self._lock:
            self._learner_callbacks.append(callback)
            online = bool(self._live.learners)
        if online:
            callback()

    def on_recording_stored(self, callback) -> None:
        """``callback(RecordingStored)`` (any thread, must return quickly) for each recording
        the learner says it stored (its RecordingEvent on ``{p}/learner/recordings``)."""
        with self._lock:
            self._stored_callbacks.append(callback)

    def _callbacks(self, which: list) -> list:
        with self._lock:
            return list(which)

    def _device_lost(self, device_id: str) -> None:
        with self._lock:
            callbacks = list(self._lost_callbacks)
        for callback in callbacks:
            try:
                callback(device_id)
            except Exception:  # noqa: BLE001
                log.exception("device-lost callback failed")

    def forget_trial(self, trial_id: str) -> None:
        """Drop what the bus knows of a trial the clinic ended itself (its device was lost)."""
        with self._lock:
            trial = self._trials.pop(trial_id, None)
            if trial is not None and trial.device_trial_id is not None \
                    and self._by_number.get((trial.device_id, trial.device_trial_id)) == trial_id:
                del self._by_number[(trial.device_id, trial.device_trial_id)]

    def device_history(self, device_id: str) -> sm.DeviceHistory | None:
        """The device's last liveliness loss and the statuses around it (None: never seen)."""
        with self._lock:
            dev = self._devices.get(device_id)
            if dev is None:
                return None
            return sm.DeviceHistory(online=dev.online, lost_at_s=dev.lost_at,
                                    regained_at_s=dev.regained_at, before=dev.before, after=dev.after)

    def list_devices(self) -> list[busmod.DeviceInfo]:
        with self._lock:
            return [self._info(d, dev) for d, dev in sorted(self._devices.items())]

    def device_status(self, device_id: str) -> busmod.DeviceInfo:
        try:
            validate_id(device_id, "device_id")
        except InvalidIdError:
            raise busmod.UnknownDevice(f"device {device_id!r} has never been seen on the bus") from None
        if device_id not in self._devices:  # maybe it came up a moment ago
            self._prime_liveliness(self.keys.alive("gateway", device_id), 0.5)
        with self._lock:
            dev = self._devices.get(device_id)
            if dev is None:
                raise busmod.UnknownDevice(f"device {device_id!r} has never been seen on the bus")
            return self._info(device_id, dev)

    def _control(self, device_id: str, op: str, params: dict) -> dict:
        info = self.device_status(device_id)
        if not info.online:
            raise busmod.DeviceUnavailable(f"device {device_id!r} is offline (no liveliness token)")
        try:
            return call(self.session, self.keys.for_device(device_id).control, op, params, self.timeout_s)
        except PeerUnavailable:
            raise busmod.BusTimeout(f"device {device_id!r} did not answer {op!r} within "
                                    f"{self.timeout_s} s") from None
        except RemoteError as exc:
            raise wm.bus_error_of(exc.error, busmod.Refused) from None

    def _check_assist(self, device_id: str, request: busmod.TrialRequest) -> None:
        """An assisted trial needs an assist service holding the session's model version."""
        with self._lock:
            online = device_id in self._live.assists
        if not online:
            raise busmod.Refused(f"no assist service is online for device {device_id!r}; start "
                                 f"`rehab assist --device-id {device_id}` or run without assist")
        if not request.model_version:
            return
        deadline = time.monotonic() + min(3.0, self.timeout_s)
        while True:  # after a promotion the assist needs a moment to fetch the model
            with self._lock:
                held = self._assist_models.get(device_id, {}).get(request.task)
            held_id = held.get("model_id") if isinstance(held, dict) else None
            if held_id == request.model_version or (held is None and device_id not in self._assist_models):
                return  # holds it, or has not reported yet (it fetches the current one itself)
            if time.monotonic() > deadline:
                raise busmod.Refused(
                    f"the assist service of {device_id!r} uses {request.task} model "
                    f"{str(held_id)[:12] if held_id else '(none)'}, not the session's "
                    f"{request.model_version[:12]}; promote the session's version first "
                    f"(POST /models/{request.task}/promote)")
            time.sleep(0.05)

    def start_trial(self, device_id: str, request: busmod.TrialRequest) -> busmod.TrialRef:
        self.device_status(device_id)
        if request.assist:
            self._check_assist(device_id, request)
        result = self._control(device_id, "start_trial", wm.start_trial_params(request))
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
        info = self.device_status(device_id)
        if trial is not None and trial.device_trial_id is not None and \
                info.current_trial_id not in (trial_id, None) and info.online:
            return  # the device runs another trial now: this one has ended already
        # Named by its number (and its record's start) when known, so the device ignores a stop
        # that reaches it after it has moved on, or restarted and numbered a new trial the same
        # (unknown only if the start's reply never came: then the running one).
        params = {} if device_trial_id is None else {"trial_id": int(device_trial_id)}
        if device_trial_id is not None and device_started_ns is not None:
            params["started_ns"] = int(device_started_ns)
        self._control(device_id, "stop_trial", params)

    def protective_stop(self, device_id: str) -> busmod.DeviceInfo:
        result = self._control(device_id, "estop", {"reason": "protective stop (REST)"})
        with self._lock:
            self._devices[device_id].estop_override = (bool(result.get("estop_latched", True)), time.time_ns())
        return self.device_status(device_id)

    def rearm(self, device_id: str) -> busmod.DeviceInfo:
        info = self.device_status(device_id)
        if "device" in info.faults:
            raise busmod.Refused(f"device {device_id!r} reports a device fault; clear it first")
        result = self._control(device_id, "rearm", {})
        if result.get("estop_latched"):
            raise busmod.Refused(f"device {device_id!r} did not re-arm (e-stop still latched)")
        with self._lock:
            self._devices[device_id].estop_override = (False, time.time_ns())
        return self.device_status(device_id)

    # ---------------------------------------------------------------- learner
    def _learner(self, op: str, params: dict, unknown: type[busmod.BusError] = busmod.UnknownModel) -> dict:
        try:
            return call(self.session, self.keys.learner_control, op, params, self.timeout_s)
        except PeerUnavailable:
            raise busmod.BusTimeout(f"the learner did not answer {op!r} within {self.timeout_s} s") from None
        except RemoteError as exc:
            if exc.error.startswith("ValueError: unknown task"):
                raise busmod.UnknownModel(exc.error.partition(": ")[2]) from None
            raise wm.bus_error_of(exc.error, unknown) from None

    def _learner_online(self) -> bool:
        with self._lock:
            return bool(self._live.learners)

    def start_recording(self, device_id: str, session_id: str, trial_id: str) -> None:
        if not self._learner_online():
            self._prime_liveliness(self.keys.alive_any("learner"), 0.5)
            if not self._learner_online():
                raise busmod.Refused("no learner service is online: the demonstration would not be recorded")
        with self._lock:
            self._trials[trial_id] = _Trial(device_id, session_id, "demonstration")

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

    def stop_recording(self, trial_id: str) -> busmod.RecordingResult:
        with self._lock:
            trial = self._trials.get(trial_id)
            uid = self._uid(trial) if trial else None
        if trial is None or trial.device_trial_id is None:
            return busmod.RecordingResult(trial_id, False, "the trial never started on the device")
        deadline = time.monotonic() + self.recording_timeout_s
        ask_at = time.monotonic() + self.recording_retry_s  # the learner's event usually comes first
        while True:
            if not self._learner_online():
                return busmod.RecordingResult(trial_id, False, "the learner went offline before it "
                                              "stored the recording (restart it and repeat the trial)")
            with self._lock:
                told = self._recording_told(trial_id, uid, trial.device_id, trial.device_trial_id)
            if told is not None:
                return told
            now = time.monotonic()
            if now >= ask_at:  # the fallback: an event missed (or published before we listened)
                ask_at = now + self.recording_retry_s
                answer = self._learner("trials", {"session_id": trial.session_id})
                found = self._recording_in(trial_id, answer.get("trials", []), uid, trial.device_id,
                                           trial.device_trial_id)
                if found is not None:
                    return found
                refused = answer.get("refused", {})
                if uid is not None and uid in refused:
                    return busmod.RecordingResult(trial_id, False, str(refused[uid]), recording_id="")
            if now > deadline:
                raise busmod.BusTimeout(f"the learner stored no recording of trial {trial_id} "
                                        f"within {self.recording_timeout_s} s")
            with self._lock:
                if self._recording_told(trial_id, uid, trial.device_id, trial.device_trial_id) is None:
                    self._recording_arrived.wait(max(0.0, min(ask_at, deadline) - now))

    def _recording_told(self, trial_id: str, uid: str | None, device_id: str,
                        device_trial_id: int) -> busmod.RecordingResult | None:
        """The verdict the learner's RecordingEvents gave on ``trial_id`` (caller holds the lock):
        a stored one found by :meth:`_recording_in`'s rule, or a refusal of its uid."""
        events = list(self._recording_events.values())
        stored = [{"trial_uid": e.trial_uid, "device_id": e.device_id, "trial_id": e.trial_id,
                   "n_samples": e.n_samples} for e in events if e.event == "stored"]  # fmt: skip
        found = self._recording_in(trial_id, stored, uid, device_id, device_trial_id)
        if found is not None:
            return found
        refusal = self._recording_events.get(uid) if uid is not None else None
        if refusal is not None and refusal.event == "refused":
            return busmod.RecordingResult(trial_id, False, refusal.reason, recording_id="")
        return None

    def find_recording(self, trial_id: str, *, session_id: str, device_id: str,
                       device_trial_id: int | None,
                       device_started_ns: int | None = None) -> busmod.RecordingResult | None:
        """The learner's recording of a finished trial if it holds one now (one question, no
        waiting): e.g. a demonstration it caught up from the device's record after a restart.
        ``device_started_ns`` (the start of the gateway's record) names it exactly."""
        if device_trial_id is None:
            return None
        with self._lock:
            trial = self._trials.get(trial_id)
            uid = self._uid(trial) if trial else None
        if uid is None and device_started_ns is not None:
            uid = wm.learner_uid(device_id, device_trial_id, device_started_ns)
        return self._recording_in(trial_id, self._learner("trials", {"session_id": session_id}).get("trials", []),
                                  uid, device_id, device_trial_id)

    def _recording_in(self, trial_id: str, summaries: list, uid: str | None, device_id: str,
                      device_trial_id: int) -> busmod.RecordingResult | None:
        """The recording of ``trial_id`` among the learner's ``summaries``: the one named ``uid``
        if we know its name, else the newest of that device and trial number (a gateway's
        numbers restart with it, so the name wins when there is one)."""
        if uid is not None:
            matches = [s for s in summaries if s.get("trial_uid") == uid]
        else:
            matches = [s for s in summaries
                       if s.get("device_id") == device_id and s.get("trial_id") == device_trial_id]
        if not matches:
            return None
        best = max(matches, key=lambda s: int(str(s["trial_uid"]).rsplit("-", 1)[-1]))
        recording_id = str(best["trial_uid"])
        with self._lock:
            self._trial_of_uid[recording_id] = trial_id
        return busmod.RecordingResult(trial_id, True, "", int(best.get("n_samples", 0)),
                                      recording_id=recording_id)

    def train(self, request: busmod.TrainRequest) -> str:
        given = list(request.recording_ids) + [""] * len(request.trial_ids)
        with self._lock:
            by_trial = {t: u for u, t in self._trial_of_uid.items()}
        uids = [u or by_trial.get(t, "") for u, t in zip(given, request.trial_ids)]
        missing = [t for t, u in zip(request.trial_ids, uids) if not u]
        if missing:
            raise busmod.Refused(f"trial(s) {missing} have no recording known to the learner")
        job = self._learner("train", {"task": request.task, "trial_uids": uids,
                                      "device_id": request.device_id, "session_id": request.session_id,
                                      "therapist_id": request.therapist_id, "promote": False},
                            unknown=busmod.Refused)
        with self._lock:
            self._watched_jobs.add(str(job["job_id"]))
        return str(job["job_id"])

    def job_status(self, job_id: str) -> busmod.JobStatus:
        return wm.job_status(self._learner("job", {"job_id": job_id}))

    def on_job_ended(self, callback: busmod.JobEndedCallback) -> None:
        """Called (from the bus's thread) when a job started through this bus ends."""
        with self._lock:
            self._job_callbacks.append(callback)

    def _watch_jobs(self) -> None:
        while not self._stop.wait(self.job_poll_s):
            with self._lock:
                jobs, callbacks = list(self._watched_jobs), list(self._job_callbacks)
            for job_id in jobs:
                try:
                    status = self.job_status(job_id)
                except busmod.UnknownModel as exc:
                    status = busmod.JobStatus(job_id, "failed", 1.0, error=f"learner lost the job: {exc.reason}")
                except busmod.BusError:
                    continue  # the learner is not answering now: keep watching
                if status.state in ("succeeded", "failed"):
                    with self._lock:
                        self._watched_jobs.discard(job_id)
                    for callback in callbacks:
                        try:
                            callback(status)
                        except Exception:  # noqa: BLE001
                            log.exception("job-ended callback failed")

    def _versions(self, task: str) -> list[busmod.ModelVersion]:
        answer = self._learner("versions", {"task": task})
        with self._lock:
            known = dict(self._trial_of_uid)
        versions = [wm.model_version(v, answer.get("current"), known) for v in answer.get("versions", [])]
        return sorted(versions, key=lambda v: v.metadata.get("version", 0), reverse=True)

    def list_model_versions(self, task: str) -> list[busmod.ModelVersion]:
        return self._versions(task)

    def get_model_version(self, task: str, version_id: str) -> busmod.ModelVersion:
        for version in self._versions(task):
            if version.version_id == version_id:
                return version
        raise busmod.UnknownModel(f"no model version {version_id!r} for task {task!r}")

    def model_profile(self, task: str, version_id: str) -> dict:
        return self._learner("model_profile", {"task": task, "version_id": version_id})

    def promote(self, task: str, version_id: str) -> busmod.ModelVersion:
        entry = self._learner("promote", {"task": task, "version_id": version_id})
        return wm.model_version(entry, entry["version_id"], dict(self._trial_of_uid))

    def rollback(self, task: str) -> busmod.ModelVersion:
        entry = self._learner("rollback", {"task": task}, unknown=busmod.Refused)
        return wm.model_version(entry, entry["version_id"], dict(self._trial_of_uid))

    def trial_samples(self, trial_id: str, *, session_id: str, device_id: str,
                      device_trial_id: int | None, recording_id: str | None,
                      rate_hz: float) -> busmod.TrialSamples:
        uid = recording_id or None
        if uid is None:
            with self._lock:
                trial = self._trials.get(trial_id)
                uid = self._uid(trial) if trial else None
        if uid is None:
            matches = [s["trial_uid"] for s in self._learner("trials", {"session_id": session_id})["trials"]
                       if s.get("device_id") == device_id and s.get("trial_id") == device_trial_id]
            uid = max(matches, key=lambda u: int(u.rsplit("-", 1)[-1])) if matches else None
        if uid is None:
            raise busmod.UnknownModel(f"the learner holds no recording of trial {trial_id}")
        # A trial that just ended may still be being stored (or repaired from the gateway's record,
        # up to the learner's repair timeout): retry within the bus timeout rather than answer 404.
        deadline = time.monotonic() + self.timeout_s + 5.0
        while True:
            try:
                data = self._learner("trial_samples", {"trial_uid": uid, "rate_hz": float(rate_hz)})
                break
            except busmod.RecordingPending:
                now = time.monotonic()
                if now >= deadline:
                    raise
                with self._lock:  # stored (or refused) is announced: ask again then, or after a while
                    if uid not in self._recording_events:
                        self._recording_arrived.wait(min(self.recording_retry_s, deadline - now))
        return busmod.TrialSamples(
            trial_id=trial_id, rate_hz=float(data["rate_hz"]), time_s=data["trial_time_s"],
            position_m=data["position_m"], velocity_m_s=data["velocity_m_s"], force_n=data["force_n"],
            assist_force_n=data["assist_force_n"], recording_id=uid,
            source=str(data.get("source", "")))

    # ---------------------------------------------------------------- telemetry
    def _end_streams(self, device_id: str) -> None:
        with self._lock:
            streams = self._streams.pop(device_id, [])
        for loop, queue in streams:
            _offer_threadsafe(loop, queue, None)

    async def telemetry(self, device_id: str, max_rate_hz: float) -> AsyncIterator[dict[str, Any]]:
        info = self.device_status(device_id)
        if not info.online:
            return
        loop, queue = asyncio.get_running_loop(), asyncio.Queue(maxsize=256)
        decimator, counters = Decimator(max_rate_hz), self.counters["state"]

        def on_state(sample) -> None:
            batch = counters.try_decode(sample.payload.to_bytes(), StateBatch)
            if batch is not None and decimator.keep(batch.stamp_ns):
                _offer_threadsafe(loop, queue, _state_dict(batch.state(-1)))

        with self._lock:
            self._streams.setdefault(device_id, []).append((loop, queue))
        subscriber = self.session.declare_subscriber(self.keys.for_device(device_id).state, on_state)
        try:
            while True:
                item = await queue.get()
                if item is None:
                    return
                yield item
        finally:
            try:
                subscriber.undeclare()
            except zenoh.ZError:
                pass
            with self._lock:
                streams = self._streams.get(device_id, [])
                if (loop, queue) in streams:
                    streams.remove((loop, queue))


def _state_dict(state: HapticState) -> dict[str, Any]:
    return {"stamp_ns": state.stamp_ns, "seq": state.seq, "device_time_s": state.device_time_s,
            "device_trial_id": state.trial_id, "trial_time_s": state.trial_time_s,
            "position_m": list(state.position_m), "velocity_m_s": list(state.velocity_m_s),
            "force_n": list(state.force_n), "applied_force_n": list(state.applied_force_n),
            "assist_force_n": list(state.assist_force_n), "flags": state.flags}


def _offer_threadsafe(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue, item) -> None:
    """Put ``item`` on an asyncio queue from another thread; a full queue drops its oldest."""
    def offer() -> None:
        if queue.full():
            queue.get_nowait()
        queue.put_nowait(item)

    try:
        loop.call_soon_threadsafe(offer)
    except RuntimeError:  # the loop is closed: the stream is gone
        pass
