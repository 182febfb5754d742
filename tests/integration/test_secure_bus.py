"""The secure bus on the real router: mTLS with a throwaway clinic PKI and the access control
generated from the role table (wire.acl), enforced by a ``rehab router`` process.

Topology: one ``rehab router --listen tls/127.0.0.1:PORT --tls-... --acl-devices hd2-1``
process; the clients are zenoh sessions in this process, each with the certificate of one
identity (``gateway-hd2-1``, ``assist-hd2-1``, ``learner``, ``api``, and the intruders
``stranger`` — valid certificate of the clinic CA, unknown CN — and ``assist-hd2-2`` — a real
role of a device this router does not serve). Loopback only, multicast scouting off. Every
"nothing arrived" is checked while a legitimate sender's traffic, interleaved with the
intruder's, does arrive (the positive control), never after a bare sleep.

Also the real gateway process through the ACL'd router. What TLS + ACL cost is measured, not
asserted, by ``rehab bench loop --bus tls,tcp`` (both ways in the same run, real services).
"""

from __future__ import annotations

import shutil
import threading
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
import zenoh

from rehab.processes import ProcessGroup, free_port
from tests.integration.conftest import (ROOT, ServiceProcess, door_package, never_connects, raw_config,
                                        wait_for)  # fmt: skip
from wire import encode_command, qos
from wire.keys import Keys
from wire.network import NetworkSettings, TlsSettings
from wire.pki import CA_CERT, CA_KEY, issue, throwaway_pki
from wire.rpc import PeerUnavailable, call

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

DEVICE = "hd2-1"
KEYS = Keys("rehab", DEVICE)
IDENTITIES = ["router", "gateway-hd2-1", "assist-hd2-1", "assist-hd2-2", "learner", "api", "stranger"]


class SecureRouter:
    """A ``rehab router`` process with TLS and the ACL for ``devices`` (or plain TCP)."""

    def __init__(self, group: ProcessGroup, pki=None, devices=(DEVICE,)) -> None:
        self.group, self.pki = group, pki
        self.port = free_port()
        scheme = "tls" if pki is not None else "tcp"
        self.endpoint = f"{scheme}/127.0.0.1:{self.port}"
        argv = ["router", "--listen", self.endpoint]
        if pki is not None:
            argv += pki.args("router")
            if devices:
                argv += ["--acl-devices", ",".join(devices)]
        self.process = ServiceProcess(group, argv, "router-tls" if pki is not None else "router-tcp")
        wait_for(lambda: "router listening on" in self.process.output() or not self.process.alive(),
                 20.0, 0.05, "the router to listen")  # fmt: skip
        assert self.process.alive(), self.process.output()

    def stop(self) -> None:
        self.process.stop()


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    base = tmp_path_factory.mktemp("secure_bus")
    pki = throwaway_pki(base / "pki", IDENTITIES)
    other = throwaway_pki(base / "other-ca", ["assist-hd2-1", "api"])  # same CNs, another CA
    group = ProcessGroup(base / "logs", cwd=ROOT)
    router = SecureRouter(group, pki)
    router.other_pki = other
    yield router
    group.stop_all(timeout_s=5.0)


def open_as(endpoint: str, tls, timeout_s: float = 15.0):
    """A client session with ``tls`` that is connected to the router (bounded, polled)."""
    session = NetworkSettings(connect=(endpoint,), tls=tls).open_session()
    wait_for(lambda: session.info.routers_zid(), timeout_s, 0.02, "the client to reach the router")
    return session


@pytest.fixture
def clients(bus):
    """``clients(cn)``: a connected session with the certificate of ``cn`` (closed after)."""
    opened: list = []

    def make(cn: str):
        session = open_as(bus.endpoint, bus.pki.tls(cn))
        opened.append(session)
        return session

    yield make
    for session in opened:
        session.close()


def _text(sample) -> str:
    return sample.payload.to_bytes().decode(errors="replace")


