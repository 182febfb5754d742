"""The learner's JobEvent (a training job ended): its round trip, and every malformed one refused
with its reason — among them the cross-field rule that a succeeded job names its version and a
failed one says why."""

from __future__ import annotations

import msgpack
import pytest

from tests.contract.test_messages import SAMPLES
from wire import DecodeCounters, DecodeError, JobEvent, decode, encode
from wire.messages import KINDS

SUCCEEDED = next(m for m in SAMPLES if type(m) is JobEvent)
FAILED = JobEvent(seq=2, stamp_ns=3, job_id="fedcba9876543210", task="cake", state="failed",
                  error="1 trial(s) given; at least 2 are needed")


@pytest.mark.parametrize("event", [SUCCEEDED, FAILED], ids=["succeeded", "failed"])
def test_round_trip(event):
    payload = encode(event)
    assert len(payload) <= JobEvent.MAX_BYTES
    assert decode(payload, JobEvent) == event
    assert KINDS["job_event"] is JobEvent


def _map(event: JobEvent = SUCCEEDED, **changes) -> bytes:
    body = msgpack.unpackb(encode(event), raw=False)
    for key, value in changes.items():
        if value is KeyError:
            body.pop(key)
        else:
            body[key] = value
    return msgpack.packb(body, use_bin_type=True)


MALFORMED = [
    ("garbage", b"\xc1\xc1garbage", "malformed"),
    ("an array", msgpack.packb([1, "job_event"]), "malformed"),
    ("a recording event", _map(k="recording_event"), "wrong_kind"),
    ("unknown version", _map(v=9), "unknown_version"),
    ("missing task", _map(task=KeyError), "wrong_length"),
    ("missing version_id", _map(version_id=KeyError), "wrong_length"),
    ("extra field", _map(progress=1.0), "wrong_length"),
    ("unknown state", _map(state="running"), "invalid_value"),
    ("state 'ended'", _map(state="ended"), "invalid_value"),
    ("job id as int", _map(job_id=7), "wrong_type"),
    ("job id too long", _map(job_id="j" * 65), "invalid_value"),
    ("empty job id", _map(job_id=""), "invalid_value"),
    ("error too long", _map(FAILED, error="e" * 4097), "invalid_value"),
    ("float seq", _map(seq=1.0), "wrong_type"),
    ("negative stamp", _map(stamp_ns=-1), "invalid_value"),
    ("succeeded without its version", _map(version_id=""), "invalid_value"),
    ("succeeded with an error", _map(error="but also failed"), "invalid_value"),
    ("failed without a reason", _map(FAILED, error=""), "invalid_value"),
    ("failed naming a version", _map(FAILED, version_id="ab" * 32), "invalid_value"),
    ("oversized", b"\x80" + b"\x00" * (9 * 1024), "oversized"),
]  # fmt: skip


@pytest.mark.parametrize("payload,reason", [(p, r) for _, p, r in MALFORMED],
                         ids=[name for name, _, _ in MALFORMED])  # fmt: skip
def test_malformed_job_event_refused_with_reason(payload, reason):
    with pytest.raises(DecodeError) as info:
        decode(payload, JobEvent)
    assert info.value.reason == reason, str(info.value)


def test_a_loop_counts_a_malformed_one_instead_of_raising():
    counters = DecodeCounters()
    assert counters.try_decode(_map(state="running"), JobEvent) is None
    assert counters.try_decode(encode(FAILED), JobEvent) == FAILED
    assert counters.snapshot() == {"invalid_value": 1}
