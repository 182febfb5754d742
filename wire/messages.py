"""The message types of the rehab system and their msgpack codecs: the wire contract.

Every message carries a schema version, a kind tag, a sequence number ``seq`` (uint64) and a
send time ``stamp_ns`` (uint64, the sender's ``time.time_ns()``). :data:`MESSAGE_TYPES` lists
them all (the key each travels on is in :mod:`wire.keys`). Two encodings:

* The fast messages use a FIXED LIST LAYOUT, a msgpack array whose position gives the field::

      StateBatch   = [1, "states", seq, stamp_ns, trial_id, n, rows]              (7 items)
      ForceCommand = [1, "command", seq, stamp_ns, sender, device_id, trial_id, task,
                      state_seq, force_n[3], flags, model_version, hold_s]      (13 items)

  ``StateBatch`` (:mod:`wire.state_batch`) carries every 1 kHz device sample since the previous
  message as ``n`` rows of 22 float64 (``rows`` a bin, :data:`wire.state_batch.COLUMNS` order);
  a consumer reads each row as a :class:`~wire.state_batch.HapticState`, which is a view and is
  never sent on its own. ``ForceCommand`` carries its 3-vector as a nested array of 3 floats.
  (ZENOH_NOTES: a list costs ~0.7/0.35 µs to pack/unpack against ~1.0/1.7 µs for a dict; a
  struct frame would be cheaper but its validation could not reject a bool or a str in place of
  a float — it cannot carry one — and every other service would need the layout by heart.
  Measured in ``tests/contract/test_codec_speed.py``. The batch is a struct frame inside msgpack
  because its rows are the gateway's own record rows, checked finite on decode.)

* The low-rate messages are msgpack maps ``{"v": 1, "k": kind, "seq": .., "stamp_ns": .., ...}``
  with every field required (but those a kind lists in ``OPTIONAL``, added later: absent, they
  take their default) and no unknown field accepted.

:func:`encode` never validates (the hot path stays lean); :func:`decode` always does, and raises
a :class:`~wire.errors.DecodeError` whose ``reason`` names the defect. Loops use
:meth:`DecodeCounters.try_decode`, which returns ``None`` and counts instead of raising.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Callable, ClassVar, TypeVar

from wire.codec import (  # noqa: F401 - SCHEMA_VERSION, ZERO3 re-exported (part of the contract)
    SCHEMA_VERSION,
    SUPPORTED_VERSIONS,
    ZERO3,
    Vec3,
    _check_header,
    _float,
    _new,
    _packb,
    _uint,
    _unpack,
    _vec3,
)
from wire.errors import (
    DecodeError,
    InvalidValue,
    MalformedPayload,
    OversizedPayload,
    UnknownVersion,
    WrongFieldType,
    WrongKind,
    WrongLength,
)
from wire.flags import CommandFlags, StateFlags  # noqa: F401 - re-exported (the flags travel in these messages)
from wire.state_batch import StateBatch

_JSON_DEPTH = 6


# ---------------------------------------------------------------------------------------------
# the command (fixed list layout; the state stream is wire.state_batch)


@dataclass(frozen=True)
class ForceCommand:
    """An assist force for one device's running trial, answering the state numbered ``state_seq``.

    ``force_n`` (3,) N is the assist to add on top of the task impedance (before device-side
    safety). The command names whom it is for (``device_id``, ``trial_id``, ``task``) so a
    gateway refuses one meant for another device or trial, who sent it (``sender``: a random
    id per assist instance, so two publishers cannot interleave), the model that computed it
    (``model_version``, 0 = none) and how long it may be held (``hold_s``: the gateway holds it
    at most this long, capped by its own limit, then its watchdog ramps the assist to zero).
    """

    seq: int
    stamp_ns: int
    state_seq: int
    force_n: Vec3
    flags: int = 0
    model_version: int = 0
    device_id: str = ""
    trial_id: int = 0
    task: str = ""
    sender: int = 0
    hold_s: float = 0.008

    KIND: ClassVar[str] = "command"
    # two ids of up to 128 characters, each up to 4 bytes in UTF-8, plus the fixed fields
    MAX_BYTES: ClassVar[int] = 1280
    LENGTH: ClassVar[int] = 13

    def _to_wire(self) -> bytes:
        return encode_command(
            self.seq, self.stamp_ns, self.state_seq, _vlist(self.force_n), int(self.flags),
            self.model_version, self.device_id, self.trial_id, self.task, self.sender,
            self.hold_s,
        )  # fmt: skip

    @classmethod
    def _from_wire(cls, payload: Any) -> "ForceCommand":
        obj = _unpack(payload, cls.MAX_BYTES)
        if type(obj) is not tuple:
            raise MalformedPayload(f"top level is {type(obj).__name__}, expected array")
        _check_header(obj, cls.KIND, cls.LENGTH)
        _, _, seq, stamp, sender, device_id, trial_id, task, state_seq, force, flags, model_version, hold = obj
        hold_s = _float(hold, "hold_s")
        if not 0.0 < hold_s <= 1.0:
            raise InvalidValue(f"hold_s={hold_s!r} must be in (0, 1] s")
        msg = _new(cls)
        msg.__dict__.update(
            seq=_uint(seq, "seq"),
            stamp_ns=_uint(stamp, "stamp_ns"),
            state_seq=_uint(state_seq, "state_seq"),
            force_n=_vec3(force, "force_n"),
            flags=_uint(flags, "flags"),
            model_version=_uint(model_version, "model_version"),
            device_id=_short_str(device_id, "device_id"),
            trial_id=_uint(trial_id, "trial_id"),
            task=_short_str(task, "task"),
            sender=_uint(sender, "sender"),
            hold_s=hold_s,
        )
        return msg


def encode_command(
    seq: int, stamp_ns: int, state_seq: int, force_n: Any, flags: int, model_version: int,
    device_id: str, trial_id: int, task: str, sender: int, hold_s: float,
) -> bytes:  # fmt: skip
    """Hot-path encoder of a ForceCommand: ``force_n`` a list/tuple of 3 Python floats.

    Layout: ``[1, "command", seq, stamp_ns, sender, device_id, trial_id, task, state_seq,
    force_n[3], flags, model_version, hold_s]`` (13 items).
    """
    return _packb([SCHEMA_VERSION, "command", seq, stamp_ns, sender, device_id, trial_id, task,
                   state_seq, force_n, flags, model_version, hold_s])  # fmt: skip


def _short_str(value: Any, name: str, max_len: int = 128) -> str:
    if type(value) is not str:
        raise WrongFieldType(f"{name}={value!r} ({type(value).__name__}), expected str")
    if len(value) > max_len:
        raise InvalidValue(f"{name} has {len(value)} characters > {max_len}")
    return value


def _vlist(v: Any) -> list[float]:
    return [float(v[0]), float(v[1]), float(v[2])]


# ---------------------------------------------------------------------------------------------
# low-rate messages (msgpack maps, schema-checked)

Checker = Callable[[Any, str], Any]


def _str(max_len: int = 256) -> Checker:
    def check(value: Any, name: str) -> str:
        if type(value) is not str:
            raise WrongFieldType(f"{name}={value!r} ({type(value).__name__}), expected str")
        if len(value) > max_len:
            raise InvalidValue(f"{name} has {len(value)} characters > {max_len}")
        return value

    return check


def _enum(*allowed: str) -> Checker:
    def check(value: Any, name: str) -> str:
        if type(value) is not str:
            raise WrongFieldType(f"{name}={value!r}, expected one of {allowed}")
        if value not in allowed:
            raise InvalidValue(f"{name}={value!r}, expected one of {allowed}")
        return value

    return check


def _bool(value: Any, name: str) -> bool:
    if type(value) is not bool:
        raise WrongFieldType(f"{name}={value!r} ({type(value).__name__}), expected bool")
    return value


def _bytes(max_len: int) -> Checker:
    def check(value: Any, name: str) -> bytes:
        if type(value) is not bytes:
            raise WrongFieldType(f"{name} is {type(value).__name__}, expected bin")
        if len(value) > max_len:
            raise OversizedPayload(f"{name} of {len(value)} bytes > {max_len}")
        return value

    return check


def _str_tuple(value: Any, name: str) -> tuple[str, ...]:
    if type(value) is not tuple:
        raise WrongFieldType(f"{name} is {type(value).__name__}, expected array of str")
    for item in value:
        if type(item) is not str:
            raise WrongFieldType(f"{name} holds {item!r}, expected str")
    return value


def _plain(value: Any, name: str, depth: int = 0) -> Any:
    """Validate a JSON-like value (str keys, finite floats) and return it with lists/dicts."""
    if depth > _JSON_DEPTH:
        raise InvalidValue(f"{name} nested deeper than {_JSON_DEPTH}")
    t = type(value)
    if t is float:
        return _float(value, name)
    if t in (int, str, bool) or value is None:
        return value
    if t is tuple or t is list:
        return [_plain(v, f"{name}[{i}]", depth + 1) for i, v in enumerate(value)]
    if t is dict:
        out = {}
        for k, v in value.items():
            if type(k) is not str:
                raise WrongFieldType(f"{name} has key {k!r}, expected str")
            out[k] = _plain(v, f"{name}.{k}", depth + 1)
        return out
    raise WrongFieldType(f"{name} holds a {t.__name__}")


def _dict(value: Any, name: str) -> dict:
    if type(value) is not dict:
        raise WrongFieldType(f"{name} is {type(value).__name__}, expected map")
    return _plain(value, name)


_COMMON: dict[str, Checker] = {"seq": _uint, "stamp_ns": _uint}
_MAX_SIGNATURE_BYTES = 128  # Ed25519 needs 64; room for another scheme without a schema change


class _MapMessage:
    """Mixin: schema-checked msgpack-map codec driven by the class's ``SCHEMA``."""

    KIND: ClassVar[str]
    MAX_BYTES: ClassVar[int]
    SCHEMA: ClassVar[dict[str, Checker]]
    # Fields added after a kind was first sent: a message without one (an older sender's)
    # decodes with the field's default instead of being refused. Every other field is required.
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()

    def _to_wire(self) -> bytes:
        body: dict[str, Any] = {"v": SCHEMA_VERSION, "k": self.KIND}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            body[f.name] = list(value) if isinstance(value, tuple) else value
        return _packb(body, use_bin_type=True)

    @classmethod
    def _from_wire(cls, payload: Any):
        obj = _unpack(payload, cls.MAX_BYTES)
        if type(obj) is not dict:
            raise MalformedPayload(f"top level is {type(obj).__name__}, expected map")
        kind, version = obj.get("k"), obj.get("v")
        if kind != cls.KIND:
            raise WrongKind(f"kind {kind!r}, expected {cls.KIND!r}")
        if type(version) is not int or version not in SUPPORTED_VERSIONS:
            raise UnknownVersion(f"schema version {version!r}")
        schema = {**_COMMON, **cls.SCHEMA}
        names = set(obj) - {"k", "v"}
        missing, extra = set(schema) - names - cls.OPTIONAL, names - set(schema)
        if missing or extra:
            raise WrongLength(f"{cls.KIND}: missing fields {sorted(missing)}, unexpected {sorted(extra)}")
        values = {name: check(obj[name], name) for name, check in schema.items() if name in names}
        try:
            return cls(**values)  # type: ignore[call-arg]
        except ValueError as exc:  # a cross-field check in __post_init__
            raise InvalidValue(str(exc)) from None