# -- (a) who can connect ------------------------------------------------------------------
def test_only_certificates_of_the_clinic_ca_connect(bus):
    base = {"mode": "client", "scouting/multicast/enabled": False, "connect/timeout_ms": 2000}
    no_cert = raw_config({**base, "connect/endpoints": [bus.endpoint],
                           "transport/link/tls": {"root_ca_certificate": str(bus.pki.ca)}})  # fmt: skip
    plain_tcp = raw_config({**base, "connect/endpoints": [f"tcp/127.0.0.1:{bus.port}"]})
    other_ca = NetworkSettings(connect=(bus.endpoint,), tls=bus.other_pki.tls("assist-hd2-1"),
                               connect_timeout_ms=2000).to_zenoh_config()  # fmt: skip
    # trusts the router (our CA) but presents another CA's certificate of a granted CN
    other_cert, other_key = bus.other_pki.paths("api")
    mixed = raw_config({**base, "connect/endpoints": [bus.endpoint], "transport/link/protocols": ["tls"],
                         "transport/link/tls": {"root_ca_certificate": str(bus.pki.ca), "enable_mtls": True,
                                                "connect_certificate": str(other_cert),
                                                "connect_private_key": str(other_key)}})  # fmt: skip
    # a certificate of the clinic CA, of a granted CN, that has expired
    expired_dir = Path(str(bus.pki.directory) + "-expired")
    expired_dir.mkdir(exist_ok=True)
    for name in (CA_CERT, CA_KEY):
        shutil.copy(bus.pki.directory / name, expired_dir / name)
    cert, key = issue(expired_dir, "api", ["127.0.0.1"], start=datetime.now(timezone.utc) - timedelta(days=3), days=1)
    expired = NetworkSettings(connect=(bus.endpoint,), tls=TlsSettings(str(bus.pki.ca), str(cert), str(key)),
                              connect_timeout_ms=2000).to_zenoh_config()  # fmt: skip
    for name, cfg in [("no certificate", no_cert), ("plain tcp", plain_tcp), ("another CA", other_ca),
                      ("another CA's client cert", mixed), ("an expired certificate", expired)]:
        assert never_connects(cfg), f"a client with {name} reached the router"
    # zenoh #2425: the listener must still accept valid clients after failed handshakes
    session = open_as(bus.endpoint, bus.pki.tls("api"), timeout_s=10.0)
    try:
        assert session.info.routers_zid()
    finally:
        session.close()


# -- (b) commands -------------------------------------------------------------------------
def test_only_the_devices_assist_commands_its_gateway(clients):
    gateway = clients("gateway-hd2-1")
    got: list[str] = []
    lock = threading.Lock()

    def on_command(sample):
        with lock:
            got.append(_text(sample))

    gateway.declare_subscriber(KEYS.command, on_command)
    senders = ["assist-hd2-1", "stranger", "assist-hd2-2", "api", "learner"]
    sessions = {cn: clients(cn) for cn in senders}
    pubs = {cn: s.declare_publisher(KEYS.command) for cn, s in sessions.items()}
    # the subscription has reached the assist (positive control), probing until it has
    wait_for(lambda: pubs["assist-hd2-1"].put(b"assist-hd2-1:probe") or got, 10.0, 0.05,
             "the assist's command to reach the gateway")  # fmt: skip
    force = [12.0, 0.0, 0.0]  # the issue's example: a 12 N command
    rounds = 60
    for i in range(rounds):
        for cn in senders:
            payload = f"{cn}:{i}:".encode() + encode_command(i, time.time_ns(), i, force, 0, 1, DEVICE,
                                                              1, "door", 7, 0.012)  # fmt: skip
            pubs[cn].put(payload)
            if cn != "assist-hd2-1":
                sessions[cn].put(KEYS.command, payload)  # without a declared publisher too
        time.sleep(0.001)
    wait_for(lambda: any(g.startswith(f"assist-hd2-1:{rounds - 1}:") for g in got), 10.0, 0.02,
             "every round of the assist's commands")  # fmt: skip
    with lock:
        by_sender = {g.split(":", 1)[0] for g in got}
        legit = sum(g.startswith("assist-hd2-1:") for g in got)
    assert by_sender == {"assist-hd2-1"}, f"commands from {by_sender - {'assist-hd2-1'}} reached the gateway"
    assert legit >= rounds


