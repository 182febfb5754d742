"""The model's wire/disk format: a msgpack envelope around a canonical, hashed payload.

Layout (schema version 2)::

    envelope = {"format": "rehab.impedance_model", "schema_version": 2,
                "sha256": <hex of sha256(payload)>, "payload": <bytes>,
                "provenance": {...}}                                    (optional, not hashed)
    payload  = msgpack({"arrays": {name: {"dtype": "<f8", "shape": [...], "data": <raw LE bytes>}},
                        "params": {...}, "state": {...}})

The payload is what determines the model's predictions — the learned arrays, the estimator's
settings, its dimensions and time range — packed canonically (map keys sorted at every level,
tuples as lists, floats as float64), so equal content gives equal bytes and its hash is the
content id, the ``model_id``: two identical fits share it. Provenance (trial ids, when and how
fast it was fitted, library versions) says how the model was made, not what it predicts, so it
travels beside the payload, outside the hash (:func:`split_provenance` takes it off).

Schema 1 blobs (provenance inside the payload, hence in the id) still load, with their old ids.
Loading checks, in order: msgpack well-formed, envelope shape, format name, schema version, hash,
payload shape, then each array's dtype/shape/length. Any failure is a :class:`ModelFormatError`.
"""

from __future__ import annotations

import hashlib
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "FORMAT_NAME", "SCHEMA_VERSION", "ModelFormatError", "encode_model", "decode_model",
    "split_provenance", "join_provenance",
]  # fmt: skip

FORMAT_NAME = "rehab.impedance_model"
SCHEMA_VERSION = 2
_DTYPES = {"<f8": np.dtype("<f8"), "<i8": np.dtype("<i8")}
_PAYLOAD_KEYS = {1: {"arrays", "params", "state", "provenance"}, 2: {"arrays", "params", "state"}}
_ENVELOPE_KEYS = {"format", "payload", "schema_version", "sha256"}


class ModelFormatError(ValueError):
    """A model blob that is corrupt, truncated, tampered with or of an unknown schema."""


def _canonical(value: Any) -> Any:
    """Sorted-key, list-only, plain-Python form of ``value`` for deterministic packing."""
    if isinstance(value, dict):
        return {str(k): _canonical(value[k]) for k in sorted(value, key=str)}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        raise TypeError("arrays go in the 'arrays' section, not in metadata")
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str, bytes)):
        return value
    raise TypeError(f"cannot serialise {type(value).__name__} in a model blob")


