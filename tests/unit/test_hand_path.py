"""The offline path to the hand (rehab.hand_path): the gateway's real safety on a lossy link.

The expectations are read from ``SafetyLimits()`` (hold, ramp, re-engage time), not copied: the
path must cost what the gateway's current limits cost.
"""

from __future__ import annotations

import pytest

from gateway.safety import SafetyLimits
from rehab.hand_path import HandPath, LinkLoss
from wire import StateFlags

DT = 0.001
FORCE = (0.0, 2.0, 0.0)
ZERO = (0.0, 0.0, 0.0)


def drive(path: HandPath, n: int, force=FORCE):
    """``n`` cycles of a trial whose assist answers every batch that reaches it with ``force``:
    the assist at the hand and the flags, per cycle."""
    out = []
    for seq in range(1, n + 1):
        now = seq * DT
        step = path.cycle(seq, now, ZERO, ZERO, True)
        out.append((step.assist_force_n[1], step.flags))
        if seq % path.batch == 0 and path.state_arrives(now):
            path.send(seq, force)
    return out


def test_outages_are_seeded_the_same_for_both_laws_of_a_seed_and_within_their_lengths():
    loss = LinkLoss(outages_per_s=10.0, outage_ms=(12.0, 40.0), seed=3)
    a, b = loss.outages(60.0, 2503), loss.outages(60.0, 2503)
    assert a == b and a != loss.outages(60.0, 2504)
    assert 400 < len(a) < 800  # ~10/s over 60 s, less the time spent in outages
    assert all(0.012 <= end - start <= 0.040 + 1e-12 for start, end in a)
    assert all(prev_end <= start for (_, prev_end), (start, _) in zip(a, a[1:]))
    assert LinkLoss().outages(60.0, 2503) == []


def test_without_loss_the_command_reaches_the_hand_a_period_late_after_the_first_ramp():
    path = HandPath()
    out = drive(path, 300)
    first = next(i for i, (_, flags) in enumerate(out) if flags & StateFlags.COMMAND_TAKEN)
    assert first + 1 == 2 * path.batch  # the batch ending at 4 answered, arriving one period later
    ramp = SafetyLimits().reengage_time_s
    assert out[first + int(ramp / DT) + 2][0] == pytest.approx(FORCE[1])
    assert path.watchdog_trips == 0 and path.states_lost == path.commands_lost == 0


def test_an_outage_longer_than_the_hold_costs_a_trip_counted_by_safety_and_the_reengage_ramp():
    limits = SafetyLimits()
    outage = (0.200, 0.230)
    path = HandPath(outages=[outage])
    out = drive(path, 400)
    assert path.watchdog_trips == 1
    assert path.commands_lost > 0 and path.states_lost > 0
    # at zero within the outage (hold then the watchdog's ramp) ...
    assert min(a for a, _ in out[200:230]) == 0.0
    # ... and back to full only a re-engage time after the first command after it
    back = next(i for i, (_, flags) in enumerate(out) if i > 230 and flags & StateFlags.COMMAND_TAKEN)
    rise = [a for a, _ in out[back:]]
    full = next(k for k, a in enumerate(rise) if a >= FORCE[1] - 1e-9)
    assert full == pytest.approx(limits.reengage_time_s / DT, abs=2)


def test_an_outage_shorter_than_the_hold_costs_nothing():
    # one exchange lost (the command arriving and the state leaving at 204 ms): the next command
    # is taken 12 ms after the last, within the hold
    path = HandPath(outages=[(0.2035, 0.2045)])
    out = drive(path, 400)
    assert path.commands_lost >= 1
    assert path.watchdog_trips == 0
    assert min(a for a, _ in out[100:]) == pytest.approx(FORCE[1])


def test_trips_grow_with_the_outage_rate():
    trips = []
    for rate in (0.0, 2.0, 10.0):
        path = HandPath(outages=LinkLoss(rate).outages(5.0, 1))
        drive(path, 5000)
        trips.append(path.watchdog_trips)
    assert trips[0] == 0 < trips[1] < trips[2]
