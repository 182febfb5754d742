"""The assist service's trial and model logic, on a stand-in session (no router, no processes).

The service is built on a fake zenoh session that records what it publishes; the test drives
it as zenoh would (``loop.on_state`` / ``_on_session`` callbacks) and hands it verified models the
way its model worker does (``fetcher.accept``). What is asserted is the commands it publishes:
which model computed them (``model_version``), their flags, and whom they name.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from assist.controller import AssistController, AssistFlag, PreparedModel
from assist.service import AssistService, AssistServiceSettings
from wire import (
    CommandFlags, ForceCommand, Keys, SessionEvent, TrialRecord, decode, encode, encode_batch,
)  # fmt: skip
from wire.state_batch import ROW
from wire.messages import TrialSummary

DEVICE = "hd2-1"
KEYS = Keys("rehab", DEVICE)
ZERO3 = (0.0, 0.0, 0.0)


# -- a stand-in zenoh session ------------------------------------------------------------------
class _Entity:
    def undeclare(self) -> None:
        pass


class _Publisher(_Entity):
    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def put(self, payload) -> None:
        self.payloads.append(bytes(payload))


class _Liveliness:
    def declare_token(self, key):
        return _Entity()

    def declare_subscriber(self, key, handler, history=False):
        return _Entity()


class FakeSession:
    """Just what AssistService declares and queries; ``get`` finds nothing (no learner)."""

    def __init__(self) -> None:
        self.publishers: dict[str, _Publisher] = {}

    def declare_publisher(self, key, **_):
        return self.publishers.setdefault(str(key), _Publisher())

    def declare_subscriber(self, key, handler, **_):
        return _Entity()

    def declare_queryable(self, key, handler, **_):
        return _Entity()

    def liveliness(self):
        return _Liveliness()

    def get(self, key, **_):
        return []


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)


# -- models ------------------------------------------------------------------------------------
class ConstantModel:
    """The therapist pushes ``mean`` N on every axis of the model, whatever the hand does."""

    def __init__(self, q: int, mean: float) -> None:
        self.p_ = self.q_ = q
        self.mean = mean

    def predict(self, h, t):
        return np.full(self.p_, self.mean), np.eye(self.p_) * 0.25


def door_model(version: int, mean: float = 4.0) -> PreparedModel:
    return PreparedModel(ConstantModel(1, mean), axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0,
                         version=version, model_id=f"{version:02x}" * 8)  # fmt: skip


def cake_model(version: int) -> PreparedModel:
    return PreparedModel(ConstantModel(3, 2.0), axes=(0, 1, 2), stiffness_n_m=200.0, damping_n_s_m=5.0,
                         version=version, model_id=f"c{version:x}" * 8)  # fmt: skip


# -- driving the service -----------------------------------------------------------------------
class Driver:
    """Feeds one device's states and session events to a service; reads back its commands."""

    def __init__(self, service: AssistService, session: FakeSession) -> None:
        self.service = service
        self.commands_pub = session.publishers[KEYS.command]
        self.seq = 0  # sample number
        self.messages = 0
        self.event_seq = 0
        self.trial_time = {}

    def start(self, trial_id: int, task: str, assist: bool = True, **params) -> None:
        self.event_seq += 1
        self.trial_time[trial_id] = 0.3  # past the soft start: a model-backed command is non-zero
        self.service._on_session(_Sample(encode(SessionEvent(
            seq=self.event_seq, stamp_ns=time.time_ns(), event="trial_started", session_id="s-1",
            trial_id=trial_id, task=task, person="patient-1", phase="reproduction", assist=assist,
            params={"task": task, **params}))))  # fmt: skip

    def end(self, trial_id: int, task: str) -> None:
        self.event_seq += 1
        self.service._on_session(_Sample(encode(SessionEvent(
            seq=self.event_seq, stamp_ns=time.time_ns(), event="trial_ended", session_id="s-1",
            trial_id=trial_id, task=task, person="patient-1", phase="reproduction", assist=True))))  # fmt: skip

    def states(self, trial_id: int, n: int, per_message: int = 1) -> list[ForceCommand]:
        """Send ``n`` state messages of ``trial_id``, each of ``per_message`` 1 kHz samples (the
        hand pushes 1 N on x); the commands they got."""
        first = len(self.commands_pub.payloads)
        for _ in range(n):
            rows = b""
            for _ in range(per_message):
                self.seq += 1
                t = self.trial_time.get(trial_id, 0.3)
                self.trial_time[trial_id] = t + 1e-3
                rows += ROW.pack(self.seq, self.seq * 1e-3, t, *ZERO3, *ZERO3, *ZERO3, 1.0, 0.0, 0.0,
                                 *ZERO3, *ZERO3, 0)  # fmt: skip
            self.messages += 1
            self.service.loop.on_state(_Sample(encode_batch(self.messages, time.time_ns(), trial_id, per_message,
                                                        rows)))  # fmt: skip
        return [decode(p, ForceCommand) for p in self.commands_pub.payloads[first:]]


