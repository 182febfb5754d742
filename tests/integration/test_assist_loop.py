"""Gateway (simulator) + assist + learner as separate processes over a real router.

One topology per module (starting the processes is most of the cost): a learner whose registry
holds a promoted door model, a simulated gateway, an assist, and a probe session in the test
that records every state, command and status. The tests leave the topology as they found it
(a killed assist is restarted by the next test that needs it); the assist-killing test runs
last.

The tests assert behaviour, never speed: which commands were sent, what they name, which model
computed them, in what order, what the device applied. Rates, intervals and latencies on the
host's clock are measured and printed, not asserted (the host is shared; a busy core is not a
defect). Waits have generous timeouts: one that expires means the behaviour never happened.
The one timing claim asserted is the device's own safety budget — assist at zero within 20 ms
of the last command — measured in device time from the device's states.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest

from gateway.loop import DeadlineSchedule
from gateway.safety import SafetyLimits
from rehab.processes import ProcessGroup
from tests.integration.conftest import (ROOT, Router, ServiceProcess, door_package, matched_publisher, open_as,
                                       wait_for)
from wire import (
    CommandFlags, DecodeCounters, DeviceStatus, ForceCommand, Keys, ModelAnnouncement, ModelBlob,
    ServiceStatus, StateBatch, StateFlags, encode,
)  # fmt: skip
from wire import qos
from wire.rpc import call, make_request

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

DEVICE = "hd2-1"
KEYS = Keys("rehab", DEVICE)
ZERO3 = (0.0, 0.0, 0.0)


# -- models ----------------------------------------------------------------------------------
# -- the probe: everything the test sees -----------------------------------------------------
class Probe:
    """Records states, commands (with arrival time) and statuses of one device.

    The state and command callbacks only keep the raw bytes (the host is shared: the probe must
    not be what slows the loop down); they are decoded, once, when a test reads them. A state
    message (:class:`wire.StateBatch`) carries every 1 kHz sample since the previous one; the
    probe keeps one decoded list of samples per message (empty for junk), so a message count
    (``n_states()``) is an index into them.
    """

    def __init__(self, session, command_session, keys: Keys = KEYS):
        """``session`` reads as the api (state, statuses); ``command_session`` holds the gateway's
        certificate, the one identity the router lets receive the device's commands."""
        self.lock = threading.Lock()
        self._raw_states: list[bytes] = []
        self._raw_commands: list[tuple[int, bytes]] = []
        # decoded, per message: [(seq, device_time_s, stamp_ns, trial_id, assist_force_n, flags)]
        self._states: list[list[tuple]] = []
        self.state_stamp: dict[int, int] = {}
        self.state_trial: dict[int, int] = {}
        # decoded: (arrival_ns, seq, state_seq, force_x, flags, model_version, trial_id, task,
        #           sender, force_n)
        self._commands: list[tuple] = []
        self.device_status: list[DeviceStatus] = []
        self.assist_status: list[ServiceStatus] = []
        self.counters = DecodeCounters()
        self.subs = [
            session.declare_subscriber(keys.state, self._on_state),
            command_session.declare_subscriber(keys.command, self._on_command),
            session.declare_subscriber(keys.status, self._on_device_status),
            session.declare_subscriber(keys.assist_status, self._on_assist_status),
        ]

    def _on_state(self, sample) -> None:
        self._raw_states.append(sample.payload.to_bytes())  # list.append is atomic under the GIL

    def _on_command(self, sample) -> None:
        self._raw_commands.append((time.time_ns(), sample.payload.to_bytes()))

    def _on_device_status(self, sample) -> None:
        msg = self.counters.try_decode(sample.payload.to_bytes(), DeviceStatus)
        if msg is not None:
            self.device_status.append(msg)

    def _on_assist_status(self, sample) -> None:
        msg = self.counters.try_decode(sample.payload.to_bytes(), ServiceStatus)
        if msg is not None:
            self.assist_status.append(msg)

    def _sync(self) -> None:
        """Decode what arrived since the last read (call with the lock held)."""
        n = len(self._raw_states)
        for raw in self._raw_states[len(self._states):n]:
            self._states.append(self._samples(raw))  # junk (garbage tests put some): []
            for st in self._states[-1]:
                self.state_stamp[st[0]] = st[2]
                self.state_trial[st[0]] = st[3]
        n = len(self._raw_commands)
        for arrival, raw in self._raw_commands[len(self._commands):n]:
            c = self.counters.try_decode(raw, ForceCommand)
            self._commands.append((arrival, c.seq, c.state_seq, c.force_n[0], c.flags, c.model_version,
                                   c.trial_id, c.task, c.sender, c.force_n)
                                  if c is not None else (arrival, 0, 0, 0.0, 0, -1, 0, "", 0, ZERO3))

    def _samples(self, raw: bytes) -> list[tuple]:
        batch = self.counters.try_decode(raw, StateBatch)
        if batch is None:
            return []
        return [(st.seq, st.device_time_s, st.stamp_ns, st.trial_id, st.assist_force_n, st.flags)
                for st in batch.states()]

    @property
    def states(self) -> list[tuple]:
        with self.lock:
            self._sync()
            return [st for message in self._states for st in message]

    @property
    def commands(self) -> list[tuple]:
        with self.lock:
            self._sync()
            return self._commands

    def n_commands(self) -> int:
        return len(self._raw_commands)

    def n_states(self) -> int:
        return len(self._raw_states)

    def commands_since(self, index: int) -> list[tuple]:
        with self.lock:
            self._sync()
            return [c for c in self._commands[index:] if c[5] >= 0]

    def trial_commands(self, trial_id: int, index: int = 0) -> list[tuple]:
        """The commands (since ``index``) that name ``trial_id``, in the order of their seq."""
        return sorted((c for c in self.commands_since(index) if c[6] == trial_id), key=lambda c: c[1])

    def states_since(self, index: int) -> list[tuple]:
        """The samples of the state messages since message ``index``."""
        with self.lock:
            self._sync()
            return [st for message in self._states[index:] for st in message]

    def last_state(self):
        """The newest sample (of the newest message), or None."""
        with self.lock:
            if not self._raw_states:
                return None
            samples = self._samples(self._raw_states[-1])
        return samples[-1] if samples else None

    def assist_counters(self) -> dict | None:
        return self.assist_status[-1].counters if self.assist_status else None

    def fresh_assist_counters(self, after_ns: int) -> dict | None:
        """The assist's counters from a status published after ``after_ns`` (its clock = ours)."""
        s = self.assist_status[-1] if self.assist_status else None
        return s.counters if s is not None and s.stamp_ns > after_ns else None

    def fresh_device_status(self, after_ns: int) -> DeviceStatus | None:
        """The gateway's status published after ``after_ns`` (its clock = ours)."""
        s = self.device_status[-1] if self.device_status else None
        return s if s is not None and s.stamp_ns > after_ns else None


