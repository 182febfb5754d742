"""The impairment core: which bytes of a link are released when (pure, times as arguments)."""

from __future__ import annotations

import random

import pytest

from rehab.impairment import DelayLine, Impairment, LineCounters


def released(line: DelayLine, until_s: float, step_s: float = 0.0005) -> list[tuple[float, bytes]]:
    """(time, data) of every chunk due, polling the line every ``step_s`` up to ``until_s``."""
    out, t = [], 0.0
    for _ in range(int(until_s / step_s) + 1):
        out += [(t, c.data) for c in line.due(t)]
        t += step_s
    return out


def test_no_impairment_releases_at_once_in_order():
    line = DelayLine()
    for i in range(5):
        line.push(0.001 * i, bytes([i]))
    assert [c.data for c in line.due(0.004)] == [bytes([i]) for i in range(5)]
    assert line.next_release_s() is None and line.queued_bytes == 0


def test_a_delay_holds_each_chunk_exactly_that_long():
    line = DelayLine(Impairment(delay_s=0.005))
    line.push(0.0, b"ab")
    line.push(0.001, b"c")
    assert line.due(0.0049) == [] and line.next_release_s() == pytest.approx(0.005)
    assert [c.data for c in line.due(0.005)] == [b"ab"]
    assert [c.data for c in line.due(0.006)] == [b"c"]
    assert line.counters.planned_delay_max_s == pytest.approx(0.005)
    assert (line.counters.bytes_in, line.counters.bytes_out) == (3, 3)


def test_jitter_stays_in_its_band_never_reorders_and_is_seeded():
    def run(seed):
        line = DelayLine(Impairment(delay_s=0.005, jitter_s=0.002), random.Random(seed))
        chunks = [line.push(0.001 * i, i.to_bytes(2, "big")) for i in range(500)]
        return line, chunks

    line, chunks = run(7)
    delays = [c.release_s - c.arrival_s for c in chunks]
    assert min(delays) >= 0.003 - 1e-12 and max(delays) <= 0.007 + 1e-12
    assert max(delays) - min(delays) > 0.003  # the jitter really varies
    releases = [c.release_s for c in chunks]
    assert releases == sorted(releases)  # FIFO: a TCP stream cannot reorder
    assert [c.release_s for c in run(7)[1]] == releases
    assert [c.release_s for c in run(8)[1]] != releases
    out = released(line, 1.0)
    assert [d for _, d in out] == [i.to_bytes(2, "big") for i in range(500)]


def test_a_stall_holds_the_chunk_and_everything_behind_it():
    line = DelayLine(Impairment(delay_s=0.001, stall_rate=1.0, retransmit_s=0.2))
    first = line.push(0.0, b"x")
    line.impairment = Impairment(delay_s=0.001)
    second = line.push(0.010, b"y")
    assert first.stalled and first.release_s == pytest.approx(0.201)
    assert second.release_s == pytest.approx(0.201)  # head-of-line blocking
    assert line.counters.stalls == 1


def test_stall_rate_is_about_right():
    line = DelayLine(Impairment(stall_rate=0.01, retransmit_s=0.0), random.Random(3))
    for i in range(20_000):
        line.push(i * 1e-4, b"z")
    assert line.counters.stalls == pytest.approx(200, rel=0.25)


def test_partition_holds_everything_and_heal_releases_it_then_flows_normally():
    line = DelayLine(Impairment(delay_s=0.002))
    line.push(0.0, b"before")
    assert [c.data for c in line.due(0.002)] == [b"before"]
    line.push(0.003, b"in-flight")
    line.partition()
    for i in range(10):
        line.push(0.004 + 0.001 * i, b"held")
    assert line.due(10.0) == [] and line.next_release_s() is None
    assert line.queued_bytes == len(b"in-flight") + 10 * 4
    assert line.counters.bytes_partitioned == 40  # what arrived during the partition
    assert line.counters.bytes_held_max == 49
    line.heal(now_s=2.0)
    out = line.due(2.0)
    assert [c.data for c in out] == [b"in-flight"] + [b"held"] * 10
    after = line.push(2.0005, b"after")
    assert after.release_s == pytest.approx(2.0025)


def test_a_line_made_during_a_partition_starts_held():
    line = DelayLine(partitioned=True)
    line.push(0.0, b"hello")
    assert line.due(1.0) == []
    line.heal(1.5)
    assert [c.data for c in line.due(1.5)] == [b"hello"]


def test_end_of_stream_queues_like_data_and_discard_counts_what_was_dropped():
    line = DelayLine(Impairment(delay_s=0.01))
    line.push(0.0, b"abc")
    line.push(0.001, b"")
    assert line.ended and line.queued_bytes == 3
    assert line.discard() == 3 and line.counters.bytes_discarded == 3
    line = DelayLine(Impairment(delay_s=0.01))
    line.push(0.0, b"abc")
    line.push(0.001, b"")
    assert [c.data for c in line.due(0.02)] == [b"abc", b""]


def test_counters_sum_and_keep_maxima():
    a = LineCounters(bytes_in=3, bytes_held_max=10, planned_delay_max_s=0.5)
    b = LineCounters(bytes_in=4, bytes_held_max=7, planned_delay_max_s=0.7)
    a.add(b)
    assert (a.bytes_in, a.bytes_held_max, a.planned_delay_max_s) == (7, 10, 0.7)


@pytest.mark.parametrize("bad", [{"delay_s": -0.001}, {"delay_s": float("nan")}, {"jitter_s": 61},
                                 {"stall_rate": 1.5}, {"retransmit_s": float("inf")}])  # fmt: skip
def test_impossible_impairments_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        Impairment(**bad)


def test_describe_says_what_is_applied():
    assert Impairment(delay_s=0.005, jitter_s=0.001).describe() == "delay 5 ms, jitter ±1 ms"