@dataclass(frozen=True)
class SessionEvent(_MapMessage):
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
class DeviceStatus(_MapMessage):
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
class FaultEvent(_MapMessage):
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
class ModelAnnouncement(_MapMessage):
    """The current model of a task: where to fetch it (``key``) and what it is."""

    seq: int
    stamp_ns: int
    task: str
    model_id: str  # hex content hash of the package (its body: not its provenance)
    version: int  # monotonic per task, 1, 2, ...
    size_bytes: int
    n_components: int
    created_at: float  # unix time, s
    key: str  # {prefix}/models/{task}/versions/{model_id}
    # The learner's Ed25519 signature of (task, model_id, version) (wire.model_signing); b"" from
    # an unsigned (or older) sender, which a verifying assist refuses.
    signature: bytes = b""

    KIND: ClassVar[str] = "model_announcement"
    MAX_BYTES: ClassVar[int] = 4 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "task": _str(128),
        "model_id": _str(128),
        "version": _uint,
        "size_bytes": _uint,
        "n_components": _uint,
        "created_at": _float,
        "key": _str(512),
        "signature": _bytes(_MAX_SIGNATURE_BYTES),
    }
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"signature"})

    def __post_init__(self) -> None:
        if self.model_id and not all(c in "0123456789abcdef" for c in self.model_id):
            raise ValueError(f"model_id {self.model_id!r} is not lower-case hex")


