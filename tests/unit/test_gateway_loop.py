"""Scheduler, command slot and one gateway cycle with a fake device and synthetic time."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.errors import DeviceFault, TrialError
from gateway.loop import CommandSlot, CycleStats, DeadlineSchedule, GatewayCore, run_guarded, run_loop
from gateway.safety import Safety
from wire import FaultEvent, ForceCommand, SessionEvent, StateBatch, StateFlags, decode, decode_states
from wire.state_batch import MAX_ROWS


def test_deadlines_are_absolute_and_late_cycles_counted():
    sch = DeadlineSchedule(0.001, 0.0, late_tolerance_s=0.0005, max_behind_s=0.02)
    assert sch.begin(0.0002) == 0.0002 and sch.next_s == 0.001
    assert abs(sch.begin(0.0019) - 0.0009) < 1e-12 and sch.late_cycles == 1
    assert abs(sch.next_s - 0.002) < 1e-12  # no drift: next += period
    sch.begin(0.100)  # a long stall: resynchronise instead of a burst of catch-up cycles
    assert sch.skipped_cycles > 90 and sch.next_s > 0.099


def test_run_loop_with_fake_clock_keeps_1khz_without_drift():
    t = [0.0]

    class Core:
        n = 0

        def cycle(self, now_s=None, late=False):
            self.n += 1
            t[0] += 0.0003  # work

    core, stats = Core(), CycleStats()
    sch = DeadlineSchedule(0.001, 0.0)
    run_loop(core, sch, stats, lambda: core.n >= 1000, clock=lambda: t[0],
             sleep=lambda s: t.__setitem__(0, t[0] + s))  # fmt: skip
    assert abs(t[0] - 0.9993) < 1e-6 and sch.late_cycles == 0
    figures = stats.window(t[0])
    assert abs(figures["loop_rate_hz"] - 1000) < 5


def cmd(seq, state_seq=0, force=(0.0, 0.0, 0.0), sender=7, **kw):
    fields = {"device_id": "hd2-1", "trial_id": 1, "task": "spring", "hold_s": 0.008} | kw
    return ForceCommand(seq, 0, state_seq, force, sender=sender, **fields)


def test_command_slot_latest_wins_and_counts():
    slot = CommandSlot()
    c = [cmd(i, i, (float(i), 0.0, 0.0)) for i in range(1, 5)]
    slot.offer(c[0])
    slot.offer(c[1])
    assert slot.take(0.0) is c[1] and slot.superseded == 1
    assert slot.take(0.0) is None
    slot.offer(c[0])  # older: ignored
    assert slot.out_of_order == 1 and slot.take(0.0) is None
    slot.offer(c[3])
    assert slot.take(0.0) is c[3]
    far_back = cmd(1, 1)
    slot.offer(cmd(5000, 1))
    slot.offer(far_back)  # the same sender far back is still out of order (no wrap-around)
    assert slot.take(0.0).seq == 5000 and slot.out_of_order == 2


def test_command_slot_a_second_sender_waits_until_the_first_is_silent():
    slot = CommandSlot(takeover_s=0.5)
    slot.offer(cmd(10, sender=1))
    assert slot.take(0.0).sender == 1
    intruder = cmd(1, sender=2, force=(9.0, 9.0, 9.0))
    slot.offer(intruder)
    assert slot.foreign == 1
    assert slot.take(0.4) is None  # sender 1 silent for less than takeover_s: still its device
    slot.offer(cmd(11, sender=1))
    assert slot.take(0.45).sender == 1
    assert slot.take(0.9) is None  # 0.45 s of silence: not yet
    assert slot.take(0.96) is intruder  # silent for longer: the new sender takes over
    slot.offer(cmd(12, sender=1))
    assert slot.take(0.97) is None and slot.foreign == 2  # and now sender 1 is the foreign one


class FakeDevice:
    def __init__(self):
        self.t, self.x, self.v = 0.0, np.zeros(3), np.zeros(3)
        self.applied = []
        self.fail = False
        self.frozen = False
        self.zeroed = 0

    def read(self):
        from gateway.device import DeviceReading

        if self.fail:
            raise DeviceFault("unplugged")
        z = np.zeros(3)
        return DeviceReading(self.t, self.x.copy(), self.v.copy(), z, z, z)

    def apply_force(self, f):
        self.applied.append(list(f))

    def step(self):
        if not self.frozen:
            self.t += 0.001

    def zero_force(self):
        self.zeroed += 1
        self.applied.append([0.0, 0.0, 0.0])

    def prepare(self, task, params):
        self.prepared = (task, params)


class SpringTask:
    name = "spring"
    time_limit_s = 1.0

    def render(self, p, v, t):
        return -10.0 * p

    def evaluate(self, t, p, f):
        return {"completed": False, "samples": len(t)}

    def completion(self):
        return Never()


class Never:
    def update(self, time_s, position_m):
        return False


class Clock:
    """The gateway's own clock: 1 ms per cycle whatever the device's time does."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 0.001
        return self.t


