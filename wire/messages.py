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
  take their default) and no unknown field accepted (:mod:`wire.map_codec`).

Where each message is defined, by its job: :mod:`wire.state_batch` (the state stream),
:mod:`wire.command` (the assist's command), :mod:`wire.device_messages` (what a gateway says:
SessionEvent, DeviceStatus, FaultEvent, TrialRecord), :mod:`wire.model_messages`
(ModelAnnouncement, ModelBlob), :mod:`wire.service_messages` (ControlRequest/Reply,
ServiceStatus, TrialSummary, the learner's RecordingEvent and JobEvent); the flags in
:mod:`wire.flags`, the loops' counting decoder in :mod:`wire.decode_counters`. This module is the one list of them all and the codec API;
``from wire.messages import X`` (or ``from wire import X``) works for every one.

:func:`encode` never validates (the hot path stays lean); :func:`decode` always does, and raises
a :class:`~wire.errors.DecodeError` whose ``reason`` names the defect. Loops use
:meth:`DecodeCounters.try_decode`, which returns ``None`` and counts instead of raising.
"""
from __future__ import annotations

from typing import Any, TypeVar

from wire.codec import SCHEMA_VERSION, ZERO3  # noqa: F401 - re-exported (part of the contract)
from wire.command import ForceCommand, encode_command
from wire.decode_counters import DecodeCounters
from wire.device_messages import DeviceStatus, FaultEvent, SessionEvent, TrialRecord
from wire.flags import CommandFlags, StateFlags  # noqa: F401 - re-exported (the flags travel in these messages)
from wire.model_messages import ModelAnnouncement, ModelBlob
from wire.service_messages import (
    ControlReply,
    ControlRequest,
    JobEvent,
    RecordingEvent,
    ServiceStatus,
    TrialSummary,
)
from wire.state_batch import StateBatch

__all__ = [
    "KINDS", "MESSAGE_TYPES", "Message", "SCHEMA_VERSION", "ZERO3", "CommandFlags", "ControlReply",
    "ControlRequest", "DecodeCounters", "DeviceStatus", "FaultEvent", "ForceCommand", "JobEvent",
    "ModelAnnouncement", "ModelBlob", "RecordingEvent", "ServiceStatus", "SessionEvent", "StateBatch", "StateFlags",
    "TrialRecord", "TrialSummary", "decode", "encode", "encode_command",
]  # fmt: skip

Message = (
    StateBatch | ForceCommand | SessionEvent | DeviceStatus | FaultEvent | ModelAnnouncement
    | ModelBlob | ControlRequest | ControlReply | ServiceStatus | TrialSummary | TrialRecord
    | RecordingEvent | JobEvent
)  # fmt: skip
MESSAGE_TYPES: tuple[type, ...] = (
    StateBatch, ForceCommand, SessionEvent, DeviceStatus, FaultEvent, ModelAnnouncement,
    ModelBlob, ControlRequest, ControlReply, ServiceStatus, TrialSummary, TrialRecord,
    RecordingEvent, JobEvent,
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
