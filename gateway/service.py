"""The gateway's Zenoh adapter: declarations, the loop thread's I/O, status, faults, control.

Declared once at start-up (``Keys`` of the device):

* publishers: ``state`` (REAL_TIME/DROP/express), ``session``, ``fault``, ``status`` (BLOCK,
  published only from the worker thread, so BLOCK never stalls the 1 kHz loop);
* subscriber on ``command`` with ``zenoh.handlers.Callback(..., indirect=False)``: the callback
  runs on zenoh's network thread and only decodes and stores the latest command;
* queryables: ``control`` (start_trial / stop_trial / estop / rearm / status) and
  ``trial/*`` (op ``get``: the device-side TrialRecord);
* liveliness token ``{prefix}/alive/gateway/{device_id}``.

Garbage on any key the gateway listens to (command, control, trial) is counted by reason in
``DeviceStatus.rejections`` and never reaches the loop.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import fields

import zenoh

from gateway.errors import TrialError
from gateway.loop import CycleStats, DeadlineSchedule, GatewayCore, run_guarded
from wire import qos
from wire.keys import Keys, trial_id_from_key
from wire.messages import DecodeCounters, DeviceStatus, ForceCommand, encode
from wire.rpc import serve_control

log = logging.getLogger("rehab.gateway")

_OPS_TIMEOUT_S = 2.0
_DEVICE_KINDS = {"SimDevice": "mujoco", "UdpDevice": "hd2"}  # DeviceStatus.extra["device_kind"]


def _device_counters(device) -> dict:
    """A device's own counters (the UDP bridge's frames, faults, zero frames) as ``{"udp": ...}``."""
    counters = getattr(device, "counters", None)
    if not callable(counters):
        return {}
    return {"udp" if _DEVICE_KINDS.get(type(device).__name__) == "hd2" else "device": counters()}


class GatewayService:
    """Owns the zenoh declarations of one gateway around a :class:`GatewayCore`."""

    def __init__(self, session: zenoh.Session, keys: Keys, core_factory, *,
                 status_period_s: float = 0.5, rate_hz: float = 1000.0) -> None:  # fmt: skip
        self.session, self.keys = session, keys
        self.rate_hz = rate_hz
        self.status_period_s = status_period_s
        self.counters = {name: DecodeCounters() for name in ("command", "control", "trial")}
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        self._state_pub = qos.declare_publisher(session, keys.state, "state")
        self.core: GatewayCore = core_factory(self._state_pub.put, self._out.put)
        self._pubs = {
            "session_event": qos.declare_publisher(session, keys.session, "session"),
            "fault_event": qos.declare_publisher(session, keys.fault, "fault"),
        }
        self._status_pub = qos.declare_publisher(session, keys.status, "status")
        self._declared = [
            session.declare_subscriber(
                keys.command, zenoh.handlers.Callback(self._on_command, indirect=False)
            ),
            session.declare_queryable(keys.control, serve_control(self._control_ops(),
                                                                  self.counters["control"])),
            session.declare_queryable(keys.trials, serve_control(
                {"get": self._op_trial, "list": self._op_trial_list}, self.counters["trial"])),
        ]  # fmt: skip
        self._token = session.liveliness().declare_token(keys.alive("gateway", keys.device_id))
        self._stop = threading.Event()
        self._status_seq = 0
        self._started = time.monotonic()
        self.stats = CycleStats()
        self.schedule: DeadlineSchedule | None = None
        self._worker = threading.Thread(target=self._work, name="gateway-io", daemon=True)
        self._worker.start()

    # -- inputs ---------------------------------------------------------------------------
    def _on_command(self, sample) -> None:
        cmd = self.counters["command"].try_decode(sample.payload.to_bytes(), ForceCommand)
        if cmd is not None:
            self.core.slot.offer(cmd)

    def _control_ops(self):
        def via_loop(op):
            def handler(request, key):
                answer = self.core.submit(op, dict(request.params))
                try:
                    result = answer.get(timeout=_OPS_TIMEOUT_S)
                except queue.Empty:
                    raise TimeoutError(f"{op}: the device loop did not answer") from None
                if isinstance(result, Exception):
                    raise result
                return result

            return handler

        ops = {op: via_loop(op) for op in ("start_trial", "stop_trial", "estop", "rearm")}
        ops["status"] = self._op_status
        return ops

    def _op_status(self, request, key):
        if request.params:
            raise TrialError(f"status takes no parameters; got {sorted(request.params)}")
        return self._status_dict()

    def _op_trial_list(self, request, key):
        """The trials this gateway still keeps (a learner that was down fetches the ones it
        missed): id, start stamp (the learner's trial uid uses it), session, phase, complete."""
        if request.params:
            raise TrialError(f"list takes no parameters; got {sorted(request.params)}")
        return {"trials": [
            {"trial_id": log.trial_id, "started_ns": log.started_ns, "session_id": log.params.session_id,
             "task": log.params.task, "phase": log.params.phase, "person": log.params.person or "",
             "assist": log.params.assist, "complete": log.complete, "n_rows": log.n_rows}
            for log in self._kept_logs()]}  # fmt: skip

    def _kept_logs(self) -> list:
        # The loop thread adds and drops trials: copy, and copy again if it changed meanwhile.
        for _ in range(100):
            try:
                return list(self.core.trials.logs.values())
            except RuntimeError:  # "mutated during iteration"
                continue
        raise TimeoutError("the trial book kept changing")

    def _op_trial(self, request, key):
        trial_id = trial_id_from_key(key)
        if trial_id is None:
            raise TrialError(f"{key!r} does not name one trial")
        trial_log = self.core.trials.get(trial_id)
        if trial_log is None:
            raise LookupError(f"trial {trial_id} is not kept (kept: {sorted(self.core.trials.logs)})")
        return trial_log.to_message(self.keys.device_id, trial_id, time.time_ns())

    # -- outputs (worker thread) ----------------------------------------------------------
    def _work(self) -> None:
        next_status = time.monotonic() + self.status_period_s
        while not self._stop.is_set():
            try:
                msg = self._out.get(timeout=max(0.0, next_status - time.monotonic()))
            except queue.Empty:
                msg = None
            if msg is not None:
                self._publish(self._pubs[type(msg).KIND], encode(msg))
            if time.monotonic() >= next_status:
                next_status += self.status_period_s
                self._publish(self._status_pub, encode(self.status_message()))

    @staticmethod
    def _publish(pub, payload: bytes) -> None:
        try:
            pub.put(payload)
        except zenoh.ZError as exc:  # session closing
            log.warning("publish failed: %s", exc)

    def _status_dict(self) -> dict:
        msg = self.status_message(consume_window=False)
        return {f.name: getattr(msg, f.name) for f in fields(msg)}

    def status_message(self, consume_window: bool = True) -> DeviceStatus:
        """The DeviceStatus now (``consume_window`` restarts the rate/jitter window)."""
        core = self.core
        figures = self.stats.window(time.perf_counter()) if consume_window else {}
        sched = self.schedule
        self._status_seq += 1
        current = core.trials.current
        return DeviceStatus(
            seq=self._status_seq, stamp_ns=time.time_ns(), device_id=self.keys.device_id,
            uptime_s=time.monotonic() - self._started, cycles=self.stats.cycles,
            late_cycles=sched.late_cycles if sched else 0,
            skipped_cycles=sched.skipped_cycles if sched else 0,
            commands_invalid=self.counters["command"].total_rejected,
            estop_latched=core.safety.estop_latched,
            trial_id=current.trial_id if current else 0, flags=core._prev_flags,
            rejections={**{k: c.snapshot() for k, c in self.counters.items()},
                        "loop": core.refusals()},
            extra={"device_faults": core.device_faults, "device_kind": _DEVICE_KINDS.get(
                type(core.device).__name__, type(core.device).__name__), **_device_counters(core.device)},
            **figures, **core.counters(),
        )  # fmt: skip

    # -- running --------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """Run the 1 kHz loop on this thread until ``stop`` is set; the force is zeroed when it
        ends, and an exception from the loop propagates (the caller exits non-zero)."""
        self.schedule = DeadlineSchedule(1.0 / self.rate_hz, self.core.clock())
        run_guarded(self.core, self.schedule, self.stats, stop.is_set, clock=self.core.clock)

    def close(self) -> None:
        """Undeclare everything (after ``run`` returned)."""
        self._stop.set()
        self._worker.join(timeout=2.0)
        for item in self._declared:
            item.undeclare()
        self._token.undeclare()