def make_core():
    dev, states, events = FakeDevice(), [], []
    core = GatewayCore(dev, SpringTask(), Safety(), states.append, events.append,
                       wall_ns=lambda: 123, clock=Clock())  # fmt: skip
    return core, dev, states, events


def start(core, **params):
    answer = core.submit("start_trial", {"task": "spring", "duration_s": 0.5, "assist": True} | params)
    core.cycle()
    return answer.get_nowait()


def test_cycle_publishes_state_and_trial_runs_to_timeout():
    core, dev, states, events = make_core()
    dev.x[:] = (0.1, 0.0, 0.0)
    core.cycle()
    s = decode_states(states[-1])[-1]
    assert s.seq == 1 and s.trial_id == 0 and s.applied_force_n == (-1.0, 0.0, 0.0)
    answer = core.submit("start_trial", {"task": "spring", "duration_s": 0.05, "assist": True,
                                         "phase": "reproduction"})  # fmt: skip
    core.cycle()
    assert answer.get_nowait()["trial_id"] == 1
    assert isinstance(events[-1], SessionEvent) and events[-1].event == "trial_started"
    for _ in range(30):
        core.slot.offer(cmd(core.seq + 1, core.seq, (0.5, 0.0, 0.0)))
        core.cycle()
    s = decode_states(states[-1])[-1]
    assert s.flags & StateFlags.TRIAL_ACTIVE and s.flags & StateFlags.REPRODUCTION
    assert s.assist_force_n[0] > 0.0
    for _ in range(40):
        core.cycle()
    ended = [e for e in events if isinstance(e, SessionEvent) and e.event == "trial_ended"]
    assert ended and ended[0].metrics["end_reason"] == "timeout"
    assert any(isinstance(e, FaultEvent) and e.reason == "watchdog" for e in events)
    log = core.trials.get(1)
    assert log.complete and 45 <= log.n_rows <= 52
    rec = log.to_message("hd2-1", 1, 0)
    assert rec.rows().shape == (log.n_rows, len(rec.columns))


def test_bad_trial_request_is_answered_with_the_error():
    core, dev, states, events = make_core()
    answer = core.submit("start_trial", {"task": "spring", "phase": "warmup"})
    core.cycle()
    assert isinstance(answer.get_nowait(), ValueError)


def test_device_fault_zeroes_force_sends_it_and_publishes_one_fault():
    core, dev, states, events = make_core()
    core.cycle()
    dev.fail = True
    for _ in range(5):
        core.cycle()
    assert dev.applied[-1] == [0.0, 0.0, 0.0] and dev.zeroed == 5  # sent on every faulted cycle
    faults = [e for e in events if isinstance(e, FaultEvent) and e.reason == "device"]
    assert len(faults) == 1 and faults[0].active  # one event per episode, not one per cycle
    assert core.device_faults == 1
    dev.fail = False
    core.cycle()
    cleared = [e for e in events if isinstance(e, FaultEvent) and e.reason == "device"]
    assert len(cleared) == 2 and not cleared[-1].active


BAD_REQUESTS = [
    ("start_trial", {"task": "spring", "duration_s": "x"}),  # the TypeError that killed the loop
    ("start_trial", {"task": 5}),
    ("start_trial", {}),
    ("start_trial", {"task": "spring", "seed": "a"}),
    ("start_trial", {"task": "spring", "seed": -1}),
    ("start_trial", {"task": "spring", "impairment": [1]}),
    ("start_trial", {"task": "spring", "fatigue": None}),
    ("start_trial", {"task": "spring", "assist": "yes"}),
    ("start_trial", {"task": "spring", "phase": ["x"]}),
    ("start_trial", {"task": "spring", "controller": {"a": 1}}),
    ("start_trial", {"task": "spring", "session_id": 3}),
    ("start_trial", {"task": "spring", "bogus": 1}),
    ("start_trial", ["task", "spring"]),
    ("stop_trial", {"now": True}),
    ("stop_trial", {"trial_id": "1"}),
    ("stop_trial", {"trial_id": True}),
    ("stop_trial", {"trial_id": 0}),
    ("stop_trial", {"trial_id": 1, "started_ns": "123"}),
    ("stop_trial", {"trial_id": 1, "started_ns": 0}),
    ("stop_trial", {"started_ns": 1.5}),
    ("stop_trial", {"trial_id": 1, "started_ns": None, "start": 123}),
    ("rearm", {"force": 1}),
    ("estop", {"reason": 5}),
    ("fly", {}),
]  # fmt: skip


