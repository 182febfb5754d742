"""A command is fresh only if the state it answers is recent in samples *and* in time on the
gateway's clock: a loop that skips cycles (a loaded host) makes a sample span more than a
period, so 20 samples could be 60 ms (seen on three hosts at 30 ms each way, docs/FAULTS.md)."""

from __future__ import annotations

import pytest

from gateway.safety import Safety, SafetyLimits
from wire import StateFlags

ZERO = (0.0, 0.0, 0.0)
FORCE = (3.0, 0.0, 0.0)


class Out:
    """A copy of one step's output (Safety reuses its output object)."""

    def __init__(self, out) -> None:
        self.flags, self.assist_force_n = out.flags, list(out.assist_force_n)


def steps(safety: Safety, seqs_and_times) -> list[Out]:
    return [Out(safety.step(t, seq, ZERO, ZERO, True)) for seq, t in seqs_and_times]


def test_at_the_loop_rate_a_command_within_both_bounds_is_taken():
    s = Safety()
    steps(s, [(k, k * 0.001) for k in range(1, 40)])
    assert s.set_command(FORCE, 25, 0.012, 0.040)  # 15 samples, 15 ms old
    out = s.step(0.040, 40, ZERO, ZERO, True)
    assert out.flags & StateFlags.COMMAND_TAKEN and not out.flags & StateFlags.COMMAND_STALE


def test_a_command_answering_a_state_older_than_the_age_bound_is_refused_though_few_samples_old():
    s = Safety()
    # a loaded loop: one cycle every 3 ms (the schedule skipped the rest)
    steps(s, [(k, k * 0.003) for k in range(1, 20)])
    assert s.set_command(FORCE, 10, 0.012, 0.060)  # 10 samples old, but taken 30 ms ago
    out = s.step(0.060, 20, ZERO, ZERO, True)
    assert out.flags & StateFlags.COMMAND_STALE and not out.flags & StateFlags.COMMAND_TAKEN
    assert out.assist_force_n == [0.0, 0.0, 0.0] and s.stale_cycles == 1


def test_a_held_command_expires_once_its_state_is_too_old_in_time():
    s = Safety(SafetyLimits(reengage_time_s=0.0))
    steps(s, [(k, k * 0.001) for k in range(1, 11)])  # state 10 taken at 10 ms
    # the loop stalls; its next cycle, at 22 ms, takes a command answering state 10 (12 ms old)
    assert s.set_command(FORCE, 10, 0.012, 0.022)
    assert s.step(0.022, 11, ZERO, ZERO, True).flags & StateFlags.COMMAND_TAKEN
    # held until 34 ms by its hold, but its state passes 20 ms of age first (at 31 ms): it
    # expires then, and the watchdog ramps from the next cycle on
    outs = steps(s, [(12, 0.028), (13, 0.031), (14, 0.032)])
    assert [bool(o.flags & StateFlags.COMMAND_STALE) for o in outs] == [False, True, False]
    assert outs[0].assist_force_n[0] == FORCE[0] and not outs[0].flags & StateFlags.WATCHDOG_TRIPPED
    assert outs[-1].flags & StateFlags.WATCHDOG_TRIPPED and outs[-1].assist_force_n[0] < FORCE[0]


def test_a_state_it_never_stepped_is_judged_by_samples_alone():
    s = Safety()
    assert s.set_command(FORCE, 5, 0.012, 1.0)  # no cycle ran with seq 5 here
    out = s.step(1.0, 10, ZERO, ZERO, True)
    assert out.flags & StateFlags.COMMAND_TAKEN


@pytest.mark.parametrize("bad", [0.0, -0.01, float("nan")])
def test_the_age_bound_must_be_positive(bad):
    with pytest.raises(ValueError, match="max_state_age_s"):
        SafetyLimits(max_state_age_s=bad)