# These tests drive the service synchronously and count its answers; a state is stamped the
# moment before it is handed over, so only the test thread being descheduled (a loaded host)
# can make one "late". Lateness is the business of tests/unit/test_arrival_delay.py: here it is
# switched off, or a busy machine skips a state and a count comes out one short (seen: 49 of 50).
NEVER_LATE = AssistServiceSettings(max_state_delay_s=3600.0)


@pytest.fixture
def assist():
    session = FakeSession()
    service = AssistService(session, KEYS, NEVER_LATE)
    try:
        yield Driver(service, session), service
    finally:
        service.close()


def _assisted(cmds, version: int) -> bool:
    return bool(cmds) and all(c.model_version == version and c.force_n[0] > 0.0
                              and not c.flags & CommandFlags.NO_MODEL for c in cmds)


def _unassisted(cmds) -> bool:
    return bool(cmds) and all(c.force_n == ZERO3 and c.model_version == 0 and c.flags & CommandFlags.NO_MODEL
                              for c in cmds)


# -- the hazard: a trial of a task without a model, after one with a model ---------------------
def test_a_trial_of_a_task_without_a_model_gets_no_assistance_after_a_trial_of_one_with(assist):
    drive, service = assist
    service.fetcher.accept("door", door_model(1))
    drive.start(1, "door")
    door = drive.states(1, 50)
    assert _assisted(door, 1), door[:3]
    drive.end(1, "door")
    drive.start(2, "cake")
    cake = drive.states(2, 200)
    assert len(cake) == 200
    assert _unassisted(cake), [c for c in cake if c.force_n != ZERO3 or c.model_version][:3]
    assert all(c.trial_id == 2 and c.task == "cake" for c in cake)
    # and back to a door trial: the door model again
    drive.end(2, "cake")
    drive.start(3, "door")
    assert _assisted(drive.states(3, 50), 1)


def test_the_fixed_gain_controller_and_back_never_carries_another_tasks_model(assist):
    drive, service = assist
    service.fetcher.accept("door", door_model(1))
    drive.start(1, "door")  # the adaptive controller now holds the door model
    assert _assisted(drive.states(1, 20), 1)
    drive.start(2, "door", controller="fixed")
    assert _assisted(drive.states(2, 20), 1)
    drive.start(3, "cake")  # adaptive again: it must not reuse the door model it held
    assert _unassisted(drive.states(3, 50))
    drive.start(4, "cake", controller="fixed")
    assert _unassisted(drive.states(4, 50))


def test_a_model_of_another_task_never_changes_the_running_trial(assist):
    drive, service = assist
    service.fetcher.accept("door", door_model(1))
    drive.start(1, "cake")
    assert _unassisted(drive.states(1, 20))
    service.fetcher.accept("door", door_model(2))  # another task's new version: not for this trial
    after = drive.states(1, 50)
    assert _unassisted(after)
    assert not any(c.flags & CommandFlags.MODEL_SWAPPED for c in after)

    drive.start(2, "door")
    assert _assisted(drive.states(2, 20), 2)
    service.fetcher.accept("cake", cake_model(1))  # a cake model arrives during a door trial
    after = drive.states(2, 50)
    assert _assisted(after, 2)
    assert not any(c.flags & CommandFlags.MODEL_SWAPPED for c in after)


