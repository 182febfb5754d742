"""Shared fixtures for multi-process tests over a local Zenoh router.

Processes are started, watched and stopped by :mod:`rehab.processes` (the same supervisor
``rehab demo`` uses): each service is ``python -m rehab.cli ...`` in its own process group with
its log in the test's temporary directory.

* ``free_port()`` — a free loopback TCP port.
* ``credentials`` — the session's throwaway clinic CA (:class:`rehab.run_credentials.RunCredentials`)
  with a certificate for the router, learner, api, the gateway and assist of every device id in
  :data:`DEVICES`, and a ``stranger``. Everything runs on the secure bus, as in a clinic.
* ``router`` — a ``rehab router`` process on a free port with mTLS and the access control:
  ``router.endpoint`` (``tls/127.0.0.1:PORT``), ``router.restart()``, ``router.kill()``,
  ``router.start()``.
* ``start_service(*argv, name=...)`` — start ``python -m rehab.cli ARGV`` connected to the
  router (``--connect`` added unless given); returns a :class:`ServiceProcess` (``.alive()``,
  ``.stop()``, ``.kill()``, ``.output()``, ``.pid``); every process is stopped at teardown
  (SIGTERM, then SIGKILL).
* ``zsession`` — a client zenoh session on the router as the ``api`` (it may read every device's
  state, status, faults and session events and call device and learner control), closed at
  teardown; ``bus_as(identity)`` — a session with another identity's certificate (e.g.
  ``assist-hd2-t`` to publish commands), closed at teardown.
* ``wait_for(predicate, timeout_s, interval_s, what)`` — poll until truthy (returned) or fail.
* ``raw_config(entries)`` — a zenoh Config from raw entries; ``never_connects(cfg, peers=...)`` —
  True if a session with it never reaches a router (or a peer) within a settling time.
* ``door_package(seed)`` — a door model package fitted on synthetic demonstrations.

:class:`Router` and :class:`ServiceProcess` take a :class:`rehab.processes.ProcessGroup`, so a
test module can build its own longer-lived topology with them (see ``test_assist_loop.py``).
"""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Callable, TypeVar

import pytest

from rehab.processes import ProcessGroup, free_port, port_open, wait_until

__all__ = ["ROOT", "DEVICES", "free_port", "port_open", "wait_for", "door_package", "ServiceProcess",
           "Router", "open_as", "matched_publisher", "never_connects", "raw_config"]

ROOT = Path(__file__).resolve().parents[2]
#: Every device id an integration test runs a gateway or an assist for: the session's CA issues
#: their certificates and the router's access control grants them (common names match exactly).
DEVICES = ("hd2-1", "hd2-2", "hd2-t", "hd2-other", "hd2-udp", *(f"hd2-fi{i}" for i in range(1, 9)))
T = TypeVar("T")


def wait_for(predicate: Callable[[], T], timeout_s: float = 10.0, interval_s: float = 0.02,
             what: str = "condition") -> T:  # fmt: skip
    """Poll ``predicate`` until it returns a truthy value (returned) or fail after ``timeout_s``."""
    try:
        return wait_until(predicate, timeout_s, what, poll_s=interval_s)
    except TimeoutError as exc:
        pytest.fail(str(exc))


def raw_config(entries: dict):
    """A zenoh Config from ``{key: value}`` entries as given (no validation of ours: a test of what
    the router or a listener refuses needs configurations our settings would never build)."""
    import json

    import zenoh

    cfg = zenoh.Config()
    for key, value in entries.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def never_connects(cfg, settle_s: float = 2.0, peers: bool = False) -> bool:
    """True if a session with ``cfg`` never reaches a router (``peers``: a peer) within
    ``settle_s``: either ``zenoh.open`` gives up (finite connect timeout) or the session stays
    alone. A refused TLS handshake only logs, hence the polling."""
    import time

    import zenoh

    try:
        session = zenoh.open(cfg)
    except zenoh.ZError:
        return True
    try:
        reached = session.info.peers_zid if peers else session.info.routers_zid
        deadline = time.monotonic() + settle_s
        while time.monotonic() < deadline:
            if reached():
                return False
            time.sleep(0.05)
        return True
    finally:
        session.close()


def door_package(seed: int):
    """A door ModelPackage fitted on synthetic demonstrations (a different seed: another version)."""
    import time

    from learner import ImpedanceModel
    from learner.model_package import ModelPackage
    from learner.synthetic import door_demonstrations
    from simulator.people import NOMINAL_DAMPING_N_S_M, NOMINAL_STIFFNESS_N_M

    demos = door_demonstrations(n_trials=3, seed=seed, stiffness_n_m=NOMINAL_STIFFNESS_N_M,
                                damping_n_s_m=NOMINAL_DAMPING_N_S_M)  # fmt: skip
    model = ImpedanceModel(n_components=6).fit(demos)
    return ModelPackage(task="door", axes=(0,), stiffness_n_m=NOMINAL_STIFFNESS_N_M,
                        damping_n_s_m=NOMINAL_DAMPING_N_S_M, model_blob=model.to_bytes(),
                        metadata={"n_components": model.n_components_, "seed": seed,
                                  "created_at": time.time()})  # fmt: skip


