"""The device's state stream: every 1 kHz sample since the previous message, in one message.

The gateway renders, guards and records at 1 kHz, but publishes at a lower rate (default
250 Hz: 4 samples per message); a message carries *every* sample since the previous one, so a
recorder sees each sample exactly once and can check the sequence for gaps. A batch of one is
the per-sample (1 kHz round trip) mode. Its layout is listed with the other messages' in
:mod:`wire.messages`: ``seq`` is the message counter, ``stamp_ns`` the gateway's wall clock at
send, ``trial_id`` the trial every row belongs to (a batch never spans two trials; 0: none),
``rows`` a bin of ``n × 22`` little-endian float64 in :data:`COLUMNS` order — the very row the
gateway writes to its trial record, so the sample goes from the loop to the wire with one
``pack_into`` and no other representation change. Integers (seq, flags) travel as exact doubles (< 2**53).

The decoder refuses a batch whose rows are not finite, whose sample numbers do not increase
by exactly one, or whose flags are not non-negative integers.

A consumer reads a row as a :class:`HapticState`, the one device sample in named fields; it is
a view of a row and never travels on its own (there is no per-sample message).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, ClassVar

from wire.codec import SCHEMA_VERSION, Vec3, _check_header, _new, _packb, _uint, _unpack
from wire.errors import InvalidValue, MalformedPayload, NonFinite, WrongFieldType, WrongLength

COLUMNS: tuple[str, ...] = (
    "seq", "device_time_s", "trial_time_s",
    "position_m_x", "position_m_y", "position_m_z",
    "velocity_m_s_x", "velocity_m_s_y", "velocity_m_s_z",
    "acceleration_m_s2_x", "acceleration_m_s2_y", "acceleration_m_s2_z",
    "force_n_x", "force_n_y", "force_n_z",
    "applied_force_n_x", "applied_force_n_y", "applied_force_n_z",
    "assist_force_n_x", "assist_force_n_y", "assist_force_n_z",
    "flags",
)  # fmt: skip
ROW = struct.Struct("<22d")
MAX_ROWS = 64  # 64 ms at 1 kHz: a batch is never longer than the watchdog could wait for
_ROWS = [struct.Struct(f"<{k * 22}d") for k in range(MAX_ROWS + 1)]  # compiled once per size


@dataclass(frozen=True)
class HapticState:
    """One device sample (1 kHz): a row of a :class:`StateBatch` in named fields.

    Vectors are (3,) in the device's base frame (x, y, z), SI units. ``force_n`` is the force
    the HAND applies to the robot (force sensor); ``applied_force_n`` the total robot force
    actually applied (task impedance + assist, after safety); ``assist_force_n`` the assist part
    actually applied after the watchdog and limits. ``trial_id`` is 0 when no trial runs.
    """

    seq: int
    stamp_ns: int
    device_time_s: float
    trial_id: int
    trial_time_s: float
    position_m: Vec3
    velocity_m_s: Vec3
    acceleration_m_s2: Vec3
    force_n: Vec3
    applied_force_n: Vec3
    assist_force_n: Vec3
    flags: int = 0


@dataclass(frozen=True)
class StateBatch:
    """Consecutive device samples; ``values`` is the flat tuple of ``n × 22`` floats."""

    seq: int
    stamp_ns: int
    trial_id: int
    n: int
    values: tuple

    KIND: ClassVar[str] = "states"
    MAX_BYTES: ClassVar[int] = 64 + MAX_ROWS * ROW.size + 16
    LENGTH: ClassVar[int] = 7

    def _to_wire(self) -> bytes:
        rows = _ROWS[self.n].pack(*self.values)
        return encode_batch(self.seq, self.stamp_ns, self.trial_id, self.n, rows)

    @classmethod
    def _from_wire(cls, payload: Any) -> "StateBatch":
        obj = _unpack(payload, cls.MAX_BYTES)
        if type(obj) is not tuple:
            raise MalformedPayload(f"top level is {type(obj).__name__}, expected array")
        _check_header(obj, cls.KIND, cls.LENGTH)
        _, _, seq, stamp, trial_id, n, rows = obj
        n = _uint(n, "n")
        if not 1 <= n <= MAX_ROWS:
            raise InvalidValue(f"n={n} outside [1, {MAX_ROWS}]")
        if type(rows) is not bytes:
            raise WrongFieldType(f"rows is {type(rows).__name__}, expected bin")
        if len(rows) != n * ROW.size:
            raise WrongLength(f"rows of {len(rows)} bytes, expected n ({n}) x {ROW.size}")
        values = _ROWS[n].unpack(rows)
        total = sum(values)
        # a finite sum means every value is finite, unless huge values overflowed it: then look
        if total - total != 0.0 and not all(math.isfinite(v) for v in values):
            raise NonFinite("a row holds NaN/inf")
        first = values[0]
        if first < 0 or first != int(first):
            raise InvalidValue(f"first sample number {first!r} is not a non-negative integer")
        for i in range(n):
            base = i * 22
            if values[base] != first + i:
                raise InvalidValue(f"row {i} has sample {values[base]!r}, expected {first + i!r}")
            flags = values[base + 21]
            if flags < 0 or flags != int(flags):
                raise InvalidValue(f"row {i}: flags {flags!r} is not a non-negative integer")
        msg = _new(cls)
        msg.__dict__.update(seq=_uint(seq, "seq"), stamp_ns=_uint(stamp, "stamp_ns"),
                            trial_id=_uint(trial_id, "trial_id"), n=n, values=values)  # fmt: skip
        return msg

    def state(self, i: int) -> HapticState:
        """Row ``i`` as a :class:`HapticState` (``stamp_ns`` is the batch's)."""
        if not -self.n <= i < self.n:
            raise IndexError(f"row {i} of a batch of {self.n}")
        b = (i % self.n) * 22
        v = self.values
        msg = _new(HapticState)
        msg.__dict__.update(
            seq=int(v[b]), stamp_ns=self.stamp_ns, device_time_s=v[b + 1], trial_id=self.trial_id,
            trial_time_s=v[b + 2], position_m=v[b + 3:b + 6], velocity_m_s=v[b + 6:b + 9],
            acceleration_m_s2=v[b + 9:b + 12], force_n=v[b + 12:b + 15],
            applied_force_n=v[b + 15:b + 18], assist_force_n=v[b + 18:b + 21],
            flags=int(v[b + 21]),
        )  # fmt: skip
        return msg

    def states(self) -> list[HapticState]:
        """Every row, oldest first."""
        return [self.state(i) for i in range(self.n)]

    @property
    def first_seq(self) -> int:
        """Sample number of the first row."""
        return int(self.values[0])

    @property
    def last_seq(self) -> int:
        """Sample number of the last row (what a command answering this batch names)."""
        return int(self.values[(self.n - 1) * 22])


def encode_batch(seq: int, stamp_ns: int, trial_id: int, n: int, rows: bytes) -> bytes:
    """Hot-path encoder: ``rows`` is ``n × 22`` float64 already packed (:data:`ROW`)."""
    return _packb([SCHEMA_VERSION, "states", seq, stamp_ns, trial_id, n, rows])


def decode_states(payload: Any) -> list[HapticState]:
    """Every sample of one state message, validated (raises a DecodeError subclass)."""
    return StateBatch._from_wire(payload).states()
