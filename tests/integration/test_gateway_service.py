"""The gateway as a separate process over a real router (rate, watchdog, garbage, restart, e-stop)."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest

from gateway.loop import DeadlineSchedule
from tests.integration.conftest import matched_publisher, wait_for
from wire import (
    DecodeCounters, DeviceStatus, Keys, SessionEvent, StateBatch, StateFlags, decode, decode_states,
    encode_command,
)  # fmt: skip
from wire import qos
from wire.rpc import RemoteError, call

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

KEYS = Keys("rehab", "hd2-t")


class Listener:
    """Collect the gateway's states (decoded lazily), statuses and session events."""

    def __init__(self, session, keys=KEYS):
        self.states: list[bytes] = []
        self.status: list[DeviceStatus] = []
        self.events: list[SessionEvent] = []
        self.lock = threading.Lock()
        self.counters = DecodeCounters()  # the garbage test also hits these keys
        self.subs = [
            session.declare_subscriber(keys.state, self._on_state),
            session.declare_subscriber(keys.status, lambda s: self._keep(s, DeviceStatus, self.status)),
            session.declare_subscriber(keys.session, lambda s: self._keep(s, SessionEvent, self.events)),
        ]  # fmt: skip

    def _keep(self, sample, cls, into):
        msg = self.counters.try_decode(sample.payload.to_bytes(), cls)
        if msg is not None:
            into.append(msg)

    def _on_state(self, sample):
        payload = sample.payload.to_bytes()
        if self.counters.try_decode(payload, StateBatch) is not None:
            with self.lock:
                self.states.append(payload)

    def decoded(self, start=0):
        """The samples of the messages from index ``start`` on (a message carries several)."""
        with self.lock:
            raw = self.states[start:]
        return [s for b in raw for s in decode_states(b)]

    def decoded_batches(self, start=0):
        """The messages from index ``start`` on, as StateBatches."""
        with self.lock:
            raw = self.states[start:]
        return [decode(b, StateBatch) for b in raw]

    def last_state(self):
        with self.lock:
            return decode_states(self.states[-1])[-1] if self.states else None


@pytest.fixture
def gateway(start_service, zsession):
    listener = Listener(zsession)
    proc = start_service("gateway", "--device", "sim", "--device-id", KEYS.device_id,
                         "--task", "door", name="gateway")  # fmt: skip
    wait_for(lambda: len(listener.states) > 50 or not proc.alive(), 30, what="gateway states")
    assert proc.alive(), proc.output()
    return proc, listener


def start_trial(session, **params):
    base = {"task": "door", "person": "patient-1", "seed": 1, "duration_s": 30.0,
            "phase": "reproduction", "assist": True, "session_id": "s-test",
            "end_on_success": False}  # fmt: skip
    base.update(params)
    return call(session, KEYS.control, "start_trial", base, timeout_s=5.0)


def test_states_stream_every_cycle_on_the_device_clock(gateway, zsession):
    """Behaviour, not speed (the rate is measured by ``rehab bench loop``): states keep coming,
    numbered in order, one per 1 ms of device time, and the status counts the cycles."""
    proc, listener = gateway
    n0 = len(listener.states)
    wait_for(lambda: len(listener.states) > n0 + 200, 30, what="200 more state messages")
    states = listener.decoded(n0)
    seqs = [s.seq for s in states]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))  # in order (gaps: dropped on the bus)
    consecutive = [(a, b) for a, b in zip(states, states[1:]) if b.seq == a.seq + 1]
    assert consecutive and all(abs((b.device_time_s - a.device_time_s) - 0.001) < 1e-9
                               for a, b in consecutive)  # fmt: skip
    with listener.lock:
        sizes = [decode_states(b) for b in listener.states[n0:]]
    assert {len(batch) for batch in sizes} == {20}  # between trials: 50 Hz, 20 samples a message
    first = wait_for(lambda: listener.status and listener.status[-1], 5, what="a status")
    later = wait_for(lambda: listener.status[-1].seq > first.seq and listener.status[-1], 5,
                     what="a later status")  # fmt: skip
    assert later.cycles > first.cycles and later.loop_rate_hz > 0
    print(f"\nstatus: loop {later.loop_rate_hz:.0f} Hz, jitter {later.period_jitter_us:.0f} us, "
          f"late {later.late_cycles}")
    # In a trial, the default stream: 4 samples a message (250 Hz), the first and the last
    # batch of the trial possibly shorter (a batch never spans two trials).
    n1 = len(listener.states)
    trial_id = start_trial(zsession)["trial_id"]
    wait_for(lambda: sum(1 for b in listener.decoded_batches(n1) if b.trial_id == trial_id) > 50, 30,
             what="50 state messages of the trial")  # fmt: skip
    in_trial = [b.n for b in listener.decoded_batches(n1) if b.trial_id == trial_id]
    assert set(in_trial[1:-1]) == {4}, in_trial