@pytest.mark.parametrize("op,params", BAD_REQUESTS)
def test_a_malformed_request_is_answered_and_the_loop_runs_on(op, params):
    core, dev, states, events = make_core()
    answer = core.submit(op, params)
    core.cycle()
    core.cycle()
    assert isinstance(answer.get_nowait(), TrialError)
    assert len(states) == 2 and core.trials.current is None
    assert core.refusals()["invalid_request"] == 1
    assert start(core, person=None) if op != "estop" else True


def test_a_malformed_estop_still_latches():
    core, dev, states, events = make_core()
    answer = core.submit("estop", {"reason": ["x"], "extra": 1})
    core.cycle()
    assert isinstance(answer.get_nowait(), TrialError) and core.safety.estop_latched


def test_estop_is_latched_before_a_start_queued_in_the_same_cycle():
    core, dev, states, events = make_core()
    started = core.submit("start_trial", {"task": "spring", "assist": True})
    stopped = core.submit("estop", {"reason": "button"})
    core.cycle()
    assert isinstance(started.get_nowait(), TrialError)  # refused: the e-stop came first
    assert stopped.get_nowait() == {"estop_latched": True}
    assert core.trials.current is None and core.safety.estop_latched
    rearmed = core.submit("rearm", {})
    core.cycle()
    assert rearmed.get_nowait()["rearmed"] and core.trials.current is None


def test_a_stop_naming_another_trial_leaves_the_running_one_alone():
    """A REST service restarted after a trial ended on its own sends the stop of the trial it
    left running late, when the device already runs the next one: that one must go on."""
    core, dev, states, events = make_core()
    assert start(core)["trial_id"] == 1
    answer = core.submit("stop_trial", {"trial_id": 1})
    core.cycle()
    assert answer.get_nowait() == {"trial_id": 1, "stopped": True}
    assert start(core)["trial_id"] == 2
    late = core.submit("stop_trial", {"trial_id": 1})  # the stop of trial 1, arriving late
    core.cycle()
    assert late.get_nowait() == {"trial_id": 2, "stopped": False}
    assert core.trials.current is not None and core.trials.current.trial_id == 2
    unnamed = core.submit("stop_trial", {})  # no number: whatever runs (the REST stop button)
    core.cycle()
    assert unnamed.get_nowait() == {"trial_id": 2, "stopped": True} and core.trials.current is None


def test_a_stop_naming_a_record_of_an_earlier_gateway_leaves_the_same_number_alone():
    """Device numbers restart with the gateway: a REST service restarted while the gateway was
    too stops "trial 1" of the earlier gateway. The restarted one runs its own trial 1, whose
    record started at another instant: the stop names that instant, so it is refused."""
    before, *_ = make_core()
    before.wall_ns = lambda: 1_000
    earlier = start(before)
    assert earlier["trial_id"] == 1 and earlier["started_ns"] == 1_000
    core, dev, states, events = make_core()  # the restarted gateway: numbering from 1 again
    core.wall_ns = lambda: 2_000
    now = start(core)
    assert now["trial_id"] == 1 and now["started_ns"] == 2_000
    late = core.submit("stop_trial", {"trial_id": 1, "started_ns": earlier["started_ns"]})
    core.cycle()
    assert late.get_nowait() == {"trial_id": 1, "stopped": False}
    assert core.trials.current is not None and core.trials.current.trial_id == 1
    own = core.submit("stop_trial", {"trial_id": 1, "started_ns": now["started_ns"]})
    core.cycle()
    assert own.get_nowait() == {"trial_id": 1, "stopped": True} and core.trials.current is None
    assert core.trials.get(1).end_reason == "stopped"
    idle = core.submit("stop_trial", {"trial_id": 1, "started_ns": now["started_ns"]})
    core.cycle()
    assert idle.get_nowait() == {"trial_id": 0, "stopped": False}