@dataclass(frozen=True)
class ModelBlob(_MapMessage):
    """A stored model version; ``body`` is opaque to the wire (learner's format)."""

    seq: int
    stamp_ns: int
    task: str
    model_id: str
    version: int
    content_type: str  # e.g. 'application/x-rehab-gmm+msgpack'
    body: bytes
    signature: bytes = b""  # as ModelAnnouncement.signature: the blob verifies on its own

    KIND: ClassVar[str] = "model_blob"
    MAX_BYTES: ClassVar[int] = 16 * 1024 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "task": _str(128),
        "model_id": _str(128),
        "version": _uint,
        "content_type": _str(128),
        "body": _bytes(16 * 1024 * 1024),
        "signature": _bytes(_MAX_SIGNATURE_BYTES),
    }
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"signature"})


@dataclass(frozen=True)
class ControlRequest(_MapMessage):
    """A request to a control queryable: ``op`` names it, ``params`` carries its arguments."""

    seq: int
    stamp_ns: int
    op: str
    params: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "control_request"
    MAX_BYTES: ClassVar[int] = 64 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {"op": _str(64), "params": _dict}


@dataclass(frozen=True)
class ControlReply(_MapMessage):
    """The reply to a ControlRequest: ``ok`` or an ``error`` message; ``result`` data."""

    seq: int
    stamp_ns: int
    op: str
    ok: bool
    error: str = ""
    result: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "control_reply"
    MAX_BYTES: ClassVar[int] = 1024 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "op": _str(64),
        "ok": _bool,
        "error": _str(4096),
        "result": _dict,
    }