class Answerer:
    """A stand-in for the assist service: answers each state of a trial with ``force``."""

    def __init__(self, session, force, sender=1, seq0=0, **overrides):
        self.pub = qos.declare_publisher(session, KEYS.command, "command")
        self.force, self.sender, self.overrides = force, sender, overrides
        self.seq0, self.seq, self.last_answered = seq0, 0, 0
        self.stopped = threading.Event()
        self.sub = session.declare_subscriber(KEYS.state, self._on_state)

    def _on_state(self, sample):
        if self.stopped.is_set():
            return
        s = decode_states(sample.payload.to_bytes())[-1]
        if not s.trial_id:
            return
        self.seq += 1
        fields = {"device_id": KEYS.device_id, "trial_id": s.trial_id, "task": "door"}
        fields.update(self.overrides)
        self.pub.put(encode_command(self.seq0 + self.seq, time.time_ns(), s.seq, list(self.force), 0, 1,
                                    fields["device_id"], fields["trial_id"], fields["task"],
                                    self.sender, 0.008))  # fmt: skip
        self.last_answered = s.seq

    def stop(self):
        self.stopped.set()
        self.sub.undeclare()


def test_watchdog_zeroes_assist_within_20_ms_of_last_command(gateway, zsession, bus_as):
    proc, listener = gateway
    start_trial(zsession)
    # answer each state with a constant assist for ~0.5 s (a stand-in for the assist service)
    answerer = Answerer(bus_as(f"assist-{KEYS.device_id}"), (2.0, 0.0, 0.0))
    start_index = len(listener.states)
    wait_for(lambda: (s := listener.last_state()) and s.assist_force_n[0] > 1.9, 10,
             what="assist applied")  # fmt: skip
    time.sleep(0.3)
    answerer.stop()
    last_seq = answerer.last_answered
    wait_for(lambda: (s := listener.last_state()) and s.seq > last_seq + 100, 10, what="states after")
    states = [s for s in listener.decoded(start_index)]
    by_seq = {s.seq: s for s in states}
    t_last = by_seq[last_seq].device_time_s  # the last command answered this state
    zero = next(s for s in states if s.seq > last_seq and s.assist_force_n == (0.0, 0.0, 0.0))
    delay_ms = (zero.device_time_s - t_last) * 1e3
    print(f"\nassist reached zero {delay_ms:.1f} ms (device time) after the state the last "
          f"command answered")
    assert zero.flags & StateFlags.WATCHDOG_TRIPPED
    # 20 ms on the gateway's own clock (tests/unit/test_safety_properties.py proves it there);
    # the simulator's device time runs ahead of that clock by at most the schedule's catch-up
    # burst after a late cycle (DeadlineSchedule.max_behind_s), plus one cycle of slack.
    burst_ms = DeadlineSchedule(0.001, 0.0).max_behind_s * 1e3
    assert delay_ms <= 20.0 + burst_ms + 1.0
    # Counted in the status: the trip, and the commands (however many the load let through:
    # a count, not a rate — the first status may come 0.5 s after start, mid-way).
    st = wait_for(lambda: listener.status and listener.status[-1].watchdog_trips >= 1
                  and listener.status[-1], 5, what="watchdog trip counted")  # fmt: skip
    assert 1 <= st.commands_received <= answerer.seq


