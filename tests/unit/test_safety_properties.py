"""Property-based tests of the device-side safety core (hypothesis).

Arbitrary sequences of gateway-clock steps (ordinary 1 ms, repeated, stalls, backwards),
commands (NaN/inf/huge forces, stale, from the future, any hold), e-stop and re-arm requests,
and assist on/off. After every step the claims of ``docs/SAFETY.md`` must hold:

* the assist never exceeds its norm limit, the total never its per-axis and norm limits;
* every output is finite;
* the assist never grows faster than the rate limit (plus the re-engage ramp) allows in one
  capped period — it may only shrink faster (toward zero, the safe direction);
* more than ``command_timeout_s + ramp_time_s`` (<= 20 ms) after the last command offered,
  the assist is exactly zero;
* while the e-stop is latched the assist is exactly zero and the total is the bounded damping.
"""

from __future__ import annotations

import math

from hypothesis import example, given, settings
from hypothesis import strategies as st

from gateway.safety import ZERO_WITHIN_S, Safety, SafetyLimits
from wire import StateFlags

LIMITS = SafetyLimits()
assert LIMITS.command_timeout_s + LIMITS.ramp_time_s <= ZERO_WITHIN_S
EPS = 1e-9

forces = st.floats(allow_nan=True, allow_infinity=True, width=64)
vec = st.tuples(forces, forces, forces)
small = st.floats(-2.9, 2.9)  # task force per axis: |task| < 5 N, so headroom never acts

events = st.one_of(
    st.tuples(st.just("tick"), st.sampled_from([0.001] * 8 + [0.0, 0.0005, 0.003, 0.05, 0.2, -0.002])),
    st.tuples(st.just("cmd"), vec, st.sampled_from([0, 0, 1, 2, 5, 19, 25, -3]),
              st.sampled_from([0.008, 0.004, 0.001, 0.5, 1.0, float("nan"), 0.0, -1.0])),
    st.tuples(st.just("cmd"), st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-40, 40)),
              st.just(0), st.just(0.008)),
    st.tuples(st.just("estop")),
    st.tuples(st.just("rearm")),
    st.tuples(st.just("assist"), st.booleans()),
    st.tuples(st.just("vel"), vec),
    # an assist that keeps answering for tens of ms: the only way a script reaches full gain
    # (the re-engage ramp takes 20 ms, a command lives 8 ms), so claim 1 is tried at its edge
    st.tuples(st.just("drive"), st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-40, 40)),
              st.integers(20, 90)),
    # the loop stalls (the clock moves, no cycle runs): the next command is first seen by the
    # cycle after the stall, so "wait, cmd, tick 0" is a fresh command after a long dt
    st.tuples(st.just("wait"), st.sampled_from([0.01, 0.05, 0.2])),
    # the assist falls silent for a while: the watchdog trips, the rate-limited force is kept
    st.tuples(st.just("quiet"), st.integers(5, 40)),
)


def _norm(v) -> float:
    return math.sqrt(sum(x * x for x in v))


def _shrunk_distance(new, old) -> float:
    """min over s in [0, 1] of |new - s·old|: how far ``new`` is from a shrunk copy of ``old``."""
    o2 = sum(x * x for x in old)
    s = 0.0 if o2 == 0 else min(1.0, max(0.0, sum(a * b for a, b in zip(new, old)) / o2))
    return _norm([a - s * b for a, b in zip(new, old)])


ZERO = (0.0, 0.0, 0.0)


# The sequences each guard exists for, always tried (the random search finds them only some of
# the time): a full-gain diagonal; a fresh command after a stall, from a held force and from a
# tripped one (the rate limit and the re-engage ramp on a capped dt); an e-stop mid-assist.
@settings(max_examples=300, deadline=None)
@given(task=st.tuples(small, small, small), script=st.lists(events, min_size=1, max_size=120))
@example(task=ZERO, script=[("drive", (15.0, 15.0, 15.0), 80)])
@example(task=ZERO, script=[("drive", (1.0, 0.0, 0.0), 60), ("wait", 0.01),
                            ("cmd", (15.0, 0.0, 0.0), 0, 0.008), ("tick", 0.0)])
