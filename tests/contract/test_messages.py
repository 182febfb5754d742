"""Round trip of every message and rejection of every malformed case, with its reason."""

from __future__ import annotations

import math

import msgpack
import pytest

from wire import (
    CommandFlags,
    ControlReply,
    ControlRequest,
    DecodeCounters,
    DecodeError,
    DeviceStatus,
    FaultEvent,
    ForceCommand,
    JobEvent,
    ModelAnnouncement,
    ModelBlob,
    RecordingEvent,
    ServiceStatus,
    SessionEvent,
    StateBatch,
    StateFlags,
    TrialRecord,
    TrialSummary,
    decode,
    encode,
    encode_batch,
    encode_command,
)
from wire.messages import KINDS, MESSAGE_TYPES
from wire.state_batch import ROW

V = (0.1, -0.2, 0.3)


def batch(n: int = 4, first: int = 7) -> StateBatch:
    """``n`` consecutive samples of a running, assisted trial (the state stream's message)."""
    flags = float(StateFlags.TRIAL_ACTIVE | StateFlags.ASSIST_ENABLED)
    values = []
    for i in range(n):
        values += [first + i, 1.25 + 1e-3 * i, 0.5 + 1e-3 * i, *V, 1.0, 2.0, 3.0, 0.0, 0.0, -9.81,
                   4.0, 5.0, 6.0, -1.0, 0.0, 1.0, 0.5, 0.0, 0.0, flags]  # fmt: skip
    return StateBatch(seq=3, stamp_ns=1_700_000_000_000_000_000, trial_id=3, n=n,
                      values=tuple(float(v) for v in values))  # fmt: skip


SAMPLES = [
    batch(),
    ForceCommand(seq=9, stamp_ns=123, state_seq=7, force_n=V, flags=int(CommandFlags.SATURATED),
                 model_version=4, device_id="hd2-1", trial_id=3, task="door", sender=2**63 - 1,
                 hold_s=0.008),
    SessionEvent(seq=1, stamp_ns=2, event="trial_ended", session_id="s-1", trial_id=3,
                 task="door", person="patient_a", phase="reproduction", assist=True,
                 metrics={"success": True, "rms_n": 1.5, "path": [1, 2.5]},
                 params={"seed": 3, "nested": {"k": "v"}}),
    DeviceStatus(seq=3, stamp_ns=4, device_id="hd2-1", uptime_s=2.0, cycles=2000,
                 loop_rate_hz=999.8, late_cycles=2, rejections={"command": {"malformed": 3}}),
    FaultEvent(seq=5, stamp_ns=6, reason="watchdog", detail="no command for 0.02 s",
               device_id="hd2-1", device_time_s=3.5, active=True),
    ModelAnnouncement(seq=1, stamp_ns=2, task="door", model_id="ab12cd", version=2,
                      size_bytes=1024, n_components=5, created_at=1.7e9,
                      key="rehab/models/door/versions/ab12cd"),
    ModelBlob(seq=1, stamp_ns=2, task="door", model_id="ab12cd", version=2,
              content_type="application/x-rehab-gmm+msgpack", body=b"\x00\x01blob"),
    ControlRequest(seq=1, stamp_ns=2, op="start_trial", params={"task": "door", "seed": 1}),
    ControlReply(seq=1, stamp_ns=2, op="start_trial", ok=False, error="busy", result={}),
    ServiceStatus(seq=1, stamp_ns=2, service="assist", instance="hd2-1",
                  counters={"cycles": 10, "p99_us": 55.5}),
    RecordingEvent(seq=1, stamp_ns=2, event="stored", trial_uid="hd2-1-3-1700000000000",
                   device_id="hd2-1", trial_id=3, session_id="s-1", n_samples=4000, source="stream"),
    TrialRecord(seq=1, stamp_ns=2, device_id="hd2-1", trial_id=3, session_id="s", task="door",
                person="p", phase="demonstration", assist=False, rate_hz=100.0,
                columns=("t", "x"), n_rows=2, data=b"\x00" * 32, complete=True,
                metrics={"success": True}),
    TrialSummary(seq=4, stamp_ns=5, instance="assist-hd2-1", trial_id=3, session_id="s-1",
                 task="door", assist=True, controller="adaptive", model_version=2,
                 model_id="ab12cd", samples=4000, force_rmse_n=0.8, in_band_fraction=0.9,
                 patient_force_rmse_n=None, patient_in_band_fraction=None, mean_assist_n=1.5,
                 peak_assist_n=4.0, patient_share=0.6),
    JobEvent(seq=1, stamp_ns=2, job_id="0123456789abcdef", task="door", state="succeeded",
             version_id="ab" * 32),
]  # fmt: skip