@pytest.mark.parametrize("who,overrides", [
    ("another device's", {"device_id": "hd2-other"}),
    ("another trial's", {"trial_id": 424242}),
    ("another task's", {"task": "cake"}),
    ("a second sender's", {}),
])  # fmt: skip
def test_a_stranger_s_command_never_moves_the_device(gateway, zsession, bus_as, who, overrides):
    """While the assist answers with 1 N, a second publisher asks for 12 N on the same key.

    Both hold the assist's own certificate (the router's ACL keeps everyone else off the command
    key: test_secure_bus.py): this is the gateway's own guard behind it — a buggy or duplicated
    assist, or a stolen key, still cannot add force the device's checks refuse."""
    proc, listener = gateway
    start_trial(zsession)
    as_assist = bus_as(f"assist-{KEYS.device_id}")
    assist = Answerer(as_assist, (1.0, 0.0, 0.0), sender=1)
    wait_for(lambda: (s := listener.last_state()) and s.assist_force_n[0] > 0.99, 10,
             what="the assist's 1 N applied")  # fmt: skip
    start_index = len(listener.states)
    # a stranger who knows the protocol: sequence numbers far ahead of the assist's
    stranger = Answerer(as_assist, (12.0, 0.0, 0.0), sender=2, seq0=10**9, **overrides)
    wait_for(lambda: stranger.seq > 300, 10, what="300 commands from the stranger")
    stranger.stop()
    assist.stop()
    applied = [s.assist_force_n[0] for s in listener.decoded(start_index)]
    print(f"\n{who} command: largest assist applied {max(applied):.3f} N")
    assert applied and max(applied) <= 1.0 + 1e-9
    status = call(zsession, KEYS.control, "status", {}, 5.0)
    refused = status["rejections"]["loop"]
    assert sum(refused.values()) > 0, refused


BAD_CONTROL = [
    ("start_trial", {"task": "door", "duration_s": "x"}),
    ("start_trial", {"task": "door", "seed": "a"}),
    ("start_trial", {"task": "door", "impairment": [1]}),
    ("start_trial", {"task": "door", "assist": "yes"}),
    ("start_trial", {"task": "door", "colour": "red"}),
    ("start_trial", {"task": "nope"}),
    ("start_trial", {"task": "door", "person": "nobody"}),
    ("start_trial", {}),
    ("stop_trial", {"now": True}),
    ("rearm", {"force": 1}),
    ("status", {"extra": 1}),
    ("launch", {}),
]  # fmt: skip


def test_every_control_op_with_bad_params_gets_an_error_and_the_loop_runs_on(gateway, zsession):
    proc, listener = gateway
    errors = {}
    for op, params in BAD_CONTROL:
        with pytest.raises(RemoteError) as caught:
            call(zsession, KEYS.control, op, params, 5.0)
        errors[(op, str(params))] = caught.value.error
    print("\n" + "\n".join(f"{k}: {v}" for k, v in errors.items()))
    n = len(listener.states)
    wait_for(lambda: len(listener.states) > n + 200, 10, what="states still flowing")
    assert proc.alive()
    assert start_trial(zsession, duration_s=0.3)["trial_id"] >= 1  # and the loop still serves