# -- (c) control queries ------------------------------------------------------------------
def test_only_the_api_reaches_device_and_learner_control(clients):
    gateway, learner = clients("gateway-hd2-1"), clients("learner")
    asked: list[str] = []

    def serve(name):
        def on_query(query):
            asked.append(f"{name}<-{query.payload.to_bytes().decode() if query.payload else ''}")
            query.reply(query.key_expr, name.encode())

        return on_query

    gateway.declare_queryable(KEYS.control, serve("control"))
    gateway.declare_queryable(KEYS.trials, serve("trial"))
    learner.declare_queryable(KEYS.learner_control, serve("learner"))
    api = clients("api")

    def answers(session, key, who):
        return [r.ok.payload.to_bytes().decode() for r in session.get(key, payload=who.encode(), timeout=1.0)
                if r.ok is not None]  # fmt: skip

    wait_for(lambda: answers(api, KEYS.control, "api") == ["control"], 10.0, 0.05, "the api's estop to be answered")
    assert answers(api, KEYS.learner_control, "api") == ["learner"]
    for cn in ("stranger", "assist-hd2-1", "assist-hd2-2", "learner", "gateway-hd2-1"):
        session = clients(cn)  # a session of its own: a session's own queryables answer locally
        assert answers(session, KEYS.control, cn) == [], f"{cn} got an answer from the device's control"
        assert answers(session, KEYS.learner_control, cn) == [], f"{cn} reached the learner's control"
    # patient data: only the learner (and the device's own assist) read trial records
    assert answers(clients("stranger"), KEYS.trial(1), "stranger") == []
    assert answers(learner, KEYS.trial(1), "learner") == ["trial"]
    assert answers(clients("assist-hd2-1"), KEYS.trial(1), "assist-hd2-1") == ["trial"]
    # the same through the wire's RPC (what the services call): a stranger's e-stop goes nowhere
    with pytest.raises(PeerUnavailable):
        call(clients("stranger"), KEYS.control, "estop", {}, timeout_s=1.0)
    queried_by = {a.split("<-", 1)[1] for a in asked if a.startswith(("control", "learner"))}
    assert queried_by == {"api"}, f"queries from {queried_by - {'api'}} reached a queryable"


# -- (d) model announcements --------------------------------------------------------------
def test_only_the_learner_announces_and_serves_models(clients):
    assist = clients("assist-hd2-1")
    got: list[str] = []
    assist.declare_subscriber("rehab/models/*/current", lambda s: got.append(_text(s)))
    learner, stranger = clients("learner"), clients("stranger")
    wait_for(lambda: learner.put(KEYS.model_current("door"), b"learner:probe") or got, 10.0, 0.05,
             "the learner's announcement to reach the assist")  # fmt: skip
    rounds = 40
    for i in range(rounds):
        stranger.put(KEYS.model_current("door"), f"stranger:{i}".encode())
        learner.put(KEYS.model_current("door"), f"learner:{i}".encode())
        time.sleep(0.001)
    wait_for(lambda: f"learner:{rounds - 1}" in got, 10.0, 0.02, "the learner's last announcement")
    assert {g.split(":", 1)[0] for g in got} == {"learner"}
    # a stranger's queryable cannot answer the assist's model fetch; the learner's can
    stranger.declare_queryable(KEYS.model_current("door"), lambda q: q.reply(q.key_expr, b"stranger"))
    stranger.declare_queryable(KEYS.model_versions("door"), lambda q: q.reply(q.key_expr, b"stranger"))
    learner.declare_queryable("rehab/models/*/current", lambda q: q.reply(KEYS.model_current("door"), b"learner"))

    def answers(key):
        return sorted(r.ok.payload.to_bytes().decode() for r in assist.get(key, timeout=1.0) if r.ok is not None)

    wait_for(lambda: answers("rehab/models/*/current") == ["learner"], 10.0, 0.05, "the learner's answer")
    assert answers(KEYS.model_current("door")) == ["learner"]
    assert answers(KEYS.model_version("door", "abc")) == []


def test_only_the_learners_events_reach_the_api(clients):
    """learner/recordings (RecordingEvent) and learner/jobs (JobEvent) on the real router: the
    learner's puts reach the api, an assist's or a stranger's do not."""
    api = clients("api")
    got: dict[str, list[str]] = {KEYS.learner_recordings: [], KEYS.learner_jobs: []}
    for key, seen in got.items():
        api.declare_subscriber(key, lambda s, seen=seen: seen.append(_text(s)))
    learner, assist, stranger = clients("learner"), clients("assist-hd2-1"), clients("stranger")
    for key, seen in got.items():
        wait_for(lambda: learner.put(key, b"learner:probe") or seen, 10.0, 0.05,
                 f"the learner's put on {key} to reach the api")  # fmt: skip
    rounds = 20
    for i in range(rounds):
        for key in got:
            stranger.put(key, f"stranger:{i}".encode())
            assist.put(key, f"assist:{i}".encode())
            learner.put(key, f"learner:{i}".encode())
        time.sleep(0.001)
    for key, seen in got.items():
        wait_for(lambda: f"learner:{rounds - 1}" in seen, 10.0, 0.02, f"the learner's last put on {key}")
        assert {g.split(":", 1)[0] for g in seen} == {"learner"}, key


