"""Codec cost of the fast messages (state batch, command), measured beside a bare msgpack baseline.

The figures are printed, never asserted against a clock: an absolute bound, or even a ratio of
two timings, is a statement about the host's load, not about the code. What is asserted is what
the measured calls did (each hot-path encoder produced what the decoder accepts and gives back).
"""

from __future__ import annotations

import time

import msgpack

from wire import ForceCommand, StateBatch, decode, encode_batch, encode_command
from wire.state_batch import ROW

SENDER = 2**63 - 1


def _per_call_us(fn, n=3000):
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def _command() -> bytes:
    v = [0.1, 0.2, 0.3]
    return encode_command(1, 2, 3, v, 0, 1, "hd2-1", 7, "door", SENDER, 0.008)


def _rows(n: int) -> bytes:
    """``n`` consecutive samples, packed as the gateway packs its record rows."""
    return b"".join(ROW.pack(10 + i, 0.5, 0.1, *[0.1, 0.2, 0.3] * 6, 16.0) for i in range(n))


def test_state_and_command_codecs_measured_beside_a_bare_unpack(capsys):
    v = [0.1, 0.2, 0.3]
    rows = _rows(4)  # the default stream: 250 Hz, 4 samples a message
    payload = encode_batch(1, 2, 3, 4, rows)
    cmd = _command()
    figures = {
        "encode_state": _per_call_us(lambda: encode_batch(1, 2, 3, 4, rows)),
        "decode_state": _per_call_us(lambda: decode(payload, StateBatch)),
        "encode_command": _per_call_us(_command),
        "decode_command": _per_call_us(lambda: decode(cmd, ForceCommand)),
        "bare_unpack_state": _per_call_us(lambda: msgpack.unpackb(payload, use_list=False)),
        "bare_unpack_command": _per_call_us(lambda: msgpack.unpackb(cmd, use_list=False)),
    }
    with capsys.disabled():
        ratios = {k: round(figures[f"decode_{k}"] / figures[f"bare_unpack_{k}"], 1) for k in ("state", "command")}
        print("\ncodec µs:", {k: round(x, 2) for k, x in figures.items()}, "decode / bare unpack:", ratios,
              f"bytes: state {len(payload)}, command {len(cmd)}")
    # What was timed is what the loops run: valid messages, decoded to what was encoded.
    batch = decode(payload, StateBatch)
    state = batch.state(-1)
    assert (batch.seq, batch.n, state.seq, state.trial_id, state.position_m) == (1, 4, 13, 3, tuple(v))
    command = decode(cmd, ForceCommand)
    assert (command.device_id, command.trial_id, command.task, command.sender, command.hold_s,
            command.model_version, command.force_n) == ("hd2-1", 7, "door", SENDER, 0.008, 1, tuple(v))
    assert len(cmd) <= ForceCommand.MAX_BYTES and len(payload) <= StateBatch.MAX_BYTES