def _pack_array(arr: np.ndarray) -> dict:
    a = np.asarray(arr)
    dtype = "<i8" if a.dtype.kind in "iu" else "<f8"
    a = np.ascontiguousarray(a, dtype=_DTYPES[dtype])
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def _unpack_array(name: str, spec: Any) -> np.ndarray:
    if not isinstance(spec, dict) or set(spec) != {"dtype", "shape", "data"}:
        raise ModelFormatError(f"array {name!r} is not a {{dtype, shape, data}} map")
    dtype = _DTYPES.get(spec["dtype"]) if isinstance(spec["dtype"], str) else None
    if dtype is None:
        raise ModelFormatError(f"array {name!r} has unsupported dtype {spec['dtype']!r}")
    shape = spec["shape"]
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ModelFormatError(f"array {name!r} has an invalid shape {shape!r}")
    data = spec["data"]
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if not isinstance(data, bytes) or len(data) != expected:
        got = len(data) if isinstance(data, bytes) else type(data).__name__
        raise ModelFormatError(f"array {name!r} of shape {shape} needs {expected} bytes; got {got}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))


def encode_model(arrays: dict[str, np.ndarray], params: dict, state: dict, provenance: dict) -> tuple[bytes, str]:
    """Pack a model; returns ``(blob, model_id)`` with model_id the payload's sha256 hex.

    ``provenance`` goes beside the payload, so it is not part of ``model_id``.
    """
    payload = _canonical({"params": params, "state": state, "arrays": {}})
    payload["arrays"] = {k: _pack_array(arrays[k]) for k in sorted(arrays)}
    payload = {k: payload[k] for k in sorted(payload)}
    payload_bytes = msgpack.packb(payload, use_bin_type=True)
    digest = hashlib.sha256(payload_bytes).hexdigest()
    return _pack_envelope(payload_bytes, digest, _canonical(provenance)), digest


def _pack_envelope(payload_bytes: bytes, digest: str, provenance: dict | None) -> bytes:
    """The one canonical envelope (sorted keys), so splitting and joining give back equal bytes."""
    envelope: dict[str, Any] = {"format": FORMAT_NAME, "payload": payload_bytes}
    if provenance is not None:
        envelope["provenance"] = provenance
    envelope |= {"schema_version": SCHEMA_VERSION, "sha256": digest}
    return msgpack.packb(envelope, use_bin_type=True)


def _current_envelope(blob: bytes) -> dict:
    envelope = _unpack(bytes(blob), "model blob")
    if not (isinstance(envelope, dict) and envelope.get("format") == FORMAT_NAME
            and envelope.get("schema_version") == SCHEMA_VERSION
            and _ENVELOPE_KEYS <= set(envelope) <= _ENVELOPE_KEYS | {"provenance"}):  # fmt: skip
        raise ModelFormatError(f"not a {FORMAT_NAME} blob of schema {SCHEMA_VERSION}")
    return envelope


def split_provenance(blob: bytes) -> tuple[bytes, dict | None]:
    """``(content, provenance)``: the blob without its provenance (the bytes a content address
    hashes; they load as the same model, with empty provenance) and the provenance taken off."""
    envelope = _current_envelope(blob)
    provenance = envelope.get("provenance")
    return _pack_envelope(envelope["payload"], envelope["sha256"], None), provenance


def join_provenance(content: bytes, provenance: dict | None) -> bytes:
    """The inverse of :func:`split_provenance`."""
    envelope = _current_envelope(content)
    return _pack_envelope(envelope["payload"], envelope["sha256"],
                          None if provenance is None else _canonical(provenance))  # fmt: skip


def decode_model(blob: bytes) -> tuple[dict[str, np.ndarray], dict, dict, dict, str]:
    """Unpack and verify a blob: ``(arrays, params, state, provenance, model_id)``."""
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise ModelFormatError(f"a model blob must be bytes; got {type(blob).__name__}")
    envelope = _unpack(bytes(blob), "model blob")
    if not isinstance(envelope, dict) or not _ENVELOPE_KEYS <= set(envelope) <= _ENVELOPE_KEYS | {"provenance"}:
        keys = sorted(envelope) if isinstance(envelope, dict) else type(envelope).__name__
        raise ModelFormatError(f"not a model envelope (keys {keys})")
    if envelope["format"] != FORMAT_NAME:
        raise ModelFormatError(f"format is {envelope['format']!r}, expected {FORMAT_NAME!r}")
    schema = envelope["schema_version"]
    if type(schema) is not int or schema not in _PAYLOAD_KEYS:
        raise ModelFormatError(
            f"unsupported schema version {schema!r} (this build reads {sorted(_PAYLOAD_KEYS)})"
        )
    if schema == 1 and "provenance" in envelope:
        raise ModelFormatError("a schema 1 envelope has no provenance beside its payload")
    payload_bytes = envelope["payload"]
    if not isinstance(payload_bytes, bytes):
        raise ModelFormatError("payload is not bytes")
    digest = hashlib.sha256(payload_bytes).hexdigest()
    if digest != envelope["sha256"]:
        raise ModelFormatError(f"content hash mismatch: stored {envelope['sha256']!r}, computed {digest!r}")
    payload = _unpack(payload_bytes, "payload")
    if not isinstance(payload, dict) or set(payload) != _PAYLOAD_KEYS[schema]:
        raise ModelFormatError(f"payload must have keys {sorted(_PAYLOAD_KEYS[schema])}")
    if not all(isinstance(payload[k], dict) for k in _PAYLOAD_KEYS[schema]):
        raise ModelFormatError("payload sections must be maps")
    provenance = payload["provenance"] if schema == 1 else envelope.get("provenance", {})
    if not isinstance(provenance, dict):
        raise ModelFormatError(f"provenance is a {type(provenance).__name__}, expected a map")
    arrays = {name: _unpack_array(name, spec) for name, spec in payload["arrays"].items()}
    return arrays, payload["params"], payload["state"], provenance, digest


def _unpack(data: bytes, what: str) -> Any:
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise ModelFormatError(f"corrupt or truncated {what}: {exc}") from None