def test_every_message_type_has_a_sample():
    assert {type(m) for m in SAMPLES} == set(MESSAGE_TYPES)


def test_every_kind_names_one_type_and_the_state_stream_is_a_registered_message():
    assert len(KINDS) == len(MESSAGE_TYPES) and KINDS["states"] is StateBatch
    assert "state" not in KINDS  # no per-sample message: a sample travels in a StateBatch


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    payload = encode(msg)
    assert isinstance(payload, bytes)
    assert len(payload) <= type(msg).MAX_BYTES
    assert decode(payload, type(msg)) == msg


def test_round_trip_accepts_zbytes_like_payloads():
    class ZBytesLike:
        def __init__(self, b):
            self.b = b

        def to_bytes(self):
            return self.b

    assert decode(ZBytesLike(encode(SAMPLES[0])), StateBatch) == SAMPLES[0]
    assert decode(bytearray(encode(SAMPLES[1])), ForceCommand) == SAMPLES[1]


def test_hot_path_encoders_match_dataclass_encoding():
    b = SAMPLES[0]
    rows = b"".join(ROW.pack(*b.values[i:i + 22]) for i in range(0, len(b.values), 22))
    assert encode_batch(b.seq, b.stamp_ns, b.trial_id, b.n, rows) == encode(b)
    c = SAMPLES[1]
    assert encode_command(c.seq, c.stamp_ns, c.state_seq, list(c.force_n), c.flags,
                          c.model_version, c.device_id, c.trial_id, c.task, c.sender,
                          c.hold_s) == encode(c)  # fmt: skip


def test_command_layout_is_the_documented_13_items():
    c = SAMPLES[1]
    assert msgpack.unpackb(encode(c)) == [
        1, "command", c.seq, c.stamp_ns, c.sender, c.device_id, c.trial_id, c.task, c.state_seq,
        list(c.force_n), c.flags, c.model_version, c.hold_s]  # fmt: skip


def test_command_fields_round_trip_at_their_limits():
    """The largest values every field takes (uint64, 128-character ids, hold_s = 1 s) fit."""
    top = 2**64 - 1
    c = ForceCommand(seq=top, stamp_ns=top, state_seq=top, force_n=(1e308, -1e308, 5e-324),
                     flags=top, model_version=top, device_id="d" * 128, trial_id=top,
                     task="t" * 128, sender=top, hold_s=1.0)  # fmt: skip
    payload = encode(c)
    assert len(payload) <= ForceCommand.MAX_BYTES
    assert decode(payload, ForceCommand) == c
    smallest = ForceCommand(seq=0, stamp_ns=0, state_seq=0, force_n=(0.0, 0.0, 0.0),
                            hold_s=5e-324)  # fmt: skip
    assert decode(encode(smallest), ForceCommand) == smallest  # empty ids, trial 0: any positive hold


def test_command_with_valid_non_ascii_ids_of_128_characters_is_accepted():
    from wire.keys import validate_id

    device_id, task = validate_id("é" * 128), "é" * 128  # a valid key chunk; task within 128
    c = ForceCommand(seq=1, stamp_ns=2, state_seq=3, force_n=V, device_id=device_id, trial_id=4,
                     task=task, sender=5, hold_s=0.008)  # fmt: skip
    assert decode(encode(c), ForceCommand) == c


