"""The assist service: the Zenoh adapter around :class:`AssistController` for one device.

Hot path (zenoh's network thread, ``indirect=False`` callback — ZENOH_NOTES measured it best):
decode the state, one controller step, encode and publish the command, add the sample to the
trial's performance sums. Nothing else happens there: models are fetched, verified (the
learner's signature and the content id: :mod:`assist.model_intake`) and prepared on a worker
thread; session events arrive on their own (reliable) subscriber. Neither touches the
controller directly: both post to an inbox that the hot path drains at the start of a cycle, so
the controller is only ever mutated on the hot path's thread — a model swap or a trial start
takes effect exactly between two cycles, and a command's ``model_version`` and
``MODEL_SWAPPED`` flag always describe the model that computed it.

A model per task: a trial is assisted with exactly the last good model of its own task, or with
none (zero force flagged ``NO_MODEL``) — never with the model of another task, e.g. the one the
previous trial used. A model arriving for another task never touches the running trial; one
arriving for its task swaps in between two cycles. The hot path keeps its own record of the trial
the controller is set up for (``_run_trial``/``_run_task``) and answers only that trial's states:
a state of a trial whose start it has not applied yet (start event late or lost, an assist
started mid-trial while the device is being asked what the trial is) gets no command — its task,
hence its model, is unknown — and the device's watchdog keeps that assist at zero.

Every command names whom it is for (``device_id``, the state's ``trial_id``, the trial's
``task``), its sender (a random id drawn once per service instance) and how long the gateway
may hold it (``command_hold_s``).
"""

from __future__ import annotations

import logging
import math
import queue
import secrets
import threading
import time
from dataclasses import dataclass

import zenoh

from assist.adaptive_pid import AdaptivePidSettings
from assist.controller import AssistController, PreparedModel
from assist.model_intake import ModelRefused, check_announcement, check_blob
from assist.performance import TrialPerformance
from wire import qos
from wire.keys import Keys
from wire.messages import (
    CommandFlags,
    ControlRequest,
    DecodeCounters,
    ModelAnnouncement,
    ModelBlob,
    ServiceStatus,
    SessionEvent,
    TrialRecord,
    TrialSummary,
    encode,
    encode_command,
)
from wire.model_signing import ModelVerifier
from assist.arrival_delay import ArrivalDelay
from rehab.lifecycle import settle_heap
from wire.rpc import PeerUnavailable, RemoteError, answering, call, reply_bytes
from wire.state_batch import StateBatch

log = logging.getLogger("rehab.assist")

__all__ = ["ArrivalDelay", "AssistService", "AssistServiceSettings"]


@dataclass(frozen=True)
class AssistServiceSettings:
    """Per-service settings: the control law, and how long to wait for a model fetch."""

    pid: AdaptivePidSettings = AdaptivePidSettings()
    fetch_timeout_s: float = 5.0
    status_period_s: float = 0.5
    # A state that reaches us later than this (relative to the least-delayed state seen) is not
    # answered: the device's watchdog would refuse the command anyway (its max_state_lag is 20
    # samples at 1 kHz), and skipping it is what lets a backlog drain instead of growing.
    max_state_delay_s: float = 0.020
    # How long the gateway may hold one command (ForceCommand.hold_s, in (0, 1] s; the gateway
    # caps it with its own limit): three periods of the default 250 Hz state stream, so two
    # lost messages in a row cost nothing; + the gateway's 8 ms ramp is the 20 ms budget.
    command_hold_s: float = 0.012

    def __post_init__(self) -> None:
        if not (math.isfinite(self.command_hold_s) and 0.0 < self.command_hold_s <= 1.0):
            raise ValueError(f"command_hold_s must be in (0, 1] s; got {self.command_hold_s!r}")


