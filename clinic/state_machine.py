"""The session state machine and the trial rules, as pure functions (no I/O, no clock).

States::

    created ──start_demonstration──▶ demonstrating ──train──▶ training ──training_succeeded──▶ trained
       │                                  ▲                      │                              │
       │                                  └──training_failed─────┘                              │
       └──────────────adopt_model (use an existing version)──────────────────────────────────▶ │
                                                                                                ▼
                                     completed ◀──complete── reproducing ◀──start_reproduction──┘
                                                                  (trained ──complete──▶ completed too)

    aborted ◀──abort── any non-terminal state

``training`` is a state of its own (the brief listed created → demonstrating → trained → ...):
while the learner fits, no demonstration may be added to the set being fitted, and a failed fit
has somewhere clear to return to (``demonstrating``, with the learner's reason kept).

Every refusal raises :class:`TransitionError` whose ``reason`` is a sentence for a clinician;
the REST layer turns it into ``409 Conflict``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum

__all__ = [
    "SessionState",
    "SessionEvent",
    "TrialKind",
    "TrialStatus",
    "TransitionError",
    "TRANSITIONS",
    "TERMINAL_STATES",
    "next_state",
    "TrialSummary",
    "check_start_demonstration",
    "check_start_reproduction",
    "check_train",
    "check_complete",
    "StatusSample",
    "DeviceHistory",
    "Reconciliation",
    "reconcile_trial",
    "gateway_restarted",
]


class SessionState(StrEnum):
    CREATED = "created"
    DEMONSTRATING = "demonstrating"
    TRAINING = "training"
    TRAINED = "trained"
    REPRODUCING = "reproducing"
    COMPLETED = "completed"
    ABORTED = "aborted"


class SessionEvent(StrEnum):
    START_DEMONSTRATION = "start_demonstration"
    TRAIN = "train"
    TRAINING_SUCCEEDED = "training_succeeded"
    TRAINING_FAILED = "training_failed"
    ADOPT_MODEL = "adopt_model"
    START_REPRODUCTION = "start_reproduction"
    COMPLETE = "complete"
    ABORT = "abort"


class TrialKind(StrEnum):
    DEMONSTRATION = "demonstration"
    REPRODUCTION = "reproduction"


class TrialStatus(StrEnum):
    RUNNING = "running"
    FINISHED = "finished"  # ended normally; metrics present
    STOPPED = "stopped"  # stopped on request before its natural end
    ABORTED = "aborted"  # protective stop, fault, session abort, service restart


TERMINAL_STATES = frozenset({SessionState.COMPLETED, SessionState.ABORTED})

S, E = SessionState, SessionEvent
#: (state, event) -> next state. Anything not listed is refused.
TRANSITIONS: dict[tuple[SessionState, SessionEvent], SessionState] = {
    (S.CREATED, E.START_DEMONSTRATION): S.DEMONSTRATING,
    (S.DEMONSTRATING, E.START_DEMONSTRATION): S.DEMONSTRATING,
    (S.DEMONSTRATING, E.TRAIN): S.TRAINING,
    (S.TRAINING, E.TRAINING_SUCCEEDED): S.TRAINED,
    (S.TRAINING, E.TRAINING_FAILED): S.DEMONSTRATING,
    (S.CREATED, E.ADOPT_MODEL): S.TRAINED,
    (S.TRAINED, E.START_REPRODUCTION): S.REPRODUCING,
    (S.REPRODUCING, E.START_REPRODUCTION): S.REPRODUCING,
    (S.TRAINED, E.COMPLETE): S.COMPLETED,
    (S.REPRODUCING, E.COMPLETE): S.COMPLETED,
    **{(s, E.ABORT): S.ABORTED for s in SessionState if s not in TERMINAL_STATES},
}
del S, E

_WHY_NOT: dict[SessionEvent, str] = {
    SessionEvent.START_DEMONSTRATION: "demonstration trials can only be started while the session "
    "is 'created' or 'demonstrating'",
    SessionEvent.TRAIN: "training needs the session in 'demonstrating'",
    SessionEvent.TRAINING_SUCCEEDED: "no training is in progress",
    SessionEvent.TRAINING_FAILED: "no training is in progress",
    SessionEvent.ADOPT_MODEL: "an existing model can only be adopted by a session that is still "
    "'created' (before any demonstration)",
    SessionEvent.START_REPRODUCTION: "reproduction trials need a model: the session must be "
    "'trained' or 'reproducing'",
    SessionEvent.COMPLETE: "only a 'trained' or 'reproducing' session can be completed",
    SessionEvent.ABORT: "the session has already ended",
}


class TransitionError(Exception):
    """A refused transition or trial action; ``reason`` says why in a clinician's words."""

    def __init__(self, reason: str, *, state: SessionState | None = None,
                 event: SessionEvent | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.state = state
        self.event = event


def next_state(state: SessionState | str, event: SessionEvent | str) -> SessionState:
    """The state after ``event`` in ``state``; raises :class:`TransitionError` if not allowed."""
    state, event = SessionState(state), SessionEvent(event)
    try:
        return TRANSITIONS[(state, event)]
    except KeyError:
        raise TransitionError(
            f"cannot {event.value.replace('_', ' ')} in state '{state.value}': {_WHY_NOT[event]}",
            state=state, event=event,
        ) from None


@dataclass(frozen=True)
class TrialSummary:
    """What the trial rules need to know about one trial of the session."""

    trial_id: str
    kind: TrialKind
    status: TrialStatus
    #: For demonstrations: did the learner accept the recording (None: not known yet).
    recording_accepted: bool | None = None

    @property
    def usable_demonstration(self) -> bool:
        return (self.kind is TrialKind.DEMONSTRATION and self.status is TrialStatus.FINISHED
                and self.recording_accepted is not False)


def _refuse_if_running(trials: Iterable[TrialSummary], what: str) -> None:
    running = [t.trial_id for t in trials if t.status is TrialStatus.RUNNING]
    if running:
        raise TransitionError(f"cannot {what}: trial {running[0]} is still running; "
                              "wait for it to end or stop it first")


def check_start_demonstration(state: SessionState, trials: Iterable[TrialSummary]) -> SessionState:
    """Next state when a demonstration trial starts (one running trial per session at most)."""
    trials = list(trials)
    new = next_state(state, SessionEvent.START_DEMONSTRATION)
    _refuse_if_running(trials, "start a demonstration")
    return new


def check_start_reproduction(state: SessionState, trials: Iterable[TrialSummary]) -> SessionState:
    """Next state when a reproduction (patient) trial starts."""
    trials = list(trials)
    new = next_state(state, SessionEvent.START_REPRODUCTION)
    _refuse_if_running(trials, "start a reproduction")
    return new


def check_train(state: SessionState, trials: Iterable[TrialSummary], min_demonstrations: int,
                chosen: Iterable[str] | None = None) -> tuple[SessionState, list[str]]:
    """Next state and the trial ids to fit on; ``chosen`` (None: all usable) must be usable ones."""
    trials = list(trials)
    new = next_state(state, SessionEvent.TRAIN)
    _refuse_if_running(trials, "train")
    usable = [t.trial_id for t in trials if t.usable_demonstration]
    if chosen is None:
        picked = usable
    else:
        picked = list(dict.fromkeys(chosen))
        unknown = [t for t in picked if t not in usable]
        if unknown:
            raise TransitionError(f"cannot train on {unknown}: not finished demonstrations of this "
                                  f"session with an accepted recording (usable: {usable})")
    if len(picked) < min_demonstrations:
        raise TransitionError(f"training needs at least {min_demonstrations} finished "
                              f"demonstrations; {len(picked)} available")
    return new, picked


def check_complete(state: SessionState, trials: Iterable[TrialSummary]) -> SessionState:
    """Next state on completing the session (no trial may still be running)."""
    trials = list(trials)
    new = next_state(state, SessionEvent.COMPLETE)
    _refuse_if_running(trials, "complete the session")
    return new


# ---------------------------------------------------------------- device loss reconciliation
class Reconciliation(StrEnum):
    """What to do with a running trial whose device lost its liveliness (see :func:`reconcile_trial`)."""

    KEEP = "keep"  # nothing lost since, or not decidable yet: wait
    BLIP = "blip"  # keep: the same gateway process still runs it; forget this loss for the trial
    DEVICE_LOST = "device_lost"  # the device is back and does not run this trial (any more)
    INTERRUPTED = "interrupted"  # the device did not come back in time


@dataclass(frozen=True)
class StatusSample:
    """One DeviceStatus as the observer saw it: ``trial_id`` (0 = none running), the gateway's
    ``uptime_s`` and ``at_s``, when it was received (the observer's monotonic clock)."""

    trial_id: int
    uptime_s: float
    at_s: float


@dataclass(frozen=True)
class DeviceHistory:
    """A device's last liveliness loss (observer's monotonic clock) and the statuses around it.

    ``lost_at_s`` None: never lost since it was first seen. ``regained_at_s`` None: not back yet.
    ``before`` is the last status received before the loss, ``after`` the latest one received
    since it came back (None: none yet)."""

    online: bool
    lost_at_s: float | None = None
    regained_at_s: float | None = None
    before: StatusSample | None = None
    after: StatusSample | None = None


def gateway_restarted(before: StatusSample | None, after: StatusSample,
                      tolerance_s: float = 1.0) -> bool:
    """Is ``after`` from a newer gateway process than ``before``? The same process's uptime grows
    with the time between the two statuses; a restarted one counts from 0 again, so its estimated
    start (receipt time - uptime) moves forward by at least the old process's uptime."""
    if before is None:
        return False
    return (after.at_s - after.uptime_s) - (before.at_s - before.uptime_s) > tolerance_s


def reconcile_trial(device_trial_id: int | None, since_s: float, history: DeviceHistory | None,
                    now_s: float, deadline_s: float, *, end_grace_s: float = 5.0,
                    uptime_tolerance_s: float = 1.0) -> Reconciliation:
    """Decide the fate of a trial the clinic believes running on a device (pure: times in s on the
    observer's monotonic clock; ``since_s`` is when the clinic started the trial, or the loss
    last judged a blip for it).

    * no loss of liveliness after ``since_s``: KEEP;
    * the device is back and a status since then says the *same process* (uptime continuing) runs
      this very trial (``trial_id == device_trial_id``): BLIP — keep it, it ends normally on its
      ``trial_ended`` (the caller passes this loss's time as ``since_s`` from now on);
    * the device is back from a restart (uptime restarted) — or its status names another trial:
      DEVICE_LOST. For the same process, only ``end_grace_s`` after it came back (an end that
      happened just after the blip may still be on its way, with its metrics);
    * the device is not back (or sent no status since) ``deadline_s`` after the loss: INTERRUPTED.
    """
    if history is None or history.lost_at_s is None or history.lost_at_s <= since_s:
        return Reconciliation.KEEP
    back = history.online and history.regained_at_s is not None
    after = history.after if back and history.after is not None \
        and history.after.at_s >= history.regained_at_s else None
    if after is not None:
        if gateway_restarted(history.before, after, uptime_tolerance_s):
            return Reconciliation.DEVICE_LOST
        if device_trial_id is None or after.trial_id != device_trial_id:
            if now_s - history.regained_at_s >= end_grace_s:
                return Reconciliation.DEVICE_LOST
            return Reconciliation.KEEP
        return Reconciliation.BLIP
    if now_s - history.lost_at_s >= deadline_s:
        return Reconciliation.INTERRUPTED
    return Reconciliation.KEEP
