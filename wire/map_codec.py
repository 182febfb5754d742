"""The low-rate messages' codec: msgpack maps checked field by field against a ``SCHEMA``.

A map message is ``{"v": 1, "k": kind, "seq": .., "stamp_ns": .., ...}`` with every field
required (but those a kind lists in ``OPTIONAL``, added later: absent, they take their default)
and no unknown field accepted. :class:`MapMessage` is the mixin that encodes and decodes one
from its dataclass fields; the checkers below (``_str(128)``, ``_enum(...)``, ``_dict`` ...) are
what a ``SCHEMA`` is written in. Each raises the :class:`~wire.errors.DecodeError` subclass whose
``reason`` names the defect. Internal to ``wire``: the messages are in the modules by their job
(:mod:`wire.messages` lists them all).
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Callable, ClassVar

from wire.codec import SCHEMA_VERSION, SUPPORTED_VERSIONS, _float, _packb, _uint, _unpack
from wire.errors import (
    InvalidValue,
    MalformedPayload,
    OversizedPayload,
    UnknownVersion,
    WrongFieldType,
    WrongKind,
    WrongLength,
)

_JSON_DEPTH = 6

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


def _optional(check: Checker) -> Checker:
    """``check``, or None (a measure that could not be computed, e.g. without a model)."""

    def optional(value: Any, name: str) -> Any:
        return None if value is None else check(value, name)

    return optional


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


class MapMessage:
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
        return cls._from_fields(obj)

    @classmethod
    def _from_fields(cls, obj: dict):
        """The message from a map of its fields (a kind and version in it are not fields),
        every one checked by ``SCHEMA``."""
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