def test_numpy_vectors_are_encoded_as_floats():
    np = pytest.importorskip("numpy")
    c = ForceCommand(seq=1, stamp_ns=2, state_seq=3, force_n=np.array([1, 2, 3]))
    assert decode(encode(c), ForceCommand).force_n == (1.0, 2.0, 3.0)


def test_ints_in_float_fields_are_accepted_as_floats():
    raw = msgpack.packb([1, "command", 1, 2, 9, "hd2-1", 4, "door", 3, [0, 1, 2], 0, 0, 1])
    msg = decode(raw, ForceCommand)
    assert msg.force_n == (0.0, 1.0, 2.0) and all(type(x) is float for x in msg.force_n)
    assert msg.hold_s == 1.0 and type(msg.hold_s) is float


# --- malformed fixed-layout payloads ------------------------------------------------------

# [1, "command", seq, stamp_ns, sender, device_id, trial_id, task, state_seq, force_n[3], flags,
#  model_version, hold_s]: i4 sender, i5 device_id, i6 trial_id, i7 task, i8 state_seq, i9 force,
#  i10 flags, i11 model_version, i12 hold_s
def _command_list(**overrides):
    lst = [1, "command", 1, 2, 9, "hd2-1", 4, "door", 3, [0.0, 0.0, 0.0], 0, 0, 0.008]
    for idx, value in overrides.items():
        lst[int(idx[1:])] = value
    return msgpack.packb(lst, use_bin_type=True)


def test_the_command_list_helper_is_a_valid_command():
    assert decode(_command_list(), ForceCommand) == ForceCommand(
        seq=1, stamp_ns=2, state_seq=3, force_n=(0.0, 0.0, 0.0), flags=0, model_version=0,
        device_id="hd2-1", trial_id=4, task="door", sender=9, hold_s=0.008)  # fmt: skip


