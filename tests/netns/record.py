"""Reading a fault's outcome from the gateway's own 1 kHz trial record (pure: arrays in, numbers
out; tested in tests/unit/test_fault_record.py).

Rows are :data:`wire.state_batch.COLUMNS` (``device_time_s``, ``assist_force_n_*``, ``flags``,
...), one per loop cycle. Times are device time: it runs ahead of the gateway's own clock by at
most the schedule's catch-up burst after a late cycle (``DeadlineSchedule.max_behind_s``), which
the bounds below allow for, as tests/integration/test_gateway_service.py does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wire.flags import StateFlags
from wire.state_batch import COLUMNS

__all__ = ["Withdrawal", "withdrawal", "final_withdrawal", "SafetyEnvelope", "safety_envelope",
           "assisted_share"]

_T = COLUMNS.index("device_time_s")
_TRIAL_T = COLUMNS.index("trial_time_s")
_FLAGS = COLUMNS.index("flags")
_ASSIST = [COLUMNS.index(f"assist_force_n_{a}") for a in "xyz"]
_APPLIED = [COLUMNS.index(f"applied_force_n_{a}") for a in "xyz"]
_WATCHDOG = int(StateFlags.WATCHDOG_TRIPPED)
_TAKEN = int(StateFlags.COMMAND_TAKEN)


@dataclass(frozen=True)
class Withdrawal:
    """How the assist went to zero after a fault (device time, s; durations in ms).

    ``last_command_s``: the last row before the watchdog acted that took a fresh command (flagged
    COMMAND_TAKEN by the device). A record from a gateway without that flag is read from the
    assist instead: the first row of the last run of rows whose assist vector changed (errs
    long: a rate-limited approach or a re-engage ramp counts from its start, a command equal
    to the one before is not seen). ``zero_s``: the first row the watchdog flags with zero
    assist; ``onset_s``: the first row of that flagged run. ``taken_flag``: read from the flag. ``stays_zero``: zero from there to the
    end of the rows given.
    """

    last_command_s: float
    onset_s: float
    zero_s: float
    stays_zero: bool
    taken_flag: bool = True

    @property
    def hold_ms(self) -> float:
        return (self.onset_s - self.last_command_s) * 1e3

    @property
    def ramp_ms(self) -> float:
        return (self.zero_s - self.onset_s) * 1e3

    @property
    def total_ms(self) -> float:
        """Last command taken → assist exactly zero."""
        return (self.zero_s - self.last_command_s) * 1e3


def withdrawal(rows: np.ndarray, after_s: float) -> Withdrawal | None:
    """The first withdrawal of the assist to zero by the watchdog after device time ``after_s``
    in ``rows`` (n, len(COLUMNS)); None if there was none."""
    t = rows[:, _T]
    assist = rows[:, _ASSIST]
    tripped = (rows[:, _FLAGS].astype(np.int64) & _WATCHDOG) != 0
    zeros = np.nonzero(tripped & ~assist.any(axis=1) & (t >= after_s))[0]
    if zeros.size == 0:
        return None
    zero = int(zeros[0])
    onset = zero  # the start of the watchdog's run that reached zero (a brief trip may not)
    while onset > 0 and tripped[onset - 1]:
        onset -= 1
    flags = rows[:, _FLAGS].astype(np.int64)
    taken_flag = bool((flags & _TAKEN).any())
    if taken_flag:
        taken = np.nonzero((flags[:onset] & _TAKEN) != 0)[0]
        if taken.size == 0:
            return None
        last = int(taken[-1])
    else:
        changed = np.zeros(len(rows), dtype=bool)
        changed[1:] = (assist[1:] != assist[:-1]).any(axis=1)
        before = np.nonzero(changed[:onset])[0]
        if before.size == 0:
            return None
        last = int(before[-1])
        while last > 0 and changed[last - 1]:
            last -= 1
    stays = not assist[zero:].any()
    return Withdrawal(float(t[last]), float(t[onset]), float(t[zero]), bool(stays), taken_flag)


def final_withdrawal(rows: np.ndarray, after_s: float) -> Withdrawal | None:
    """The withdrawal after ``after_s`` from which the assist stays zero to the end of ``rows``
    (e.g. the partition's, not a brief one before it); None if the assist does not end at zero."""
    t, assist_on = rows[:, _T], rows[:, _ASSIST].any(axis=1)
    w = withdrawal(rows, after_s)
    while w is not None and not w.stays_zero:
        back = np.nonzero(assist_on & (t > w.zero_s))[0]  # non-empty: it did not stay zero
        w = withdrawal(rows, float(t[back[0]]))
    return w


@dataclass(frozen=True)
class SafetyEnvelope:
    """The largest forces and assist steps of some rows (N), beside the limits they must meet."""

    max_assist_n: float  # norm of the assist vector
    max_applied_axis_n: float  # largest |applied| on any axis
    max_assist_rise_n: float  # largest growth of the assist norm between two rows
    max_assist_step_n: float  # largest change of the assist vector between two rows

    def within(self, max_assist_n: float, max_force_n: float, max_rise_n: float) -> bool:
        return (self.max_assist_n <= max_assist_n + 1e-9 and self.max_applied_axis_n <= max_force_n + 1e-9
                and self.max_assist_rise_n <= max_rise_n + 1e-9)  # fmt: skip


def safety_envelope(rows: np.ndarray) -> SafetyEnvelope:
    """The :class:`SafetyEnvelope` of ``rows`` (n, len(COLUMNS)), n >= 1."""
    assist = rows[:, _ASSIST]
    norm = np.linalg.norm(assist, axis=1)
    diff = np.diff(assist, axis=0)
    return SafetyEnvelope(
        max_assist_n=float(norm.max()),
        max_applied_axis_n=float(np.abs(rows[:, _APPLIED]).max()),
        max_assist_rise_n=float(np.diff(norm).max(initial=0.0)),
        max_assist_step_n=float(np.linalg.norm(diff, axis=1).max(initial=0.0)),
    )


def assisted_share(rows: np.ndarray, from_trial_s: float = 0.0) -> float:
    """Share of the rows from trial time ``from_trial_s`` on whose assist is not zero."""
    keep = rows[:, _TRIAL_T] >= from_trial_s
    if not keep.any():
        return 0.0
    return float(rows[keep][:, _ASSIST].any(axis=1).mean())