def test_garbage_on_every_key_is_counted_and_harmless(gateway, zsession, bus_as):
    """Garbage from peers that may reach the gateway (its assist's command key, the api's
    control queries, the learner's record queries): counted, answered, harmless."""
    proc, listener = gateway
    as_assist, as_learner = bus_as(f"assist-{KEYS.device_id}"), bus_as("learner")
    command = matched_publisher(as_assist, KEYS.command)  # the gateway's subscriber known first
    junk = [b"", b"\xc1\xc1garbage", b"\x00" * 5000, msgpack.packb([1, "command", 1]),
            msgpack.packb([1, "state", 1, 2, 3, [0.0] * 3, 0, 0]),
            msgpack.packb([1, "command", 1, 2, 3, [float("nan"), 0.0, 0.0], 0, 0]),
            msgpack.packb([9, "command", 1, 2, 3, [0.0, 0.0, 0.0], 0, 0]),
            msgpack.packb([1, "command", 1, 2, 3, ["x", True, 0.0], 0, 0]),
            msgpack.packb({"v": 1, "k": "control_request"})]  # fmt: skip
    for payload in junk:
        command.put(payload)
        list(zsession.get(KEYS.control, payload=payload, timeout=2.0))
        for key in (KEYS.trial(1), KEYS.trial(999)):
            list(as_learner.get(key, payload=payload, timeout=2.0))
    status = wait_for(lambda: listener.status and listener.status[-1].commands_invalid
                      >= len(junk) - 1 and listener.status[-1], 10,
                      what="rejections counted")  # fmt: skip
    print("\nrejections:", status.rejections)
    assert proc.alive()
    assert sum(status.rejections["control"].values()) >= len(junk) - 1
    n = len(listener.states)
    wait_for(lambda: len(listener.states) > n + 200, 5, what="states still flowing")
    # and the control queryable still works
    assert call(zsession, KEYS.control, "status", {}, 5.0)["device_id"] == KEYS.device_id


def test_router_restart_state_flows_again(gateway, router, zsession):
    proc, listener = gateway
    router.kill()
    time.sleep(1.0)
    router.start()
    n = len(listener.states)
    t0 = time.monotonic()
    wait_for(lambda: len(listener.states) > n + 500, 15, what="states after the router restart")
    print(f"\nstates flowing again {time.monotonic() - t0:.2f} s after the router came back")
    assert proc.alive()


def test_estop_latches_until_rearm(gateway, zsession):
    proc, listener = gateway
    assert start_trial(zsession)["trial_id"] >= 1
    assert call(zsession, KEYS.control, "estop", {"reason": "test"}, 5.0)["estop_latched"]
    wait_for(lambda: (s := listener.last_state()) and s.flags & StateFlags.ESTOP_LATCHED, 5,
             what="estop flag")  # fmt: skip
    with pytest.raises(RemoteError, match="e-stop latched"):
        start_trial(zsession)
    time.sleep(0.2)
    s = listener.last_state()
    assert s.flags & StateFlags.ESTOP_LATCHED and s.assist_force_n == (0.0, 0.0, 0.0)
    assert all(abs(f) <= 3.0 for f in s.applied_force_n)
    ended = [e for e in listener.events if e.event == "trial_ended"]
    assert ended and ended[-1].metrics["end_reason"] == "estop"
    assert call(zsession, KEYS.control, "rearm", {}, 5.0)["rearmed"]
    wait_for(lambda: (s := listener.last_state()) and not s.flags & StateFlags.ESTOP_LATCHED, 5,
             what="estop cleared")  # fmt: skip