class ServiceProcess:
    """A test's handle on one service process of a :class:`ProcessGroup`."""

    def __init__(self, group: ProcessGroup, argv: list[str], name: str, env: dict | None = None) -> None:
        base, n = name, 1
        while name in group.services and group.services[name].alive:
            n += 1
            name = f"{base}-{n}"
        self.group, self.name, self.argv = group, name, list(argv)
        self.process = group.start(name, *argv, env=env)
        self.proc = self.process.popen

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.process.alive

    def output(self) -> str:
        try:
            return self.process.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> int | None:
        """Signal the process and wait; SIGKILL if it does not exit in ``timeout_s``."""
        if self.group.services.get(self.name) is not self.process:  # the name was reused
            return self.proc.poll()
        return self.group.stop(self.name, timeout_s, sig)

    def kill(self) -> None:
        """SIGKILL (a crash)."""
        self.stop(signal.SIGKILL)


def open_as(credentials, identity: str, endpoint: str, timeout_s: float = 15.0):
    """A client session of ``identity`` that has reached the router (bounded, polled: a refused
    TLS handshake only logs, so the session's routers are checked rather than an exception)."""
    session = credentials.settings(identity, endpoint).open_session()
    try:
        wait_until(lambda: session.info.routers_zid(), timeout_s, f"{identity} to reach the router",
                   poll_s=0.02)  # fmt: skip
    except TimeoutError:
        session.close()
        raise
    return session


def matched_publisher(session, key: str, timeout_s: float = 15.0):
    """A publisher on ``key`` once it knows of a matching subscriber. zenoh filters on the
    writer's side: a session opened a moment ago may not have learnt the subscribers yet and
    would drop its first puts (a test that counts what arrived must not race that)."""
    pub = session.declare_publisher(key)
    try:
        wait_until(lambda: pub.matching_status.matching, timeout_s, f"a subscriber of {key} to be known",
                   poll_s=0.02)  # fmt: skip
    except TimeoutError:
        pub.undeclare()
        raise
    return pub


class Router:
    """A ``rehab router`` process with mTLS and the access control of the group's credentials,
    on a fixed free port (restartable on the same port)."""

    def __init__(self, group: ProcessGroup) -> None:
        if group.credentials is None:
            raise ValueError("the router needs a ProcessGroup with credentials (the secure bus)")
        self.group = group
        self.port = free_port()
        self.endpoint = group.credentials.endpoint(self.port)
        self.process: ServiceProcess | None = None

    def start(self, timeout_s: float = 15.0) -> None:
        argv = ["router", "--listen", self.endpoint, *self.group.credentials.router_args()]
        self.process = ServiceProcess(self.group, argv, "router")
        wait_for(lambda: port_open(self.port) or not self.process.alive(), timeout_s, 0.05,
                 "the router to listen")  # fmt: skip
        assert self.process.alive(), self.process.output()

    def kill(self) -> None:
        if self.process is not None:
            self.process.kill()

    def restart(self) -> None:
        self.kill()
        self.start()

    def stop(self) -> None:
        if self.process is not None:
            self.process.stop()


@pytest.fixture(scope="session")
def credentials(tmp_path_factory):
    from rehab.run_credentials import RunCredentials

    return RunCredentials(tmp_path_factory.mktemp("pki"), DEVICES, extra=("stranger",))


@pytest.fixture
def process_group(tmp_path, credentials):
    group = ProcessGroup(tmp_path / "logs", cwd=ROOT, credentials=credentials)
    yield group
    group.stop_all(timeout_s=5.0)


@pytest.fixture
def router(process_group):
    r = Router(process_group)
    r.start()
    yield r
    r.stop()


@pytest.fixture
def start_service(router, process_group):
    started: list[ServiceProcess] = []

    def start(*argv: str, name: str = "service", env: dict | None = None) -> ServiceProcess:
        args = list(argv)
        if "--connect" not in args:
            args += ["--connect", router.endpoint]
        proc = ServiceProcess(process_group, args, name, env)
        started.append(proc)
        return proc

    yield start
    for proc in reversed(started):
        proc.stop()


@pytest.fixture
def bus_as(router, credentials):
    opened: list = []

    def make(identity: str):
        session = open_as(credentials, identity, router.endpoint)
        opened.append(session)
        return session

    yield make
    for session in opened:
        session.close()


@pytest.fixture
def zsession(bus_as):
    return bus_as("api")