#: Why the gateway refuses a command that does not belong to its running trial, or comes from a
#: sender other than the active one (DeviceStatus.rejections["loop"]).
REFUSED_AS_MISADDRESSED = ("wrong_device", "wrong_trial", "wrong_task", "foreign_sender", "non_finite")


def refusals(status: DeviceStatus) -> dict[str, int]:
    loop = status.rejections.get("loop", {})
    return {reason: loop.get(reason, 0) for reason in REFUSED_AS_MISADDRESSED}


def wait_device_status(probe: Probe) -> DeviceStatus:
    now = time.time_ns()
    return wait_for(lambda: probe.fresh_device_status(now), 15, 0.05, "a fresh device status")


def wait_assist_counters(probe: Probe) -> dict:
    now = time.time_ns()
    return wait_for(lambda: probe.fresh_assist_counters(now), 15, 0.05, "a fresh assist status")


@dataclass
class Topology:
    group: ProcessGroup
    router: Router
    session: object
    probe: Probe
    gateway: ServiceProcess
    learner: ServiceProcess
    assist: ServiceProcess
    data_dir: object
    packages: list
    sessions: dict

    def as_(self, identity: str):
        """A session with ``identity``'s certificate (one per identity, closed with the module)."""
        if identity not in self.sessions:
            self.sessions[identity] = open_as(self.group.credentials, identity, self.router.endpoint)
        return self.sessions[identity]

    def start_assist(self) -> None:
        self.assist = ServiceProcess(self.group, ["assist", "--device-id", DEVICE, "--connect",
                                                  self.router.endpoint], "assist")  # fmt: skip

    def ensure_assist(self) -> None:
        """Restart the assist if an earlier test killed it; wait for commands with a model."""
        if not self.assist.alive():
            self.start_assist()
        wait_for(lambda: (c := self.probe.assist_counters()) and "door" in c["models"]
                 or not self.assist.alive(), 60, 0.05, "the assist to hold the door model")
        assert self.assist.alive(), self.assist.output()[-3000:]

    def check_alive(self) -> None:
        for proc in (self.router.process, self.gateway, self.learner, self.assist):
            assert proc.alive(), f"{proc.name} died:\n{proc.output()[-3000:]}"


