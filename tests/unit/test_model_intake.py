"""The assist's model intake checks (assist.model_intake), pure: a signed announcement and its
blob are taken; a forged, unsigned, redirected or tampered one is refused with its reason."""

from __future__ import annotations

import logging
from dataclasses import replace

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from assist.model_intake import ModelRefused, check_announcement, check_blob, verifier_for
from learner.model_package import ModelPackage
from wire.errors import InvalidSettingsError
from wire.keys import Keys
from wire.messages import ModelAnnouncement, ModelBlob
from wire.model_signing import ModelVerifier, sign_model

KEYS = Keys("rehab", "hd2-1")
LEARNER = Ed25519PrivateKey.generate()
VERIFIER = ModelVerifier([LEARNER.public_key()])


def package(task: str = "door", note: str = "a") -> ModelPackage:
    """A package; the checks here never load the model inside, so its bytes are a stand-in."""
    return ModelPackage(task=task, axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0,
                        model_blob=b"model bytes " + note.encode(), metadata={"note": note})  # fmt: skip


def signed(pkg: ModelPackage, version: int = 1, key=LEARNER) -> tuple[ModelAnnouncement, ModelBlob]:
    """The announcement and blob the learner sends for ``pkg`` as version ``version``."""
    model_id = pkg.version_id
    signature = sign_model(key, pkg.task, model_id, version)
    ann = ModelAnnouncement(seq=1, stamp_ns=1, task=pkg.task, model_id=model_id, version=version,
                            size_bytes=len(pkg.to_bytes()), n_components=1, created_at=0.0,
                            key=KEYS.model_version(pkg.task, model_id), signature=signature)  # fmt: skip
    blob = ModelBlob(seq=1, stamp_ns=1, task=pkg.task, model_id=model_id, version=version,
                     content_type="application/x-rehab-model-package+msgpack", body=pkg.to_bytes(),
                     signature=signature)  # fmt: skip
    return ann, blob


def refused(check, *args) -> str:
    with pytest.raises(ModelRefused) as info:
        check(*args)
    return info.value.reason


def test_the_learners_signed_version_is_taken():
    pkg = package()
    ann, blob = signed(pkg, 3)
    assert check_announcement(ann, VERIFIER, KEYS) == KEYS.model_version("door", pkg.version_id)
    taken = check_blob(ann, blob, VERIFIER)
    assert taken == pkg.content() and taken.version_id == pkg.version_id
    assert taken.metadata == {}  # the unsigned provenance stops at the intake


def test_altered_provenance_passes_the_signature_and_is_dropped():
    """Provenance is outside the signed content id: a blob whose provenance was rewritten in
    transit is the signed version all the same, and the assist never sees the rewrite."""
    import msgpack

    pkg = package()
    ann, blob = signed(pkg)
    outer = msgpack.unpackb(blob.body, raw=False)
    outer["provenance"]["metadata"] = {"note": "rewritten", "trials": ["someone else's"]}
    taken = check_blob(ann, replace(blob, body=msgpack.packb(outer, use_bin_type=True)), VERIFIER)
    assert taken == pkg.content() and taken.metadata == {}


def test_a_forged_announcement_is_refused_before_anything_is_fetched():
    ann, _ = signed(package(), key=Ed25519PrivateKey.generate())  # another key
    assert refused(check_announcement, ann, VERIFIER, KEYS) == "bad_signature"
    ann, _ = signed(package())
    assert refused(check_announcement, replace(ann, signature=b""), VERIFIER, KEYS) == "unsigned"
    # the learner's signature of v1, re-labelled v2 (or another task)
    assert refused(check_announcement, replace(ann, version=2), VERIFIER, KEYS) == "bad_signature"
    assert refused(check_announcement, replace(ann, task="cake"), VERIFIER, KEYS) == "bad_signature"


def test_an_announcement_pointing_elsewhere_is_refused():
    ann, _ = signed(package())
    for key in ("rehab/models/door/versions/" + "00" * 32, "evil/models/door/versions/x", "rehab/**"):
        assert refused(check_announcement, replace(ann, key=key), VERIFIER, KEYS) == "mismatch"


def test_a_tampered_blob_is_refused():
    pkg = package()
    ann, blob = signed(pkg)
    body = bytearray(blob.body)
    body[body.index(b"model bytes") + 3] ^= 0x20  # one byte of the model inside
    assert refused(check_blob, ann, replace(blob, body=bytes(body)), VERIFIER) == "tampered"
    # another well-formed package (its own hash intact) in place of the signed one
    _, other = signed(package(note="b"))
    assert refused(check_blob, ann, replace(blob, body=other.body), VERIFIER) == "tampered"
    assert refused(check_blob, ann, replace(blob, body=b"\x93not a package"), VERIFIER) == "bad_package"


def test_a_blob_of_another_version_or_with_a_bad_signature_is_refused():
    ann, blob = signed(package(), 2)
    assert refused(check_blob, ann, replace(blob, version=1), VERIFIER) == "mismatch"
    assert refused(check_blob, ann, replace(blob, model_id="00" * 32), VERIFIER) == "mismatch"
    forged = sign_model(Ed25519PrivateKey.generate(), ann.task, ann.model_id, 2)
    assert refused(check_blob, ann, replace(blob, signature=forged), VERIFIER) == "bad_signature"
    assert refused(check_blob, ann, replace(blob, signature=b""), VERIFIER) == "unsigned"


def test_a_signed_model_of_another_task_announced_for_this_one_is_refused():
    cake = package(task="cake")
    model_id = cake.version_id
    signature = sign_model(LEARNER, "door", model_id, 1)  # the learner never signs this, but say it did
    ann = replace(signed(package())[0], model_id=model_id, key=KEYS.model_version("door", model_id),
                  signature=signature)  # fmt: skip
    blob = replace(signed(cake)[1], task="door", signature=signature)
    assert refused(check_blob, ann, blob, VERIFIER) == "mismatch"


def test_unverified_intake_takes_unsigned_versions_but_still_checks_content():
    unverified = ModelVerifier.unverified()
    ann, blob = signed(package())
    ann, blob = replace(ann, signature=b""), replace(blob, signature=b"")
    check_announcement(ann, unverified, KEYS)
    check_blob(ann, blob, unverified)
    _, other = signed(package(note="b"))
    assert refused(check_blob, ann, replace(blob, body=other.body), unverified) == "tampered"


def test_verifier_policy_secure_bus_needs_a_key_plain_tcp_warns(caplog):
    pub = LEARNER.public_key()
    assert verifier_for([pub], secure_bus=True).verifies
    assert verifier_for([pub], secure_bus=False).verifies  # a key given is always used
    with pytest.raises(InvalidSettingsError, match="--model-verify-key"):
        verifier_for([], secure_bus=True)
    with caplog.at_level(logging.WARNING, logger="rehab.assist"):
        assert not verifier_for([], secure_bus=False).verifies
    assert "UNVERIFIED MODELS" in caplog.text
