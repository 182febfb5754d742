"""Trials on the device side (pure): parameters, the running trial, and its full-rate record.

The record is preallocated when the trial starts (``max_duration_s`` at the loop rate), so the
1 kHz cycle only writes one row; rows beyond the capacity are counted in ``dropped_rows``.
The gateway keeps the current and the last ``keep`` trials and serves them as
:class:`wire.TrialRecord` (columns below) so a recorder can repair gaps in its stream.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from gateway.errors import TrialError
from gateway.safety import SafetyLimits
from wire.keys import validate_id
from wire.messages import SessionEvent, TrialRecord
from wire.state_batch import COLUMNS, ROW
from wire.tasks import CONTROLLERS, DEFAULT_CONTROLLER

# The record's columns are the state stream's rows: one layout from the loop to the wire.
_TRIAL_TIME = COLUMNS.index("trial_time_s")
_POSITION = slice(COLUMNS.index("position_m_x"), COLUMNS.index("position_m_z") + 1)
_FORCE = slice(COLUMNS.index("force_n_x"), COLUMNS.index("force_n_z") + 1)


@dataclass(frozen=True)
class TrialParams:
    """What ``start_trial`` asks for; validated on construction."""

    task: str
    person: str | None = None
    impairment: float | None = None
    fatigue_rate_per_s: float = 0.0
    seed: int | None = None
    duration_s: float | None = None  # None: the task's time limit
    phase: str = "demonstration"
    assist: bool = False
    session_id: str = ""
    end_on_success: bool = True
    #: Assist control law for this trial, read by the assist service from the session event.
    controller: str = DEFAULT_CONTROLLER

    @classmethod
    def from_request(cls, params: dict) -> "TrialParams":
        """From a ControlRequest's params; TrialError names the bad value."""
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(params) - known - {"fatigue"})
        if unknown:
            raise TrialError(f"unknown start_trial parameter(s) {unknown}; known {sorted(known)}")
        values = dict(params)
        if "fatigue" in values:
            values["fatigue_rate_per_s"] = values.pop("fatigue")
        if "task" not in values:
            raise TrialError("start_trial needs 'task'")
        return cls(**values)

    def __post_init__(self) -> None:
        # Every field is checked for its type as well as its range: a request arrives from the
        # network, and a str where a number belongs must be an answered error, never a
        # TypeError in the device loop.
        try:
            validate_id(self.task, "task")
            if self.person is not None:
                validate_id(self.person, "person")
        except ValueError as exc:
            raise TrialError(str(exc)) from None
        if not isinstance(self.phase, str) or self.phase not in SessionEvent.PHASES:
            raise TrialError(f"phase {self.phase!r} must be one of {SessionEvent.PHASES}")
        if self.duration_s is not None and not (finite_number(self.duration_s)
                                                and 0 < self.duration_s <= 600):  # fmt: skip
            raise TrialError(f"duration_s={self.duration_s!r} must be a number in (0, 600]")
        if self.impairment is not None and not (finite_number(self.impairment)
                                                and 0.0 <= self.impairment <= 1.0):  # fmt: skip
            raise TrialError(f"impairment={self.impairment!r} must be a number in [0, 1]")
        if not (finite_number(self.fatigue_rate_per_s) and self.fatigue_rate_per_s >= 0):
            raise TrialError(f"fatigue={self.fatigue_rate_per_s!r} must be a finite number >= 0")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int)
                                      or not 0 <= self.seed < 2**63):  # fmt: skip
            raise TrialError(f"seed={self.seed!r} must be an int in [0, 2**63)")
        if not isinstance(self.session_id, str) or len(self.session_id) > 128:
            raise TrialError(f"session_id={self.session_id!r} must be a str of <= 128 chars")
        if not isinstance(self.controller, str) or self.controller not in CONTROLLERS:
            raise TrialError(f"controller={self.controller!r} must be one of {CONTROLLERS}")
        if not isinstance(self.assist, bool) or not isinstance(self.end_on_success, bool):
            raise TrialError(f"assist={self.assist!r} and end_on_success={self.end_on_success!r} "
                             "must be booleans")  # fmt: skip

    def as_dict(self) -> dict:
        """Plain-value copy for SessionEvent.params."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class TrialLog:
    """One trial's preallocated full-rate record.

    ``started_device_s`` is the gateway's device time of the trial's first sample (None until
    the loop has read it): trial time counts from there on any device, whether its clock
    restarts with the trial (the stand-in) or runs on (an HD2)."""

    trial_id: int
    params: TrialParams
    rate_hz: float
    started_device_s: float | None
    started_ns: int
    capacity: int
    rows: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    n_rows: int = 0
    dropped_rows: int = 0
    complete: bool = False
    metrics: dict = field(default_factory=dict)
    end_reason: str = ""
    duration_s: float = math.inf  # the trial ends (timeout) at this trial time

    def __post_init__(self) -> None:
        if self.rows is None:
            self.rows = np.zeros((self.capacity, len(COLUMNS)), dtype="<f8")
        self._bytes = memoryview(self.rows).cast("B")  # the rows as ROW-packed bytes

    def append(self, row) -> None:
        """Write one row (a sequence of len(COLUMNS) numbers)."""
        self.append_packed(ROW.pack(*row))

    def append_packed(self, row) -> None:
        """Write one row already packed as :data:`wire.state_batch.ROW` (bytes or a memoryview):
        the loop packs each sample once, for its state batch, and copies those bytes here."""
        n = self.n_rows
        if n >= self.capacity:
            self.dropped_rows += 1
            return
        self._bytes[n * ROW.size:(n + 1) * ROW.size] = row
        self.n_rows = n + 1

    def view(self) -> np.ndarray:
        """The rows written so far, (n_rows, len(COLUMNS)) (a view)."""
        return self.rows[: self.n_rows]

    def trial_time_s(self, start: int = 0) -> np.ndarray:
        """(n,) trial time of rows ``start`` .. written, s (a view)."""
        return self.rows[start: self.n_rows, _TRIAL_TIME]

    def position_m(self, start: int = 0) -> np.ndarray:
        """(n, 3) hand position of rows ``start`` .. written, m (a view)."""
        return self.rows[start: self.n_rows, _POSITION]

    def force_n(self, start: int = 0) -> np.ndarray:
        """(n, 3) force of the hand on the robot of rows ``start`` .. written, N (a view)."""
        return self.rows[start: self.n_rows, _FORCE]

    def to_message(self, device_id: str, seq: int, stamp_ns: int) -> TrialRecord:
        """The record as a wire TrialRecord (a copy of the rows so far)."""
        p = self.params
        return TrialRecord(
            seq=seq, stamp_ns=stamp_ns, device_id=device_id, trial_id=self.trial_id,
            session_id=p.session_id, task=p.task, person=p.person or "", phase=p.phase,
            assist=p.assist, rate_hz=self.rate_hz, columns=COLUMNS, n_rows=self.n_rows,
            data=self.view().tobytes(), complete=self.complete, dropped_rows=self.dropped_rows,
            metrics=dict(self.metrics),
        )  # fmt: skip


_WATCHDOG_BIT = 1  # wire.StateFlags.WATCHDOG_TRIPPED
_ASSIST_COLUMNS = [COLUMNS.index(f"assist_force_n_{axis}") for axis in "xyz"]
_FLAGS_COLUMN = COLUMNS.index("flags")


def assist_measures(rows: np.ndarray, rate_hz: float = 1000.0, window_s: float = 0.020,
                    floor_n: float = 1.0, fall_to: float = 0.2,
                    recovery_s: float = SafetyLimits().reengage_time_s) -> dict:  # fmt: skip
    """How continuous the assistance was over a trial's record ``rows`` (n, len(COLUMNS)):

    * ``watchdog_trips`` — cycles where the WATCHDOG flag rose (commands stopped or went stale);
    * ``assist_dropouts`` — times the applied assist (norm) fell from >= ``floor_n`` to below
      ``fall_to`` of that within ``window_s`` (what the hand feels as the assist dropping out),
      each counted once, at its start;
    * ``watchdog_dropouts`` — those of the dropouts during which the watchdog acted (the
      network's share: commands late or lost); the others are the control law's own;
    * ``max_assist_step_n`` — the largest change of the assist vector between two samples, N;
    * ``law_assist_variation_n_per_s`` — how much the assist moved per second (the sum of its
      steps' sizes over the trial's duration), leaving out every step the watchdog took: while
      its flag is up and for ``recovery_s`` (the re-engage ramp) after. What the control law
      itself did to the hand: a trip moves the assist down and back up by the whole force, and
      the adaptive and fixed trials of a patient run minutes apart, on whatever load the host
      has then — counted in, the comparison of two laws measures the host.
    """
    n = rows.shape[0]
    if n < 2:
        return {"watchdog_trips": 0, "assist_dropouts": 0, "watchdog_dropouts": 0,
                "max_assist_step_n": 0.0, "law_assist_variation_n_per_s": 0.0}
    flags = rows[:, _FLAGS_COLUMN].astype(np.int64)
    tripped = (flags & _WATCHDOG_BIT) != 0
    trips = int(np.count_nonzero(tripped[1:] & ~tripped[:-1]))
    assist = rows[:, _ASSIST_COLUMNS]
    norm = np.linalg.norm(assist, axis=1)
    steps = np.linalg.norm(np.diff(assist, axis=0), axis=1)
    step = float(steps.max())
    # step k (sample k to k + 1) is the watchdog's if its flag is up at k + 1 or was within the
    # re-engage ramp before it
    r = max(0, int(math.ceil(recovery_s * rate_hz - 1e-9)))
    recent = np.concatenate([np.zeros(r, dtype=bool), tripped[1:]])
    watchdogs = np.lib.stride_tricks.sliding_window_view(recent, r + 1).any(axis=1)
    law_variation = float(steps[~watchdogs].sum() * rate_hz / (n - 1))
    w = max(1, int(round(window_s * rate_hz)))
    padded = np.concatenate([norm, np.full(w, np.inf)])
    ahead = np.lib.stride_tricks.sliding_window_view(padded[1:], w)[:n].min(axis=1)
    falls = (norm >= floor_n) & (ahead < fall_to * norm)
    # one event per fall: a fall counts only if the sample before it was not already falling
    starts = falls & ~np.concatenate([[False], falls[:-1]])
    flagged = np.concatenate([tripped, np.zeros(w, dtype=bool)])
    by_watchdog = np.lib.stride_tricks.sliding_window_view(flagged[1:], w)[:n].any(axis=1)
    return {"watchdog_trips": trips, "assist_dropouts": int(np.count_nonzero(starts)),
            "watchdog_dropouts": int(np.count_nonzero(starts & by_watchdog)),
            "max_assist_step_n": step, "law_assist_variation_n_per_s": law_variation}


def finite_number(value) -> bool:
    """A finite int or float, not a bool."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))  # fmt: skip


class TrialBook:
    """The current trial and the last ``keep`` finished ones, by trial id (ids start at 1)."""

    def __init__(self, keep: int = 4) -> None:
        self.keep = keep
        self.logs: OrderedDict[int, TrialLog] = OrderedDict()
        self.next_id = 1
        self.current: TrialLog | None = None

    def start(self, params: TrialParams, rate_hz: float, max_duration_s: float,
              device_time_s: float | None, stamp_ns: int) -> TrialLog:  # fmt: skip
        """Open a new trial log (the caller checks that none is running); it ends at
        ``max_duration_s`` of trial time."""
        capacity = int(math.ceil(max_duration_s * rate_hz)) + 16
        log = TrialLog(self.next_id, params, rate_hz, device_time_s, stamp_ns, capacity,
                       duration_s=max_duration_s)  # fmt: skip
        self.next_id += 1
        self.logs[log.trial_id] = log
        while len(self.logs) > self.keep + 1:
            self.logs.popitem(last=False)
        self.current = log
        return log

    def finish(self, reason: str, metrics: dict) -> TrialLog | None:
        """Close the current trial; returns it (None if none ran)."""
        log = self.current
        if log is None:
            return None
        log.complete, log.end_reason = True, reason
        log.metrics = {**metrics, "end_reason": reason, "n_rows": log.n_rows,
                       "dropped_rows": log.dropped_rows}  # fmt: skip
        self.current = None
        return log

    def get(self, trial_id: int) -> TrialLog | None:
        """A kept trial by id."""
        return self.logs.get(trial_id)