def control(session, op: str, params: dict | None = None, timeout_s: float = 5.0):
    return call(session, KEYS.control, op, params or {}, timeout_s)


def start_assisted_trial(topo: Topology, duration_s: float = 30.0) -> int:
    """Stop any running trial, start an assisted patient trial; wait until assist is applied."""
    control(topo.session, "stop_trial")
    reply = control(topo.session, "start_trial", {
        "task": "door", "person": "patient-1", "phase": "reproduction", "assist": True, "seed": 1,
        "duration_s": duration_s, "end_on_success": False, "session_id": "s-assist-loop"})  # fmt: skip
    trial_id = reply["trial_id"]
    wait_for(lambda: (s := topo.probe.last_state()) and s[3] == trial_id and s[4][0] != 0.0, 60, 0.01,
             "a non-zero applied assist force in the trial")  # fmt: skip
    return trial_id


@pytest.fixture(scope="module")
def topo(tmp_path_factory, credentials):
    from learner.registry import ModelRegistry

    tmp = tmp_path_factory.mktemp("assist-loop")
    packages = [door_package(0), door_package(1)]
    data_dir = tmp / "learner"
    registry = ModelRegistry(data_dir / "models")
    v1 = registry.add(packages[0], metadata=packages[0].metadata)
    registry.promote("door", v1.version_id)

    group = ProcessGroup(tmp / "logs", cwd=ROOT, credentials=credentials)
    router = Router(group)
    sessions: dict = {}
    try:
        router.start()
        session = sessions["api"] = open_as(credentials, "api", router.endpoint)
        sessions[f"gateway-{DEVICE}"] = open_as(credentials, f"gateway-{DEVICE}", router.endpoint)
        probe = Probe(session, sessions[f"gateway-{DEVICE}"])
        ep = router.endpoint
        learner = ServiceProcess(group, ["learner", "--data", str(data_dir), "--connect", ep], "learner")
        gateway = ServiceProcess(group, ["gateway", "--device", "sim", "--device-id", DEVICE, "--task", "door",
                                         "--connect", ep], "gateway")  # fmt: skip
        wait_for(lambda: list(session.liveliness().get(KEYS.alive("learner", "learner-1"), timeout=1.0))
                 or not learner.alive(), 60, 0.1, "the learner's liveliness token")  # fmt: skip
        topology = Topology(group, router, session, probe, gateway, learner, None, data_dir, packages,  # type: ignore[arg-type]
                            sessions)
        topology.start_assist()
        wait_for(lambda: probe.n_states() > 200 or not gateway.alive(), 60, 0.05, "gateway states")
        topology.ensure_assist()
        topology.check_alive()
        yield topology
    finally:
        for s in sessions.values():
            s.close()
        group.stop_all(timeout_s=5.0)


