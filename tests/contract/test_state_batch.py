"""The state stream's message: round trip and every kind of malformed input refused."""

from __future__ import annotations

import math

import msgpack
import pytest

from wire import COLUMNS, DecodeCounters, HapticState, StateBatch, decode, decode_states, encode
from wire.errors import DecodeError
from wire.state_batch import MAX_ROWS, ROW, encode_batch


def rows(n, first=10, flags=16.0, **at):
    out = []
    for i in range(n):
        row = [first + i, 0.5 + 0.001 * i, 0.001 * i] + [0.1 * (i + k) for k in range(18)] + [flags]
        for index, value in at.items():
            row[int(index[1:])] = value
        out.append(row)
    return b"".join(ROW.pack(*r) for r in out)


def test_columns_are_the_gateway_record_s():
    from gateway.trials import COLUMNS as RECORD

    assert RECORD is COLUMNS and len(COLUMNS) == 22 == ROW.size // 8


def test_round_trip_gives_every_row_as_a_state():
    payload = encode_batch(3, 99, 7, 4, rows(4))
    batch = decode(payload, StateBatch)
    assert (batch.seq, batch.stamp_ns, batch.trial_id, batch.n) == (3, 99, 7, 4)
    assert (batch.first_seq, batch.last_seq) == (10, 13)
    states = decode_states(payload)
    assert [s.seq for s in states] == [10, 11, 12, 13]
    last = states[-1]
    assert isinstance(last, HapticState) and last.trial_id == 7 and last.flags == 16
    assert last.position_m == pytest.approx((0.3, 0.4, 0.5))
    assert last.assist_force_n == pytest.approx((1.8, 1.9, 2.0))
    assert decode(encode(batch), StateBatch) == batch


def test_a_batch_of_one_is_the_per_sample_mode():
    assert [s.seq for s in decode_states(encode_batch(1, 1, 0, 1, rows(1, first=0)))] == [0]


BAD = [
    ("nan", encode_batch(1, 1, 1, 2, rows(2, r4=math.nan))),
    ("inf", encode_batch(1, 1, 1, 2, rows(2, r13=-math.inf))),
    ("gap in samples", encode_batch(1, 1, 1, 2, rows(1) + rows(1, first=12))),
    ("negative flags", encode_batch(1, 1, 1, 1, rows(1, flags=-1.0))),
    ("fractional flags", encode_batch(1, 1, 1, 1, rows(1, flags=1.5))),
    ("fractional seq", encode_batch(1, 1, 1, 1, rows(1, first=0.5))),
    ("n = 0", encode_batch(1, 1, 1, 0, b"")),
    ("n too big", encode_batch(1, 1, 1, MAX_ROWS + 1, rows(MAX_ROWS + 1))),
    ("n does not match", encode_batch(1, 1, 1, 3, rows(2))),
    ("truncated rows", encode_batch(1, 1, 1, 2, rows(2)[:-3])),
    ("rows not bin", msgpack.packb([1, "states", 1, 1, 1, 1, [0.0] * 22])),
    ("trial id a str", msgpack.packb([1, "states", 1, 1, "7", 1, rows(1)])),
    ("negative seq", msgpack.packb([1, "states", -1, 1, 1, 1, rows(1)])),
    ("wrong kind", msgpack.packb([1, "state", 1, 1, 1, 1, rows(1)])),
    ("unknown version", msgpack.packb([2, "states", 1, 1, 1, 1, rows(1)])),
    ("extra item", msgpack.packb([1, "states", 1, 1, 1, 1, rows(1), 0])),
    ("a map", msgpack.packb({"k": "states"})),
    ("garbage", b"\xc1\xc1\xc1"),
    ("empty", b""),
]  # fmt: skip


@pytest.mark.parametrize("why,payload", BAD, ids=[b[0] for b in BAD])
def test_malformed_batches_are_refused_and_counted(why, payload):
    with pytest.raises(DecodeError):
        decode(payload, StateBatch)
    counters = DecodeCounters()
    assert counters.try_decode(payload, StateBatch) is None and counters.total_rejected == 1