# -- (e) reading a patient's stream -------------------------------------------------------
def test_a_stranger_cannot_read_a_devices_state(clients):
    learner, stranger, other_assist = clients("learner"), clients("stranger"), clients("assist-hd2-2")
    learned: list[str] = []
    leaked: list[str] = []
    learner.declare_subscriber(KEYS.all_devices("state"), lambda s: learned.append(_text(s)))
    for key in (KEYS.state, KEYS.all_devices("state"), "rehab/**", "**"):
        stranger.declare_subscriber(key, lambda s, key=key: leaked.append(f"stranger@{key}"))
    other_assist.declare_subscriber(KEYS.state, lambda s: leaked.append("assist-hd2-2"))
    gateway = clients("gateway-hd2-1")
    pub = qos.declare_publisher(gateway, KEYS.state, "state")  # the gateway's own QoS
    seq = iter(range(1_000_000))
    wait_for(lambda: pub.put(f"state:{next(seq)}".encode()) or len(learned) >= 100, 15.0, 0.002,
             "100 states to reach the learner")  # fmt: skip
    assert leaked == [], f"states leaked to {sorted(set(leaked))}"


# -- (f) signed models: the learner's certificate without its signing key ------------------
@pytest.mark.slow
def test_a_forged_or_tampered_model_is_refused_counted_and_the_last_good_one_kept(bus, clients):
    """The real assist process (with the learner's public key, ``pki.args``) and a client holding
    the learner's certificate — which the ACL lets announce and serve models — but not its
    signing key: a forged announcement and a tampered blob are refused and counted in the
    assist's status, which keeps the genuine version; the genuine next version is then taken."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from wire import ModelAnnouncement, ModelBlob, ServiceStatus, encode
    from wire.messages import DecodeCounters
    from wire.model_signing import read_signing_key, sign_model

    good = door_package(0)
    newer = door_package(1)  # other demonstrations: another version id
    learner_key = read_signing_key(bus.pki.model_signing_key)
    blobs: dict[str, bytes] = {}

    def announce(pkg, version: int, key=learner_key, body: bytes | None = None) -> bytes:
        """The announcement of ``pkg`` as ``version`` signed with ``key``; its blob is served."""
        model_id = pkg.version_id
        at = KEYS.model_version("door", model_id)
        signature = sign_model(key, "door", model_id, version)
        blobs[at] = encode(ModelBlob(seq=version, stamp_ns=time.time_ns(), task="door", model_id=model_id,
                                     version=version, content_type="application/x-rehab-model-package+msgpack",
                                     body=pkg.to_bytes() if body is None else body, signature=signature))
        return encode(ModelAnnouncement(seq=version, stamp_ns=time.time_ns(), task="door", model_id=model_id,
                                        version=version, size_bytes=0, n_components=6, created_at=time.time(),
                                        key=at, signature=signature))  # fmt: skip

    learner = clients("learner")
    current = announce(good, 1)
    learner.declare_queryable("rehab/models/*/current", lambda q: q.reply(KEYS.model_current("door"), current))
    learner.declare_queryable("rehab/models/*/versions/*", lambda q: str(q.key_expr) in blobs and q.reply(
        q.key_expr, blobs[str(q.key_expr)]))  # fmt: skip
    api = clients("api")
    statuses: list = []
    counters = DecodeCounters()
    api.declare_subscriber(KEYS.assist_status, lambda s: statuses.append(
        counters.try_decode(s.payload.to_bytes(), ServiceStatus)))  # fmt: skip
    assist = ServiceProcess(bus.group, ["assist", "--device-id", DEVICE, "--connect", bus.endpoint,
                                        *bus.pki.args("assist-hd2-1")], "assist-signed")  # fmt: skip
    try:
        def status() -> dict:
            assert assist.alive(), assist.output()[-3000:]
            return next((st.counters for st in reversed(statuses) if st is not None), {})

        def door() -> str:
            return status().get("models", {}).get("door", {}).get("model_id", "")

        def refused(reason: str) -> int:
            return status().get("rejected", {}).get("model", {}).get(reason, 0)

        wait_for(lambda: door() == good.version_id, 60, 0.1, "the assist to take the learner's signed v1")
        forged = announce(newer, 2, key=Ed25519PrivateKey.generate())
        wait_for(lambda: learner.put(KEYS.model_current("door"), forged) or refused("bad_signature") >= 1,
                 30, 0.2, "the forged announcement to be refused")  # fmt: skip
        body = bytearray(newer.to_bytes())
        body[len(body) // 2] ^= 0x01
        tampered = announce(newer, 2, body=bytes(body))  # the learner's signature, altered bytes
        wait_for(lambda: learner.put(KEYS.model_current("door"), tampered) or refused("tampered") >= 1,
                 30, 0.2, "the tampered blob to be refused")  # fmt: skip
        after = status()
        assert door() == good.version_id and after["models"]["door"]["version"] == 1
        assert after["models_rejected"] >= 2 and after["model_swaps"] == 1
        assert after["model_verification"].startswith("models verified with key")
        # the positive control: the genuine v2 through the same path is taken
        genuine = announce(newer, 2)
        wait_for(lambda: learner.put(KEYS.model_current("door"), genuine) or door() == newer.version_id,
                 30, 0.2, "the genuine v2 to be taken")  # fmt: skip
        assert "Traceback" not in assist.output(), assist.output()[-3000:]
    finally:
        assist.stop()


# -- liveliness (zenoh #1562 reported tokens passing a deny-all ACL) ------------------------
def test_liveliness_tokens_are_filtered_by_the_acl(clients):
    api = clients("api")
    seen: list[str] = []
    api.liveliness().declare_subscriber("rehab/alive/**", lambda s: seen.append(f"{s.kind}:{s.key_expr}"),
                                        history=True)  # fmt: skip
    stranger = clients("stranger")
    fake = [stranger.liveliness().declare_token(k) for k in
            (KEYS.alive("gateway", DEVICE), KEYS.alive("learner", "evil"), KEYS.alive("assist", DEVICE))]
    learner = clients("learner")
    learner_token = learner.liveliness().declare_token(KEYS.alive("learner", "learner-1"))
    wait_for(lambda: any(s.endswith("rehab/alive/learner/learner-1") for s in seen), 10.0, 0.02,
             "the learner's token at the api")  # fmt: skip
    def present() -> set[str]:
        return {str(r.ok.key_expr) for r in api.liveliness().get("rehab/alive/**", timeout=2.0) if r.ok}

    # polled: on a loaded host one query may time out before its answer (seen once, empty)
    found = wait_for(lambda: (p := present()) and "rehab/alive/learner/learner-1" in p and p, 15.0, 0.1,
                     "the learner's token in a liveliness query")  # fmt: skip
    assert found == {"rehab/alive/learner/learner-1"}, found
    assert not any("gateway" in s or "evil" in s or "assist" in s for s in seen), seen
    # the stranger cannot observe others' tokens (it sees only its own, locally)
    observed = {str(r.ok.key_expr) for r in stranger.liveliness().get("rehab/alive/**", timeout=1.0) if r.ok}
    assert "rehab/alive/learner/learner-1" not in observed
    # the real gateway's token does arrive
    gateway = clients("gateway-hd2-1")
    gateway.liveliness().declare_token(KEYS.alive("gateway", DEVICE))
    wait_for(lambda: any(s.endswith(f"rehab/alive/gateway/{DEVICE}") for s in seen), 10.0, 0.02,
             "the gateway's token at the api")  # fmt: skip
    for token in fake + [learner_token]:
        token.undeclare()


# -- the real gateway process through the ACL'd router --------------------------------------
def test_the_real_gateway_service_through_the_acl(bus, clients):
    gateway = ServiceProcess(bus.group, ["gateway", "--device", "sim", "--device-id", DEVICE,
                                         "--connect", bus.endpoint, *bus.pki.args("gateway-hd2-1")],
                             "gateway-hd2-1")  # fmt: skip
    try:
        learner, api, stranger = clients("learner"), clients("api"), clients("stranger")
        states: list[int] = []
        stolen: list[int] = []
        learner.declare_subscriber(KEYS.all_devices("state"), lambda s: states.append(1))
        stranger.declare_subscriber(KEYS.state, lambda s: stolen.append(1))
        wait_for(lambda: len(states) >= 50 or not gateway.alive(), 30.0, 0.05,
                 "the gateway's states at a learner subscriber")  # fmt: skip
        assert gateway.alive(), gateway.output()
        status = call(api, KEYS.control, "status", {}, timeout_s=2.0)
        assert status["device_id"] == DEVICE and not status["estop_latched"]
        with pytest.raises(PeerUnavailable):
            call(stranger, KEYS.control, "estop", {}, timeout_s=1.0)
        with pytest.raises(PeerUnavailable):
            call(stranger, KEYS.control, "start_trial", {"task": "door"}, timeout_s=1.0)
        # a stranger's well-formed 12 N commands; then the assist's garbage, which must arrive
        for i in range(50):
            stranger.put(KEYS.command, encode_command(i + 1, time.time_ns(), i, [12.0, 0.0, 0.0], 0, 1,
                                                      DEVICE, 0, "door", 99, 0.012))  # fmt: skip
        assist = clients("assist-hd2-1")

        def garbage_counted():
            assist.put(KEYS.command, b"\xc1 not msgpack")
            return call(api, KEYS.control, "status", {}, timeout_s=2.0)["commands_invalid"] > 0

        wait_for(garbage_counted, 15.0, 0.1, "the assist's command to reach the real gateway")
        after = call(api, KEYS.control, "status", {}, timeout_s=2.0)
        assert after["commands_received"] == 0, "a stranger's command reached the gateway"
        assert not after["estop_latched"], "a stranger latched the e-stop"
        assert stolen == []
    finally:
        gateway.stop()


@pytest.mark.slow
def test_gateway_assist_and_learner_work_through_the_acl(bus, clients, tmp_path):
    """The role table covers what the real services declare: with every service on its own
    certificate, the assist fetches the learner's model, its commands are applied by the
    gateway in an assisted trial started by the api, and the learner records the trial."""
    from learner.registry import ModelRegistry
    from wire import ServiceStatus
    from wire.messages import DecodeCounters

    data_dir = tmp_path / "learner"
    package = door_package(0)
    registry = ModelRegistry(data_dir / "models")
    registry.promote("door", registry.add(package, metadata=package.metadata).version_id)
    ep = bus.endpoint
    procs = [
        ServiceProcess(bus.group, ["learner", "--data", str(data_dir), "--connect", ep,
                                   *bus.pki.args("learner")], "learner"),
        ServiceProcess(bus.group, ["gateway", "--device", "sim", "--device-id", DEVICE, "--task", "door",
                                   "--connect", ep, *bus.pki.args("gateway-hd2-1")], "gateway"),
        ServiceProcess(bus.group, ["assist", "--device-id", DEVICE, "--connect", ep,
                                   *bus.pki.args("assist-hd2-1")], "assist"),
    ]  # fmt: skip
    try:
        api = clients("api")

        def check():
            for proc in procs:
                assert proc.alive(), f"{proc.name} died:\n{proc.output()[-3000:]}"

        statuses: list = []
        counters = DecodeCounters()
        api.declare_subscriber(KEYS.assist_status, lambda s: statuses.append(
            counters.try_decode(s.payload.to_bytes(), ServiceStatus)))  # fmt: skip
        for service, instance in (("learner", "learner-1"), ("gateway", DEVICE), ("assist", DEVICE)):
            wait_for(lambda: check() or list(api.liveliness().get(KEYS.alive(service, instance), timeout=1.0)),
                     60, 0.1, f"the {service}'s liveliness token at the api")  # fmt: skip
        wait_for(lambda: check() or any(st is not None and "door" in st.counters.get("models", {})
                                        for st in statuses[-3:]),
                 60, 0.1, "the assist to load the learner's door model through the ACL")  # fmt: skip
        call(api, KEYS.control, "stop_trial", {}, 5.0)
        reply = call(api, KEYS.control, "start_trial", {
            "task": "door", "person": "patient-1", "phase": "reproduction", "assist": True, "seed": 1,
            "duration_s": 30.0, "end_on_success": False, "session_id": "s-secure"}, 5.0)  # fmt: skip
        assert reply["trial_id"] >= 1
        wait_for(lambda: check() or call(api, KEYS.control, "status", {}, 5.0)["commands_applied"] > 50,
                 60, 0.2, "the assist's commands to be applied by the gateway")  # fmt: skip
        call(api, KEYS.control, "stop_trial", {}, 5.0)
        wait_for(lambda: check() or call(api, KEYS.learner_control, "trials", {"session_id": "s-secure"},
                                         5.0)["trials"],
                 60, 0.2, "the learner to record the trial")  # fmt: skip
        for proc in procs:
            assert "Traceback" not in proc.output(), proc.output()[-3000:]
    finally:
        for proc in reversed(procs):
            proc.stop()
