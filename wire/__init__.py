"""The wire contract of the rehab system: key expressions, messages and codecs, QoS, network.

Every service imports these and nothing else defines a key or a payload layout (the layouts are
listed in :mod:`wire.messages`, the keys in :mod:`wire.keys`)::

    from wire import Keys, StateBatch, ForceCommand, encode, decode, DecodeCounters
"""

from wire.errors import (
    DECODE_REASONS,
    DecodeError,
    InvalidIdError,
    InvalidSettingsError,
    InvalidValue,
    MalformedPayload,
    NonFinite,
    OversizedPayload,
    UnknownVersion,
    WireError,
    WrongFieldType,
    WrongKind,
    WrongLength,
)
from wire.keys import Keys, trial_id_from_key, validate_id, validate_prefix
from wire.messages import (
    KINDS,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    ZERO3,
    CommandFlags,
    ControlReply,
    ControlRequest,
    DecodeCounters,
    DeviceStatus,
    FaultEvent,
    ForceCommand,
    JobEvent,
    ModelAnnouncement,
    ModelBlob,
    RecordingEvent,
    ServiceStatus,
    SessionEvent,
    StateFlags,
    TrialRecord,
    TrialSummary,
    decode,
    encode,
    encode_command,
)
from wire.state_batch import COLUMNS, HapticState, StateBatch, decode_states, encode_batch

# The network layer and request/reply load zenoh: imported on first use only, so a pure core
# that needs two flag enums or a codec (gateway.safety, assist.controller) never loads zenoh.
_LAZY = {
    "NetworkSettings": "wire.network", "add_network_arguments": "wire.network",
    "validate_endpoint": "wire.network", "PeerUnavailable": "wire.rpc", "RemoteError": "wire.rpc",
    "RpcError": "wire.rpc", "call": "wire.rpc", "serve_control": "wire.rpc",
}  # fmt: skip


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'wire' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value

__all__ = [
    "DECODE_REASONS", "DecodeError", "InvalidIdError", "InvalidSettingsError", "InvalidValue",
    "MalformedPayload", "NonFinite", "OversizedPayload", "UnknownVersion", "WireError",
    "WrongFieldType", "WrongKind", "WrongLength",
    "Keys", "trial_id_from_key", "validate_id", "validate_prefix",
    "KINDS", "MESSAGE_TYPES", "SCHEMA_VERSION", "ZERO3", "CommandFlags", "ControlReply",
    "ControlRequest", "DecodeCounters", "DeviceStatus", "FaultEvent", "ForceCommand",
    "HapticState", "JobEvent", "ModelAnnouncement", "ModelBlob", "RecordingEvent", "ServiceStatus", "SessionEvent",
    "StateFlags", "TrialRecord", "TrialSummary", "decode", "encode", "encode_command",
    "COLUMNS", "StateBatch", "decode_states", "encode_batch",
    "NetworkSettings", "add_network_arguments", "validate_endpoint",
    "PeerUnavailable", "RemoteError", "RpcError", "call", "serve_control",
]  # fmt: skip