class AssistService:
    """Closes the loop for one device; ``close()`` to stop (commands stop, the watchdog acts)."""

    def __init__(self, session, keys: Keys, settings: AssistServiceSettings | None = None,
                 instance: str | None = None, verifier: ModelVerifier | None = None,
                 link_session=None):  # fmt: skip
        """``verifier`` decides which signed models are used (``assist.model_intake.verifier_for``;
        None: unverified, for tests that hand models in directly). ``link_session``: a session
        connected straight to the gateway's listener (``wire.network.assist_link_settings``);
        the state subscriber and the command publisher are declared on it, everything else on
        ``session`` (through the router)."""
        self.session, self.keys = session, keys
        self.settings = settings or AssistServiceSettings()
        self.verifier = verifier or ModelVerifier.unverified()
        self._refusals_logged: set[str] = set()  # reasons already logged (a flood logs once)
        self.instance = instance or keys.device_id or "assist"
        pid = self.settings.pid
        from dataclasses import replace
        self._controllers = {
            "adaptive": AssistController(pid),
            "fixed": AssistController(replace(pid, adaptive=False)),
        }
        self.controller = self._controllers["adaptive"]
        # Who sends these commands: a random id per instance (a restarted assist draws a new one),
        # so the gateway can tell two publishers apart and never interleave their commands.
        self.sender = secrets.randbits(63)
        self._hold_s = float(self.settings.command_hold_s)
        self.counters = {"state": DecodeCounters(), "session": DecodeCounters(), "model": DecodeCounters(),
                         "performance": DecodeCounters()}
        self.stats = {"cycles": 0, "commands": 0, "zero_commands": 0, "commands_without_model": 0,
                      "model_swaps": 0, "models_rejected": 0, "late_states_skipped": 0, "idle_states": 0,
                      "unknown_trial_states": 0, "cycle_us_max": 0.0, "cycle_us_sum": 0.0}
        self._delay = ArrivalDelay(self.settings.max_state_delay_s)
        self.models: dict[str, PreparedModel] = {}  # task -> last good model
        # The trial as the session thread last set it up (start event or join) ...
        self._task = ""
        self._trial_id = 0
        # ... and as the hot path applied it: the trial the controller is set up for (0: none).
        self._run_trial = 0
        self._run_task = ""
        self._session_id = ""
        self._assist_on = False
        self._perf: TrialPerformance | None = None
        # Controller changes posted by other threads, applied by the hot path between two cycles.
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._asked: set[int] = set()  # device trial numbers already looked up (joined mid-way)
        self._flag_swap = False
        self._seq = 0
        self._summary_seq = 0  # TrialSummary.seq: this instance's summaries, counted
        self.last_summaries: list[TrialSummary] = []
        self._fetches: queue.Queue = queue.Queue()
        self._stop = threading.Event()

        loop_session = session if link_session is None else link_session
        self._cmd_pub = loop_session.declare_publisher(keys.command, **qos.COMMAND.kwargs())
        self._status_pub = session.declare_publisher(keys.assist_status, **qos.STATUS.kwargs())
        self._perf_pub = session.declare_publisher(keys.trial_summaries, **qos.SESSION.kwargs())
        self._declared = [
            session.declare_subscriber(keys.session, self._on_session),
            session.declare_subscriber(f"{keys.prefix}/models/*/current", self._on_announcement),
            session.declare_queryable(keys.trial_summaries, answering(self._on_performance_query)),
            session.liveliness().declare_token(keys.alive("assist", self.instance)),
            # A learner (re)appearing may hold a current model we could not fetch before.
            session.liveliness().declare_subscriber(keys.alive_any("learner"), self._on_learner_alive,
                                                    history=True),
        ]
        self._workers = [threading.Thread(target=self._fetch_loop, name="assist-models", daemon=True),
                         threading.Thread(target=self._status_loop, name="assist-status", daemon=True)]
        for worker in self._workers:
            worker.start()
        self._request_current_models()
        # Declared last: the loop starts only once everything it relies on exists.
        self._declared.append(loop_session.declare_subscriber(
            keys.state, zenoh.handlers.Callback(self._on_state, indirect=False)))

    # -- hot path ----------------------------------------------------------------------------
    def _on_state(self, sample) -> None:
        started = time.perf_counter()
        if not self._inbox.empty():
            self._apply_inbox()
        batch = self.counters["state"].try_decode(sample.payload.to_bytes(), StateBatch)
        if batch is None:
            self._publish(0, (0.0, 0.0, 0.0), CommandFlags.BAD_INPUT, 0, self._run_trial, self._run_task)
            return
        trial_id = batch.trial_id
        if trial_id == 0:
            # No trial on the device: nothing to assist, and the device ignores assist commands
            # outside trials — answering idle states would only cost CPU.
            self.stats["idle_states"] += batch.n
            return
        if trial_id != self._trial_id and trial_id not in self._asked:
            # A trial whose start we did not see (this service started, or restarted, mid-trial,
            # or its start event is late or lost): ask the device what it is, on the worker.
            self._asked.add(trial_id)
            self._fetches.put(("trial", trial_id))
        if trial_id != self._run_trial:
            # Not the trial the controller is set up for: its task, hence its model, is unknown
            # here (yet). No command — the device's watchdog keeps the assist at zero — rather
            # than one computed with whatever model the controller holds.
            self.stats["unknown_trial_states"] += batch.n
            return
        if self._delay.late(batch.stamp_ns, time.time_ns()):
            self.stats["late_states_skipped"] += batch.n
            return
        controller = self.controller
        perf = self._perf if trial_id == self._trial_id else None
        v = batch.values
        # Every sample goes through the controller (its integral and derivative see the 1 kHz
        # signal whatever the stream rate); one command answers the batch's last sample.
        out = controller.step_rows(trial_id, v, batch.n, perf)
        flags = int(out.flags)
        if self._flag_swap:
            flags |= CommandFlags.MODEL_SWAPPED
            self._flag_swap = False
        prepared = controller.model
        force = out.force_n
        self._publish(int(v[(batch.n - 1) * 22]), (float(force[0]), float(force[1]), float(force[2])),
                      flags, prepared.version if prepared else 0, trial_id, self._run_task)
        stats = self.stats
        stats["cycles"] += 1
        elapsed_us = (time.perf_counter() - started) * 1e6
        stats["cycle_us_sum"] += elapsed_us
        if elapsed_us > stats["cycle_us_max"]:
            stats["cycle_us_max"] = elapsed_us

    def _apply_inbox(self) -> None:
        """Apply the posted controller changes (hot path, between two cycles).

        The model a trial uses is looked up here, at the moment the change is applied, in
        ``self.models`` (the worker stores a good model there before it posts it): the latest
        good model of the trial's own task, or None. A swap is flagged (``_flag_swap``) on the
        first command computed with the new model — that cycle's state may turn out late or
        invalid and get no command of its own; a trial start clears the flag (its first model
        is not a swap).
        """
        while True:
            try:
                kind, item = self._inbox.get_nowait()
            except queue.Empty:
                return
            if kind == "model":
                # A new good model of task ``item``: only a running trial of that task takes it.
                if self._run_trial and item == self._run_task:
                    prepared = self.models.get(item)
                    if prepared is not None and prepared is not self.controller.model:
                        self.controller.set_model(prepared)
                        self._flag_swap = True
            elif kind == "trial_started":
                controller, trial_id, task, assist_on = item
                # Exactly this task's model, or none (zero force, NO_MODEL): never the one the
                # controller still holds from a trial of another task.
                controller.set_model(self.models.get(task))
                controller.start_trial(trial_id, assist_on)
                self.controller, self._run_trial, self._run_task = controller, trial_id, task
                self._flag_swap = False
            elif kind == "trial_ended":
                if item == self._run_trial:
                    self.controller.end_trial()
                    self._run_trial, self._run_task = 0, ""

    def _publish(self, state_seq: int, force, flags: int, model_version: int, trial_id: int, task: str) -> None:
        self._seq += 1  # one per command sent: a gap at the receiver is a lost command
        self._cmd_pub.put(encode_command(self._seq, time.time_ns(), state_seq, force, flags, model_version,
                                         self.keys.device_id, trial_id, task, self.sender, self._hold_s))
        stats = self.stats
        stats["commands"] += 1
        if force == (0.0, 0.0, 0.0):
            stats["zero_commands"] += 1
        if not model_version:
            stats["commands_without_model"] += 1

    # -- session -----------------------------------------------------------------------------
    def _on_session(self, sample) -> None:
        event = self.counters["session"].try_decode(sample.payload.to_bytes(), SessionEvent)
        if event is None:
            return
        if event.event == "trial_started":
            self._begin_trial(event.task, event.trial_id, event.session_id, bool(event.assist),
                              str(event.params.get("controller", "adaptive")))
        elif event.event == "trial_ended" and event.trial_id == self._trial_id:
            perf, self._perf = self._perf, None
            self._inbox.put(("trial_ended", event.trial_id))
            if perf is not None:
                self._publish_summary(event, perf)

    def _begin_trial(self, task: str, trial_id: int, session_id: str, assist_on: bool, mode: str) -> None:
        """Set up a trial (from its start event, or joined mid-way); the hot path applies it."""
        controller = self._controllers.get(mode, self._controllers["adaptive"])
        self._task, self._trial_id, self._session_id = task, trial_id, session_id
        self._assist_on = assist_on
        if task not in self.models:
            self._fetches.put(("current", task))
        self._perf = TrialPerformance(self.settings.pid.band_sigmas)
        # The hot path takes the task's model when it applies the start (see _apply_inbox).
        self._inbox.put(("trial_started", (controller, trial_id, task, assist_on)))

    def _publish_summary(self, event: SessionEvent, perf: TrialPerformance) -> None:
        prepared = self.controller.model
        self._summary_seq += 1
        summary = TrialSummary(
            self._summary_seq, time.time_ns(), self.instance, trial_id=event.trial_id,
            session_id=event.session_id, task=event.task, assist=self._assist_on,
            controller="fixed" if self.controller is self._controllers["fixed"] else "adaptive",
            model_version=prepared.version if prepared else 0,
            model_id=prepared.model_id if prepared else "", **perf.summary())
        self.last_summaries = (self.last_summaries + [summary])[-50:]
        self._perf_pub.put(encode(summary))

    def _on_performance_query(self, query) -> None:
        """Reply with the kept per-trial summaries (``?trial_id=N`` for one); bad requests are counted."""
        counters = self.counters["performance"]
        payload = query.payload
        if payload is not None and len(payload.to_bytes()) > 0:
            # The query takes no payload; an empty one or a ControlRequest is tolerated.
            if counters.try_decode(payload.to_bytes(), ControlRequest) is None:
                self._reply_error(query, f"invalid request: {counters.last_error}")
                return
        wanted = str(query.parameters.get("trial_id") or "") if query.parameters else ""
        if wanted and not wanted.isdigit():
            counters.reject("invalid_value", f"trial_id={wanted!r} is not a positive integer")
            self._reply_error(query, f"trial_id={wanted!r} is not a positive integer")
            return
        counters.accepted += 1
        for summary in list(self.last_summaries):
            if not wanted or str(summary.trial_id) == wanted:
                query.reply(query.key_expr, encode(summary))

    @staticmethod
    def _reply_error(query, error: str) -> None:
        try:
            query.reply(query.key_expr, reply_bytes("performance", ok=False, error=error))
        except zenoh.ZError as exc:
            log.warning("performance reply failed: %s", exc)

    # -- models ------------------------------------------------------------------------------
    def _request_current_models(self) -> None:
        self._fetches.put(("current", "*"))

    def _on_learner_alive(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._request_current_models()

    def _on_announcement(self, sample) -> None:
        ann = self.counters["model"].try_decode(sample.payload.to_bytes(), ModelAnnouncement)
        if ann is not None:
            self._fetches.put(("announcement", ann))

    def _fetch_loop(self) -> None:
        while not self._stop.is_set():
            try:
                kind, item = self._fetches.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                if kind == "trial":
                    self._join_trial(item)
                elif kind == "current":
                    self._fetch_current(item)
                else:
                    self._load(item)
            except Exception as exc:  # a failed fetch must never stop the worker
                log.warning("model fetch failed: %s", exc)

    def _fetch_current(self, task: str) -> None:
        """Ask the learner for the current model of ``task`` ('*': every task) and load it."""
        for reply in self.session.get(f"{self.keys.prefix}/models/{task}/current", timeout=self.settings.fetch_timeout_s):
            if reply.ok is not None:
                ann = self.counters["model"].try_decode(reply.ok.payload.to_bytes(), ModelAnnouncement)
                if ann is not None:
                    self._load(ann)

    def _join_trial(self, trial_id: int) -> None:
        """Join a running trial we missed the start of: its task and assist flag come from the
        device's own record of it (worker thread); the rest is the normal trial start."""
        if trial_id == self._trial_id:
            return
        record = call(self.session, self.keys.trial(trial_id), "get", {}, self.settings.fetch_timeout_s,
                      payload_type=TrialRecord)
        if record.complete or trial_id == self._trial_id:
            return  # it ended meanwhile, or its start event arrived after all
        if record.task not in self.models:
            self._fetch_current(record.task)
        log.info("joining trial %s (%s, assist %s) already in progress", trial_id, record.task, record.assist)
        self._begin_trial(record.task, trial_id, record.session_id, record.assist, "adaptive")

    def _load(self, ann: ModelAnnouncement) -> None:
        """Verify, fetch, verify again and prepare an announced version (worker thread); any
        refusal is counted by reason and the task keeps its last good model."""
        try:
            # Verified first, even for the version already held: a forged announcement is
            # counted, and never makes us fetch anything.
            key = check_announcement(ann, self.verifier, self.keys)
            current = self.models.get(ann.task)
            if current is not None and current.model_id == ann.model_id:
                return
            try:
                blob: ModelBlob = call(self.session, key, "get", {}, self.settings.fetch_timeout_s,
                                       payload_type=ModelBlob)  # fmt: skip
            except (PeerUnavailable, RemoteError) as exc:
                raise ModelRefused("unavailable", str(exc)) from None
            package = check_blob(ann, blob, self.verifier)
            prepared = PreparedModel(package.load_model(), tuple(package.axes), package.stiffness_n_m,
                                     package.damping_n_s_m, version=ann.version, model_id=ann.model_id)
            # Warm the prediction path once so the first real cycle pays no first-call costs.
            zeros = [0.0] * len(prepared.axes)
            prepared.reference(zeros, 0.0, by_time=False)
            prepared.reference(zeros, 0.0, by_time=True)
        except ModelRefused as exc:
            self._refuse(ann, exc.reason, exc.detail)
            return
        except Exception as exc:  # noqa: BLE001 - whatever is wrong with a new model, keep the last good one
            # ValueError (model, axes), ZError, anything a corrupt model makes its decoder raise.
            self._refuse(ann, "bad_model", f"{type(exc).__name__}: {exc}")
            return
        self._accept_model(ann.task, prepared)

    def _refuse(self, ann: ModelAnnouncement, reason: str, detail: str) -> None:
        """Count a refused version (``rejected.model.<reason>`` and ``models_rejected`` in the
        status); log each reason once, so a forger's flood cannot flood the log."""
        self.counters["model"].reject(reason, detail)
        self.stats["models_rejected"] += 1
        level = logging.DEBUG if reason in self._refusals_logged else logging.WARNING
        self._refusals_logged.add(reason)
        log.log(level, "model %s v%s of %r refused (%s); keeping the last good one: %s (further '%s' "
                "refusals are counted in the status, not logged)", ann.model_id[:12], ann.version, ann.task,
                reason, detail, reason)  # fmt: skip

    def _accept_model(self, task: str, prepared: PreparedModel) -> None:
        """Keep a verified model as ``task``'s last good one; a running trial of ``task`` swaps
        to it between two cycles, a trial of any other task never sees it."""
        self.models[task] = prepared  # stored before it is posted: the hot path reads it here
        self.stats["model_swaps"] += 1
        self._inbox.put(("model", task))
        # The compiled model is meant to stay: out of the full GC passes (rehab.lifecycle). Its
        # predecessor's objects, if frozen, stay allocated — a model's few, once per promotion.
        settle_heap(f"model {prepared.version} of {task!r} installed")

    # -- status ------------------------------------------------------------------------------
    def status_counters(self) -> dict:
        stats = dict(self.stats)
        cycles = max(stats["cycles"], 1)
        stats["cycle_us_mean"] = stats.pop("cycle_us_sum") / cycles
        prepared = self.controller.model if self._run_trial else None
        return {**stats, "trial_id": self._trial_id, "task": self._task,
                "assisting": {"trial_id": self._run_trial, "task": self._run_task,
                              "model_version": prepared.version if prepared else 0},
                "models": {t: {"version": m.version, "model_id": m.model_id} for t, m in list(self.models.items())},
                "model_verification": self.verifier.description,
                "rejected": {k: c.snapshot() for k, c in self.counters.items()}}

    def _status_loop(self) -> None:
        seq = 0
        while not self._stop.wait(self.settings.status_period_s):
            seq += 1
            try:
                self._status_pub.put(encode(ServiceStatus(seq, time.time_ns(), "assist", self.instance,
                                                          self.status_counters())))
            except Exception as exc:  # noqa: BLE001 - one failed report must not end the reports
                if self._stop.is_set():
                    return
                log.warning("status not published: %s", exc)

    def close(self) -> None:
        self._stop.set()
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                pass