def test_the_running_tasks_model_swaps_in_between_two_cycles(assist):
    drive, service = assist
    drive.start(1, "cake")
    before = drive.states(1, 20)
    assert _unassisted(before)
    service.fetcher.accept("cake", cake_model(1))  # the first cake model, mid-trial
    after = drive.states(1, 20)
    assert all(c.model_version == 1 and not c.flags & CommandFlags.NO_MODEL for c in after)
    assert after[0].flags & CommandFlags.MODEL_SWAPPED
    assert not any(c.flags & CommandFlags.MODEL_SWAPPED for c in after[1:])

    drive.start(2, "door")
    # Accepted after the start event but before the trial's first cycle: its first model, no swap.
    service.fetcher.accept("door", door_model(1))
    v1 = drive.states(2, 20)
    service.fetcher.accept("door", door_model(2))
    v2 = drive.states(2, 20)
    cmds = v1 + v2
    seqs = [c.seq for c in cmds]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # one command per state, none lost
    assert [c.model_version for c in cmds] == [1] * 20 + [2] * 20
    assert [bool(c.flags & CommandFlags.MODEL_SWAPPED) for c in cmds] == [False] * 20 + [True] + [False] * 19
    assert all(c.force_n[0] > 0.0 for c in cmds)


def test_a_model_accepted_twice_is_one_swap_and_a_start_is_no_swap(assist):
    drive, service = assist
    door = door_model(1)
    service.fetcher.accept("door", door)
    drive.start(1, "door")
    service.fetcher.accept("door", door)  # e.g. the announcement and the 'current' reply
    cmds = drive.states(1, 20)
    assert _assisted(cmds, 1)
    assert not any(c.flags & CommandFlags.MODEL_SWAPPED for c in cmds)


def test_commands_name_the_device_the_trial_its_task_the_sender_and_the_hold(assist):
    drive, service = assist
    service.fetcher.accept("door", door_model(3))
    drive.start(5, "door")
    cmds = drive.states(5, 20)
    assert {(c.device_id, c.trial_id, c.task, c.sender, c.hold_s) for c in cmds} == {
        (DEVICE, 5, "door", service.sender, AssistServiceSettings().command_hold_s)}
    assert [c.state_seq for c in cmds] == list(range(cmds[0].state_seq, cmds[0].state_seq + 20))
    assert 0 < service.sender < 2**63


def test_one_command_answers_each_message_of_several_samples_with_its_last(assist):
    drive, service = assist
    service.fetcher.accept("door", door_model(1))
    drive.start(1, "door")
    cmds = drive.states(1, 25, per_message=4)
    assert len(cmds) == 25 and _assisted(cmds, 1)
    assert [c.state_seq for c in cmds] == list(range(cmds[0].state_seq, cmds[0].state_seq + 100, 4))
    assert cmds[-1].state_seq == drive.seq  # the newest sample of the newest message
    drive.start(2, "cake")
    assert _unassisted(drive.states(2, 25, per_message=4))


def test_each_instance_draws_its_own_sender_and_holds_commands_as_configured():
    services = [AssistService(FakeSession(), KEYS, AssistServiceSettings(command_hold_s=0.02, max_state_delay_s=3600.0)) for _ in range(3)]
    try:
        assert len({s.sender for s in services}) == 3
        session = FakeSession()
        service = AssistService(session, KEYS, AssistServiceSettings(command_hold_s=0.02, max_state_delay_s=3600.0))
        services.append(service)
        drive = Driver(service, session)
        drive.start(1, "door")
        assert {c.hold_s for c in drive.states(1, 5)} == {0.02}
    finally:
        for s in services:
            s.close()


