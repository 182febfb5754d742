"""The msgpack primitives every wire codec is built from: the header, the field checks.

Internal to ``wire``: :mod:`wire.messages` and :mod:`wire.state_batch` build their messages
from these (so both share one header rule and one definition of a valid uint, float and
3-vector); nothing outside the package imports them. Each check raises the
:class:`~wire.errors.DecodeError` subclass whose ``reason`` names the defect.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack

from wire.errors import (
    InvalidValue,
    MalformedPayload,
    NonFinite,
    OversizedPayload,
    UnknownVersion,
    WrongFieldType,
    WrongKind,
    WrongLength,
)

SCHEMA_VERSION = 1
SUPPORTED_VERSIONS = frozenset({1})
_UINT64_MAX = 2**64 - 1

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)


def _as_bytes(payload: Any) -> bytes:
    if type(payload) is bytes:
        return payload
    if isinstance(payload, (bytearray, memoryview)):
        return bytes(payload)
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    if to_bytes is not None and not isinstance(payload, int):
        return to_bytes()
    raise MalformedPayload(f"payload of type {type(payload).__name__}, expected bytes")


def _unpack(payload: Any, max_bytes: int) -> Any:
    data = _as_bytes(payload)
    if len(data) > max_bytes:
        raise OversizedPayload(f"{len(data)} bytes > max {max_bytes}")
    if not data:
        raise MalformedPayload("empty payload")
    try:
        return msgpack.unpackb(data, use_list=False, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as exc:
        # ValueError covers truncation, ExtraData (trailing bytes), FormatError, StackError
        # and invalid UTF-8; TypeError an unhashable map key.
        raise MalformedPayload(f"not a msgpack message: {type(exc).__name__}: {exc}") from None


def _uint(value: Any, name: str) -> int:
    if type(value) is not int:
        raise WrongFieldType(f"{name}={value!r} ({type(value).__name__}), expected uint")
    if value < 0 or value > _UINT64_MAX:
        raise InvalidValue(f"{name}={value} outside uint64")
    return value


def _float(value: Any, name: str) -> float:
    t = type(value)
    if t is float:
        if value - value != 0.0:  # NaN or ±inf
            raise NonFinite(f"{name}={value!r}")
        return value
    if t is int:
        return float(value)
    raise WrongFieldType(f"{name}={value!r} ({t.__name__}), expected float")


def _vec3(value: Any, name: str) -> Vec3:
    if type(value) is not tuple:
        raise WrongFieldType(f"{name} is {type(value).__name__}, expected array of 3 floats")
    if len(value) != 3:
        raise WrongLength(f"{name} has {len(value)} elements, expected 3")
    x, y, z = value
    if type(x) is float and type(y) is float and type(z) is float:
        s = x + y + z
        # s - s is 0.0 for any finite sum; confirm per element (a huge finite sum can overflow)
        if s - s != 0.0 and not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise NonFinite(f"{name}={value!r}")
        return value
    return (_float(x, name), _float(y, name), _float(z, name))


def _check_header(obj: tuple, kind: str, length: int) -> None:
    if len(obj) < 2:
        raise WrongLength(f"array of {len(obj)} items, expected {length}")
    version, got_kind = obj[0], obj[1]
    if got_kind != kind:
        raise WrongKind(f"kind {got_kind!r}, expected {kind!r}")
    if type(version) is not int or version not in SUPPORTED_VERSIONS:
        raise UnknownVersion(f"schema version {version!r}, supported {sorted(SUPPORTED_VERSIONS)}")
    if len(obj) != length:
        raise WrongLength(f"{kind} array of {len(obj)} items, expected {length}")


_new = object.__new__
_packb = msgpack.packb