# The header and field checks are wire.codec's, shared with the state stream (whose own cases are
# in test_state_batch.py): every defect of a fixed-layout message, shown on the command.
COMMAND_MALFORMED = [
    ("garbage", b"\xc1\xc1\xc1garbage", "malformed"),
    ("empty", b"", "malformed"),
    ("truncated", encode(SAMPLES[1])[:-5], "malformed"),
    ("trailing bytes", encode(SAMPLES[1]) + b"\x00", "malformed"),
    ("a map", msgpack.packb({"v": 1, "k": "command"}), "malformed"),
    ("scalar", msgpack.packb(42), "malformed"),
    ("states sent as command", encode(SAMPLES[0]), "wrong_kind"),
    ("version as str", _command_list(i0="1"), "unknown_version"),
    ("too short", msgpack.packb([1, "command", 7, 8]), "wrong_length"),
    ("one item", msgpack.packb([1]), "wrong_length"),
    ("force of 4", _command_list(i9=[0.0] * 4), "wrong_length"),
    ("force as scalar", _command_list(i9=1.0), "wrong_type"),
    ("None in force", _command_list(i9=[None, 0.0, 0.0]), "wrong_type"),
    ("-inf in force", _command_list(i9=[0.0, -math.inf, 0.0]), "non_finite"),
    ("float seq", _command_list(i2=1.5), "wrong_type"),
    ("bool seq", _command_list(i2=True), "wrong_type"),
    ("negative seq", _command_list(i2=-1), "invalid_value"),
    ("NaN force", _command_list(i9=[math.nan, 0.0, 0.0]), "non_finite"),
    ("inf force", _command_list(i9=[0.0, 0.0, math.inf]), "non_finite"),
    ("str force", _command_list(i9="force"), "wrong_type"),
    ("bool force", _command_list(i9=[False, 0.0, 0.0]), "wrong_type"),
    ("short force", _command_list(i9=[1.0]), "wrong_length"),
    ("str state_seq", _command_list(i8="3"), "wrong_type"),
    ("unknown version", _command_list(i0=2), "unknown_version"),
    ("oversized", b"\x00" * (ForceCommand.MAX_BYTES + 1), "oversized"),
    ("random bytes", bytes(range(256))[:200], "malformed"),
    ("old 8-item layout", msgpack.packb([1, "command", 1, 2, 3, [0.0, 0.0, 0.0], 0, 0]), "wrong_length"),
    ("12 items (no hold_s)", msgpack.packb(msgpack.unpackb(_command_list())[:-1]), "wrong_length"),
    ("14 items", msgpack.packb(msgpack.unpackb(_command_list()) + [0]), "wrong_length"),
    # sender: a uint64
    ("str sender", _command_list(i4="9"), "wrong_type"),
    ("bool sender", _command_list(i4=True), "wrong_type"),
    ("float sender", _command_list(i4=9.0), "wrong_type"),
    ("None sender", _command_list(i4=None), "wrong_type"),
    ("negative sender", _command_list(i4=-1), "invalid_value"),
    # device_id, task: str of at most 128 characters
    ("int device_id", _command_list(i5=1), "wrong_type"),
    ("None device_id", _command_list(i5=None), "wrong_type"),
    ("bin device_id", _command_list(i5=b"hd2-1"), "wrong_type"),
    ("array device_id", _command_list(i5=["hd2-1"]), "wrong_type"),
    ("device_id of 129 characters", _command_list(i5="d" * 129), "invalid_value"),
    ("int task", _command_list(i7=2), "wrong_type"),
    ("bool task", _command_list(i7=False), "wrong_type"),
    ("bin task", _command_list(i7=b"door"), "wrong_type"),
    ("map task", _command_list(i7={"task": "door"}), "wrong_type"),
    ("task of 129 characters", _command_list(i7="t" * 129), "invalid_value"),
    # trial_id: a uint64
    ("str trial_id", _command_list(i6="4"), "wrong_type"),
    ("bool trial_id", _command_list(i6=True), "wrong_type"),
    ("float trial_id", _command_list(i6=4.0), "wrong_type"),
    ("negative trial_id", _command_list(i6=-4), "invalid_value"),
    # hold_s: a finite float in (0, 1]
    ("NaN hold_s", _command_list(i12=math.nan), "non_finite"),
    ("inf hold_s", _command_list(i12=math.inf), "non_finite"),
    ("-inf hold_s", _command_list(i12=-math.inf), "non_finite"),
    ("zero hold_s", _command_list(i12=0.0), "invalid_value"),
    ("int zero hold_s", _command_list(i12=0), "invalid_value"),
    ("-0.0 hold_s", _command_list(i12=-0.0), "invalid_value"),
    ("negative hold_s", _command_list(i12=-0.008), "invalid_value"),
    ("hold_s just over 1 s", _command_list(i12=1.0000001), "invalid_value"),
    ("hold_s of 2 s", _command_list(i12=2), "invalid_value"),
    ("str hold_s", _command_list(i12="0.008"), "wrong_type"),
    ("bool hold_s", _command_list(i12=True), "wrong_type"),
    ("None hold_s", _command_list(i12=None), "wrong_type"),
]  # fmt: skip


@pytest.mark.parametrize("payload,reason", [(p, r) for _, p, r in COMMAND_MALFORMED],
                         ids=[name for name, _, _ in COMMAND_MALFORMED])  # fmt: skip
def test_malformed_command_rejected_with_reason(payload, reason):
    with pytest.raises(DecodeError) as info:
        decode(payload, ForceCommand)
    assert info.value.reason == reason, str(info.value)


# --- malformed map payloads ---------------------------------------------------------------

def _map_of(msg, **changes):
    body = msgpack.unpackb(encode(msg))
    for key, value in changes.items():
        if value is KeyError:
            body.pop(key)
        else:
            body[key] = value
    return msgpack.packb(body, use_bin_type=True)


