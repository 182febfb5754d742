"""How a model travels: the learner's announcement of a task's current model and the stored blob.

Both carry the learner's Ed25519 signature (:mod:`wire.model_signing`), so each verifies on its
own; map messages (:mod:`wire.map_codec`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from wire.codec import _float, _uint
from wire.map_codec import Checker, MapMessage, _bytes, _str

__all__ = ["ModelAnnouncement", "ModelBlob"]

_MAX_SIGNATURE_BYTES = 128  # Ed25519 needs 64; room for another scheme without a schema change


@dataclass(frozen=True)
class ModelAnnouncement(MapMessage):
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
class ModelBlob(MapMessage):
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