@pytest.mark.parametrize("adaptive", [True, False])
def test_each_law_a_trial_may_ask_for_has_its_controller_and_fixed_gains_fix_every_law(adaptive):
    """``rehab assist --fixed-gains`` (the service's PID with ``adaptive=False``) holds the gains
    of every trial, whichever law it names; the fixed-gain law always holds them."""
    from assist.adaptive_pid import AdaptivePidSettings
    from wire.tasks import CONTROLLERS, FIXED_GAIN_CONTROLLER

    service = AssistService(FakeSession(), KEYS, replace(NEVER_LATE, pid=AdaptivePidSettings(adaptive=adaptive)))
    try:
        laws = {name: c.settings.adaptive for name, c in service._controllers.items()}
    finally:
        service.close()
    assert laws == {name: adaptive and name != FIXED_GAIN_CONTROLLER for name in CONTROLLERS}


@pytest.mark.parametrize("hold_s", [0.0, -0.008, 1.5, math.nan, math.inf])
def test_command_hold_outside_0_to_1_s_is_refused(hold_s):
    with pytest.raises(ValueError, match="command_hold_s"):
        AssistServiceSettings(command_hold_s=hold_s)


def test_idle_states_and_states_of_a_trial_not_started_here_get_no_command(assist):
    drive, service = assist
    service.fetcher.accept("door", door_model(1))
    assert drive.states(0, 20) == []  # no trial on the device
    drive.start(1, "door")
    assert _assisted(drive.states(1, 10), 1)
    drive.end(1, "door")
    assert drive.states(1, 10) == []  # late states of the ended trial
    assert service.stats["unknown_trial_states"] >= 10


# -- joining a trial mid-way (its start event was missed) --------------------------------------
def _record(trial_id: int, task: str) -> TrialRecord:
    return TrialRecord(seq=1, stamp_ns=time.time_ns(), device_id=DEVICE, trial_id=trial_id, session_id="s-1",
                       task=task, person="patient-1", phase="reproduction", assist=True, rate_hz=1000.0,
                       columns=("t",), n_rows=0, data=b"", complete=False)  # fmt: skip


@pytest.mark.parametrize("joined_task,version", [("cake", 0), ("door", 1)])
def test_a_joined_trial_uses_its_own_tasks_model_or_none(assist, monkeypatch, joined_task, version):
    import assist.trial_join as join_module

    drive, service = assist
    asked = []
    answer = threading.Event()  # the device answers when the test says so

    def device_record(session, key, op, params, timeout_s, payload_type=None):
        asked.append(key)
        assert answer.wait(30.0)
        return _record(int(str(key).rsplit("/", 1)[-1]), joined_task)

    monkeypatch.setattr(join_module, "call", device_record)
    service.fetcher.accept("door", door_model(1))
    drive.start(1, "door")  # the controller holds the door model ...
    assert _assisted(drive.states(1, 20), 1)
    # ... when trial 2 starts and its start event is lost: the service asks the device (worker).
    early = drive.states(2, 5)
    assert early == [], "no command before the trial's task is known"
    assert service.stats["unknown_trial_states"] == 5
    answer.set()
    deadline = time.monotonic() + 30.0
    while service.trial.trial_id != 2:
        assert time.monotonic() < deadline, "the worker never joined trial 2"
        time.sleep(0.01)
    assert asked == [KEYS.trial(2)]
    cmds = drive.states(2, 50)
    assert len(cmds) == 50 and all(c.trial_id == 2 and c.task == joined_task for c in cmds)
    if version:
        assert _assisted(cmds, version)
    else:
        assert _unassisted(cmds)


# -- the controller ---------------------------------------------------------------------------
def test_controller_model_can_be_cleared_and_set_again():
    ctl = AssistController()
    ctl.set_model(door_model(1))
    ctl.start_trial(1, True)
    x = np.array([1.0, 0.0, 0.0])
    zero = np.zeros(3)
    assert ctl.step(1, 0.3, zero, zero, zero, x).force_n[0] > 0.0
    for clear in (lambda: ctl.set_model(None), ctl.clear_model):
        ctl.set_model(door_model(1))
        clear()
        assert ctl.model is None
        out = ctl.step(1, 0.301, zero, zero, zero, x)
        assert out.force_n == ZERO3 and out.flags & AssistFlag.NO_MODEL
    ctl.set_model(door_model(2))
    out = ctl.step(1, 0.302, zero, zero, zero, x)
    assert out.force_n[0] > 0.0 and not out.flags & AssistFlag.NO_MODEL


