"""What a gateway says about its device: trial events, counters, faults and a trial's record.

``SessionEvent`` (trial started/ended, with the task metrics), ``DeviceStatus`` (~2 Hz
counters), ``FaultEvent`` (a safety action or fault) and ``TrialRecord`` (the device-side record
of one trial, served to the learner). All are map messages (:mod:`wire.map_codec`); the state
stream is :mod:`wire.state_batch`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from wire.codec import _float, _uint
from wire.map_codec import Checker, MapMessage, _bool, _bytes, _dict, _enum, _str, _str_tuple

__all__ = ["DeviceStatus", "FaultEvent", "SessionEvent", "TrialRecord"]


@dataclass(frozen=True)
class SessionEvent(MapMessage):
    """A trial or phase event of one device. ``metrics`` is filled on ``trial_ended``."""

    seq: int
    stamp_ns: int
    event: str  # 'trial_started' | 'trial_ended' | 'phase'
    session_id: str = ""
    trial_id: int = 0
    task: str = ""
    person: str = ""
    phase: str = "demonstration"  # 'demonstration' | 'reproduction'
    assist: bool = False
    metrics: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "session_event"
    MAX_BYTES: ClassVar[int] = 64 * 1024
    EVENTS: ClassVar[tuple[str, ...]] = ("trial_started", "trial_ended", "phase")
    PHASES: ClassVar[tuple[str, ...]] = ("demonstration", "reproduction")
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "event": _enum(*EVENTS),
        "session_id": _str(128),
        "trial_id": _uint,
        "task": _str(128),
        "person": _str(128),
        "phase": _enum(*PHASES),
        "assist": _bool,
        "metrics": _dict,
        "params": _dict,
    }


@dataclass(frozen=True)
class DeviceStatus(MapMessage):
    """Counters of one gateway, published ~2 Hz. Rates in Hz, times in µs or s as named."""

    seq: int
    stamp_ns: int
    device_id: str
    uptime_s: float = 0.0
    cycles: int = 0
    loop_rate_hz: float = 0.0  # over the last status interval
    period_jitter_us: float = 0.0  # std of the cycle period over the last interval
    max_lateness_us: float = 0.0  # worst start-after-deadline over the last interval
    late_cycles: int = 0  # cumulative: started later than deadline + tolerance
    skipped_cycles: int = 0  # cumulative: deadlines skipped after a long stall
    states_published: int = 0
    commands_received: int = 0  # valid commands decoded
    commands_applied: int = 0  # commands taken by a cycle
    commands_superseded: int = 0  # overwritten by a newer one before a cycle took them
    commands_invalid: int = 0  # rejected by the decoder (see rejections)
    commands_stale: int = 0  # cycles whose latest command was too old
    commands_out_of_order: int = 0  # older seq than one already received
    watchdog_trips: int = 0
    force_clip_cycles: int = 0
    rate_limit_cycles: int = 0
    faults: int = 0
    estop_latched: bool = False
    trial_id: int = 0
    flags: int = 0
    rejections: dict = field(default_factory=dict)  # {stream: {reason: count}}
    extra: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "device_status"
    MAX_BYTES: ClassVar[int] = 64 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "device_id": _str(128),
        "uptime_s": _float,
        "cycles": _uint,
        "loop_rate_hz": _float,
        "period_jitter_us": _float,
        "max_lateness_us": _float,
        "late_cycles": _uint,
        "skipped_cycles": _uint,
        "states_published": _uint,
        "commands_received": _uint,
        "commands_applied": _uint,
        "commands_superseded": _uint,
        "commands_invalid": _uint,
        "commands_stale": _uint,
        "commands_out_of_order": _uint,
        "watchdog_trips": _uint,
        "force_clip_cycles": _uint,
        "rate_limit_cycles": _uint,
        "faults": _uint,
        "estop_latched": _bool,
        "trial_id": _uint,
        "flags": _uint,
        "rejections": _dict,
        "extra": _dict,
    }


@dataclass(frozen=True)
class FaultEvent(MapMessage):
    """A safety action or fault on a device (``active`` False when it clears)."""

    seq: int
    stamp_ns: int
    reason: str  # 'watchdog' | 'estop' | 'force_limit' | 'rate_limit' | 'device' | 'overrun' ...
    detail: str = ""
    device_id: str = ""
    device_time_s: float = 0.0
    active: bool = True

    KIND: ClassVar[str] = "fault_event"
    MAX_BYTES: ClassVar[int] = 8 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "reason": _str(64),
        "detail": _str(2048),
        "device_id": _str(128),
        "device_time_s": _float,
        "active": _bool,
    }


@dataclass(frozen=True)
class TrialRecord(MapMessage):
    """The device-side record of one trial: ``n_rows`` × ``len(columns)`` float64 samples.

    ``data`` is little-endian float64, row-major; ``rows()`` returns it as an
    ``(n_rows, n_columns)`` numpy array. ``complete`` is False while the trial runs.
    """

    seq: int
    stamp_ns: int
    device_id: str
    trial_id: int
    session_id: str
    task: str
    person: str
    phase: str
    assist: bool
    rate_hz: float
    columns: tuple[str, ...]
    n_rows: int
    data: bytes
    complete: bool
    dropped_rows: int = 0
    metrics: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "trial_record"
    MAX_BYTES: ClassVar[int] = 64 * 1024 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "device_id": _str(128),
        "trial_id": _uint,
        "session_id": _str(128),
        "task": _str(128),
        "person": _str(128),
        "phase": _str(32),
        "assist": _bool,
        "rate_hz": _float,
        "columns": _str_tuple,
        "n_rows": _uint,
        "data": _bytes(64 * 1024 * 1024),
        "complete": _bool,
        "dropped_rows": _uint,
        "metrics": _dict,
    }

    def __post_init__(self) -> None:
        expected = self.n_rows * len(self.columns) * 8
        if len(self.data) != expected:
            raise ValueError(
                f"data has {len(self.data)} bytes, expected n_rows ({self.n_rows}) x "
                f"columns ({len(self.columns)}) x 8 = {expected}"
            )

    def rows(self):
        """The samples as an (n_rows, n_columns) float64 numpy array."""
        import numpy as np

        return np.frombuffer(self.data, dtype="<f8").reshape(self.n_rows, len(self.columns))