# -- (a) the loop ----------------------------------------------------------------------------
def test_the_loop_answers_the_trials_states_with_commands_the_gateway_takes(topo):
    topo.ensure_assist()
    probe = topo.probe
    trial_id = start_assisted_trial(topo)
    baseline = refusals(wait_device_status(probe))
    i0, s0, t0 = probe.n_commands(), probe.n_states(), time.monotonic()
    wait_for(lambda: len(probe.trial_commands(trial_id, i0)) >= 1000, 60, 0.05, "1000 commands in the trial")
    elapsed = time.monotonic() - t0
    cmds = probe.trial_commands(trial_id, i0)
    states = [s for s in probe.states_since(s0) if s[3] == trial_id]
    status = wait_device_status(probe)
    counters = wait_assist_counters(probe)

    # Measured, printed, not asserted: rates and ages on this host's clock.
    stamps = probe.state_stamp
    ages_ms = np.array([(c[0] - stamps[c[2]]) / 1e6 for c in cmds if c[2] in stamps])
    print(f"\ncommands {len(cmds) / elapsed:.0f}/s, states {len(states) / elapsed:.0f}/s; state age at "
          f"command arrival: p50 {np.median(ages_ms):.2f} ms, p99 {np.percentile(ages_ms, 99):.2f} ms; "
          f"commands answering states the probe saw {len(ages_ms) / len(cmds):.1%}; assist cycle mean "
          f"{counters['cycle_us_mean']:.0f} µs, max {counters['cycle_us_max']:.0f} µs, late states "
          f"skipped {counters['late_states_skipped']}")  # fmt: skip

    # Every command is the door model's answer to a state of this trial, named for it ...
    assert all(c[5] >= 1 and not c[4] & CommandFlags.NO_MODEL for c in cmds)
    assert {c[7] for c in cmds} == {"door"} and len({c[8] for c in cmds}) == 1, "one sender, the door task"
    answered = [c for c in cmds if c[2] in probe.state_trial]
    assert answered and all(probe.state_trial[c[2]] == trial_id for c in answered)
    # ... at most one per state message (answering its newest sample), in the order of the
    # samples (the assist never answers one twice, or out of order), ...
    state_seqs = [c[2] for c in cmds]
    assert all(b > a for a, b in zip(state_seqs, state_seqs[1:])), "commands answer states in order"
    # ... and the gateway took them: none refused as misaddressed, and the assist was applied.
    assert refusals(status) == baseline, f"commands refused: {refusals(status)} (before {baseline})"
    assert any(s[4][0] != 0.0 for s in states), "the applied assist force stayed zero in an assisted trial"
    assert counters["assisting"]["trial_id"] == trial_id and counters["assisting"]["task"] == "door"
    assert counters["assisting"]["model_version"] == counters["models"]["door"]["version"] >= 1
    control(topo.session, "stop_trial")
    topo.check_alive()


# -- (a') a model per task -------------------------------------------------------------------
def test_a_trial_of_a_task_without_a_model_gets_no_assistance_right_after_one_with_a_model(topo):
    """The hazard: an assisted cake trial right after an assisted door trial, with no cake model,
    used to get the door model's assistance (up to saturation), version set and no flag."""
    topo.ensure_assist()
    probe, session = topo.probe, topo.session
    door_trial = start_assisted_trial(topo)  # door model: assistance applied
    wait_for(lambda: any(c[5] >= 1 and c[3] != 0.0 for c in probe.trial_commands(door_trial, -500)), 30, 0.02,
             "model-backed door commands")  # fmt: skip
    door_version = wait_assist_counters(probe)["models"]["door"]["version"]
    control(session, "stop_trial")
    i0, s0 = probe.n_commands(), probe.n_states()
    cake_trial = control(session, "start_trial", {
        "task": "cake", "person": "patient-1", "phase": "reproduction", "assist": True, "seed": 1,
        "duration_s": 60.0, "end_on_success": False, "session_id": "s-assist-loop"})["trial_id"]  # fmt: skip
    wait_for(lambda: len(probe.trial_commands(cake_trial, i0)) >= 500, 60, 0.02, "500 commands in the cake trial")
    mid = refusals(wait_device_status(probe))
    i1 = probe.n_commands()
    wait_for(lambda: len(probe.trial_commands(cake_trial, i1)) >= 500, 60, 0.02, "500 more commands")
    counters = wait_assist_counters(probe)
    status = wait_device_status(probe)
    cmds = probe.trial_commands(cake_trial, i0)
    states = [s for s in probe.states_since(s0) if s[3] == cake_trial]
    print(f"\ncake trial {cake_trial}: {len(cmds)} commands, {len(states)} states; assisting "
          f"{counters['assisting']}; models held {sorted(counters['models'])}")

    # Every command answering the cake trial: zero force, NO_MODEL, model version 0, named for it.
    assert all(c[9] == ZERO3 for c in cmds), [c for c in cmds if c[9] != ZERO3][:3]
    assert all(c[4] & CommandFlags.NO_MODEL and c[5] == 0 for c in cmds), \
        [c for c in cmds if not c[4] & CommandFlags.NO_MODEL or c[5] != 0][:3]  # fmt: skip
    assert all(c[7] == "cake" for c in cmds)
    # The device applied no assistance in the whole trial ...
    assert states and all(s[4] == ZERO3 for s in states), [s for s in states if s[4] != ZERO3][:3]
    # ... while it took these commands (they name its trial and its task), not refusing them.
    assert refusals(status) == mid, f"commands refused: {refusals(status)} (before {mid})"
    assert counters["assisting"] == {"trial_id": cake_trial, "task": "cake", "model_version": 0}
    assert "cake" not in counters["models"] and counters["models"]["door"]["version"] == door_version
    control(session, "stop_trial")

    # and the next door trial is assisted by the door model again
    door_again = start_assisted_trial(topo)
    wait_for(lambda: any(c[5] == door_version for c in probe.trial_commands(door_again, -500)), 30, 0.02,
             "door commands with the door model")  # fmt: skip
    control(session, "stop_trial")
    topo.check_alive()


