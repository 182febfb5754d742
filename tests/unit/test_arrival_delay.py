"""Late states and clock steps (issue 12): the assist tells a state that reaches it too late
without trusting the gateway's wall clock to match its own; a clock stepped by seconds on either
host costs at most a bounded run of skipped states, never a storm."""

from __future__ import annotations

from assist.arrival_delay import ArrivalDelay

PERIOD_NS = 4_000_000  # a state message every 4 ms (the 250 Hz stream)
MAX_RUN = 500


def _stream(delay: ArrivalDelay, n: int, *, t0: int = 10**18, skew: int = 0, net_ns=lambda i: 500_000,
            step_at: int | None = None, step_ns: int = 0, who: str = "gateway") -> list[bool]:
    """``n`` states; the gateway's clock is ``skew`` ns ahead of ours; at ``step_at`` one host's
    clock steps by ``step_ns``. Returns which states were judged late."""
    out = []
    for i in range(n):
        sent = t0 + i * PERIOD_NS
        stamp = sent + skew
        arrival = sent + net_ns(i)
        if step_at is not None and i >= step_at:
            if who == "gateway":
                stamp += step_ns
            else:
                arrival += step_ns
        out.append(delay.late(stamp, arrival))
    return out


def test_steady_states_are_never_late_whatever_the_clocks_offset():
    for skew in (0, 3 * 10**9, -7 * 10**9):
        assert not any(_stream(ArrivalDelay(0.020), 2000, skew=skew))


def test_a_state_delayed_beyond_the_limit_is_late_and_the_stream_recovers_after():
    spike = range(1000, 1010)
    late = _stream(ArrivalDelay(0.020), 2000, net_ns=lambda i: 30_000_000 if i in spike else 500_000)
    assert [i for i, x in enumerate(late) if x] == list(spike)


def test_clock_drift_is_followed():
    drift = lambda i: 500_000 + i * PERIOD_NS // 10_000  # 100 ppm: 24 ms over 60 s  # noqa: E731
    assert not any(_stream(ArrivalDelay(0.020), 15_000, net_ns=drift))


def test_a_clock_stepped_by_seconds_costs_a_bounded_run_then_nothing():
    for who, step_ns in (("gateway", -5 * 10**9), ("assist", +5 * 10**9)):
        # the offset rises by 5 s: every state looks late until the reference restarts
        late = _stream(ArrivalDelay(0.020, max_run=MAX_RUN), 4000, step_at=1000, step_ns=step_ns, who=who)
        assert not any(late[:1000])
        assert sum(late) == MAX_RUN and all(late[1000:1000 + MAX_RUN]), (who, sum(late))
        assert not any(late[1000 + MAX_RUN + 1:]), who
    for who, step_ns in (("gateway", +5 * 10**9), ("assist", -5 * 10**9)):
        # the offset falls: the reference follows at once, nothing is late
        assert not any(_stream(ArrivalDelay(0.020), 4000, step_at=1000, step_ns=step_ns, who=who)), who
