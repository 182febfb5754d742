"""One cycle of the 1 kHz gateway loop (pure: no zenoh, no wall clock — clocks and outputs are injected).

:class:`GatewayCore` — one cycle: read device, render the task, take the latest command,
safety, apply, publish the state, record the trial row, end the trial on success/timeout. The
schedule that runs it (``DeadlineSchedule``, ``CycleStats``, ``run_loop``, ``run_guarded``) is in
:mod:`gateway.schedule`, the command mailbox (``CommandSlot``) in :mod:`gateway.commands`; both
are re-exported here.
"""

from __future__ import annotations

import math
import queue
import time
from dataclasses import asdict, is_dataclass
from typing import Any, Callable

from gateway.commands import CommandSlot
from gateway.errors import DeviceFault, TrialError
from gateway.safety import Safety
from gateway.schedule import CycleStats, DeadlineSchedule, run_guarded, run_loop
from gateway.trials import TrialBook, TrialParams, assist_measures
from wire.flags import StateFlags
from wire.messages import FaultEvent, ForceCommand, SessionEvent
from wire.state_batch import MAX_ROWS, ROW, encode_batch

__all__ = ["GatewayCore", "REFUSALS", "CommandSlot", "CycleStats", "DeadlineSchedule", "run_guarded",
           "run_loop"]

_ROW_SIZE = ROW.size
_pack_row = ROW.pack_into

_TRIAL = int(StateFlags.TRIAL_ACTIVE)
_ASSIST = int(StateFlags.ASSIST_ENABLED)
_LATE = int(StateFlags.LATE_CYCLE)
_FAULT = int(StateFlags.DEVICE_FAULT)
_REPRO = int(StateFlags.REPRODUCTION)
_REFUSED = int(StateFlags.COMMAND_REFUSED)
_CLIP_OR_RATE = int(StateFlags.FORCE_CLIPPED | StateFlags.RATE_LIMITED)
_WATCHED = (
    ("watchdog", int(StateFlags.WATCHDOG_TRIPPED)),
    ("estop", int(StateFlags.ESTOP_LATCHED)),
    ("force_limit", int(StateFlags.FORCE_CLIPPED)),
    ("rate_limit", int(StateFlags.RATE_LIMITED)),
)


#: Why the loop refused a command (``GatewayCore.refused`` counts them by reason).
REFUSALS = ("wrong_device", "no_trial", "wrong_trial", "wrong_task", "non_finite")