# -- signed models: what the worker takes from the learner -------------------------------------
class _Reply:
    def __init__(self, data: bytes) -> None:
        self.ok = _Sample(data)
        self.err = None


class ModelServingSession(FakeSession):
    """A FakeSession whose ``get`` answers model-version keys with the blobs the test serves
    (as the learner's queryable would); records every key asked."""

    def __init__(self) -> None:
        super().__init__()
        self.blobs: dict[str, bytes] = {}
        self.asked: list[str] = []  # model versions asked for (not the worker's 'current' queries)

    def get(self, key, **_):
        if "/versions/" in str(key):
            self.asked.append(str(key))
        return [_Reply(self.blobs[str(key)])] if str(key) in self.blobs else []


@pytest.fixture(scope="module")
def door_packages():
    """Two door versions with a real fitted model (what PreparedModel loads)."""
    from learner import ImpedanceModel
    from learner.model_package import ModelPackage
    from learner.synthetic import door_demonstrations

    def fit(seed: int) -> bytes:  # other demonstrations: another model, another content id
        demos = door_demonstrations(n_trials=2, seed=seed, stiffness_n_m=200.0, damping_n_s_m=5.0)
        return ImpedanceModel(n_components=3, random_state=0).fit(demos).to_bytes()

    return [ModelPackage(task="door", axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0, model_blob=fit(seed),
                         metadata={"n_components": 3, "note": f"v{seed + 1}"}) for seed in (0, 1)]  # fmt: skip