@example(task=ZERO, script=[("drive", (12.0, 0.0, 0.0), 80), ("quiet", 30), ("wait", 0.01),
                            ("cmd", (12.0, 0.0, 0.0), 0, 0.008), ("tick", 0.0)])
@example(task=ZERO, script=[("drive", (12.0, 0.0, 0.0), 80), ("estop",), ("tick", 0.001)])
def test_safety_claims_hold_over_arbitrary_sequences(task, script):
    safety = Safety(LIMITS)
    now, seq, assist_on = 0.0, 0, True
    velocity = (0.0, 0.0, 0.0)
    last_offer = -math.inf
    prev = [0.0, 0.0, 0.0]
    grow_max = LIMITS.max_rate_n_per_s * LIMITS.max_dt_s \
        + LIMITS.max_assist_n * LIMITS.max_dt_s / LIMITS.reengage_time_s  # fmt: skip
    steps = []  # (kind, args) with every "drive" unrolled into command + tick pairs
    for event in script:
        if event[0] == "drive":
            steps += [("cmd", event[1], 0, 0.008), ("tick", 0.001)] * event[2]
        elif event[0] == "quiet":
            steps += [("tick", 0.001)] * event[1]
        else:
            steps.append(event)
    for event in steps:
        kind = event[0]
        if kind == "cmd":
            _, force, lag, hold = event
            safety.set_command(force, max(0, seq - lag), hold, now)
            last_offer = now
            continue
        if kind == "estop":
            safety.request_estop("test")
            continue
        if kind == "rearm":
            safety.rearm()
            continue
        if kind == "assist":
            assist_on = event[1]
            continue
        if kind == "vel":
            velocity = event[1]
            continue
        if kind == "wait":
            now += event[1]
            continue
        now += event[1]
        seq += 1
        out = safety.step(now, seq, task, velocity, assist_on)
        applied, assist = list(out.applied_force_n), list(out.assist_force_n)
        assert all(math.isfinite(x) for x in applied + assist)
        for i in range(3):
            assert abs(applied[i]) <= LIMITS.max_force_n[i] + EPS
        if out.flags & StateFlags.ESTOP_LATCHED:
            assert assist == [0.0, 0.0, 0.0]
            assert all(abs(x) <= LIMITS.estop_max_force_n + EPS for x in applied)
        else:
            assert _norm(assist) <= LIMITS.max_assist_n + EPS
            assert _norm(applied) <= LIMITS.max_force_norm_n + 1e-6
        assert _shrunk_distance(assist, prev) <= grow_max + 1e-6, (prev, assist)
        if now - last_offer > LIMITS.command_timeout_s + LIMITS.ramp_time_s + EPS:
            # hold + ramp (<= 20 ms) after the last command offered, nothing is left of it
            assert assist == [0.0, 0.0, 0.0], (now - last_offer, assist)
        prev = assist


@settings(max_examples=200, deadline=None)
@given(script=st.lists(st.sampled_from(["estop", "tick", "cmd", "rearm"]), min_size=1, max_size=60))
def test_a_requested_estop_is_latched_at_the_next_step_and_zeroes_assist(script):
    safety = Safety(SafetyLimits(reengage_time_s=0.0, max_rate_n_per_s=1e6))
    now, seq, requested = 0.0, 0, False
    for item in script:
        if item == "estop":
            safety.request_estop("button")
            requested = True
        elif item == "rearm":
            if safety.rearm():
                requested = False
        elif item == "cmd":
            safety.set_command((5.0, 5.0, 5.0), seq, 0.008, now)
        else:
            now += 0.001
            seq += 1
            out = safety.step(now, seq, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)
            if requested:
                assert safety.estop_latched and out.flags & StateFlags.ESTOP_LATCHED
                assert list(out.assist_force_n) == [0.0, 0.0, 0.0]


def test_a_stall_does_not_scale_the_rate_limit():
    """A 100 ms stall used to let the assist jump 0 → 15 N in one cycle (rate · dt). (The age
    bound would refuse this command, whose state is 100 ms old: it is lifted here, this is about
    the rate limit; tests/unit/test_safety_state_age.py is about the age.)"""
    safety = Safety(SafetyLimits(reengage_time_s=0.0, max_state_age_s=1.0))
    safety.step(0.0, 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)
    safety.set_command((15.0, 0.0, 0.0), 1, 0.008, 0.100)
    out = safety.step(0.100, 2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)
    assert 0.0 < out.assist_force_n[0] <= LIMITS.max_rate_n_per_s * LIMITS.max_dt_s + EPS