@dataclass(frozen=True)
class ServiceStatus(_MapMessage):
    """Counters of a non-device service (assist, learner), published at a low rate."""

    seq: int
    stamp_ns: int
    service: str
    instance: str
    counters: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "service_status"
    MAX_BYTES: ClassVar[int] = 64 * 1024
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "service": _str(64),
        "instance": _str(128),
        "counters": _dict,
    }


@dataclass(frozen=True)
class RecordingEvent(_MapMessage):
    """The learner's verdict on one trial's recording: ``stored`` (``n_samples``, ``source``:
    stream / repaired / device) or ``refused`` (``reason``). Whoever waits for a recording
    listens for it instead of polling the learner; the learner's ``trials`` op stays the
    fallback for an event missed."""

    seq: int
    stamp_ns: int
    event: str  # 'stored' | 'refused'
    trial_uid: str
    device_id: str
    trial_id: int  # the gateway's trial number
    session_id: str = ""
    n_samples: int = 0
    source: str = ""
    reason: str = ""

    KIND: ClassVar[str] = "recording_event"
    MAX_BYTES: ClassVar[int] = 16 * 1024
    EVENTS: ClassVar[tuple[str, ...]] = ("stored", "refused")
    SCHEMA: ClassVar[dict[str, Checker]] = {
        "event": _enum(*EVENTS),
        "trial_uid": _str(256),
        "device_id": _str(128),
        "trial_id": _uint,
        "session_id": _str(128),
        "n_samples": _uint,
        "source": _str(32),
        "reason": _str(4096),
    }


@dataclass(frozen=True)
class TrialRecord(_MapMessage):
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


# ---------------------------------------------------------------------------------------------
# public codec API

Message = (
    StateBatch | ForceCommand | SessionEvent | DeviceStatus | FaultEvent | ModelAnnouncement
    | ModelBlob | ControlRequest | ControlReply | ServiceStatus | TrialRecord | RecordingEvent
)  # fmt: skip
MESSAGE_TYPES: tuple[type, ...] = (
    StateBatch, ForceCommand, SessionEvent, DeviceStatus, FaultEvent, ModelAnnouncement,
    ModelBlob, ControlRequest, ControlReply, ServiceStatus, TrialRecord, RecordingEvent,
)  # fmt: skip
KINDS: dict[str, type] = {cls.KIND: cls for cls in MESSAGE_TYPES}

M = TypeVar("M")


def encode(msg: Any) -> bytes:
    """Encode a message to bytes (no validation; see :func:`decode`)."""
    to_wire = getattr(type(msg), "_to_wire", None)
    if to_wire is None:
        raise TypeError(f"{type(msg).__name__} is not a wire message")
    return to_wire(msg)


def decode(payload: Any, expected_type: type[M]) -> M:
    """Decode and validate ``payload`` (bytes or ZBytes) as ``expected_type``.

    Raises a :class:`~wire.errors.DecodeError` subclass whose ``reason`` names the defect.
    """
    from_wire = getattr(expected_type, "_from_wire", None)
    if from_wire is None:
        raise TypeError(f"{expected_type!r} is not a wire message type")
    return from_wire(payload)


class DecodeCounters:
    """Decode without raising, counting accepted messages and rejections by reason.

    One instance per subscribed stream; safe to update from a zenoh callback thread and read
    from another (plain int/dict updates under the GIL).
    """

    __slots__ = ("accepted", "rejected", "last_error")

    def __init__(self) -> None:
        self.accepted = 0
        self.rejected: dict[str, int] = {}
        self.last_error = ""

    def try_decode(self, payload: Any, expected_type: type[M]) -> M | None:
        """The decoded message, or None (and one more rejection counted) if invalid."""
        try:
            msg = expected_type._from_wire(payload)  # type: ignore[attr-defined]
        except DecodeError as exc:
            self.reject(exc.reason, str(exc))
            return None
        self.accepted += 1
        return msg

    def reject(self, reason: str, detail: str = "") -> None:
        """Count a rejection decided elsewhere (e.g. a wrong key, an out-of-range value)."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_error = detail or reason

    @property
    def total_rejected(self) -> int:
        """Rejections of every reason."""
        return sum(self.rejected.values())

    def snapshot(self) -> dict[str, int]:
        """A copy of the rejection counts by reason."""
        return dict(self.rejected)