# -- (c) garbage -----------------------------------------------------------------------------
def test_garbage_on_every_assist_key_is_counted_and_harmless(topo):
    topo.ensure_assist()
    probe, session = topo.probe, topo.session
    before = wait_for(lambda: probe.assist_counters(), 10, 0.05, "an assist status")["rejected"]
    nan = float("nan")
    junk = [
        b"", b"\xc1\xc1garbage", b"\x00" * 5000, b"\xff" * 70_000,
        msgpack.packb([1, "state", 1, 2]),  # wrong length
        msgpack.packb([1, "state", 1, 2, 0.0, 1, 0.0, [nan, 0.0, 0.0], [0.0] * 3, [0.0] * 3, [0.0] * 3,
                       [0.0] * 3, [0.0] * 3, 0]),  # NaN
        msgpack.packb([9, "state", 1, 2, 0.0, 1, 0.0] + [[0.0] * 3] * 6 + [0]),  # unknown version
        msgpack.packb([1, "state", 1, 2, 0.0, 1, 0.0, ["x", True, 0.0]] + [[0.0] * 3] * 5 + [0]),
        msgpack.packb({"v": 1, "k": "session_event", "seq": 1}),  # missing fields
        msgpack.packb({"v": 1, "k": "model_announcement", "seq": 1, "stamp_ns": 1, "task": "door",
                       "model_id": "NOT-HEX", "version": 1, "size_bytes": 1, "n_components": 1,
                       "created_at": 0.0, "key": "x"}),  # invalid value
        msgpack.packb({"v": 1, "k": "control_request", "seq": -1, "stamp_ns": 0, "op": 3, "params": {}}),
    ]
    perf_key = f"{KEYS.assist_status}/performance"
    # Each from the identity the router lets put there (anyone else's is dropped by the ACL:
    # test_secure_bus.py): garbage from a buggy gateway or learner.
    as_gateway, as_learner = topo.as_(f"gateway-{DEVICE}"), topo.as_("learner")
    pubs = [matched_publisher(as_gateway, KEYS.state), matched_publisher(as_gateway, KEYS.session),
            matched_publisher(as_learner, KEYS.model_current("door")),
            matched_publisher(as_learner, "rehab/models/nonesuch/current")]
    for payload in junk:
        for pub in pubs:
            pub.put(payload)
        if payload:  # an empty payload is a valid performance query (it takes none)
            list(session.get(perf_key, payload=payload, timeout=2.0))
    list(session.get(f"{perf_key}?trial_id=abc", timeout=2.0))
    sent_at = time.time_ns()

    def counted():
        c = probe.fresh_assist_counters(sent_at)
        if c is None:
            return None
        r = c["rejected"]
        grown = {k: sum(r.get(k, {}).values()) - sum(before.get(k, {}).values()) for k in r}
        done = (grown["state"] >= len(junk) and grown["session"] >= len(junk)
                and grown["model"] >= 2 * len(junk) and grown["performance"] >= len(junk))
        return (c, grown) if done else None

    counters, grown = wait_for(counted, 30, 0.05, "the assist to count every rejection")
    print("\nrejections grown by", grown, "\nby reason:", counters["rejected"])
    assert topo.assist.alive()
    # still closing the loop (in a trial: the assist answers states only while one runs), and
    # the performance queryable still answers a valid request
    trial_id = start_assisted_trial(topo)
    n = probe.n_commands()
    wait_for(lambda: len(probe.trial_commands(trial_id, n)) >= 500, 60, 0.02, "500 commands in the trial")
    assert all(c[5] >= 1 and not c[4] & CommandFlags.NO_MODEL for c in probe.trial_commands(trial_id, n))
    replies = list(session.get(perf_key, payload=make_request("performance"), timeout=2.0))
    assert all(r.ok is not None for r in replies)
    control(session, "stop_trial")
    topo.check_alive()


