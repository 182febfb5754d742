"""Issue 12's clock row on the running three-host system: the wall clock stepped mid-trial.

The three hosts are network namespaces of one machine and share its CLOCK_REALTIME, so this
steps every host's wall clock at once (by +3 s, then back by 3 s, as an NTP correction would)
— not one host against the others; that case is the rule's own unit test
(tests/unit/test_arrival_delay.py). What a real step reaches here: every wall-clock stamp
(states, commands, events, the learner's names of trials, SQLite's times, token and certificate
validity) and the assist's arrival-delay reference, whose running minimum a state stamped before
a backward step and received after it pulls down by the step — the later states then look late
until the reference restarts (``ArrivalDelay.max_run`` messages, ~2 s at 250 Hz). The device's
safety runs on its monotonic clock, which a step does not move.

Asserted: the assist answers again within the same trial after each step (a command the device
takes), the trial's last seconds — after any recovery could be over — are assisted again, the
device stays online, the trial runs to its end, nothing beyond the safety limits.
How long each recovery took, the trips and the skipped states are printed (load-dependent).
The clock is restored by the net amount whatever happens (``finally``)."""

from __future__ import annotations

import time
from contextlib import contextmanager

import pytest

import numpy as np

from rehab.processes import wait_until
from tests.netns.system import DEVICE
from tests.netns.test_fault_matrix import assert_safe, rows_of, start_direct_trial, wait_assisted, wait_ended
from wire.flags import StateFlags
from wire.state_batch import COLUMNS

# Phase 2 only (one test at a time): a step moves the clock of every process on the machine.
pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(240)]

STEP_S = 3.0
#: Forward-and-back pairs per trial: only a state in flight across a backward step pulls the
#: assist's reference down, so one pair need not provoke it; each pair is another chance.
PAIRS = 4
#: long enough for every pair, and a ~2 s recovery after each back step, inside the trial
DURATION_S = 6.0 + 3.0 * PAIRS
_TAKEN = int(StateFlags.COMMAND_TAKEN)
#: the end of the trial, after every step's recovery could be over, must be assisted again
TAIL_S = 3.0


def _clock_unsettable() -> str | None:
    """Why this process may not step CLOCK_REALTIME (None: it may; checked by a no-op set)."""
    try:
        time.clock_settime(time.CLOCK_REALTIME, time.clock_gettime(time.CLOCK_REALTIME))
    except (PermissionError, OSError) as exc:
        return f"cannot set CLOCK_REALTIME here: {exc}"
    return None


@contextmanager
def wall_clock_steps():
    """``step(s)`` moves the wall clock by ``s`` seconds; on exit the sum of the steps is undone."""
    applied: list[float] = []

    def step(seconds: float) -> None:
        time.clock_settime(time.CLOCK_REALTIME, time.clock_gettime(time.CLOCK_REALTIME) + seconds)
        applied.append(seconds)

    try:
        yield step
    finally:
        net = sum(applied)
        if net:
            time.clock_settime(time.CLOCK_REALTIME, time.clock_gettime(time.CLOCK_REALTIME) - net)


def test_the_wall_clock_stepped_forward_and_back_mid_trial(clinic):
    reason = _clock_unsettable()
    if reason is not None:
        pytest.skip(reason)
    watch = clinic.watch
    skipped0 = (watch.assist[-1].counters.get("late_states_skipped", 0) if watch.assist else 0)
    number = start_direct_trial(clinic, duration_s=DURATION_S)
    wait_assisted(clinic, number)
    recovered: dict[str, list[float]] = {"forward": [], "back": []}
    steps = [("forward", STEP_S), ("back", -STEP_S)] * PAIRS
    with wall_clock_steps() as step:
        for label, seconds in steps:
            n0 = watch.n_states()
            step(seconds)
            stepped = time.monotonic()
            # answered again in this trial: a command the device took after the step (a latch
            # over every state since, not a sample of the newest one), before the trial ends
            wait_until(lambda: watch.flagged_since(n0, number, _TAKEN) or watch.ended(number), 30.0,
                       f"a command taken after the {label} step", poll_s=0.01,
                       check=clinic.group.check)  # fmt: skip
            assert watch.flagged_since(n0, number, _TAKEN), f"no command taken after the {label} step"
            assert watch.ended(number) is None, f"the trial ended before the assist was back ({label})"
            recovered[label].append(time.monotonic() - stepped)
            wait_assisted(clinic, number, cycles=200)  # and it stays
    ended = wait_ended(clinic, number, timeout_s=DURATION_S + 30.0)
    rows, metrics = rows_of(clinic, number)
    skipped = (watch.assist[-1].counters.get("late_states_skipped", 0) if watch.assist else 0) - skipped0
    ms = {k: [round(v * 1e3) for v in vs] for k, vs in recovered.items()}
    print(f"\nwall clock +{STEP_S:.0f} s then -{STEP_S:.0f} s, {PAIRS} times mid-trial: a command taken "
          f"again {ms['forward']} ms after the forward steps, {ms['back']} ms after the back ones; "
          f"states skipped as late by the "
          f"assist {skipped} (its status may lag ~0.5 s); watchdog trips {metrics['watchdog_trips']}, "
          f"dropouts {metrics['watchdog_dropouts']}; ended {ended.metrics['end_reason']!r}")  # fmt: skip
    t = rows[:, COLUMNS.index("trial_time_s")]
    taken = (rows[:, COLUMNS.index("flags")].astype(np.int64) & _TAKEN) != 0
    gaps = np.diff(t[taken]) if taken.sum() > 1 else np.array([np.inf])
    tail = t >= t[-1] - TAIL_S
    assist = np.linalg.norm(rows[:, [COLUMNS.index(f"assist_force_n_{a}") for a in "xyz"]], axis=1)
    print(f"  longest time without a command taken: {gaps.max() * 1e3:.0f} ms; last {TAIL_S:.0f} s: "
          f"{int(taken[tail].sum())} commands taken, assisted {np.mean(assist[tail] > 0):.1%} of cycles")
    assert ended.metrics["end_reason"] == "timeout"
    assert clinic.get(f"/devices/{DEVICE}")["online"]
    # whatever a step did to the assist's reference, it was over before the trial's end: the
    # last seconds are assisted (a reference that never restarts would leave them without help)
    assert taken[tail].any() and (assist[tail] > 0).any()
    assert_safe(rows)