def test_estop_ends_the_running_trial_and_a_later_rearm_cannot_resume_it():
    core, dev, states, events = make_core()
    assert start(core)["trial_id"] == 1
    core.submit("estop", {})
    core.cycle()
    assert core.trials.current is None and core.trials.get(1).end_reason == "estop"
    core.submit("rearm", {})
    core.cycle()
    core.slot.offer(cmd(1, core.seq, (5.0, 0.0, 0.0)))
    core.cycle()
    s = decode_states(states[-1])[-1]
    assert s.trial_id == 0 and s.assist_force_n == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("field,value,reason", [
    ("device_id", "hd2-2", "wrong_device"),
    ("trial_id", 2, "wrong_trial"),
    ("task", "cake", "wrong_task"),
])  # fmt: skip
def test_a_command_for_another_device_trial_or_task_is_refused(field, value, reason):
    core, dev, states, events = make_core()
    start(core)
    for k in range(30):
        core.slot.offer(cmd(k + 1, core.seq, (5.0, 0.0, 0.0), **{field: value}))
        core.cycle()
    s = decode_states(states[-1])[-1]
    assert s.assist_force_n == (0.0, 0.0, 0.0) and s.flags & StateFlags.COMMAND_REFUSED
    assert core.refusals()[reason] == 30


def test_commands_outside_a_trial_are_refused():
    core, dev, states, events = make_core()
    core.slot.offer(cmd(1, 0, (5.0, 0.0, 0.0)))
    core.cycle()
    assert core.refusals()["no_trial"] == 1


def test_a_second_publisher_cannot_interleave_with_the_assist():
    core, dev, states, events = make_core()
    start(core)
    intruder = []
    for k in range(80):  # the assist asks for 1 N, an intruder for 12 N, alternately
        core.slot.offer(cmd(k + 1, core.seq, (1.0, 0.0, 0.0), sender=1))
        core.slot.offer(cmd(k + 1, core.seq, (12.0, 0.0, 0.0), sender=666))
        core.cycle()
        intruder.append(decode_states(states[-1])[-1].assist_force_n[0])
    assert max(intruder) <= 1.0 + 1e-9 and intruder[-1] == pytest.approx(1.0)
    assert core.slot.foreign == 80


@pytest.mark.parametrize("fault", ["frozen", "backwards"])
def test_a_device_clock_that_stops_or_goes_back_is_a_fault(fault):
    core, dev, states, events = make_core()
    start(core)
    for k in range(20):
        core.slot.offer(cmd(k + 1, core.seq, (3.0, 0.0, 0.0)))
        core.cycle()
    if fault == "frozen":
        dev.frozen = True
    else:
        dev.t -= 0.5
    for k in range(60):  # commands keep coming: only the device's clock is wrong
        core.slot.offer(cmd(100 + k, core.seq, (3.0, 0.0, 0.0)))
        core.cycle()
    faults = [e for e in events if isinstance(e, FaultEvent) and e.reason == "device"]
    assert faults and ("frozen" in faults[0].detail or "went back" in faults[0].detail)
    assert dev.applied[-1] == [0.0, 0.0, 0.0] and dev.zeroed > 0
    assert core.trials.get(1).end_reason == "device_fault"


def test_a_dying_loop_zeroes_the_force_and_the_exception_propagates():
    core, dev, states, events = make_core()
    start(core)
    core.task = None
    boom = RuntimeError("bug in the cycle")

    def broken(now_s=None, late=False):
        raise boom

    core.cycle = broken
    with pytest.raises(RuntimeError):
        run_guarded(core, DeadlineSchedule(0.001, 0.0), CycleStats(), lambda: False,
                    clock=lambda: 0.0, sleep=lambda s: None)  # fmt: skip
    assert dev.applied[-1] == [0.0, 0.0, 0.0] and dev.zeroed == 1


