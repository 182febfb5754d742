"""The device directory of :class:`clinic.zenoh_bus.ZenohBus`: who is online (liveliness), each
device's status and faults, its control queryable (protective stop, re-arm; the trial correlator's
starts and stops go through it too), and the callbacks on a device lost or a learner back."""

from __future__ import annotations

import logging
import time

import zenoh

from clinic import bus as busmod
from clinic import state_machine as sm
from clinic import wire_mapping as wm
from clinic.zenoh_state import _Device, _FAULT_BITS, _FAULT_NAMES
from wire.errors import InvalidIdError
from wire.keys import validate_id
from wire.messages import DeviceStatus, FaultEvent
from wire.rpc import PeerUnavailable, RemoteError, call

log = logging.getLogger("clinic.zenoh_bus")


class DeviceDirectory:
    """Who is online and how each device is (liveliness, statuses, faults), the
    device's control queryable (protective stop, re-arm) and the callbacks on a device lost or a
    learner back.

    A part of :class:`clinic.zenoh_bus.ZenohBus` (it holds the session, the lock and the
    records its ``__init__`` makes); not used on its own."""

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

    def _device_lost(self, device_id: str) -> None:
        with self._lock:
            callbacks = list(self._lost_callbacks)
        for callback in callbacks:
            try:
                callback(device_id)
            except Exception:  # noqa: BLE001
                log.exception("device-lost callback failed")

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
