"""A model version as it is stored, announced and fetched: the fitted model plus what it needs.

The assist service needs more than the GMM to use it: the task, which device axes the model's
dimensions are, and the Γ, Ψ eq. 2 was evaluated with (the same values must be used to estimate
the patient's hand). A :class:`ModelPackage` carries those with the model blob and provenance.
Layout (schema 2)::

    package = msgpack({"body": <bytes>, "sha256": sha256(body),
                       "provenance": {"metadata": {...}, "model": {...} | None}})
    body    = msgpack({"magic", "schema": 2, "task", "axes", "stiffness_n_m", "damping_n_s_m",
                       "model": <the model blob without its provenance>})

Its ``version_id`` is the sha256 of the body: everything that decides what the assist does with
the version (task, axes, Γ/Ψ, the model's arrays and settings), and nothing that says when or
from what it was made. So two identical fits share a version id, and any change to what the
version predicts is detected (:class:`PackageTampered`); this is the id the learner signs
(``wire.model_signing``), so the signature covers exactly the body.

Provenance — the training metadata (trial ids, created_at, fit time, software version, who) and
the model's own (``ImpedanceModel.provenance_``) — travels beside the body, outside the hash and
the signature. That is safe because nothing downstream of a signature check reads it: the
assist's intake keeps only :meth:`ModelPackage.content` of a fetched blob, and the record the
clinic shows (version, trials, created_at) is the learner's registry entry, served over the
learner's own control channel, not a blob's copy. Schema 1 packages (metadata inside the body,
the model blob whole) still load, under their old ids.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace

import msgpack
import numpy as np

from learner.serialization import ModelFormatError, join_provenance, split_provenance

__all__ = ["ModelPackage", "PackageFormatError", "PackageTampered", "PACKAGE_SCHEMA"]

PACKAGE_SCHEMA = 2
_READABLE = (1, 2)
_MAGIC = "rehab-model-package"
MAX_PACKAGE_BYTES = 16 * 1024 * 1024


class PackageFormatError(ValueError):
    """A model package blob is corrupt, truncated, tampered with or of an unknown schema."""


class PackageTampered(PackageFormatError):
    """A well-formed package whose body does not match its own hash: changed after it was made."""


def _matrix(value) -> list:
    return np.asarray(value, dtype=float).tolist()


@dataclass(frozen=True)
class ModelPackage:
    """Task, axes, eq. 2 parameters, the ImpedanceModel bytes and provenance metadata."""

    task: str
    axes: tuple[int, ...]
    stiffness_n_m: list | float
    damping_n_s_m: list | float
    model_blob: bytes
    metadata: dict = field(default_factory=dict)

    def to_bytes(self) -> bytes:
        """The package's canonical bytes: the hashed body, its hash, the provenance beside."""
        model, model_provenance = _split(self.model_blob)
        body = {
            "magic": _MAGIC,
            "schema": PACKAGE_SCHEMA,
            "task": self.task,
            "axes": list(self.axes),
            "stiffness_n_m": _matrix(self.stiffness_n_m),
            "damping_n_s_m": _matrix(self.damping_n_s_m),
            "model": model,
        }
        packed = msgpack.packb(body, use_bin_type=True)
        digest = hashlib.sha256(packed).digest()
        provenance = {"metadata": self.metadata, "model": model_provenance}
        return msgpack.packb({"body": packed, "sha256": digest, "provenance": provenance}, use_bin_type=True)

    @property
    def version_id(self) -> str:
        """Hex sha256 of the canonical body: the version's content address."""
        return version_id_of(self.to_bytes())

    def content(self) -> "ModelPackage":
        """This package without its provenance: only what its version id vouches for."""
        return replace(self, model_blob=_split(self.model_blob)[0], metadata={})

    @classmethod
    def from_bytes(cls, blob: bytes) -> "ModelPackage":
        """Decode and verify a package; raises :class:`PackageFormatError` with the reason."""
        body, provenance = _verified_body(blob)
        try:
            if body["schema"] == 1:  # metadata inside the body, the model blob whole
                model_blob, metadata = bytes(body["model"]), dict(body.get("metadata") or {})
            else:
                model_blob = _join(bytes(body["model"]), provenance["model"])
                metadata = dict(provenance["metadata"])
            pkg = cls(
                task=str(body["task"]),
                axes=tuple(int(a) for a in body["axes"]),
                stiffness_n_m=body["stiffness_n_m"],
                damping_n_s_m=body["damping_n_s_m"],
                model_blob=model_blob,
                metadata=metadata,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise PackageFormatError(f"model package is missing or has a bad field: {exc}") from None
        return pkg

    def load_model(self):
        """The ImpedanceModel inside (raises the model's own format error if it is bad)."""
        from learner.impedance_model import ImpedanceModel

        return ImpedanceModel.from_bytes(self.model_blob)


def _split(model_blob: bytes) -> tuple[bytes, dict | None]:
    """The model's content and its provenance; a blob of another format is content whole."""
    try:
        return split_provenance(model_blob)
    except ModelFormatError:  # an older model blob, or opaque bytes: hashed as they are
        return bytes(model_blob), None


def _join(model: bytes, provenance: dict | None) -> bytes:
    return model if provenance is None else join_provenance(model, provenance)


def _verified_body(blob: bytes) -> tuple[dict, dict]:
    """``(body, provenance)`` of a package whose body matches its hash."""
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise PackageFormatError(f"model package must be bytes; got {type(blob).__name__}")
    if len(blob) > MAX_PACKAGE_BYTES:
        raise PackageFormatError(f"model package is {len(blob)} bytes; the limit is {MAX_PACKAGE_BYTES}")
    try:
        outer = msgpack.unpackb(bytes(blob), raw=False)
        packed, digest = outer["body"], outer["sha256"]
        if hashlib.sha256(packed).digest() != digest:
            raise PackageTampered("model package hash mismatch: corrupt or tampered")
        body = msgpack.unpackb(packed, raw=False)
        provenance = outer.get("provenance")
    except PackageFormatError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise PackageFormatError(f"model package is not valid msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(body, dict) or body.get("magic") != _MAGIC:
        raise PackageFormatError("not a model package (magic missing)")
    if body.get("schema") not in _READABLE:
        raise PackageFormatError(
            f"model package schema {body.get('schema')!r} is not supported (expected one of {_READABLE})"
        )
    if body["schema"] >= 2 and not (isinstance(provenance, dict) and set(provenance) == {"metadata", "model"}
                                    and isinstance(provenance["metadata"], dict)
                                    and isinstance(provenance["model"], (dict, type(None)))):  # fmt: skip
        raise PackageFormatError("model package provenance must be {metadata: map, model: map | nil}")
    return body, provenance or {}


def version_id_of(blob: bytes) -> str:
    """The version id of a package blob (verifies it first)."""
    _verified_body(blob)
    outer = msgpack.unpackb(bytes(blob), raw=False)
    return hashlib.sha256(outer["body"]).hexdigest()