def test_an_assist_restarted_mid_trial_joins_the_running_trial(topo):
    topo.ensure_assist()
    probe = topo.probe
    trial_id = start_assisted_trial(topo, duration_s=60.0)
    old_senders = {c[8] for c in probe.trial_commands(trial_id)}
    topo.group.kill(topo.assist.name)
    wait_for(lambda: (s := probe.last_state()) and s[4] == ZERO3, 15, 0.01, "the watchdog to zero the assist")
    i0 = probe.n_commands()
    topo.start_assist()  # it never sees this trial's start event
    # It asks the device what the running trial is, takes the door model and assists again.
    wait_for(lambda: any(c[5] >= 1 for c in probe.trial_commands(trial_id, i0)), 60, 0.05,
             "commands computed with a model from the restarted assist")
    wait_for(lambda: (s := probe.last_state()) and s[3] == trial_id and s[4][0] != 0.0, 30, 0.01,
             "assistance applied again in the same trial")
    new = probe.trial_commands(trial_id, i0)
    assert len(old_senders) == 1 and not {c[8] for c in new} & old_senders, "a restarted assist is a new sender"
    assert all(c[7] == "door" for c in new)
    # Before it knew the trial's task it sent nothing for it; once it did, the door model only.
    assert all(c[5] >= 1 and not c[4] & CommandFlags.NO_MODEL for c in new)
    control(topo.session, "stop_trial")
    topo.check_alive()


