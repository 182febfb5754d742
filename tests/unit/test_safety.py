"""Device-side safety with synthetic time (1 ms cycles)."""

from __future__ import annotations

import pytest

from gateway.safety import Safety, SafetyLimits
from wire import StateFlags

DT = 0.001
ZERO = (0.0, 0.0, 0.0)


def run(safety, t0, n, seq0, task=ZERO, vel=ZERO, assist=True, command=None):
    """n cycles from t0; ``command`` (force) is re-sent every cycle if given."""
    outs = []
    for k in range(n):
        t, seq = t0 + k * DT, seq0 + k
        if command is not None:
            safety.set_command(command, seq, 0.008, t)
        out = safety.step(t, seq, task, vel, assist)
        outs.append((t, list(out.applied_force_n), list(out.assist_force_n), out.flags))
    return outs


def test_assist_passes_when_fresh_and_ramps_to_zero_within_20_ms():
    s = Safety(SafetyLimits(max_rate_n_per_s=1e6, reengage_time_s=0.0))
    outs = run(s, 0.0, 50, 1, command=(5.0, 0.0, -2.0))
    assert outs[-1][2] == [5.0, 0.0, -2.0]
    last_cmd_t = outs[-1][0]
    after = run(s, last_cmd_t + DT, 40, 51)
    zero_t = next(t for t, _, a, _ in after if a == [0.0, 0.0, 0.0])
    assert zero_t - last_cmd_t <= 0.020 + 1e-9
    assert after[-1][3] & StateFlags.WATCHDOG_TRIPPED
    assert s.watchdog_trips == 1
    # monotone ramp, never overshoots
    xs = [a[0] for _, _, a, _ in after]
    assert all(b <= a + 1e-12 for a, b in zip(xs, xs[1:]))


def test_assist_reengages_smoothly_after_a_trip():
    s = Safety(SafetyLimits(max_rate_n_per_s=1e6, reengage_time_s=0.050))
    run(s, 0.0, 100, 1, command=(5.0, 0.0, 0.0))
    run(s, 0.100, 30, 101)  # commands stop: the watchdog ramps the assist to zero
    back = [a[0] for _, _, a, _ in run(s, 0.130, 60, 131, command=(5.0, 0.0, 0.0))]
    steps = [b - a for a, b in zip(back, back[1:])]
    assert back[0] < 0.2 and max(steps) <= 5.0 * 0.001 / 0.050 + 1e-9  # ≤ 0.1 N per ms
    assert back[-1] == pytest.approx(5.0)


def test_stalled_loop_ramps_by_its_whole_dt():
    s = Safety()
    run(s, 0.0, 20, 1, command=(3.0, 0.0, 0.0))
    out = s.step(0.019 + 0.030, 21, ZERO, ZERO, True)  # a 30 ms stall
    assert out.assist_force_n == [0.0, 0.0, 0.0]


def test_stale_by_state_seq_trips_even_if_commands_keep_coming():
    s = Safety(SafetyLimits(max_state_lag=5, max_rate_n_per_s=1e6))
    run(s, 0.0, 10, 1, command=(4.0, 0.0, 0.0))
    outs = []
    for k in range(30):  # commands keep arriving but answer an old state
        t = 0.010 + k * DT
        s.set_command((4.0, 0.0, 0.0), 1, 0.008, t)
        outs.append(s.step(t, 11 + k, ZERO, ZERO, True).assist_force_n[0])
    assert outs[-1] == 0.0
    assert s.stale_cycles > 0


def test_rate_limit_spreads_a_jump_and_flags_it():
    s = Safety(SafetyLimits(max_rate_n_per_s=1000.0, reengage_time_s=0.0))
    outs = run(s, 0.0, 12, 1, command=(10.0, 0.0, 0.0))
    assist = [a[0] for _, _, a, _ in outs]
    assert assist[1] == pytest.approx(1.0) and assist[-1] == pytest.approx(10.0)
    assert outs[1][3] & StateFlags.RATE_LIMITED
    assert not outs[-1][3] & StateFlags.RATE_LIMITED


def test_force_limits_clip_total_and_assist_uses_only_headroom():
    s = Safety(SafetyLimits(max_force_n=(10.0,) * 3, max_force_norm_n=30.0, max_assist_n=8.0,
                            max_rate_n_per_s=1e6, reengage_time_s=0.0))  # fmt: skip
    outs = run(s, 0.0, 5, 1, task=(7.0, -12.0, 0.0), command=(0.0, 0.0, -9.0))
    _, applied, assist, flags = outs[-1]
    assert applied == [7.0, -10.0, -8.0]  # task clipped per axis; assist clipped to 8 N (norm)
    assert assist == [0.0, 0.0, -8.0]
    assert flags & StateFlags.FORCE_CLIPPED


