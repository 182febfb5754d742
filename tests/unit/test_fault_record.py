"""The fault-matrix readings of a gateway trial record (tests/netns/record.py), on rows made by
the real device-side safety core (gateway.safety.Safety) with known command times."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.safety import Safety, SafetyLimits
from tests.netns.record import assisted_share, final_withdrawal, safety_envelope, withdrawal
from wire.flags import StateFlags
from wire.state_batch import COLUMNS

DT = 0.001


def rows_from_safety(forces, every: int = 4, n: int = 400, hold_s: float = 0.012,
                     limits: SafetyLimits | None = None):  # fmt: skip
    """Rows of a trial at 1 kHz where command ``k`` (force ``forces[k]``) is offered at cycle
    ``k * every`` while there are forces; returns (rows, times the commands were taken)."""
    safety = Safety(limits)
    rows, taken = np.zeros((n, len(COLUMNS))), []
    for i in range(n):
        now = i * DT
        k, offer = divmod(i, every)
        if offer == 0 and k < len(forces) and forces[k] is not None:  # None: no command
            assert safety.set_command(forces[k], i, hold_s, now)
            taken.append(now)
        out = safety.step(now, i, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)
        row = rows[i]
        row[COLUMNS.index("seq")], row[COLUMNS.index("device_time_s")] = i, now
        row[COLUMNS.index("trial_time_s")] = now
        for a, axis in enumerate("xyz"):
            row[COLUMNS.index(f"assist_force_n_{axis}")] = out.assist_force_n[a]
            row[COLUMNS.index(f"applied_force_n_{axis}")] = out.applied_force_n[a]
        row[COLUMNS.index("flags")] = out.flags
    return rows, taken


def varying(n: int):
    return [(2.0 + 0.01 * k, 0.5, 0.0) for k in range(n)]


def without_taken_flag(rows: np.ndarray) -> np.ndarray:
    """The rows as a gateway without the COMMAND_TAKEN flag recorded them."""
    out = rows.copy()
    col = COLUMNS.index("flags")
    out[:, col] = out[:, col].astype(np.int64) & ~int(StateFlags.COMMAND_TAKEN)
    return out


def test_the_device_flags_exactly_the_cycles_that_took_a_command():
    rows, taken = rows_from_safety(varying(50))
    flagged = rows[(rows[:, COLUMNS.index("flags")].astype(np.int64) & StateFlags.COMMAND_TAKEN) != 0]
    assert list(flagged[:, COLUMNS.index("device_time_s")]) == pytest.approx(taken)


def test_a_stale_command_is_not_flagged_taken():
    safety = Safety()
    assert safety.set_command((1.0, 0.0, 0.0), 0, 0.012, 0.0)
    out = safety.step(0.0, 30, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)  # answers a state 30 old
    assert out.flags & StateFlags.COMMAND_STALE and not out.flags & StateFlags.COMMAND_TAKEN


@pytest.mark.parametrize("flagged", [True, False], ids=["taken-flag", "from-the-assist"])
def test_the_last_command_taken_and_the_zero_after_it_are_read_exactly(flagged):
    rows, taken = rows_from_safety(varying(50))  # commands until cycle 196, then silence
    w = withdrawal(rows if flagged else without_taken_flag(rows), after_s=0.0)
    assert w is not None and w.stays_zero and w.taken_flag is flagged
    assert w.last_command_s == pytest.approx(taken[-1])
    assert w.hold_ms == pytest.approx(12.0 + 1.0)  # the hold, then the first cycle past it
    # 12 + 8 ms on the gateway's clock; the first row *exactly* zero may be one cycle later
    # (at 20 ms the ramp's ceiling is ~1e-15 from float rounding): the bound allows one cycle.
    assert 7.0 <= w.ramp_ms <= 8.0 + 1e-6 and w.total_ms <= 20.0 + 1.0 + 1e-6


def test_a_last_command_equal_to_the_one_before_is_seen_by_its_flag_only():
    forces = varying(49) + [varying(49)[-1]]
    rows, taken = rows_from_safety(forces)
    assert withdrawal(rows, after_s=0.0).last_command_s == pytest.approx(taken[-1])
    w = withdrawal(without_taken_flag(rows), after_s=0.0)
    assert w.last_command_s == pytest.approx(taken[-2])  # from the assist: the long side
    assert w.total_ms > 20.0


def test_a_rate_limited_approach_counts_from_its_start_without_the_flag():
    limits = SafetyLimits(max_rate_n_per_s=100.0)  # 0.1 N per cycle: a 1 N step takes 10 cycles
    forces = [(1.0 * (k % 2), 0.0, 0.0) for k in range(30)]
    rows, taken = rows_from_safety(forces, every=10, n=600, limits=limits)
    assert withdrawal(rows, after_s=0.0).last_command_s == pytest.approx(taken[-1])
    assert withdrawal(without_taken_flag(rows), after_s=0.0).last_command_s <= taken[-1] + 1e-9


def test_only_a_withdrawal_after_the_given_time_counts_and_none_without_one():
    rows, taken = rows_from_safety(varying(50))
    assert withdrawal(rows, after_s=1.0) is None
    busy, _ = rows_from_safety(varying(200), n=400)  # commands to the end: never withdrawn
    assert withdrawal(busy, after_s=0.0) is None


def test_stays_zero_is_false_when_assistance_comes_back():
    rows, _ = rows_from_safety(varying(50))
    rows[-5:, COLUMNS.index("assist_force_n_x")] = 0.3
    assert withdrawal(rows, after_s=0.0).stays_zero is False


def test_the_final_withdrawal_is_the_one_the_assist_never_comes_back_from():
    # commands until 100 ms, a gap of 40 ms (a withdrawal), commands again until 300 ms, silence
    forces = varying(100)
    rows, taken = rows_from_safety([None if 25 <= k < 35 else f for k, f in enumerate(forces)], n=500)
    first = withdrawal(rows, after_s=0.0)
    assert first is not None and not first.stays_zero
    final = final_withdrawal(rows, after_s=0.0)
    assert final.stays_zero and final.last_command_s == pytest.approx(taken[-1])
    assert final.total_ms <= 21.0 + 1e-6
    assert final_withdrawal(rows_from_safety(varying(200))[0], after_s=0.0) is None


def test_envelope_and_share():
    rows, _ = rows_from_safety(varying(50))
    env = safety_envelope(rows)
    limits = SafetyLimits()
    assert env.max_assist_n == pytest.approx(np.hypot(2.49, 0.5), rel=1e-6)
    assert env.within(limits.max_assist_n, 20.0, limits.max_rate_n_per_s * limits.max_dt_s)
    assert not env.within(1.0, 20.0, 6.0)
    share = assisted_share(rows)
    assert 0.5 < share < 0.6  # assisted until ~cycle 216 of 400
    assert assisted_share(rows, from_trial_s=0.3) == 0.0