# -- (e) model swap --------------------------------------------------------------------------
def test_new_model_version_swaps_between_cycles_and_a_bad_one_is_refused(topo):
    from learner.registry import ModelRegistry

    topo.ensure_assist()
    probe, session = topo.probe, topo.session
    trial_id = start_assisted_trial(topo)
    wait_for(lambda: (c := probe.trial_commands(trial_id)) and c[-1][5] == 1, 30, 0.01, "commands from version 1")
    before = wait_assist_counters(probe)  # after the trial's first model-backed commands
    registry = ModelRegistry(topo.data_dir / "models")
    v2 = registry.add(topo.packages[1], metadata=topo.packages[1].metadata)
    trips0 = wait_device_status(probe).watchdog_trips
    promoted = call(session, KEYS.learner_control, "promote", {"task": "door", "version_id": v2.version_id}, 10.0)
    assert promoted["version"] == 2
    wait_for(lambda: sum(c[5] == 2 for c in probe.trial_commands(trial_id)) >= 300, 60, 0.01,
             "300 commands of version 2")
    after = wait_assist_counters(probe)
    cmds = probe.trial_commands(trial_id)  # every command of this trial the probe got, by seq

    versions = [c[5] for c in cmds]
    first_v2 = versions.index(2)
    # By seq: version 1 up to the swap, version 2 from it on — nothing else, nothing mixed.
    assert first_v2 > 0 and versions == [1] * first_v2 + [2] * (len(cmds) - first_v2)
    assert not any(c[4] & CommandFlags.NO_MODEL for c in cmds)
    # The first command of version 2 says so, and no other does.
    swapped = [i for i, c in enumerate(cmds) if c[4] & CommandFlags.MODEL_SWAPPED]
    assert swapped == [first_v2], f"MODEL_SWAPPED on commands {swapped}, first v2 at {first_v2}"
    # The assist's own account (also of commands the probe may have missed): it sent none
    # without a model across the swap, and one model was taken.
    assert after["commands_without_model"] == before["commands_without_model"]
    assert after["model_swaps"] == before["model_swaps"] + 1
    assert after["models"]["door"]["version"] == 2 and after["assisting"]["model_version"] == 2

    last_v1, v2_first = cmds[first_v2 - 1], cmds[first_v2]
    window = cmds[max(0, first_v2 - 200): first_v2 + 200]
    gaps_ms = np.diff(np.array([c[0] for c in window]) / 1e6)
    trips = wait_device_status(probe).watchdog_trips - trips0
    print(f"\nat the swap: command seq {last_v1[1]} (v1) -> {v2_first[1]} (v2), state_seq "
          f"{last_v1[2]} -> {v2_first[2]}; around it (±200 commands) largest arrival interval "
          f"{gaps_ms.max():.2f} ms, commands missed by the probe "
          f"{int(np.sum(np.diff([c[1] for c in window]) - 1))}; gateway watchdog trips {trips}")
    # Consecutive in the assist's own numbering whenever the probe got both (it may drop one).
    if v2_first[1] - last_v1[1] == 1:
        assert v2_first[2] > last_v1[2], "the v2 command answers a later state"

    # An announcement of a version whose blob does not decode: refused, counted, v2 kept.
    bad_id = "ab" * 32
    bad_key = KEYS.model_version("door", bad_id)

    def serve_bad(query):
        blob = ModelBlob(seq=1, stamp_ns=time.time_ns(), task="door", model_id=bad_id, version=3,
                         content_type="application/x-rehab-gmm+msgpack", body=b"\x93not a package")
        query.reply(bad_key, encode(blob))

    as_learner = topo.as_("learner")  # a learner gone wrong: the only identity that may announce
    queryable = as_learner.declare_queryable(bad_key, serve_bad)
    try:
        pub = qos.declare_publisher(as_learner, KEYS.model_current("door"), "models")
        pub.put(encode(ModelAnnouncement(seq=99, stamp_ns=time.time_ns(), task="door", model_id=bad_id,
                                         version=3, size_bytes=15, n_components=1, created_at=time.time(),
                                         key=bad_key)))  # fmt: skip
        announced = time.time_ns()
        counters = wait_for(lambda: (c := probe.fresh_assist_counters(announced)) and
                            c["models_rejected"] > after["models_rejected"] and c, 30, 0.05, "the bad version refused")
        i1 = probe.n_commands()
        wait_for(lambda: len(probe.trial_commands(trial_id, i1)) >= 200, 60, 0.01, "commands after the refusal")
        later = probe.trial_commands(trial_id, i1)
        assert all(c[5] == 2 for c in later), "the last good model must stay in use"
        assert not any(c[4] & (CommandFlags.MODEL_SWAPPED | CommandFlags.NO_MODEL) for c in later)
        assert counters["models"]["door"]["version"] == 2 and counters["model_swaps"] == after["model_swaps"]
        pub.undeclare()
    finally:
        queryable.undeclare()
    print(f"models_rejected {counters['models_rejected']}, swaps {counters['model_swaps']}, "
          f"assist cycle mean {counters['cycle_us_mean']:.0f} µs, max {counters['cycle_us_max']:.0f} µs")
    control(session, "stop_trial")
    topo.check_alive()


# -- (d) router restart ----------------------------------------------------------------------
def test_router_restart_state_to_command_flow_resumes(topo):
    topo.ensure_assist()
    probe = topo.probe
    pids = {p.name: p.pid for p in (topo.gateway, topo.learner, topo.assist)}
    trial_id = start_assisted_trial(topo)  # the assist answers states while a trial runs
    wait_for(lambda: probe.trial_commands(trial_id), 30, 0.01, "commands")
    topo.router.kill()
    killed = time.monotonic()
    last_seq = max(c[2] for c in probe.commands_since(-50))  # nothing arrives once the router is gone
    topo.router.start()
    back = time.monotonic()
    back_wall_ns = time.time_ns()

    def resumed():
        new = [c for c in probe.trial_commands(trial_id, -300) if c[2] > last_seq]
        return len(new) >= 200 and new

    new = wait_for(resumed, 60, 0.01, "state->command flow after the router restart")
    print(f"\nrouter down {back - killed:.2f} s (kill + restart); first new command "
          f"{(new[0][0] - back_wall_ns) / 1e9:.2f} s after the router listened again")
    # The same processes, the same trial, the door model's commands again.
    assert {p.name: p.pid for p in (topo.gateway, topo.learner, topo.assist)} == pids
    assert all(c[5] >= 1 and c[7] == "door" and not c[4] & CommandFlags.NO_MODEL for c in new)
    topo.check_alive()
    # the assist's status stream is back too
    wait_assist_counters(probe)
    control(topo.session, "stop_trial")


