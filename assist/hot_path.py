"""The assist's hot path: a state message in, one controller step over its samples, one command out.

It runs on zenoh's network thread (an ``indirect=False`` callback — ZENOH_NOTES measured it
best) and does nothing else: models are fetched and prepared on a worker thread, session events
arrive on their own subscriber. Neither touches the controller directly: both post to an inbox
that :meth:`CommandLoop.on_state` drains at the start of a cycle, so the controller is only ever
mutated on this thread — a model swap or a trial start takes effect exactly between two cycles,
and a command's ``model_version`` and ``MODEL_SWAPPED`` flag always describe the model that
computed it.

A trial is one :class:`AssistedTrial`, made once when the trial is set up (its start event, or
a join mid-way) and never copied: the session side holds the latest one it set up
(``AssistService.trial``), this loop the one it applied (:attr:`CommandLoop.running`), and both
are the same object once the start is applied. The loop answers only that trial's states: a
state of a trial whose start it has not applied yet (start event late or lost, an assist started
mid-trial while the device is being asked what the trial is) gets no command — its task, hence
its model, is unknown — and the device's watchdog keeps that assist at zero.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass
from typing import Callable, Mapping

from assist.arrival_delay import ArrivalDelay
from assist.controller import AssistController, PreparedModel
from assist.performance import TrialPerformance
from wire.messages import CommandFlags, DecodeCounters, encode_command
from wire.state_batch import StateBatch

__all__ = ["AssistedTrial", "CommandLoop", "NO_TRIAL"]


@dataclass(eq=False)
class AssistedTrial:
    """One trial as this assist runs it: the one record of it (see the module docstring).

    Its fields are set once, when it is made; only ``perf`` changes: the hot path feeds it the
    trial's states, and the session side takes it (sets it None) when the trial ends, so the
    hot path stops feeding it before its summary is computed.
    """

    trial_id: int = 0  # the device's trial number (0: no trial)
    task: str = ""
    session_id: str = ""
    assist_on: bool = False
    law: str = ""  # the name of the control law (wire.tasks.CONTROLLERS) ...
    controller: AssistController | None = None  # ... and the controller that runs it
    perf: TrialPerformance | None = None


#: No trial set up (yet), or the last one ended.
NO_TRIAL = AssistedTrial()


class CommandLoop:
    """One device's commands: ``on_state`` per state message; the ``post_*`` methods (any thread)
    queue a controller change that the next cycle applies first."""

    def __init__(self, publisher, device_id: str, models: Mapping[str, PreparedModel], delay: ArrivalDelay,
                 counters: DecodeCounters, stats: dict, sender: int, hold_s: float,
                 ask_device: Callable[[int], None]) -> None:  # fmt: skip
        """``models``: each task's last good model (the model worker stores one before it posts
        it); ``ask_device(trial_id)``: look up a trial whose start was not seen (not on this
        thread); ``stats``: the service's counters, of which this loop keeps the cycle's."""
        self._publisher, self._device_id = publisher, device_id
        self._models, self._delay = models, delay
        self._counters, self._stats = counters, stats
        self._sender, self._hold_s = sender, hold_s
        self._ask_device = ask_device
        # The trial this thread applied last (NO_TRIAL: none, or it ended): whose states it answers.
        self.running: AssistedTrial = NO_TRIAL
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        # Device trial numbers not to ask the device about: started here, or already looked up.
        self._asked: set[int] = set()
        self._flag_swap = False
        self._seq = 0

    # -- posted by other threads ---------------------------------------------------------------
    def post_model(self, task: str) -> None:
        """A new good model of ``task`` is in ``models``: a running trial of ``task`` takes it."""
        self._inbox.put(("model", task))

    def post_trial_started(self, trial: AssistedTrial) -> None:
        """``trial`` is set up: the next cycle runs it (with its task's model, or none)."""
        self._inbox.put(("trial_started", trial))

    def post_trial_ended(self, trial_id: int) -> None:
        self._inbox.put(("trial_ended", trial_id))

    # -- the cycle -----------------------------------------------------------------------------
    def on_state(self, sample) -> None:
        started = time.perf_counter()
        if not self._inbox.empty():
            self._apply_inbox()
        batch = self._counters.try_decode(sample.payload.to_bytes(), StateBatch)
        running = self.running
        if batch is None:
            self._publish(0, (0.0, 0.0, 0.0), CommandFlags.BAD_INPUT, 0, running.trial_id, running.task)
            return
        trial_id = batch.trial_id
        if trial_id == 0:
            # No trial on the device: nothing to assist, and the device ignores assist commands
            # outside trials — answering idle states would only cost CPU.
            self._stats["idle_states"] += batch.n
            return
        if trial_id != running.trial_id and trial_id not in self._asked:
            # A trial whose start we did not see (this service started, or restarted, mid-trial,
            # or its start event is late or lost): ask the device what it is, on the worker.
            self._asked.add(trial_id)
            self._ask_device(trial_id)
        if trial_id != running.trial_id:
            # Not the trial the controller is set up for: its task, hence its model, is unknown
            # here (yet). No command — the device's watchdog keeps the assist at zero — rather
            # than one computed with whatever model the controller holds.
            self._stats["unknown_trial_states"] += batch.n
            return
        if self._delay.late(batch.stamp_ns, time.time_ns()):
            self._stats["late_states_skipped"] += batch.n
            return
        controller = running.controller
        perf = running.perf  # None once the session side has taken it (the trial ended)
        # Every sample goes through the controller (its integral and derivative see the 1 kHz
        # signal whatever the stream rate); one command answers the batch's last sample.
        out = controller.step_rows(trial_id, batch.values, batch.n, perf)
        flags = int(out.flags)
        if self._flag_swap:
            flags |= CommandFlags.MODEL_SWAPPED
            self._flag_swap = False
        prepared = controller.model
        force = out.force_n
        self._publish(batch.last_seq, (float(force[0]), float(force[1]), float(force[2])), flags,
                      prepared.version if prepared else 0, trial_id, running.task)  # fmt: skip
        stats = self._stats
        stats["cycles"] += 1
        elapsed_us = (time.perf_counter() - started) * 1e6
        stats["cycle_us_sum"] += elapsed_us
        if elapsed_us > stats["cycle_us_max"]:
            stats["cycle_us_max"] = elapsed_us

    def _apply_inbox(self) -> None:
        """Apply the posted controller changes (hot path, between two cycles).

        The model a trial uses is looked up here, at the moment the change is applied, in
        ``models``: the latest good model of the trial's own task, or None. A swap is flagged
        (``_flag_swap``) on the first command computed with the new model — that cycle's state
        may turn out late or invalid and get no command of its own; a trial start clears the
        flag (its first model is not a swap).
        """
        while True:
            try:
                kind, item = self._inbox.get_nowait()
            except queue.Empty:
                return
            running = self.running
            if kind == "model":
                # A new good model of task ``item``: only a running trial of that task takes it.
                if running.trial_id and item == running.task:
                    prepared = self._models.get(item)
                    if prepared is not None and prepared is not running.controller.model:
                        running.controller.set_model(prepared)
                        self._flag_swap = True
            elif kind == "trial_started":
                trial: AssistedTrial = item
                # Exactly this task's model, or none (zero force, NO_MODEL): never the one the
                # controller still holds from a trial of another task.
                trial.controller.set_model(self._models.get(trial.task))
                trial.controller.start_trial(trial.trial_id, trial.assist_on)
                self.running = trial
                self._asked.add(trial.trial_id)  # its start was seen: nothing to ask the device
                self._flag_swap = False
            elif kind == "trial_ended":
                if item == running.trial_id:
                    running.controller.end_trial()
                    self.running = NO_TRIAL

    def _publish(self, state_seq: int, force, flags: int, model_version: int, trial_id: int, task: str) -> None:
        self._seq += 1  # one per command sent: a gap at the receiver is a lost command
        self._publisher.put(encode_command(self._seq, time.time_ns(), state_seq, force, flags, model_version,
                                           self._device_id, trial_id, task, self._sender, self._hold_s))
        stats = self._stats
        stats["commands"] += 1
        if force == (0.0, 0.0, 0.0):
            stats["zero_commands"] += 1
        if not model_version:
            stats["commands_without_model"] += 1