class GatewayCore:
    """Everything one cycle does, with the outputs injected.

    ``publish_state(bytes)`` is called every cycle (must not block); ``emit(message)`` gets
    SessionEvents and FaultEvents (the service publishes them from another thread);
    ``wall_ns()`` stamps messages; ``clock()`` is the gateway's own monotonic clock (s), the
    one every safety time is measured on. ``device`` follows ``gateway.device.HapticDevice``;
    ``task`` is a ``simulator.tasks.Task`` (``render``, ``evaluate``, ``completion``,
    ``time_limit_s``) or None; the core holds it alone (``make_task(name)`` makes each trial's)
    and hands it to ``device.prepare``.
    A device whose clock does not advance for ``device_stall_s`` of our clock is a fault (a
    backstop: a device that checks itself, like the UDP bridge at 20 ms, names the cause first).
    Every cycle's sample is packed into the outgoing :class:`wire.StateBatch`, published every
    ``publish_every`` cycles during a trial (1: per-sample mode) and every
    ``idle_publish_every`` cycles between trials (default: the same), at once when a trial
    starts or ends (a batch never spans two trials, and a trial's last samples go out before
    its end event). Between trials nobody closes a loop on the stream (the assist answers
    trial states only, the learner records trials only): a screen is all that reads it, and a
    slower idle stream spares the router, the assist and the learner most of a device's
    messages while it waits for its next patient.
    """

    def __init__(self, device, task, safety: Safety, publish_state: Callable[[bytes], Any],
                 emit: Callable[[Any], Any], *, device_id: str = "hd2-1", rate_hz: float = 1000.0,
                 make_task: Callable[[str], Any] | None = None, wall_ns: Callable[[], int] = time.time_ns,
                 clock: Callable[[], float] = time.perf_counter, keep_trials: int = 4,
                 success_check_every: int = 100, device_stall_s: float = 0.040,
                 publish_every: int = 1, idle_publish_every: int | None = None) -> None:  # fmt: skip
        idle_publish_every = publish_every if idle_publish_every is None else idle_publish_every
        for name, every in (("publish_every", publish_every), ("idle_publish_every", idle_publish_every)):
            if not (type(every) is int and 1 <= every <= MAX_ROWS):
                raise ValueError(f"{name}={every!r} must be an int in [1, {MAX_ROWS}]")
        self.device, self.task, self.safety = device, task, safety
        self.publish_state, self.emit, self.wall_ns = publish_state, emit, wall_ns
        self.clock = clock
        self.device_id, self.rate_hz = device_id, rate_hz
        self.make_task = make_task
        self.slot = CommandSlot()
        self.trials = TrialBook(keep_trials)
        self.requests: queue.SimpleQueue = queue.SimpleQueue()
        self.success_check_every = success_check_every
        self.device_stall_s = device_stall_s
        self.seq = 0
        self.publish_every = publish_every
        self.idle_publish_every = idle_publish_every
        self._batch = bytearray(ROW.size * max(publish_every, idle_publish_every))
        self._batch_view = memoryview(self._batch)
        self._batch_n = 0
        self._batch_trial = 0
        self.messages_published = 0
        self.states_published = 0
        self.device_faults = 0
        self.faults = 0
        self.refused = {reason: 0 for reason in REFUSALS}
        self.request_errors = 0
        self._fault_seq = 0
        self._event_seq = 0
        self._time_offset_s = 0.0  # device time restarts at each sim reset; ours never goes back
        self._prepared = False  # device.prepare ran: its clock may have restarted
        self._last_time_s = 0.0
        self._last_device_t: float | None = None  # the device's own time at its last advance
        self._device_advanced_s = 0.0  # our clock when the device's time last advanced
        self._faulted = False
        self._prev_flags = 0
        self._last_report: dict[str, float] = {}
        self._zero = [0.0, 0.0, 0.0]
        self._trial_flags = 0  # TRIAL_ACTIVE, ASSIST_ENABLED, REPRODUCTION of the running trial
        self._completion = None  # the running trial's task.completion() (end on success)
        self._checked_rows = 0  # rows of the running trial it has seen

    # -- requests from other threads (applied at the start of a cycle) ---------------------
    def submit(self, op: str, params: dict) -> "queue.SimpleQueue":
        """Queue a control op for the loop; the reply (dict or exception) arrives on the queue.

        An e-stop is requested here, on the caller's thread, before it is queued: the loop
        latches it before it applies anything else, even a request queued earlier."""
        if op == "estop":
            reason = params.get("reason", "") if isinstance(params, dict) else ""
            self.safety.request_estop(reason if isinstance(reason, str) and reason else "estop requested")
        answer: queue.SimpleQueue = queue.SimpleQueue()
        self.requests.put((op, params, answer))
        return answer

    def _drain_requests(self) -> None:
        self._latch_estop()
        while True:
            try:
                op, params, answer = self.requests.get_nowait()
            except queue.Empty:
                return
            try:
                answer.put(self._apply(op, params))
            except Exception as exc:  # noqa: BLE001 - a request must never stop the loop
                self.request_errors += 1
                answer.put(exc if isinstance(exc, TrialError) else TrialError(f"{op}: {type(exc).__name__}: {exc}"))

    def _latch_estop(self) -> None:
        if self.safety.latch_requested() or (self.safety.estop_latched and self.trials.current):
            self._end_trial("estop")

    def _apply(self, op: str, params: dict) -> dict:
        if not isinstance(params, dict):
            raise TrialError(f"{op}: params must be a map, got {type(params).__name__}")
        if op == "start_trial":
            return self._start_trial(TrialParams.from_request(params))
        if op == "estop":
            # Latched already (see submit); a malformed request still stops the robot, and its
            # caller is told what was wrong with it.
            bad = _unknown_params(params, ("reason",))
            reason = params.get("reason", "")
            if bad or not isinstance(reason, str) or len(reason) > 256:
                raise TrialError(f"estop latched, but the request was malformed: "
                                 f"reason must be a str of <= 256 chars; unknown {bad}")  # fmt: skip
            return {"estop_latched": True}
        if op == "stop_trial":
            return self._stop_trial(params)
        _reject_params(op, params)
        if op == "rearm":
            if self.trials.current is not None:
                raise TrialError("rearm refused: a trial is running")
            return {"rearmed": self.safety.rearm(), "estop_latched": self.safety.estop_latched}
        raise TrialError(f"unknown op {op!r}")

    # -- trials ---------------------------------------------------------------------------
    def _stop_trial(self, params: dict) -> dict:
        """Stop the running trial; with ``trial_id`` and/or ``started_ns``, only if it is that
        one. A stop sent late (a REST service restarted and stopping what it left running, after
        the device has moved on to a new trial) must not end a trial it was not meant for. The
        number alone is not enough: it restarts at 1 with the gateway, so a restarted gateway
        may run another trial of the same number; ``started_ns`` (the record's start, in the
        start's reply) names one record of one gateway process."""
        bad = _unknown_params(params, ("trial_id", "started_ns"))
        wanted, started = params.get("trial_id"), params.get("started_ns")
        if bad or not all(v is None or (type(v) is int and v >= 1) for v in (wanted, started)):
            raise TrialError(f"stop_trial: trial_id and started_ns must be ints >= 1 (or absent); "
                             f"unknown {bad}")  # fmt: skip
        current = self.trials.current
        if current is None or (wanted is not None and current.trial_id != wanted) \
                or (started is not None and current.started_ns != started):
            return {"trial_id": current.trial_id if current else 0, "stopped": False}
        log = self._end_trial("stopped")
        return {"trial_id": log.trial_id, "stopped": True}

    def _start_trial(self, params: TrialParams) -> dict:
        if self.trials.current is not None:
            raise TrialError(f"trial {self.trials.current.trial_id} is running; stop it first")
        if self.safety.estop_pending:
            raise TrialError("e-stop latched; rearm first")
        if self._faulted:
            raise TrialError("device fault; wait until the device answers again")
        task = self.make_task(params.task) if self.make_task else self.task
        self._prepare_device(task, params)
        self.task = task
        self.safety.clear_command()
        duration = params.duration_s or task.time_limit_s or 60.0
        # the trial's time starts at its first sample, read by this cycle after the prepare
        log = self.trials.start(params, self.rate_hz, duration, None, self.wall_ns())
        log.metrics["duration_s"] = duration
        self._trial_flags = (_TRIAL | (_ASSIST if params.assist else 0)
                             | (_REPRO if params.phase == "reproduction" else 0))  # fmt: skip
        self._completion = task.completion() if params.end_on_success else None
        self._checked_rows = 0
        self._event("trial_started", log)
        return {"trial_id": log.trial_id, "duration_s": duration, "task": params.task,
                "started_ns": log.started_ns}

    def _end_trial(self, reason: str):
        log = self.trials.current
        if log is None:
            return None
        metrics = {**self._evaluate(log), **assist_measures(log.view(), self.rate_hz,
                                                            recovery_s=self.safety.limits.reengage_time_s)}
        self.trials.finish(reason, metrics)
        self._flush()  # the trial's last samples reach the wire before its end event
        self._event("trial_ended", log)
        return log

    def _prepare_device(self, task, params) -> None:
        """``device.prepare``; a clock it restarts is re-based by the next read (``_read``)."""
        self.device.prepare(task, params)
        self._prepared = True
        self._last_device_t = None

    def _evaluate(self, log) -> dict:
        if self.task is None or log.n_rows < 2:
            return {}
        try:
            m = self.task.evaluate(log.trial_time_s(), log.position_m(), log.force_n())
        except (ValueError, IndexError, FloatingPointError) as exc:
            return {"evaluate_error": str(exc)}
        return _plain(asdict(m) if is_dataclass(m) else dict(m))

    def _event(self, event: str, log) -> None:
        self._event_seq += 1
        p = log.params
        # A trial's start is stamped with the instant its record holds: the learner names the
        # trial from it, and must get the same name when it fetches the record later.
        stamp = log.started_ns if event == "trial_started" else self.wall_ns()
        self.emit(SessionEvent(
            seq=self._event_seq, stamp_ns=stamp, event=event, session_id=p.session_id,
            trial_id=log.trial_id, task=p.task, person=p.person or "", phase=p.phase,
            assist=p.assist, metrics=log.metrics if event == "trial_ended" else {},
            params=_plain(p.as_dict()),
        ))  # fmt: skip

    def _fault(self, reason: str, detail: str, active: bool, now_s: float) -> None:
        self._fault_seq += 1
        if active:
            self.faults += 1
        self.emit(FaultEvent(self._fault_seq, self.wall_ns(), reason, detail, self.device_id,
                             now_s, active))  # fmt: skip

    # -- the cycle ------------------------------------------------------------------------
    def _read(self, now_s: float):
        """The device's reading and our (never decreasing) device time for it; None on a fault
        (a DeviceFault, or a device clock that stopped advancing or went back)."""
        try:
            r = self.device.read()
            t = float(r.time_s)
            last = self._last_device_t
            if last is None or t > last:
                self._last_device_t, self._device_advanced_s = t, now_s
            elif t < last or not math.isfinite(t):
                raise DeviceFault(f"device clock went back from {last} s to {t} s")
            elif now_s - self._device_advanced_s > self.device_stall_s:
                raise DeviceFault(f"device clock frozen at {t} s for "
                                  f"{(now_s - self._device_advanced_s) * 1e3:.0f} ms")  # fmt: skip
        except DeviceFault as exc:
            self._device_fault(exc, now_s)
            return None, 0.0
        if self._faulted:
            # Recovered (a reset simulator, a rebooted HD2 restarting its clock near 0): our
            # device time continues one period after the last sample, never going back.
            self._faulted = self._prepared = False
            self._time_offset_s = self._last_time_s + 1.0 / self.rate_hz - t
            self._fault("device", "device answering again", False, now_s)
        elif self._prepared:
            # First sample after a prepare: a clock that restarted (the stand-in's, at 0) is
            # re-based the same way; one that runs on (an HD2's) keeps its offset.
            self._prepared = False
            if self._time_offset_s + t <= self._last_time_s:
                self._time_offset_s = self._last_time_s + 1.0 / self.rate_hz - t
        dev_s = self._time_offset_s + t
        self._last_time_s = dev_s
        return r, dev_s

    def cycle(self, now_s: float | None = None, late: bool = False) -> None:
        """One 1 kHz cycle at gateway time ``now_s`` (default: ``clock()``). Never raises on bad
        commands or requests; a device fault zeroes the force (and sends the zero)."""
        if now_s is None:
            now_s = self.clock()
        # Requests first: an e-stop latches before anything else, and a start_trial's device
        # reset is read below, so the trial's first sample and force are after the reset.
        if not self.requests.empty() or self.safety.estop_pending:
            self._drain_requests()
        r, dev_s = self._read(now_s)
        if r is None:
            return
        pos, vel = r.position_m, r.velocity_m_s
        log = self.trials.current
        trial_id, trial_t, flags = 0, 0.0, 0
        assist_on = False
        if log is not None:
            if log.started_device_s is None:
                log.started_device_s = dev_s
            trial_id, trial_t = log.trial_id, dev_s - log.started_device_s
            assist_on, flags = log.params.assist, self._trial_flags
        task_f = self.task.render(pos, vel, trial_t) if self.task is not None else self._zero
        cmd = self.slot.take(now_s)
        if cmd is not None:
            flags |= self._accept(cmd, log, now_s)
        self.seq += 1
        out = self.safety.step(now_s, self.seq, task_f, vel, assist_on)
        flags |= out.flags | (_LATE if late else 0)
        try:
            self.device.apply_force(out.applied_force_n)
            self.device.step()
        except DeviceFault as exc:
            self._device_fault(exc, now_s)
            flags |= _FAULT
        if trial_id != self._batch_trial:
            self._flush()
            self._batch_trial = trial_id
        # The sample is packed once, in the record's layout (wire.state_batch.COLUMNS), for the
        # state batch; the trial record copies those bytes.
        at = self._batch_n * _ROW_SIZE
        _pack_row(self._batch, at, self.seq, dev_s, trial_t, *pos, *vel, *r.acceleration_m_s2,
                  *r.force_n, *out.applied_force_n, *out.assist_force_n, flags)  # fmt: skip
        if log is not None:
            log.append_packed(self._batch_view[at:at + _ROW_SIZE])
        self._batch_n += 1
        if self._batch_n >= (self.publish_every if log is not None else self.idle_publish_every):
            self._flush()
        changed = (flags ^ self._prev_flags) & 0b1111
        if changed:
            self._report_changes(flags, changed, dev_s)
        self._prev_flags = flags
        if log is not None:
            self._check_end(log, trial_t)

    def _flush(self) -> None:
        """Publish the samples packed since the last message (if any) as one StateBatch."""
        n = self._batch_n
        if not n:
            return
        self._batch_n = 0
        self.messages_published += 1
        self.states_published += n
        self.publish_state(encode_batch(self.messages_published, self.wall_ns(), self._batch_trial,
                                        n, bytes(self._batch_view[: n * _ROW_SIZE])))  # fmt: skip

    def _accept(self, cmd: ForceCommand, log, now_s: float) -> int:
        """Hand ``cmd`` to safety if it is meant for this device's running trial; else count
        the refusal and return the COMMAND_REFUSED flag."""
        if cmd.device_id != self.device_id:
            reason = "wrong_device"
        elif log is None:
            reason = "no_trial"
        elif cmd.trial_id != log.trial_id:
            reason = "wrong_trial"
        elif cmd.task != log.params.task:
            reason = "wrong_task"
        elif self.safety.set_command(cmd.force_n, cmd.state_seq, cmd.hold_s, now_s):
            return 0
        else:
            reason = "non_finite"
        self.refused[reason] += 1
        return _REFUSED

    def _report_changes(self, flags: int, changed: int, now_s: float) -> None:
        # watchdog and e-stop: both edges. Limits can toggle every cycle: rising edges only,
        # at most one report per reason per ``limit_report_interval_s`` (counters have the rest).
        for reason, bit in _WATCHED:
            if not changed & bit:
                continue
            active = bool(flags & bit)
            if bit & (_CLIP_OR_RATE):
                if not active or now_s - self._last_report.get(reason, -1e9) < 0.5:
                    continue
                self._last_report[reason] = now_s
            detail = self.safety.estop_reason if reason == "estop" else ""
            self._fault(reason, detail, active, now_s)

    def _check_end(self, log, trial_t: float) -> None:
        if trial_t >= log.duration_s:
            self._end_trial("timeout")
        elif self._completion is not None and log.n_rows % self.success_check_every == 0:
            # only the rows since the last check: the task's tracker carries the rest
            start, self._checked_rows = self._checked_rows, log.n_rows
            if self._completion.update(log.trial_time_s(start), log.position_m(start)):
                self._end_trial("success")

    def _device_fault(self, exc: Exception, now_s: float) -> None:
        """Zero force, sent now; one fault event per episode; end the trial; reset a simulator."""
        self.zero_force()
        self.safety.clear_command()
        if self._faulted:
            return
        self._faulted = True
        self.device_faults += 1
        self._fault("device", str(exc), True, self._last_time_s)
        self._end_trial("device_fault")
        self._last_device_t = None
        if self.task is not None:
            try:  # the stand-in starts over at the task's start, nobody holding
                self.device.prepare(self.task, None)
            except DeviceFault:
                pass

    def zero_force(self) -> None:
        """Command zero force and send it now (faults, shutdown, a dying loop). Never raises."""
        try:
            self.device.zero_force()
        except Exception:  # noqa: BLE001 - the last resort must not raise: nothing else would run
            pass

    def counters(self) -> dict[str, int]:
        """Cumulative counters for the status message."""
        s, c = self.safety, self.slot
        return {
            "states_published": self.states_published, "commands_received": c.received,
            "commands_applied": c.taken, "commands_superseded": c.superseded,
            "commands_out_of_order": c.out_of_order, "commands_stale": s.stale_cycles,
            "watchdog_trips": s.watchdog_trips, "force_clip_cycles": s.clip_cycles,
            "rate_limit_cycles": s.rate_cycles, "faults": self.faults,
        }  # fmt: skip

    def refusals(self) -> dict[str, int]:
        """Commands and requests refused by the loop, by reason (non-zero only)."""
        counts = dict(self.refused, foreign_sender=self.slot.foreign,
                      invalid_request=self.request_errors)  # fmt: skip
        return {k: v for k, v in counts.items() if v}


def _unknown_params(params: dict, known: tuple[str, ...]) -> list[str]:
    return sorted(str(k) for k in params if k not in known)


def _reject_params(op: str, params: dict) -> None:
    """Ops without parameters refuse any (a typo must not pass silently)."""
    if params:
        raise TrialError(f"{op} takes no parameters; got {_unknown_params(params, ())}")


def _plain(value: Any) -> Any:
    """numpy scalars/arrays and tuples to plain msgpack-able values; non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):
        return _plain(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