# -- (b) kill the assist (last: it leaves the assist dead) -----------------------------------
def test_killing_the_assist_trips_the_watchdog_and_zeroes_the_assist_within_20_ms(topo):
    topo.ensure_assist()
    probe = topo.probe
    trial_id = start_assisted_trial(topo)
    s0 = probe.n_states()
    wait_for(lambda: sum(s[4][0] != 0.0 for s in probe.states_since(s0)) > 300, 60, 0.01,
             "300 states with assist applied")
    trips0 = wait_for(lambda: probe.device_status and probe.device_status[-1], 15).watchdog_trips
    topo.group.kill(topo.assist.name)
    killed_ns = time.time_ns()
    wait_for(lambda: (s := probe.last_state()) and s[2] > killed_ns + 300_000_000, 30, 0.01,
             "0.3 s of states after the kill")
    last_cmd = max(probe.trial_commands(trial_id), key=lambda c: c[2])  # the assist is dead: these are all
    states = [s for s in probe.states_since(s0) if s[3] == trial_id]
    by_seq = {s[0]: s for s in states}
    after = [s for s in states if s[0] > last_cmd[2]]
    zero = next(s for s in after if s[4] == ZERO3)
    trip = next(s for s in after if s[5] & StateFlags.WATCHDOG_TRIPPED)
    # Gateway side: the last state before the zero still under a fresh command. The gateway took
    # its last command at most command_timeout before that state's cycle.
    last_fresh = [s for s in states if s[0] < zero[0] and not s[5] & StateFlags.WATCHDOG_TRIPPED][-1]
    device_side_ms = (zero[1] - last_fresh[1]) * 1e3 + SafetyLimits().command_timeout_s * 1e3
    trip_to_zero_ms = (zero[1] - trip[1]) * 1e3
    later = [s for s in after if s[0] >= zero[0]]
    last_state = by_seq.get(last_cmd[2])  # the probe may have missed it: then nothing to print
    if last_state is not None:
        since_state_ms = (zero[1] - last_state[1]) * 1e3
        rtt_ms = (last_cmd[0] - last_state[2]) / 1e6  # state published -> command seen (same host)
        print(f"\nassist force exactly zero {since_state_ms:.1f} ms (device time) after the state the "
              f"last command answered, ≈{since_state_ms - rtt_ms:.1f} ms after that command arrived "
              f"(its round trip {rtt_ms:.2f} ms)")
    print(f"watchdog flag → zero {trip_to_zero_ms:.1f} ms; gateway side: ≤ {device_side_ms:.1f} ms "
          f"(device time) after the last command it took")
    assert zero[5] & StateFlags.WATCHDOG_TRIPPED
    # The safety budget: zero within 20 ms of the last command the gateway took, on the
    # gateway's own clock (proved on that clock by tests/unit/test_safety_properties.py). Read
    # here in the simulator's device time, which runs ahead of the gateway's clock by at most
    # the schedule's catch-up burst after a late cycle (DeadlineSchedule.max_behind_s, 5 ms).
    burst_ms = DeadlineSchedule(0.001, 0.0).max_behind_s * 1e3
    assert device_side_ms <= 20.0 + burst_ms + 1.0 + 1e-6  # + one cycle of slack (and rounding)
    assert all(s[4] == ZERO3 for s in later), "the assist force must stay zero"
    status = wait_for(lambda: probe.device_status[-1].watchdog_trips > trips0 and probe.device_status[-1],
                      15, 0.05, "the watchdog trip counted")
    assert status.watchdog_trips >= trips0 + 1
    control(topo.session, "stop_trial")
    assert topo.gateway.alive()
