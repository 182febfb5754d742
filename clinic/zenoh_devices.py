"""The device directory of :class:`clinic.zenoh_bus.ZenohBus`: who is online (liveliness), each
device's status and faults, its control queryable (protective stop, re-arm; the trial correlator's
starts and stops go through it too), and the callbacks on a device lost or a learner back."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import zenoh

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic import wire_mapping as wm
from wire.errors import InvalidIdError
from wire.keys import Keys, validate_id
from wire.messages import DecodeCounters, DeviceStatus, FaultEvent, StateFlags
from wire.rpc import PeerUnavailable, RemoteError, call

log = logging.getLogger("clinic.zenoh_bus")

__all__ = ["DeviceDirectory", "chunk_after"]

#: Faults shown on a device while active (limits that act for a cycle are counters, not faults).
_FAULT_BITS = ((int(StateFlags.WATCHDOG_TRIPPED), "watchdog"), (int(StateFlags.DEVICE_FAULT), "device"))
_FAULT_NAMES = {name for _, name in _FAULT_BITS}


def chunk_after(key, marker: str) -> str:
    """The key's chunk after ``marker`` (``{p}/device/{dev}/...`` -> dev), '' if none."""
    parts = str(key).split("/")
    return parts[parts.index(marker) + 1] if marker in parts[:-1] else ""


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
class _Live:
    """Who is online, by liveliness token: learners and assists (by device); gateways are devices."""

    learners: set[str] = field(default_factory=set)
    assists: set[str] = field(default_factory=set)


class DeviceDirectory:
    """Who is online and how each device is (liveliness, statuses, faults), the device's control
    queryable (protective stop, re-arm) and the callbacks on a device lost or a learner back.

    Fed by the bus's subscribers (:meth:`on_alive`, :meth:`on_status`, :meth:`on_fault`) and by
    the trial correlator (:meth:`note_trial_ended`). ``trial_name(device, number)`` names the
    clinic's trial a device runs (the correlator knows; None: only the device's number is known).
    """

    def __init__(self, session, keys: Keys, *, timeout_s: float, status_counters: DecodeCounters,
                 fault_counters: DecodeCounters,
                 trial_name: Callable[[str, int], str | None] = lambda device, number: None) -> None:  # fmt: skip
        self.session, self.keys, self.timeout_s = session, keys, timeout_s
        self.status_counters, self.fault_counters, self.trial_name = status_counters, fault_counters, trial_name
        self._lock = threading.RLock()
        self._devices: dict[str, _Device] = {}
        self._live = _Live()
        self._lost_callbacks: list = []  # (device_id) -> None, on a gateway's liveliness loss
        self._learner_callbacks: list = []  # () -> None, when a learner comes online
        self._gone_callbacks: list = []  # (device_id) -> None, whenever a gateway's token goes

    # -- liveliness ----------------------------------------------------------------------------
    def set_alive(self, key: str, alive: bool) -> None:
        """A liveliness token ``{p}/alive/{service}/{instance}`` appeared (or went)."""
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
            self._call_each(self._learner_callbacks, (), "learner-online")
        if service == "gateway" and lost:
            self._device_lost(instance)
        if service == "gateway" and not alive:
            self._call_each(self._gone_callbacks, (instance,), "gateway-gone")

    def on_alive(self, sample) -> None:
        self.set_alive(str(sample.key_expr), sample.kind != zenoh.SampleKind.DELETE)

    def prime_liveliness(self, key: str, timeout_s: float) -> None:
        """Read the tokens present now (the history subscriber delivers them asynchronously)."""
        try:
            for reply in self.session.liveliness().get(key, timeout=timeout_s):
                if reply.ok is not None:
                    self.set_alive(str(reply.ok.key_expr), True)
        except zenoh.ZError as exc:
            log.warning("liveliness query %s failed: %s", key, exc)

    def learners_online(self) -> bool:
        with self._lock:
            return bool(self._live.learners)

    def assist_online(self, device_id: str) -> bool:
        with self._lock:
            return device_id in self._live.assists

    # -- statuses and faults -------------------------------------------------------------------
    def on_status(self, sample) -> None:
        status = self.status_counters.try_decode(sample.payload.to_bytes(), DeviceStatus)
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

    def on_fault(self, sample) -> None:
        event = self.fault_counters.try_decode(sample.payload.to_bytes(), FaultEvent)
        if event is not None and event.reason in _FAULT_NAMES:
            with self._lock:
                dev = self._devices.setdefault(chunk_after(sample.key_expr, "device"), _Device())
                dev.faults[event.reason] = (event.active, event.stamp_ns)

    def note_trial_ended(self, device_id: str, device_trial_id: int, stamp_ns: int) -> None:
        """The device's trial_ended: a status older than it that still names the trial is stale."""
        with self._lock:
            self._devices.setdefault(device_id, _Device()).ended = (device_trial_id, stamp_ns)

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
            current = self.trial_name(device_id, device_trial) or f"device-trial-{device_trial}"
        kind = str(status.extra.get("device_kind", "unknown")) if status else "unknown"
        loop = {name: getattr(status, name) for name in busmod.LOOP_FIELDS} if status else None
        return busmod.DeviceInfo(device_id=device_id, online=dev.online,
                                 state=wm.device_state(dev.online, latched, device_trial, faults),
                                 faults=faults, current_trial_id=current, kind=kind,
                                 last_seen_ns=dev.last_seen_ns, loop=loop)

    # -- callbacks -----------------------------------------------------------------------------
    def on_device_lost(self, callback) -> None:
        """``callback(device_id)`` (any thread, must return quickly) when a gateway's liveliness
        is lost, or a restart is seen in its status without that loss having been seen."""
        with self._lock:
            self._lost_callbacks.append(callback)

    def on_gateway_gone(self, callback) -> None:
        """``callback(device_id)`` whenever a gateway's liveliness token goes (its streams end)."""
        with self._lock:
            self._gone_callbacks.append(callback)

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

    def _device_lost(self, device_id: str) -> None:
        self._call_each(self._lost_callbacks, (device_id,), "device-lost")

    def _call_each(self, which: list, args: tuple, what: str) -> None:
        with self._lock:
            callbacks = list(which)
        for callback in callbacks:
            try:
                callback(*args)
            except Exception:  # noqa: BLE001 - one bad callback must not lose it for others
                log.exception("%s callback failed", what)

    # -- what the REST service asks ------------------------------------------------------------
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
            self.prime_liveliness(self.keys.alive("gateway", device_id), 0.5)
        with self._lock:
            dev = self._devices.get(device_id)
            if dev is None:
                raise busmod.UnknownDevice(f"device {device_id!r} has never been seen on the bus")
            return self._info(device_id, dev)

    def control(self, device_id: str, op: str, params: dict) -> dict:
        """Ask the device's control queryable ``op`` (the device must be online)."""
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

    def protective_stop(self, device_id: str) -> busmod.DeviceInfo:
        result = self.control(device_id, "estop", {"reason": "protective stop (REST)"})
        with self._lock:
            self._devices[device_id].estop_override = (bool(result.get("estop_latched", True)), time.time_ns())
        return self.device_status(device_id)

    def rearm(self, device_id: str) -> busmod.DeviceInfo:
        info = self.device_status(device_id)
        if "device" in info.faults:
            raise busmod.Refused(f"device {device_id!r} reports a device fault; clear it first")
        result = self.control(device_id, "rearm", {})
        if result.get("estop_latched"):
            raise busmod.Refused(f"device {device_id!r} did not re-arm (e-stop still latched)")
        with self._lock:
            self._devices[device_id].estop_override = (False, time.time_ns())
        return self.device_status(device_id)
