"""The assist service: the Zenoh adapter around :class:`AssistController` for one device.

It wires the jobs, each in a module of its own, to the bus:

- :mod:`assist.hot_path` — each state message: one controller step, one command (zenoh's network
  thread); the only place the controller is mutated, between two cycles.
- :mod:`assist.model_fetch` — each task's current model fetched, verified and prepared (the
  worker thread).
- :mod:`assist.trial_join` — a trial whose start was not seen looked up on the device (worker).
- :mod:`assist.summaries` — a TrialSummary when a trial ends, served to queries.
- :mod:`assist.status` — the ServiceStatus, ~2 Hz (its own thread).

Session events arrive here, on their own (reliable) subscriber, and are posted to the hot path.

A model per task: a trial is assisted with exactly the last good model of its own task, or with
none (zero force flagged ``NO_MODEL``) — never with the model of another task, e.g. the one the
previous trial used. A model arriving for another task never touches the running trial; one
arriving for its task swaps in between two cycles.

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
from dataclasses import dataclass, replace

import zenoh

from assist.adaptive_pid import AdaptivePidSettings
from assist.arrival_delay import ArrivalDelay
from assist.controller import AssistController
from assist.hot_path import NO_TRIAL, AssistedTrial, CommandLoop
from assist.model_fetch import ModelFetcher
from assist.performance import TrialPerformance
from assist.status import publish_status, status_counters
from assist.summaries import SummaryPublisher
from assist.trial_join import TrialJoin
from wire import qos
from wire.keys import Keys
from wire.messages import DecodeCounters, SessionEvent
from wire.model_signing import ModelVerifier
from wire.rpc import answering
from wire.tasks import ADAPTIVE_CONTROLLER, CONTROLLERS, DEFAULT_CONTROLLER, FIXED_GAIN_CONTROLLER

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


def _controllers(pid: AdaptivePidSettings) -> dict[str, AssistController]:
    """One controller per law a trial may ask for (``wire.tasks.CONTROLLERS``): the adaptive law
    runs ``pid`` as given (``rehab assist --fixed-gains`` fixes its gains too), the fixed-gain
    law the same PID with its gains held."""
    laws = {ADAPTIVE_CONTROLLER: pid, FIXED_GAIN_CONTROLLER: replace(pid, adaptive=False)}
    return {name: AssistController(laws[name]) for name in CONTROLLERS}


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
        self.instance = instance or keys.device_id or "assist"
        self._controllers = _controllers(self.settings.pid)
        self.counters = {"state": DecodeCounters(), "session": DecodeCounters(), "model": DecodeCounters(),
                         "performance": DecodeCounters()}
        self.stats = {"cycles": 0, "commands": 0, "zero_commands": 0, "commands_without_model": 0,
                      "model_swaps": 0, "models_rejected": 0, "late_states_skipped": 0, "idle_states": 0,
                      "unknown_trial_states": 0, "cycle_us_max": 0.0, "cycle_us_sum": 0.0}
        # The trial set up last (its start event, or a join mid-way): the hot path gets the same
        # object (assist.hot_path.AssistedTrial); NO_TRIAL before the first.
        self.trial: AssistedTrial = NO_TRIAL
        # Jobs for the worker thread: ("current", task | "*"), ("announcement", ann), ("trial", id).
        self._fetches: queue.Queue = queue.Queue()
        self._stop = threading.Event()

        loop_session = session if link_session is None else link_session
        command_pub = loop_session.declare_publisher(keys.command, **qos.COMMAND.kwargs())
        status_pub = session.declare_publisher(keys.assist_status, **qos.STATUS.kwargs())
        summary_pub = session.declare_publisher(keys.trial_summaries, **qos.SESSION.kwargs())
        self.fetcher = ModelFetcher(session, keys, verifier or ModelVerifier.unverified(),
                                    self.settings.fetch_timeout_s, self.counters["model"], self.stats,
                                    on_accepted=self._on_model_accepted)  # fmt: skip
        self.models = self.fetcher.models
        # Who sends these commands: a random id per instance (a restarted assist draws a new one),
        # so the gateway can tell two publishers apart and never interleave their commands.
        self.sender = secrets.randbits(63)
        self.loop = CommandLoop(command_pub, keys.device_id, self.models,
                                ArrivalDelay(self.settings.max_state_delay_s), self.counters["state"],
                                self.stats, self.sender, float(self.settings.command_hold_s),
                                ask_device=lambda trial_id: self._fetches.put(("trial", trial_id)))  # fmt: skip
        self.joiner = TrialJoin(session, keys, self.settings.fetch_timeout_s, lambda: self.trial.trial_id,
                                self.fetcher, self._begin_trial)  # fmt: skip
        self.summaries = SummaryPublisher(summary_pub, self.instance, self.counters["performance"])
        self._declared = [
            session.declare_subscriber(keys.session, self._on_session),
            session.declare_subscriber(keys.all_current_models, self._on_announcement),
            session.declare_queryable(keys.trial_summaries, answering(self.summaries.on_query)),
            session.liveliness().declare_token(keys.alive("assist", self.instance)),
            # A learner (re)appearing may hold a current model we could not fetch before.
            session.liveliness().declare_subscriber(keys.alive_any("learner"), self._on_learner_alive,
                                                    history=True),
        ]
        status = (status_pub, self.instance, self.status_counters, self.settings.status_period_s, self._stop)
        self._workers = [threading.Thread(target=self._fetch_loop, name="assist-models", daemon=True),
                         threading.Thread(target=publish_status, args=status, name="assist-status", daemon=True)]
        for worker in self._workers:
            worker.start()
        self._request_current_models()
        # Declared last: the loop starts only once everything it relies on exists.
        self._declared.append(loop_session.declare_subscriber(
            keys.state, zenoh.handlers.Callback(self.loop.on_state, indirect=False)))

    @property
    def verifier(self) -> ModelVerifier:
        return self.fetcher.verifier

    # -- session -----------------------------------------------------------------------------
    def _on_session(self, sample) -> None:
        event = self.counters["session"].try_decode(sample.payload.to_bytes(), SessionEvent)
        if event is None:
            return
        if event.event == "trial_started":
            self._begin_trial(event.task, event.trial_id, event.session_id, bool(event.assist),
                              str(event.params.get("controller", DEFAULT_CONTROLLER)))
        elif event.event == "trial_ended" and event.trial_id == self.trial.trial_id:
            trial = self.trial
            perf, trial.perf = trial.perf, None  # the hot path stops feeding it
            # The model the hot path ran the trial with (its end is not applied yet); none if it
            # never applied the trial's start (no state came: no command was computed).
            prepared = trial.controller.model if self.loop.running is trial else None
            self.loop.post_trial_ended(event.trial_id)
            if perf is not None:
                self.summaries.publish(event, trial, perf, prepared)

    def _begin_trial(self, task: str, trial_id: int, session_id: str, assist_on: bool, law: str) -> None:
        """Set up a trial (from its start event, or joined mid-way); the hot path applies it."""
        law = law if law in self._controllers else DEFAULT_CONTROLLER
        if task not in self.models:
            self._fetches.put(("current", task))
        trial = AssistedTrial(trial_id, task, session_id, assist_on, law, self._controllers[law],
                              TrialPerformance(self.settings.pid.band_sigmas))  # fmt: skip
        self.trial = trial
        # The hot path takes the task's model when it applies the start (CommandLoop._apply_inbox).
        self.loop.post_trial_started(trial)

    # -- models ------------------------------------------------------------------------------
    def _request_current_models(self) -> None:
        self._fetches.put(("current", "*"))

    def _on_learner_alive(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._request_current_models()

    def _on_announcement(self, sample) -> None:
        ann = self.fetcher.announcement(sample.payload.to_bytes())
        if ann is not None:
            self._fetches.put(("announcement", ann))

    def _on_model_accepted(self, task: str) -> None:
        self.loop.post_model(task)

    def _fetch_loop(self) -> None:
        while not self._stop.is_set():
            try:
                kind, item = self._fetches.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                if kind == "trial":
                    self.joiner.join(item)
                elif kind == "current":
                    self.fetcher.fetch_current(item)
                else:
                    self.fetcher.load(item)
            except Exception as exc:  # a failed fetch must never stop the worker
                log.warning("model fetch failed: %s", exc)

    # -- status ------------------------------------------------------------------------------
    def status_counters(self) -> dict:
        return status_counters(self.stats, self.trial, self.loop, self.models, self.verifier.description,
                               self.counters)  # fmt: skip

    def close(self) -> None:
        self._stop.set()
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                pass
