"""The learner signs what it sends: its announcements and blobs pass the assist's intake checks
(assist.model_intake) with the learner's public key; an unsigned learner's are refused."""

from __future__ import annotations

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from assist.model_intake import ModelRefused, check_announcement, check_blob
from learner.model_package import ModelPackage
from learner.service import LearnerService
from wire.keys import Keys
from wire.messages import ModelBlob, decode
from wire.model_signing import ModelVerifier
from wire.network import NetworkSettings

KEYS = Keys("rehab", "hd2-1")
SIGNING_KEY = Ed25519PrivateKey.generate()


class _Query:
    """What ``_on_version_query`` reads of a zenoh query, and the reply it sends."""

    def __init__(self, key: str) -> None:
        self.key_expr = key
        self.replies: list[bytes] = []

    def reply(self, key, payload) -> None:
        self.replies.append(bytes(payload))


@pytest.fixture
def session():
    session = NetworkSettings(mode="peer").open_session()  # no endpoints: nothing leaves the process
    yield session
    session.close()


def _learner(session, tmp_path, signing_key):
    service = LearnerService(session, KEYS, tmp_path, specs={}, signing_key=signing_key)
    package = ModelPackage(task="door", axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0,
                           model_blob=b"stand-in model", metadata={"n_components": 1})  # fmt: skip
    return service, service.registry.add(package)


def _sent(service, version):
    ann = service.announcer.announcement(version)
    query = _Query(KEYS.model_version(version.task, version.version_id))
    service.announcer.on_version_query(query)
    (reply,) = query.replies
    return ann, decode(reply, ModelBlob)


def test_what_the_learner_sends_verifies_with_its_public_key(session, tmp_path):
    service, version = _learner(session, tmp_path, SIGNING_KEY)
    try:
        ann, blob = _sent(service, version)
        verifier = ModelVerifier([SIGNING_KEY.public_key()])
        assert check_announcement(ann, verifier, KEYS) == ann.key
        assert check_blob(ann, blob, verifier).version_id == version.version_id
        other = ModelVerifier([Ed25519PrivateKey.generate().public_key()])
        with pytest.raises(ModelRefused, match="bad_signature"):
            check_announcement(ann, other, KEYS)
    finally:
        service.close()


def test_an_unsigned_learners_models_are_refused_by_a_verifying_assist(session, tmp_path):
    service, version = _learner(session, tmp_path, None)
    try:
        ann, blob = _sent(service, version)
        assert ann.signature == b"" and blob.signature == b""
        with pytest.raises(ModelRefused, match="unsigned"):
            check_announcement(ann, ModelVerifier([SIGNING_KEY.public_key()]), KEYS)
    finally:
        service.close()
