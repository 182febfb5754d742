"""The ``signature`` field of ModelAnnouncement and ModelBlob (wire.model_signing signs it):
round trip, an older sender's message without it, and malformed signatures."""

from __future__ import annotations

import msgpack
import pytest

from tests.contract.test_messages import _map_of  # one way to rewrite a map payload

from wire import DecodeError, ModelAnnouncement, ModelBlob, decode, encode

SIG = bytes(range(64))
ANN = ModelAnnouncement(seq=1, stamp_ns=2, task="door", model_id="ab" * 32, version=2, size_bytes=1024,
                        n_components=5, created_at=1.7e9, key="rehab/models/door/versions/" + "ab" * 32,
                        signature=SIG)  # fmt: skip
BLOB = ModelBlob(seq=1, stamp_ns=2, task="door", model_id="ab" * 32, version=2,
                 content_type="application/x-rehab-model-package+msgpack", body=b"\x00blob", signature=SIG)
MESSAGES = [ANN, BLOB]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_a_signed_message_round_trips(msg):
    assert decode(encode(msg), type(msg)) == msg
    assert msgpack.unpackb(encode(msg))["signature"] == SIG


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_an_older_senders_message_without_a_signature_decodes_unsigned(msg):
    old = decode(_map_of(msg, signature=KeyError), type(msg))
    assert old.signature == b"" and old.model_id == msg.model_id and old.version == msg.version


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
@pytest.mark.parametrize("signature,reason", [("a str", "wrong_type"), (None, "wrong_type"),
                                              (b"\x00" * 129, "oversized")])  # fmt: skip
def test_a_malformed_signature_is_rejected_with_its_reason(msg, signature, reason):
    with pytest.raises(DecodeError) as info:
        decode(_map_of(msg, signature=signature), type(msg))
    assert info.value.reason == reason


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_only_the_signature_is_optional(msg):
    for name in ("task", "model_id", "version"):
        with pytest.raises(DecodeError) as info:
            decode(_map_of(msg, **{name: KeyError}), type(msg))
        assert info.value.reason == "wrong_length"
    with pytest.raises(DecodeError) as info:
        decode(_map_of(msg, signatures=SIG), type(msg))
    assert info.value.reason == "wrong_length"
