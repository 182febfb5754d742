"""The wire package's exceptions, drawn in one place.

::

    WireError
     ├── InvalidIdError (also ValueError)      a device/task/service id or prefix unusable in a key
     ├── InvalidSettingsError (also ValueError) a network setting refused at start-up
     ├── ModelSignatureError (also ValueError)  a model version not signed by a trusted key;
     │                                          ``.reason`` "unsigned" or "bad_signature"
     └── DecodeError (also ValueError)          a payload rejected; ``.reason`` is a short code
          ├── MalformedPayload      "malformed"       not msgpack / truncated / not the top-level type
          ├── OversizedPayload      "oversized"       longer than the kind's maximum
          ├── WrongKind             "wrong_kind"      another message's kind tag
          ├── UnknownVersion        "unknown_version" a schema version this code does not read
          ├── WrongLength           "wrong_length"    a fixed layout or a vector of the wrong length
          ├── WrongFieldType        "wrong_type"      e.g. a str or bool where a float belongs
          ├── NonFinite             "non_finite"      NaN or ±inf in a float field
          └── InvalidValue          "invalid_value"   a value outside its domain (negative seq, unknown event)

Services never let a ``DecodeError`` reach their loop: they call
:meth:`wire.messages.DecodeCounters.try_decode`, which counts the rejection by ``reason``.
"""

from __future__ import annotations


class WireError(Exception):
    """Base of every error raised by the wire package."""


class InvalidIdError(WireError, ValueError):
    """An id or prefix that cannot be used as a key-expression chunk."""


class InvalidSettingsError(WireError, ValueError):
    """A network setting refused at start-up (bad mode, endpoint, size)."""


class ModelSignatureError(WireError, ValueError):
    """A model announcement or blob whose signature is missing or does not verify
    (:mod:`wire.model_signing`); ``reason`` is the countable code."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class DecodeError(WireError, ValueError):
    """A payload rejected by a decoder; ``reason`` is a short, countable code."""

    reason = "invalid"

    def __init__(self, detail: str = "") -> None:
        super().__init__(f"{self.reason}: {detail}" if detail else self.reason)
        self.detail = detail


class MalformedPayload(DecodeError):
    """Not msgpack, truncated, trailing bytes, or the wrong top-level container."""

    reason = "malformed"


class OversizedPayload(DecodeError):
    """Payload longer than the maximum allowed for its kind."""

    reason = "oversized"


class WrongKind(DecodeError):
    """A well-formed message of another kind."""

    reason = "wrong_kind"


class UnknownVersion(DecodeError):
    """A schema version this code does not read."""

    reason = "unknown_version"


class WrongLength(DecodeError):
    """A fixed layout or a 3-vector with the wrong number of elements."""

    reason = "wrong_length"


class WrongFieldType(DecodeError):
    """A field of the wrong type (bool or str where a number belongs, etc.)."""

    reason = "wrong_type"


class NonFinite(DecodeError):
    """NaN or infinity in a float field."""

    reason = "non_finite"


class InvalidValue(DecodeError):
    """A value outside its domain (negative sequence number, unknown event name...)."""

    reason = "invalid_value"


DECODE_REASONS: tuple[str, ...] = tuple(
    cls.reason
    for cls in (
        MalformedPayload,
        OversizedPayload,
        WrongKind,
        UnknownVersion,
        WrongLength,
        WrongFieldType,
        NonFinite,
        InvalidValue,
    )
)