def test_the_re_engage_ramp_after_a_stall_grows_by_one_capped_period():
    """A 10 ms stall (short enough that the command answering the state before it is still
    fresh) must not let the re-engage ramp take 10 ms worth of gain in one cycle."""
    safety = Safety(SafetyLimits(max_rate_n_per_s=1e6))
    now, seq = 0.0, 0
    for _ in range(80):  # full gain
        safety.set_command((12.0, 0.0, 0.0), seq, 0.008, now)
        now, seq = now + 0.001, seq + 1
        safety.step(now, seq, ZERO, ZERO, True)
    for _ in range(30):  # the assist falls silent: tripped, ramped to zero
        now, seq = now + 0.001, seq + 1
        out = safety.step(now, seq, ZERO, ZERO, True)
    assert out.assist_force_n == [0.0, 0.0, 0.0]
    now += 0.010  # the loop stalls; the next command is first seen after it
    safety.set_command((12.0, 0.0, 0.0), seq, 0.008, now)
    out = safety.step(now, seq + 1, ZERO, ZERO, True)
    step_max = 12.0 * LIMITS.max_dt_s / LIMITS.reengage_time_s
    assert 0.0 < out.assist_force_n[0] <= step_max + EPS


def test_a_diagonal_command_is_limited_on_its_norm():
    safety = Safety(SafetyLimits(reengage_time_s=0.0, max_rate_n_per_s=1e6))
    for k in range(5):
        safety.set_command((15.0, 15.0, 15.0), k, 0.008, k * 0.001)
        out = safety.step(k * 0.001, k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)
    assert out.assist_force_n[0] > 0.0
    assert _norm(out.assist_force_n) <= LIMITS.max_assist_n + EPS
    assert out.assist_force_n[0] == out.assist_force_n[1] == out.assist_force_n[2] > 0
    assert out.flags & StateFlags.FORCE_CLIPPED


def test_nan_command_refused_and_nan_task_force_replaced_by_zero():
    safety = Safety()
    assert not safety.set_command((float("nan"), 0.0, 0.0), 1, 0.008, 0.0)
    assert safety.invalid_commands == 1
    out = safety.step(0.0, 1, (float("nan"), 1.0, 0.0), (0.0, 0.0, 0.0), True)
    assert list(out.applied_force_n) == [0.0, 0.0, 0.0]
    assert out.flags & StateFlags.NON_FINITE


def test_task_force_ramps_back_in_after_rearm():
    """The task force used to return as a step on re-arm."""
    safety = Safety(SafetyLimits(rearm_ramp_s=0.1))
    task = (6.0, 0.0, 0.0)
    safety.request_estop("test")
    safety.step(0.0, 1, task, (0.0, 0.0, 0.0), False)
    assert safety.rearm()
    applied = [safety.step(0.001 * k, 1 + k, task, (0.0, 0.0, 0.0), False).applied_force_n[0]
               for k in range(1, 120)]  # fmt: skip
    steps = [b - a for a, b in zip(applied, applied[1:])]
    assert applied[0] <= 6.0 * 0.001 / 0.1 + EPS and max(steps) <= 6.0 * 0.001 / 0.1 + EPS
    assert applied[-1] == 6.0


def test_a_command_cannot_be_held_longer_than_the_gateway_allows():
    """A command asking to be held for 1 s is held for command_timeout_s at most."""
    safety = Safety(SafetyLimits(reengage_time_s=0.0, max_rate_n_per_s=1e6))
    safety.step(0.0, 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)
    safety.set_command((5.0, 0.0, 0.0), 1, 1.0, 0.001)
    assist = [safety.step(0.001 * k, k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True).assist_force_n[0]
              for k in range(1, 30)]  # fmt: skip
    assert assist[0] == 5.0
    last_nonzero = max(k for k, a in enumerate(assist, 1) if a != 0.0)
    assert (last_nonzero - 1) * 0.001 < LIMITS.command_timeout_s + LIMITS.ramp_time_s
