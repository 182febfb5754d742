"""The assist's hot path: a state message in, one controller step over its samples, one command out.

It runs on zenoh's network thread (an ``indirect=False`` callback — ZENOH_NOTES measured it
best) and does nothing else: models are fetched and prepared on a worker thread, session events
arrive on their own subscriber. Neither touches the controller directly: both post to an inbox
that :meth:`CommandLoop.on_state` drains at the start of a cycle, so the controller is only ever
mutated on this thread — a model swap or a trial start takes effect exactly between two cycles,
and a command's ``model_version`` and ``MODEL_SWAPPED`` flag always describe the model that
computed it.

The loop keeps its own record of the trial the controller is set up for (``run_trial`` /
``run_task``) and answers only that trial's states: a state of a trial whose start it has not
applied yet (start event late or lost, an assist started mid-trial while the device is being
asked what the trial is) gets no command — its task, hence its model, is unknown — and the
device's watchdog keeps that assist at zero.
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

__all__ = ["CommandLoop", "SessionTrial"]

@dataclass
class SessionTrial:
    """The trial as the session thread last set it up (its start event, or a join mid-way): what
    the summary of its end reports, and whose states feed ``perf``. The hot path's own record of
    the trial it applied is :attr:`CommandLoop.run_trial`."""

    task: str = ""
    trial_id: int = 0
    session_id: str = ""
    assist_on: bool = False
    perf: TrialPerformance | None = None


class CommandLoop:
    """One device's commands: ``on_state`` per state message; the ``post_*`` methods (any thread)
    queue a controller change that the next cycle applies first."""

    def __init__(self, publisher, device_id: str, controller: AssistController,
                 models: Mapping[str, PreparedModel], trial: SessionTrial, delay: ArrivalDelay,
                 counters: DecodeCounters, stats: dict, sender: int, hold_s: float,
                 ask_device: Callable[[int], None]) -> None:  # fmt: skip
        """``models``: each task's last good model (the model worker stores one before it posts
        it); ``ask_device(trial_id)``: look up a trial whose start was not seen (not on this
        thread); ``stats``: the service's counters, of which this loop keeps the cycle's."""
        self._publisher, self._device_id = publisher, device_id
        self.controller = controller
        self._models, self._trial, self._delay = models, trial, delay
        self._counters, self._stats = counters, stats
        self._sender, self._hold_s = sender, hold_s
        self._ask_device = ask_device
        # The trial the controller is set up for (0: none), as this thread applied it.
        self.run_trial = 0
        self.run_task = ""
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._asked: set[int] = set()  # device trial numbers already looked up (joined mid-way)
        self._flag_swap = False
        self._seq = 0

    # -- posted by other threads ---------------------------------------------------------------
    def post_model(self, task: str) -> None:
        """A new good model of ``task`` is in ``models``: a running trial of ``task`` takes it."""
        self._inbox.put(("model", task))

    def post_trial_started(self, controller: AssistController, trial_id: int, task: str, assist_on: bool) -> None:
        self._inbox.put(("trial_started", (controller, trial_id, task, assist_on)))

    def post_trial_ended(self, trial_id: int) -> None:
        self._inbox.put(("trial_ended", trial_id))

    # -- the cycle -----------------------------------------------------------------------------
    def on_state(self, sample) -> None:
        started = time.perf_counter()
        if not self._inbox.empty():
            self._apply_inbox()
        batch = self._counters.try_decode(sample.payload.to_bytes(), StateBatch)
        if batch is None:
            self._publish(0, (0.0, 0.0, 0.0), CommandFlags.BAD_INPUT, 0, self.run_trial, self.run_task)
            return
        trial_id = batch.trial_id
        if trial_id == 0:
            # No trial on the device: nothing to assist, and the device ignores assist commands
            # outside trials — answering idle states would only cost CPU.
            self._stats["idle_states"] += batch.n
            return
        if trial_id != self._trial.trial_id and trial_id not in self._asked:
            # A trial whose start we did not see (this service started, or restarted, mid-trial,
            # or its start event is late or lost): ask the device what it is, on the worker.
            self._asked.add(trial_id)
            self._ask_device(trial_id)
        if trial_id != self.run_trial:
            # Not the trial the controller is set up for: its task, hence its model, is unknown
            # here (yet). No command — the device's watchdog keeps the assist at zero — rather
            # than one computed with whatever model the controller holds.
            self._stats["unknown_trial_states"] += batch.n
            return
        if self._delay.late(batch.stamp_ns, time.time_ns()):
            self._stats["late_states_skipped"] += batch.n
            return
        controller = self.controller
        perf = self._trial.perf if trial_id == self._trial.trial_id else None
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
                      prepared.version if prepared else 0, trial_id, self.run_task)  # fmt: skip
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
            if kind == "model":
                # A new good model of task ``item``: only a running trial of that task takes it.
                if self.run_trial and item == self.run_task:
                    prepared = self._models.get(item)
                    if prepared is not None and prepared is not self.controller.model:
                        self.controller.set_model(prepared)
                        self._flag_swap = True
            elif kind == "trial_started":
                controller, trial_id, task, assist_on = item
                # Exactly this task's model, or none (zero force, NO_MODEL): never the one the
                # controller still holds from a trial of another task.
                controller.set_model(self._models.get(task))
                controller.start_trial(trial_id, assist_on)
                self.controller, self.run_trial, self.run_task = controller, trial_id, task
                self._flag_swap = False
            elif kind == "trial_ended":
                if item == self.run_trial:
                    self.controller.end_trial()
                    self.run_trial, self.run_task = 0, ""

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
