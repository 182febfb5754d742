"""A model version as it is stored, announced and fetched: the fitted model plus what it needs.

The assist service needs more than the GMM to use it: the task, which device axes the model's
dimensions are, and the Γ, Ψ eq. 2 was evaluated with (the same values must be used to estimate
the patient's hand). A :class:`ModelPackage` carries those with the model blob and provenance.
Its ``version_id`` is the sha256 of its canonical bytes, so a version is immutable and
content-addressed: the same bytes always have the same id, and any changed byte is detected.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import msgpack
import numpy as np

__all__ = ["ModelPackage", "PackageFormatError", "PackageTampered", "PACKAGE_SCHEMA"]

PACKAGE_SCHEMA = 1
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
        body = {
            "magic": _MAGIC,
            "schema": PACKAGE_SCHEMA,
            "task": self.task,
            "axes": list(self.axes),
            "stiffness_n_m": _matrix(self.stiffness_n_m),
            "damping_n_s_m": _matrix(self.damping_n_s_m),
            "model": bytes(self.model_blob),
            "metadata": self.metadata,
        }
        packed = msgpack.packb(body, use_bin_type=True)
        digest = hashlib.sha256(packed).digest()
        return msgpack.packb({"body": packed, "sha256": digest}, use_bin_type=True)

    @property
    def version_id(self) -> str:
        """Hex sha256 of the canonical body: the version's content address."""
        return version_id_of(self.to_bytes())

    @classmethod
    def from_bytes(cls, blob: bytes) -> "ModelPackage":
        """Decode and verify a package; raises :class:`PackageFormatError` with the reason."""
        body = _verified_body(blob)
        try:
            axes = tuple(int(a) for a in body["axes"])
            pkg = cls(
                task=str(body["task"]),
                axes=axes,
                stiffness_n_m=body["stiffness_n_m"],
                damping_n_s_m=body["damping_n_s_m"],
                model_blob=bytes(body["model"]),
                metadata=dict(body.get("metadata") or {}),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise PackageFormatError(f"model package is missing or has a bad field: {exc}") from None
        return pkg

    def load_model(self):
        """The ImpedanceModel inside (raises the model's own format error if it is bad)."""
        from learner.impedance_model import ImpedanceModel

        return ImpedanceModel.from_bytes(self.model_blob)


def _verified_body(blob: bytes) -> dict:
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
    except PackageFormatError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise PackageFormatError(f"model package is not valid msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(body, dict) or body.get("magic") != _MAGIC:
        raise PackageFormatError("not a model package (magic missing)")
    if body.get("schema") != PACKAGE_SCHEMA:
        raise PackageFormatError(
            f"model package schema {body.get('schema')!r} is not supported (expected {PACKAGE_SCHEMA})"
        )
    return body


def version_id_of(blob: bytes) -> str:
    """The version id of a package blob (verifies it first)."""
    _verified_body(blob)
    outer = msgpack.unpackb(bytes(blob), raw=False)
    return hashlib.sha256(outer["body"]).hexdigest()