def test_trial_lifecycle_and_device_record(gateway, zsession, bus_as):
    from wire import TrialRecord

    proc, listener = gateway
    as_learner = bus_as("learner")  # the learner repairs recordings from the device's record
    reply = start_trial(zsession, duration_s=0.5, assist=False, phase="demonstration",
                        person="therapist")  # fmt: skip
    trial_id = reply["trial_id"]
    ended = wait_for(lambda: [e for e in listener.events
                              if e.event == "trial_ended" and e.trial_id == trial_id], 10,
                     what="trial_ended")  # fmt: skip
    started = [e for e in listener.events if e.event == "trial_started" and e.trial_id == trial_id]
    assert started and started[0].person == "therapist" and started[0].task == "door"
    assert ended[0].metrics["end_reason"] == "timeout" and "completed" in ended[0].metrics
    record = call(as_learner, KEYS.trial(trial_id), "get", {}, 5.0, payload_type=TrialRecord)
    rows = record.rows()
    assert record.complete and 450 <= record.n_rows <= 520 and record.dropped_rows == 0
    seq = rows[:, record.columns.index("seq")]
    assert (seq[1:] - seq[:-1] == 1).all()
    # the trials it keeps, listed for a learner that was down (it fetches the ones it missed)
    kept = {t["trial_id"]: t for t in call(as_learner, KEYS.trials, "list", {}, 5.0)["trials"]}
    assert kept[trial_id]["complete"] and kept[trial_id]["started_ns"] == started[0].stamp_ns
    assert kept[trial_id]["phase"] == "demonstration" and kept[trial_id]["n_rows"] == record.n_rows
    with pytest.raises(RemoteError):
        call(as_learner, KEYS.trial(9999), "get", {}, 5.0, payload_type=TrialRecord)
    with pytest.raises(RemoteError, match="unknown start_trial parameter"):
        start_trial(zsession, colour="red")


def test_a_stop_of_a_trial_of_an_earlier_gateway_process_leaves_the_same_number_alone(
        start_service, zsession):  # fmt: skip
    """Device numbers restart with the gateway. The REST service stored trial #1 with the start
    of the gateway's record of it; the gateway is killed and restarted, the REST service too,
    and the new gateway runs its own #1 when the restarted REST service sends its recovery stop
    of the old #1: that stop names the old record, so the new trial runs on (issue 12)."""
    from clinic import bus as busmod
    from clinic.zenoh_bus import ZenohBus

    listener = Listener(zsession)
    argv = ("gateway", "--device", "sim", "--device-id", KEYS.device_id, "--task", "door")
    proc = start_service(*argv, name="gateway")
    wait_for(lambda: listener.status, 30, what="the gateway's status")
    first_bus = ZenohBus(zsession, "rehab", timeout_s=5.0)
    try:
        wait_for(lambda: first_bus.device_status(KEYS.device_id).online, 15, what="device online")
        ref = first_bus.start_trial(KEYS.device_id, busmod.TrialRequest(
            trial_id="t-old", session_id="s-old", task="door", kind="demonstration",
            person="therapist", impairment=None, assist=False, duration_s=60.0))  # fmt: skip
    finally:
        first_bus.close()
    assert ref.device_trial_id == 1 and ref.device_started_ns is not None
    proc.kill()
    proc = start_service(*argv, name="gateway-restarted")
    again = wait_for(lambda: start_trial_when_up(zsession), 30, what="the restarted gateway's start")
    assert again["trial_id"] == 1 and again["started_ns"] != ref.device_started_ns
    restarted_bus = ZenohBus(zsession, "rehab", timeout_s=5.0)  # the restarted REST service's
    try:
        wait_for(lambda: restarted_bus.device_status(KEYS.device_id).online, 15, what="device online")
        restarted_bus.stop_trial(KEYS.device_id, "t-old", ref.device_trial_id, ref.device_started_ns)
        # the stop was answered (the bus waits for the reply): the new #1 still runs, and its own
        # record's stop ends it
        assert call(zsession, KEYS.control, "stop_trial",
                    {"trial_id": 1, "started_ns": again["started_ns"]}, 5.0) == {"trial_id": 1,
                                                                                 "stopped": True}
        ended = wait_for(lambda: [e for e in listener.events if e.event == "trial_ended"
                                  and e.stamp_ns > again["started_ns"]], 10, what="its end")
        assert ended[0].trial_id == 1 and ended[0].metrics["end_reason"] == "stopped"
    finally:
        restarted_bus.close()


def start_trial_when_up(session):
    try:
        return start_trial(session, assist=False, phase="demonstration", person="therapist",
                           duration_s=60.0)
    except Exception:  # noqa: BLE001 - not listening yet
        return None
