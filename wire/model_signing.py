"""Signed model versions: the learner signs what it announces, the assist verifies before use.

What is signed is the *statement* "version ``version`` of task ``task`` is the package whose
content id is ``model_id``" — a msgpack array ``["rehab-model-signature", 1, task, model_id,
version]`` (length-prefixed fields, so no two statements share bytes; the tag keeps the key from
signing anything else). ``model_id`` is the sha256 of the package's canonical content — its body:
task, axes, Γ/Ψ, the model's arrays and settings (``learner.model_package``) — so one signature
binds the announcement's fields and everything the assist uses: a receiver checks the signature,
then that the fetched body hashes to the signed id. The package's provenance (when, from which
trials) travels beside the body, unsigned, and the assist drops it unread.
Ed25519 signatures are deterministic, so the learner signs at announce time with whatever key it
holds now — rotating the key re-signs every version at the next announcement, and no signature
is stored beside a package.

Key files (``rehab pki init`` / ``rehab pki model-key`` make them beside the CA;
:func:`signing_key_in` makes one in the learner's data directory when none is configured)::

    model-signing.key            Ed25519 private key, PKCS#8 PEM, mode 0600: the learner only
    model-signing.pub            its public key, SubjectPublicKeyInfo PEM: every assist
    model-signing.previous.pub   the key before the last rotation (assists trust both meanwhile)

The pure part — :func:`signed_statement`, :func:`sign_model`, :class:`ModelVerifier` — does no
I/O; the ``read_*``/``make_*`` functions at the end are the thin file adapter.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Iterable, Sequence

import msgpack
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from wire.errors import InvalidSettingsError, ModelSignatureError

__all__ = [
    "MODEL_SIGNING_KEY", "MODEL_VERIFY_KEY", "PREVIOUS_VERIFY_KEY", "SIGNATURE_BYTES", "ModelVerifier",
    "fingerprint", "make_signing_key", "read_signing_key", "read_verify_keys", "sign_model",
    "signed_statement", "signing_key_in",
]  # fmt: skip

MODEL_SIGNING_KEY = "model-signing.key"
MODEL_VERIFY_KEY = "model-signing.pub"
PREVIOUS_VERIFY_KEY = "model-signing.previous.pub"
SIGNATURE_BYTES = 64  # Ed25519
_TAG = "rehab-model-signature"
_STATEMENT_VERSION = 1


def signed_statement(task: str, model_id: str, version: int) -> bytes:
    """The exact bytes signed for version ``version`` (content id ``model_id``) of ``task``."""
    if not isinstance(task, str) or not isinstance(model_id, str):
        raise TypeError(f"task and model_id must be str; got {type(task).__name__}, "
                        f"{type(model_id).__name__}")
    if type(version) is not int or version < 0:
        raise ValueError(f"version must be a non-negative int; got {version!r}")
    return msgpack.packb([_TAG, _STATEMENT_VERSION, task, model_id, version], use_bin_type=True)


def sign_model(key: Ed25519PrivateKey, task: str, model_id: str, version: int) -> bytes:
    """The 64-byte Ed25519 signature of :func:`signed_statement`."""
    return key.sign(signed_statement(task, model_id, version))


def fingerprint(key: Ed25519PublicKey | Ed25519PrivateKey) -> str:
    """A short, stable name of a key for logs and status (sha256 of the raw public key, 16 hex)."""
    public = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


class ModelVerifier:
    """Decides whether a signed statement comes from a trusted learner key.

    With keys, a statement is accepted only if its signature verifies with one of them (several
    keys: during a rotation). :meth:`unverified` — no keys — accepts everything, signed or not;
    it exists for plain-TCP test setups and says so in :attr:`description`.
    """

    def __init__(self, keys: Sequence[Ed25519PublicKey]) -> None:
        keys = tuple(keys)
        if not keys:
            raise ValueError("a ModelVerifier needs at least one public key (or ModelVerifier.unverified())")
        for key in keys:
            if not isinstance(key, Ed25519PublicKey):
                raise TypeError(f"model verify keys must be Ed25519 public keys; got {type(key).__name__}")
        self.keys = keys

    @classmethod
    def unverified(cls) -> "ModelVerifier":
        """A verifier that checks nothing (unsigned models accepted)."""
        verifier = cls.__new__(cls)
        verifier.keys = ()
        return verifier

    @property
    def verifies(self) -> bool:
        return bool(self.keys)

    @property
    def description(self) -> str:
        if not self.keys:
            return "UNVERIFIED: unsigned models accepted"
        return "models verified with key(s) " + ", ".join(fingerprint(k) for k in self.keys)

    def verify(self, task: str, model_id: str, version: int, signature: bytes) -> None:
        """Return if the statement is signed by a trusted key; raise :class:`ModelSignatureError`
        (``reason`` ``"unsigned"`` or ``"bad_signature"``) otherwise."""
        if not self.keys:
            return
        what = f"version {version} of {task!r} ({model_id[:12]})"
        if not signature:
            raise ModelSignatureError("unsigned", f"{what} carries no signature")
        if len(signature) != SIGNATURE_BYTES:
            raise ModelSignatureError("bad_signature", f"{what}: signature of {len(signature)} bytes, "
                                                       f"expected {SIGNATURE_BYTES}")  # fmt: skip
        statement = signed_statement(task, model_id, version)
        for key in self.keys:
            try:
                key.verify(bytes(signature), statement)
                return
            except InvalidSignature:
                continue
        trusted = ", ".join(fingerprint(k) for k in self.keys)
        raise ModelSignatureError("bad_signature", f"{what} is not signed by a trusted key ({trusted}): "
                                                   "forged, altered or signed with another key")  # fmt: skip


# -- key files ------------------------------------------------------------------------------
def _private_pem(key: Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())  # fmt: skip


def _public_pem(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)


def read_signing_key(path: str | Path) -> Ed25519PrivateKey:
    """The learner's private key from a PEM file; :class:`InvalidSettingsError` naming the file."""
    path = Path(path)
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise InvalidSettingsError(f"model signing key {str(path)!r} cannot be read: {exc}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise InvalidSettingsError(f"model signing key {str(path)!r} is {type(key).__name__}, not Ed25519")
    return key


def read_verify_keys(paths: Iterable[str | Path]) -> list[Ed25519PublicKey]:
    """The trusted public keys from PEM files (a private key file is refused: give the .pub)."""
    keys = []
    for path in map(Path, paths):
        try:
            key = serialization.load_pem_public_key(path.read_bytes())
        except (OSError, ValueError, TypeError) as exc:
            raise InvalidSettingsError(
                f"model verify key {str(path)!r} cannot be read as a public key: {exc}") from None
        if not isinstance(key, Ed25519PublicKey):
            raise InvalidSettingsError(f"model verify key {str(path)!r} is {type(key).__name__}, not Ed25519")
        keys.append(key)
    return keys


def _write_pair(d: Path, key: Ed25519PrivateKey) -> tuple[Path, Path]:
    from wire.pki import _write_private, _write_public

    key_path, pub_path = d / MODEL_SIGNING_KEY, d / MODEL_VERIFY_KEY
    _write_private(key_path, _private_pem(key))
    _write_public(pub_path, _public_pem(key.public_key()))
    return key_path, pub_path


def make_signing_key(directory: str | Path, *, rotate: bool = False) -> tuple[Path, Path]:
    """Write a new key pair ``(model-signing.key, model-signing.pub)`` in ``directory``.

    Refuses to replace an existing pair unless ``rotate``; then the old public key is kept as
    ``model-signing.previous.pub`` (assists trust it until every one has the new key) and the
    old private key is overwritten.
    """
    from wire.pki import PkiError, _write_public

    d = Path(directory)
    pub_path = d / MODEL_VERIFY_KEY
    if ((d / MODEL_SIGNING_KEY).exists() or pub_path.exists()) and not rotate:
        raise PkiError(f"{d} already holds a model-signing key ({MODEL_SIGNING_KEY}); rotate it on purpose "
                       "('rehab pki model-key --rotate')")  # fmt: skip
    if rotate and pub_path.is_file():
        _write_public(d / PREVIOUS_VERIFY_KEY, pub_path.read_bytes())
    return _write_pair(d, Ed25519PrivateKey.generate())


def signing_key_in(directory: str | Path) -> tuple[Ed25519PrivateKey, Path, bool]:
    """The key pair kept in ``directory`` (the learner's data directory), made if absent.

    Returns ``(private key, public key path, created)``: the caller logs the path, which is what
    the clinic copies to every assist. The .pub is rewritten from the .key each time, so it
    always matches it.
    """
    d = Path(directory)
    key_path = d / MODEL_SIGNING_KEY
    created = not key_path.exists()
    if created:
        key = Ed25519PrivateKey.generate()
        _, pub_path = _write_pair(d, key)
        return key, pub_path, True
    from wire.pki import _write_public

    key = read_signing_key(key_path)
    pub_path = d / MODEL_VERIFY_KEY
    _write_public(pub_path, _public_pem(key.public_key()))
    return key, pub_path, False