EVENT = SAMPLES[2]
MAP_MALFORMED = [
    ("array instead of map", msgpack.packb([1, "session_event"]), "malformed"),
    ("wrong kind", _map_of(EVENT, k="fault_event"), "wrong_kind"),
    ("no kind", _map_of(EVENT, k=KeyError), "wrong_kind"),
    ("unknown version", _map_of(EVENT, v=7), "unknown_version"),
    ("missing field", _map_of(EVENT, task=KeyError), "wrong_length"),
    ("extra field", _map_of(EVENT, surprise=1), "wrong_length"),
    ("unknown event", _map_of(EVENT, event="trial_exploded"), "invalid_value"),
    ("unknown phase", _map_of(EVENT, phase="warmup"), "invalid_value"),
    ("int as bool", _map_of(EVENT, assist=1), "wrong_type"),
    ("float seq", _map_of(EVENT, seq=1.0), "wrong_type"),
    ("NaN in metrics", _map_of(EVENT, metrics={"rms": math.nan}), "non_finite"),
    ("inf deep in params", _map_of(EVENT, params={"a": [1.0, {"b": math.inf}]}), "non_finite"),
    ("metrics not a map", _map_of(EVENT, metrics=[1, 2]), "wrong_type"),
    ("non-str key", msgpack.packb({1: 2}), "malformed"),
    ("oversized", b"\x80" + b"\x00" * (70 * 1024), "oversized"),
]  # fmt: skip


@pytest.mark.parametrize("payload,reason", [(p, r) for _, p, r in MAP_MALFORMED],
                         ids=[name for name, _, _ in MAP_MALFORMED])  # fmt: skip
def test_malformed_session_event_rejected_with_reason(payload, reason):
    with pytest.raises(DecodeError) as info:
        decode(payload, SessionEvent)
    assert info.value.reason == reason, str(info.value)


def test_model_announcement_requires_hex_id():
    bad = _map_of(SAMPLES[5], model_id="not-hex!")
    with pytest.raises(DecodeError) as info:
        decode(bad, ModelAnnouncement)
    assert info.value.reason == "invalid_value"


def test_trial_record_checks_data_size_and_gives_rows():
    rec = next(m for m in SAMPLES if type(m) is TrialRecord)
    assert rec.rows().shape == (2, 2)
    with pytest.raises(DecodeError) as info:
        decode(_map_of(rec, n_rows=3), TrialRecord)
    assert info.value.reason == "invalid_value"


def test_model_blob_body_must_be_bin():
    with pytest.raises(DecodeError) as info:
        decode(_map_of(SAMPLES[6], body="text"), ModelBlob)
    assert info.value.reason == "wrong_type"


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_every_type_rejects_garbage_and_other_kinds(msg):
    cls = type(msg)
    for other in SAMPLES:
        if type(other) is not cls:
            with pytest.raises(DecodeError):
                decode(encode(other), cls)
    for junk in (b"\xff" * 10, b"\x00", b"\x92\x01", msgpack.packb("hello")):
        with pytest.raises(DecodeError):
            decode(junk, cls)


def test_decode_counters_count_by_reason_and_never_raise():
    counters = DecodeCounters()
    assert counters.try_decode(encode(SAMPLES[1]), ForceCommand) == SAMPLES[1]
    assert counters.try_decode(b"junk\xc1", ForceCommand) is None
    assert counters.try_decode(encode(SAMPLES[0]), ForceCommand) is None
    assert counters.try_decode(_command_list(i9=[math.nan, 0.0, 0.0]), ForceCommand) is None
    assert counters.try_decode(12345, ForceCommand) is None  # not even bytes
    assert counters.accepted == 1
    assert counters.snapshot() == {"malformed": 2, "wrong_kind": 1, "non_finite": 1}
    assert counters.total_rejected == 4
    assert counters.last_error.startswith("malformed")


def test_encode_refuses_non_messages():
    with pytest.raises(TypeError):
        encode({"k": "state"})
    with pytest.raises(TypeError):
        decode(b"", dict)