@pytest.fixture
def signed_assist():
    """An assist that verifies with the learner's key; ``serve(pkg, version, ...)`` makes the
    learner's announcement of a version and serves its blob."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from wire import ModelAnnouncement, ModelBlob
    from wire.model_signing import ModelVerifier, sign_model

    learner_key = Ed25519PrivateKey.generate()
    session = ModelServingSession()
    service = AssistService(session, KEYS, NEVER_LATE, verifier=ModelVerifier([learner_key.public_key()]))

    def serve(pkg, version: int, key=learner_key, body: bytes | None = None) -> ModelAnnouncement:
        model_id = pkg.version_id
        signature = sign_model(key, "door", model_id, version)
        at = KEYS.model_version("door", model_id)
        session.blobs[at] = encode(ModelBlob(
            seq=1, stamp_ns=time.time_ns(), task="door", model_id=model_id, version=version,
            content_type="application/x-rehab-model-package+msgpack",
            body=pkg.to_bytes() if body is None else body, signature=signature))  # fmt: skip
        return ModelAnnouncement(seq=version, stamp_ns=time.time_ns(), task="door", model_id=model_id,
                                 version=version, size_bytes=0, n_components=3, created_at=0.0, key=at,
                                 signature=signature)  # fmt: skip

    try:
        yield Driver(service, session), service, session, serve
    finally:
        service.close()


def test_a_forged_or_tampered_model_is_refused_counted_and_the_last_good_one_kept(signed_assist, door_packages,
                                                                                 caplog):  # fmt: skip
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    drive, service, session, serve = signed_assist
    v1, v2 = door_packages
    service.fetcher.load(serve(v1, 1))  # the learner's genuine v1
    assert service.models["door"].model_id == v1.version_id
    drive.start(1, "door")
    assert all(c.model_version == 1 and not c.flags & CommandFlags.NO_MODEL for c in drive.states(1, 20))

    genuine_v2 = serve(v2, 2)
    v2_key = genuine_v2.key
    forged = serve(v2, 2, key=Ed25519PrivateKey.generate())  # the right model, another key
    asked = len(session.asked)
    with caplog.at_level(logging.WARNING, logger="rehab.assist"):
        service.fetcher.load(forged)
        service.fetcher.load(forged)  # a second one: counted, not logged again
        service.fetcher.load(replace(genuine_v2, signature=b""))  # unsigned
        service.fetcher.load(replace(genuine_v2, version=7))  # the learner's signature of v2, re-labelled v7
        assert session.asked[asked:] == [], "a forged announcement made the assist fetch"
        body = bytearray(v2.to_bytes())
        body[len(body) // 2] ^= 0x01
        service.fetcher.load(serve(v2, 2, body=bytes(body)))  # genuine announcement, tampered blob
        service.fetcher.load(serve(v2, 2, body=v1.to_bytes()))  # genuine announcement, another package
        assert session.asked[asked:] == [v2_key, v2_key]

    counters = service.status_counters()
    assert counters["rejected"]["model"] == {"bad_signature": 3, "unsigned": 1, "tampered": 2}
    assert counters["models_rejected"] == 6 and counters["model_swaps"] == 1
    assert counters["models"]["door"] == {"version": 1, "model_id": v1.version_id}
    assert counters["model_verification"].startswith("models verified with key")
    after = drive.states(1, 20)
    assert all(c.model_version == 1 and not c.flags & (CommandFlags.NO_MODEL | CommandFlags.MODEL_SWAPPED)
               for c in after)  # fmt: skip
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert [w.split("(")[1].split(")")[0] for w in warnings] == ["bad_signature", "unsigned", "tampered"]

    # the positive control: the learner's genuine v2 is taken, between two cycles
    service.fetcher.load(serve(v2, 2))
    swapped = drive.states(1, 20)
    assert [c.model_version for c in swapped] == [2] * 20 and swapped[0].flags & CommandFlags.MODEL_SWAPPED
    assert service.status_counters()["models_rejected"] == 6


# -- one record of the running trial ------------------------------------------------------------
def _summaries(session: FakeSession) -> list[TrialSummary]:
    return [decode(p, TrialSummary) for p in session.publishers[KEYS.trial_summaries].payloads]


def test_the_trial_is_one_record_the_hot_path_runs_and_the_summary_reports():
    """The trial set up on its start event is the very object the hot path runs (no copy of
    its fields that could drift), and its summary names that trial's law and model."""
    from wire.tasks import FIXED_GAIN_CONTROLLER

    session = FakeSession()
    service = AssistService(session, KEYS, NEVER_LATE)
    try:
        drive = Driver(service, session)
        service.fetcher.accept("door", door_model(3))
        drive.start(1, "door", controller=FIXED_GAIN_CONTROLLER)
        assert _assisted(drive.states(1, 10), 3)
        assert service.loop.running is service.trial and service.trial.law == FIXED_GAIN_CONTROLLER
        counters = service.status_counters()
        assert (counters["trial_id"], counters["assisting"]["trial_id"]) == (1, 1)
        drive.end(1, "door")
        (summary,) = _summaries(session)
        assert (summary.trial_id, summary.controller, summary.model_version) == (1, FIXED_GAIN_CONTROLLER, 3)
        assert service.trial.perf is None  # taken at the end: the hot path feeds it no more
        drive.states(0, 1)  # the next cycle applies the end
        assert service.loop.running.trial_id == 0 and service.status_counters()["assisting"]["trial_id"] == 0
    finally:
        service.close()


def test_a_trial_that_ended_before_its_first_state_reports_no_model():
    """No state of it came, so no command was computed with any model: its summary says none
    (not the model the controller held from an earlier trial)."""
    session = FakeSession()
    service = AssistService(session, KEYS, NEVER_LATE)
    try:
        drive = Driver(service, session)
        service.fetcher.accept("door", door_model(3))
        drive.start(1, "door")
        assert _assisted(drive.states(1, 5), 3)
        drive.end(1, "door")
        drive.start(2, "door")
        drive.end(2, "door")  # before any state of trial 2
        first, second = _summaries(session)
        assert (first.trial_id, first.model_version) == (1, 3)
        assert (second.trial_id, second.model_version, second.model_id) == (2, 0, "")
    finally:
        service.close()
