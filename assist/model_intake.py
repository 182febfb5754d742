"""Which model versions the assist takes: the checks between an announcement and its use, pure.

A model reaches the assist as an announcement (task, content id, version, signature), then a
blob fetched by that id. Before anything is fetched or prepared:

1. :func:`check_announcement` — the announcement is signed by a trusted learner key and names
   the key the learner serves that version on (so a forged one never makes the assist query a
   key of the forger's choosing);
2. :func:`check_blob` — the blob names the same task, id and version, carries a valid signature
   of its own, and the package's content (its hashed body: task, axes, Γ/Ψ, the model's arrays
   and settings) hashes to the signed id (``learner.model_package``), the package being of the
   announced task. The package's provenance travels outside that hash, so it is not vouched for:
   the intake hands on only the package's content, and the assist never sees the provenance.

Each refusal is a :class:`ModelRefused` whose ``reason`` the service counts (``unsigned``,
``bad_signature``, ``mismatch``, ``tampered``, ``bad_package``); the caller keeps its last good
model. :func:`verifier_for` is the start-up policy: on the secure bus an assist must be given
the learner's public key; only on plain TCP may it run without one (and then it says so).
"""

from __future__ import annotations

import logging
from typing import Sequence

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from learner.model_package import ModelPackage, PackageFormatError, PackageTampered
from wire.errors import InvalidSettingsError, ModelSignatureError
from wire.keys import Keys
from wire.messages import ModelAnnouncement, ModelBlob
from wire.model_signing import ModelVerifier

log = logging.getLogger("rehab.assist")

__all__ = ["ModelRefused", "check_announcement", "check_blob", "verifier_for"]


class ModelRefused(Exception):
    """A model version the assist will not use; ``reason`` is a short countable code."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


def _verify(verifier: ModelVerifier, what: str, task: str, model_id: str, version: int,
            signature: bytes) -> None:  # fmt: skip
    try:
        verifier.verify(task, model_id, version, signature)
    except ModelSignatureError as exc:
        raise ModelRefused(exc.reason, f"{what}: {exc.detail}") from None


def check_announcement(ann: ModelAnnouncement, verifier: ModelVerifier, keys: Keys) -> str:
    """The key to fetch the announced version from; :class:`ModelRefused` if it is not to be."""
    _verify(verifier, "announcement", ann.task, ann.model_id, ann.version, ann.signature)
    try:
        expected = keys.model_version(ann.task, ann.model_id)
    except ValueError as exc:  # a task or id unusable in a key
        raise ModelRefused("mismatch", f"announcement names an invalid task or id: {exc}") from None
    if ann.key != expected:
        raise ModelRefused("mismatch", f"announcement points at {ann.key!r}, not {expected!r}")
    return expected


def check_blob(ann: ModelAnnouncement, blob: ModelBlob, verifier: ModelVerifier) -> ModelPackage:
    """The signed content of the package inside ``blob`` (no provenance), if it is exactly the
    version ``ann`` announced."""
    if (blob.task, blob.model_id, blob.version) != (ann.task, ann.model_id, ann.version):
        raise ModelRefused("mismatch", f"fetched v{blob.version} {blob.model_id[:12]} of {blob.task!r}, but "
                                       f"v{ann.version} {ann.model_id[:12]} of {ann.task!r} was announced")
    _verify(verifier, "blob", blob.task, blob.model_id, blob.version, blob.signature)
    try:
        package = ModelPackage.from_bytes(blob.body)
    except PackageTampered as exc:
        raise ModelRefused("tampered", f"blob of {ann.model_id[:12]}: {exc}") from None
    except PackageFormatError as exc:
        raise ModelRefused("bad_package", f"blob of {ann.model_id[:12]}: {exc}") from None
    if package.version_id != ann.model_id:
        raise ModelRefused("tampered", f"blob content is {package.version_id[:12]}, not the signed "
                                       f"{ann.model_id[:12]}")  # fmt: skip
    if package.task != ann.task:
        raise ModelRefused("mismatch", f"package is a model of {package.task!r}, announced for {ann.task!r}")
    return package.content()  # the signed part only: the unsigned provenance stops here


def verifier_for(keys: Sequence[Ed25519PublicKey], secure_bus: bool) -> ModelVerifier:
    """The assist's verifier: the given keys; none on the secure bus is a start-up error; none on
    plain TCP accepts unsigned models, logged loudly (that bus authenticates nobody anyway)."""
    if keys:
        return ModelVerifier(keys)
    if secure_bus:
        raise InvalidSettingsError(
            "no model verify key: on the secure bus the assist verifies every model the learner signs. "
            "Give --model-verify-key PEM (env REHAB_MODEL_VERIFY_KEY; the learner's model-signing.pub, "
            "made by 'rehab pki init', see docs/SECURITY.md)"
        )
    log.warning("UNVERIFIED MODELS: no model verify key on a plain-TCP bus — any model announced on it is "
                "used unchecked. Use only on an isolated test machine (docs/SECURITY.md, 'Signed models').")
    return ModelVerifier.unverified()