def test_states_are_batched_every_sample_once_and_a_batch_never_spans_two_trials():
    dev, out = FakeDevice(), []
    core = GatewayCore(dev, SpringTask(), Safety(), lambda b: out.append(("states", b)),
                       lambda e: out.append(("event", e)), wall_ns=lambda: 123, clock=Clock(),
                       publish_every=4)  # fmt: skip
    for _ in range(6):
        core.cycle()
    core.submit("start_trial", {"task": "spring", "duration_s": 0.02})
    for _ in range(40):
        core.cycle()
    batches = [decode(b, StateBatch) for kind, b in out if kind == "states"]
    seqs = [s.seq for b in batches for s in b.states()]
    assert seqs == list(range(1, len(seqs) + 1))  # every sample exactly once, in order
    assert 46 - len(seqs) < 4  # at most one batch still being filled
    assert all(1 <= b.n <= 4 for b in batches)
    assert all({s.trial_id for s in b.states()} == {b.trial_id} for b in batches)
    assert batches[1].n == 2 and batches[1].trial_id == 0  # flushed early: the trial started
    ended = next(i for i, (kind, e) in enumerate(out) if kind == "event" and e.event == "trial_ended")
    last_of_trial = max(i for i, (kind, b) in enumerate(out)
                        if kind == "states" and decode(b, StateBatch).trial_id == 1)  # fmt: skip
    assert last_of_trial < ended  # the trial's last samples go out before its end event
    assert core.states_published == len(seqs) and core.messages_published == len(batches)


def test_trial_time_starts_at_the_trial_s_first_sample_on_a_device_whose_clock_runs_on():
    core, dev, states, events = make_core()
    for _ in range(300):  # the device has been up 0.3 s, as an HD2's clock would have
        core.cycle()
    start(core, duration_s=0.05)
    log = core.trials.get(1)
    assert dev.prepared[0] is core.task and dev.prepared[1].task == "spring"
    assert log.trial_time_s()[0] == 0.0 and log.started_device_s == pytest.approx(0.3, abs=0.002)
    for _ in range(60):
        core.cycle()
    assert log.end_reason == "timeout" and 49 <= log.n_rows <= 52


class Reach:
    """Completed once the handle has been beyond 5 cm; remembers what it was fed."""

    def __init__(self):
        self.fed = []

    def update(self, time_s, position_m):
        self.fed.append(len(time_s))
        return bool(np.any(position_m[:, 0] > 0.05))


def test_success_is_checked_on_the_new_rows_only_and_ends_the_trial():
    core, dev, states, events = make_core()
    reach = Reach()
    core.task.completion = lambda: reach
    start(core, duration_s=1.0)
    for k in range(260):
        if k == 150:
            dev.x[0] = 0.1
        core.cycle()
    log = core.trials.get(1)
    assert log.end_reason == "success" and log.n_rows == 200  # the check after the reach
    assert reach.fed == [100, 100]  # each check saw only the rows since the one before


def test_between_trials_states_go_out_at_the_idle_rate_every_sample_still_once():
    dev, out = FakeDevice(), []
    core = GatewayCore(dev, SpringTask(), Safety(), lambda b: out.append(("states", b)),
                       lambda e: out.append(("event", e)), wall_ns=lambda: 123, clock=Clock(),
                       publish_every=4, idle_publish_every=20)  # fmt: skip
    for _ in range(45):  # idle: two full batches of 20, 5 samples waiting
        core.cycle()
    core.submit("start_trial", {"task": "spring", "duration_s": 0.02})
    for _ in range(20 + 60):  # the trial's 20 samples, then idle again
        core.cycle()
    batches = [decode(b, StateBatch) for kind, b in out if kind == "states"]
    seqs = [s.seq for b in batches for s in b.states()]
    assert seqs == list(range(1, len(seqs) + 1))  # every sample exactly once, in order
    sizes = [(b.trial_id, b.n) for b in batches]
    assert sizes[:3] == [(0, 20), (0, 20), (0, 5)]  # idle at 20, flushed early when the trial starts
    trial = [n for tid, n in sizes if tid == 1]
    assert 20 <= sum(trial) <= 22 and max(trial) <= 4  # the trial (0.02 s) at its own rate
    after = [n for tid, n in sizes[3 + len(trial):]]
    assert after and all(n == 20 for n in after)  # idle again at the idle rate


@pytest.mark.parametrize("every", [0, MAX_ROWS + 1, 2.5])
def test_an_idle_batch_size_outside_a_state_batch_is_refused(every):
    with pytest.raises(ValueError, match="idle_publish_every"):
        GatewayCore(FakeDevice(), SpringTask(), Safety(), lambda b: None, lambda e: None,
                    publish_every=4, idle_publish_every=every)  # fmt: skip
