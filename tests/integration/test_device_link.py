"""The direct gateway<->assist link on the secure bus: a real ``rehab gateway --assist-listen``
process (peer mode, still a client of a real ``rehab router`` with TLS and the role table's
access control) enforces mTLS and its own access control (wire.acl.device_link_access_control)
on the listener its assist connects to.

Sessions in this process connect straight to that listener, each with one certificate: the
device's assist (the positive control: every "nothing arrived" below is checked while its own
traffic does arrive), a stranger (valid certificate of the clinic CA, unknown CN), another
device's assist, a certificate of another CA, and no certificate at all (plain TCP). Then the
real assist process on the link closes the loop in an assisted trial started through the router.
What the link saves is measured, not asserted: ``rehab bench loop --link router,p2p``.
"""

from __future__ import annotations

import time

import pytest

from rehab.processes import ProcessGroup, free_port
from tests.integration.conftest import (ROOT, ServiceProcess, door_package, never_connects, raw_config,
                                        wait_for)  # fmt: skip
from tests.integration.test_secure_bus import SecureRouter, open_as
from wire import encode_command
from wire.keys import Keys
from wire.network import NetworkSettings, assist_link_settings
from wire.pki import throwaway_pki
from wire.rpc import PeerUnavailable, call

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

DEVICE = "hd2-1"
KEYS = Keys("rehab", DEVICE)
IDENTITIES = ["router", "gateway-hd2-1", "assist-hd2-1", "assist-hd2-2", "learner", "api", "stranger"]


@pytest.fixture(scope="module")
def linked(tmp_path_factory):
    """A router, and the real gateway of hd2-1 listening for its assist on ``link``."""
    base = tmp_path_factory.mktemp("device_link")
    pki = throwaway_pki(base / "pki", IDENTITIES)
    group = ProcessGroup(base / "logs", cwd=ROOT)
    router = SecureRouter(group, pki)
    router.link = f"tls/127.0.0.1:{free_port()}"
    router.other_pki = throwaway_pki(base / "other-ca", ["assist-hd2-1"])  # same CN, another CA
    router.gateway = ServiceProcess(group, ["gateway", "--device", "sim", "--device-id", DEVICE, "--task", "door",
                                            "--connect", router.endpoint, "--assist-listen", router.link,
                                            *pki.args("gateway-hd2-1")], "gateway-hd2-1")  # fmt: skip
    wait_for(lambda: "running" in router.gateway.output() or not router.gateway.alive(), 30.0, 0.05,
             "the gateway to start")  # fmt: skip
    assert router.gateway.alive(), router.gateway.output()
    yield router
    group.stop_all(timeout_s=5.0)


@pytest.fixture
def on_link(linked):
    """``on_link(cn)``: a session on the gateway's listener with the certificate of ``cn``."""
    opened: list = []

    def make(cn: str, settle: bool = True):
        client = NetworkSettings(connect=(linked.endpoint,), tls=linked.pki.tls(cn))
        settings, extra = assist_link_settings(client, (linked.link,))
        session = settings.open_session(extra)
        opened.append(session)
        if settle:
            wait_for(lambda: session.info.peers_zid(), 15.0, 0.02, f"{cn} to reach the gateway's listener")
        return session

    yield make
    for session in opened:
        session.close()


def _status(api) -> dict:
    return call(api, KEYS.control, "status", {}, timeout_s=2.0)


def test_the_listener_takes_only_certificates_of_the_clinic_ca(linked):
    base = {"mode": "peer", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
            "listen/endpoints": [], "connect/timeout_ms": 2000, "connect/exit_on_failure": False}  # fmt: skip
    port = linked.link.rsplit(":", 1)[1]
    plain = {**base, "connect/endpoints": [f"tcp/127.0.0.1:{port}"]}
    assert never_connects(raw_config(plain), peers=True), "a plain TCP session reached the TLS listener"
    other = linked.other_pki.tls("assist-hd2-1")
    foreign = {**base, "connect/endpoints": [linked.link], "transport/link/protocols": ["tls"],
               "transport/link/tls": {"root_ca_certificate": other.root_ca, "enable_mtls": True,
                                      "connect_certificate": other.cert, "connect_private_key": other.key}}
    assert never_connects(raw_config(foreign), peers=True), "a certificate of another CA reached the listener"
    no_cert = {**base, "connect/endpoints": [linked.link], "transport/link/protocols": ["tls"],
               "transport/link/tls": {"root_ca_certificate": str(linked.pki.ca), "enable_mtls": True}}
    assert never_connects(raw_config(no_cert), peers=True), "a session without a certificate reached the listener"


