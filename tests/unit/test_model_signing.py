"""Signed model versions (wire.model_signing): what is signed, what verifies, what is refused
(the key files ``rehab pki`` and the learner make: tests/adapters/test_model_signing_keys.py)."""

from __future__ import annotations

import msgpack
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from wire.errors import ModelSignatureError
from wire.model_signing import SIGNATURE_BYTES, ModelVerifier, fingerprint, sign_model, signed_statement

ID = "ab" * 32
OTHER_ID = "cd" * 32


@pytest.fixture(scope="module")
def learner_key():
    return Ed25519PrivateKey.generate()


@pytest.fixture(scope="module")
def verifier(learner_key):
    return ModelVerifier([learner_key.public_key()])


def _refused(verifier, *statement) -> str:
    with pytest.raises(ModelSignatureError) as info:
        verifier.verify(*statement)
    return info.value.reason


# -- the statement --------------------------------------------------------------------------
def test_the_statement_is_a_tagged_length_prefixed_array():
    assert msgpack.unpackb(signed_statement("door", ID, 3)) == ["rehab-model-signature", 1, "door", ID, 3]
    # length-prefixed fields: moving characters between fields changes the bytes
    assert signed_statement("door", ID, 3) != signed_statement("doo", "r" + ID, 3)


@pytest.mark.parametrize("bad", [(1, ID, 1), ("door", None, 1), ("door", ID, -1), ("door", ID, 1.0),
                                 ("door", ID, True)])  # fmt: skip
def test_the_statement_refuses_fields_of_the_wrong_type(bad):
    with pytest.raises((TypeError, ValueError)):
        signed_statement(*bad)


# -- sign / verify --------------------------------------------------------------------------
def test_a_signature_verifies_with_the_learners_key(learner_key, verifier):
    signature = sign_model(learner_key, "door", ID, 3)
    assert len(signature) == SIGNATURE_BYTES
    assert sign_model(learner_key, "door", ID, 3) == signature  # Ed25519 is deterministic
    verifier.verify("door", ID, 3, signature)  # no exception


def test_a_flipped_byte_of_the_signature_is_refused(learner_key, verifier):
    signature = bytearray(sign_model(learner_key, "door", ID, 3))
    for i in (0, 31, 63):
        flipped = bytearray(signature)
        flipped[i] ^= 0x01
        assert _refused(verifier, "door", ID, 3, bytes(flipped)) == "bad_signature"


@pytest.mark.parametrize("task,model_id,version", [("cake", ID, 3), ("door", OTHER_ID, 3), ("door", ID, 4),
                                                   ("door", ID[:-1] + "c", 3)])  # fmt: skip
def test_a_signature_moved_to_another_task_id_or_version_is_refused(learner_key, verifier, task, model_id,
                                                                   version):  # fmt: skip
    signature = sign_model(learner_key, "door", ID, 3)
    assert _refused(verifier, task, model_id, version, signature) == "bad_signature"


def test_a_signature_of_another_key_is_refused(verifier):
    forger = Ed25519PrivateKey.generate()
    assert _refused(verifier, "door", ID, 3, sign_model(forger, "door", ID, 3)) == "bad_signature"


@pytest.mark.parametrize("signature,reason", [(b"", "unsigned"), (b"\x00" * 64, "bad_signature"),
                                              (b"\x01" * 63, "bad_signature"), (b"\x01" * 65, "bad_signature")])
def test_no_signature_or_one_of_the_wrong_length_is_refused(verifier, signature, reason):
    assert _refused(verifier, "door", ID, 3, signature) == reason


def test_during_a_rotation_both_keys_verify_and_the_error_names_them(learner_key):
    new_key = Ed25519PrivateKey.generate()
    both = ModelVerifier([learner_key.public_key(), new_key.public_key()])
    both.verify("door", ID, 3, sign_model(learner_key, "door", ID, 3))
    both.verify("door", ID, 3, sign_model(new_key, "door", ID, 3))
    with pytest.raises(ModelSignatureError) as info:
        both.verify("door", ID, 3, sign_model(Ed25519PrivateKey.generate(), "door", ID, 3))
    assert fingerprint(learner_key) in str(info.value) and fingerprint(new_key.public_key()) in str(info.value)


def test_an_unverified_verifier_accepts_anything_and_says_so():
    unverified = ModelVerifier.unverified()
    unverified.verify("door", ID, 3, b"")
    unverified.verify("door", ID, 3, b"garbage")
    assert not unverified.verifies and "UNVERIFIED" in unverified.description


def test_a_verifier_needs_an_ed25519_public_key(learner_key):
    with pytest.raises(ValueError):
        ModelVerifier([])
    with pytest.raises(TypeError):
        ModelVerifier([learner_key])  # the private key: give the public one
    assert ModelVerifier([learner_key.public_key()]).verifies