def test_no_assist_means_exactly_zero_assist():
    s = Safety()
    outs = run(s, 0.0, 5, 1, task=(1.5, 0.0, 0.0), assist=False, command=(5.0, 5.0, 5.0))
    assert outs[-1][1] == [1.5, 0.0, 0.0] and outs[-1][2] == [0.0, 0.0, 0.0]
    assert not outs[-1][3] & StateFlags.WATCHDOG_TRIPPED


def test_no_command_flag_before_first_command():
    s = Safety()
    out = s.step(0.0, 1, ZERO, ZERO, True)
    assert out.flags & StateFlags.NO_COMMAND and out.assist_force_n == [0.0, 0.0, 0.0]


def test_estop_latches_damps_and_needs_rearm_and_fresh_command():
    s = Safety(SafetyLimits(estop_damping_n_s_m=5.0, estop_max_force_n=2.0,
                            max_rate_n_per_s=1e6))  # fmt: skip
    run(s, 0.0, 5, 1, command=(5.0, 0.0, 0.0))
    s.request_estop("button")
    outs = run(s, 0.005, 20, 6, task=(3.0, 0.0, 0.0), vel=(0.2, -1.0, 0.0),
               command=(5.0, 0.0, 0.0))  # fmt: skip
    for _, applied, assist, flags in outs:
        assert flags & StateFlags.ESTOP_LATCHED
        assert applied == [-1.0, 2.0, -0.0] or applied == [-1.0, 2.0, 0.0]
        assert assist == [0.0, 0.0, 0.0]
    assert s.estop_latched and s.estop_reason == "button" and s.estops == 1
    assert s.rearm() and not s.estop_latched
    assert not s.rearm()
    out = s.step(0.030, 30, ZERO, ZERO, True)
    assert out.assist_force_n == [0.0, 0.0, 0.0] and out.flags & StateFlags.NO_COMMAND


@pytest.mark.parametrize("kwargs", [
    {"command_timeout_s": 0.015, "ramp_time_s": 0.010},
    {"max_force_n": (1.0, 1.0)},
    {"max_rate_n_per_s": 0.0},
    {"max_assist_n": float("nan")},
    {"max_dt_s": 0.0},
    {"max_state_lag": 1.5},
    {"ramp_time_s": 0.0},
    {"max_state_lag": 0},
])  # fmt: skip
def test_bad_limits_refused(kwargs):
    with pytest.raises(ValueError):
        SafetyLimits(**kwargs)


def _assist_lost_to_an_outage(limits: SafetyLimits, outage_ms: int) -> tuple[float, int]:
    """(ms of full assist lost, watchdog trips) when a 250 Hz command stream (4 ms apart, held
    12 ms) loses every message sent in ``outage_ms`` ms from t = 200 ms, on 1 kHz cycles."""
    s, force, lost_ms = Safety(limits), 5.0, 0.0
    for ms in range(600):
        t = ms / 1000
        if ms % 4 == 0 and not 200 <= ms < 200 + outage_ms:
            s.set_command((force, 0.0, 0.0), ms, 0.012, t)
        out = s.step(t, ms, ZERO, ZERO, True)
        if ms >= 150:  # full gain long before the outage
            lost_ms += (force - out.assist_force_n[0]) / force
    return lost_ms, s.watchdog_trips


@pytest.mark.parametrize("outage_ms", [16, 20, 24, 32, 48, 100])
def test_a_trip_costs_the_patient_less_assist_than_the_outage_lasted(outage_ms):
    """The recovery must not cost more than the loss itself: the ramp down (after the 12 ms
    hold) and the re-engage ramp together take less assist than the outage's length. With the
    earlier 50 ms re-engage a 16 ms outage cost 22 ms of assist, a 48 ms one 60 ms."""
    lost_ms, trips = _assist_lost_to_an_outage(SafetyLimits(), outage_ms)
    assert trips == 1
    assert 0 < lost_ms < outage_ms


def test_two_lost_messages_cost_nothing():
    lost_ms, trips = _assist_lost_to_an_outage(SafetyLimits(), 8)
    assert (lost_ms, trips) == (0.0, 0)


def test_the_default_re_engage_never_returns_faster_than_a_quarter_of_the_rate_limit():
    """No jolt on the way back: the re-engage ramp alone brings the largest assist back at
    max_assist_n / reengage_time_s, well inside the rate limit every command already obeys."""
    lim = SafetyLimits()
    assert lim.max_assist_n / lim.reengage_time_s <= lim.max_rate_n_per_s / 4
    s = Safety(SafetyLimits(max_rate_n_per_s=1e6))
    run(s, 0.0, 100, 1, command=(15.0, 0.0, 0.0))
    run(s, 0.100, 30, 101)  # a trip: down to zero
    back = [a[0] for _, _, a, _ in run(s, 0.130, 40, 131, command=(15.0, 0.0, 0.0))]
    steps = [b - a for a, b in zip(back, back[1:])]
    assert max(steps) <= 15.0 * DT / lim.reengage_time_s + 1e-9
    assert back[-1] == pytest.approx(15.0)