@pytest.mark.parametrize("intruder", ["stranger", "assist-hd2-2"])
def test_only_the_devices_assist_reads_state_and_commands_on_the_listener(linked, on_link, intruder):
    api = open_as(linked.endpoint, linked.pki.tls("api"))
    try:
        thief = on_link(intruder)
        assist = on_link("assist-hd2-1")
        states, stolen = [], []
        assist.declare_subscriber(KEYS.state, lambda s: states.append(1))
        thief.declare_subscriber(KEYS.state, lambda s: stolen.append(str(s.key_expr)))
        # (its own puts below reach its own wildcard subscriber inside its session: not counted)
        thief.declare_subscriber("rehab/**", lambda s: str(s.key_expr) != KEYS.command and stolen.append(
            str(s.key_expr)))  # fmt: skip
        wait_for(lambda: len(states) >= 50, 20.0, 0.02, "the state at the assist, over the link")
        before = _status(api)
        # the intruder's well-formed 12 N commands, then the assist's garbage, which must arrive
        for i in range(50):
            thief.put(KEYS.command, encode_command(i + 1, time.time_ns(), i, [12.0, 0.0, 0.0], 0, 1,
                                                   DEVICE, 0, "door", 99, 0.012))  # fmt: skip

        def garbage_counted():
            assist.put(KEYS.command, b"\xc1 not msgpack")
            return _status(api)["commands_invalid"] > before["commands_invalid"]

        wait_for(garbage_counted, 15.0, 0.1, "the assist's command to reach the gateway over the link")
        after = _status(api)
        assert after["commands_received"] == before["commands_received"], "an intruder's command arrived"
        assert stolen == [], f"{intruder} read {len(stolen)} samples over the link: {sorted(set(stolen))}"
        with pytest.raises(PeerUnavailable):  # nothing else passes the listener: not the control
            call(thief, KEYS.control, "estop", {}, timeout_s=1.0)
        with pytest.raises(PeerUnavailable):  # and not the router's side of the bus either
            call(assist, "rehab/learner/control", "status", {}, timeout_s=1.0)
        assert not _status(api)["estop_latched"]
    finally:
        api.close()


@pytest.mark.slow
def test_the_real_assist_closes_the_loop_over_the_link(linked, tmp_path):
    """The assist process with ``--gateway-connect``: its model through the router, the state
    and its commands over the link, applied by the gateway in an assisted trial."""
    from learner.registry import ModelRegistry
    from wire import ServiceStatus
    from wire.messages import DecodeCounters

    data_dir = tmp_path / "learner"
    package = door_package(0)
    registry = ModelRegistry(data_dir / "models")
    registry.promote("door", registry.add(package, metadata=package.metadata).version_id)
    ep, pki = linked.endpoint, linked.pki
    procs = [ServiceProcess(linked.group, ["learner", "--data", str(data_dir), "--connect", ep,
                                           *pki.args("learner")], "learner-link"),
             ServiceProcess(linked.group, ["assist", "--device-id", DEVICE, "--connect", ep,
                                           "--gateway-connect", linked.link, *pki.args("assist-hd2-1")],
                            "assist-link")]  # fmt: skip
    api = open_as(ep, pki.tls("api"))
    try:
        def check():
            for proc in (*procs, linked.gateway):
                assert proc.alive(), f"{proc.name} died:\n{proc.output()[-3000:]}"

        statuses: list = []
        counters = DecodeCounters()
        api.declare_subscriber(KEYS.assist_status, lambda s: statuses.append(
            counters.try_decode(s.payload.to_bytes(), ServiceStatus)))  # fmt: skip
        wait_for(lambda: check() or any(st is not None and "door" in st.counters.get("models", {})
                                        for st in statuses[-3:]),
                 60, 0.1, "the assist to load the learner's door model through the router")  # fmt: skip
        call(api, KEYS.control, "stop_trial", {}, 5.0)
        invalid_before = _status(api)["commands_invalid"]  # the garbage of the tests above
        call(api, KEYS.control, "start_trial", {
            "task": "door", "person": "patient-1", "phase": "reproduction", "assist": True, "seed": 1,
            "duration_s": 30.0, "end_on_success": False, "session_id": "s-link"}, 5.0)  # fmt: skip
        wait_for(lambda: check() or _status(api)["commands_applied"] > 100, 30.0, 0.2,
                 "the assist's commands to be applied over the link")  # fmt: skip
        # The assist's status comes ~2 Hz: the newest one may predate the trial (seen in CI:
        # model_version 0 in a status sent before the start), so wait for one of the trial.
        wait_for(lambda: check() or any(st is not None and ((st.counters.get("assisting") or {})
                                                            .get("model_version") or 0) > 0
                                        for st in statuses[-3:]),
                 10, 0.1, "an assist status showing the model it assists with")  # fmt: skip
        assert _status(api)["commands_invalid"] == invalid_before
    finally:
        api.close()
        for proc in procs:
            proc.stop()

