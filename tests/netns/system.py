"""The clinic's system on three hosts (network namespaces), for the fault matrix.

Placed as ``deploy/`` places it (one router, on the edge box; every service its client):

=========  ======================================  ==========================================
host       services (``ip netns exec NS rehab``)   reaches the router at
=========  ======================================  ==========================================
device-pc  gateway (MuJoCo stand-in)               tls/127.0.0.1:7447 — the device link proxy
                                                   on its own loopback, forwarding to the edge
edge-box   router, assist                          tls/127.0.0.1:7447 (the assist, locally)
server     learner (a promoted door model), api    tls/<edge-box>:7447
=========  ======================================  ==========================================

Everything runs on the secure bus (mTLS and the router's access control) from a throwaway CA
whose certificates name 127.0.0.1 and the hosts' addresses. The gateway's link — the
edge↔device link of issue 12: states go up and commands come down over it — goes through
:class:`rehab.link_proxy.LinkProxy` (``device_link``), which delays, partitions and heals it and
counts what it did. The test process (in the machine's own namespace) reaches the router and
the REST api through two unimpaired forwarders on its loopback (``bus_window``,
``api_window``); nothing is reachable from outside the namespaces. Each service starts from its
``deploy/`` file (:meth:`ThreeHostClinic.run`); ``start_<service>`` starts one again after a
test killed it. Starting takes ~15–25 s on 2 cores.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
from collections import deque
import time
from pathlib import Path

import httpx

from rehab.link_proxy import LinkProxy
from rehab.netns import Hosts, in_netns
from rehab.processes import ProcessGroup, ServiceDied, wait_until
from rehab.run_credentials import RunCredentials
from wire import DecodeCounters, DeviceStatus, Keys, ServiceStatus, SessionEvent, StateBatch
from wire.messages import TrialRecord
from wire.rpc import call

__all__ = ["DEVICE", "KEYS", "ThreeHostClinic"]

ROOT = Path(__file__).resolve().parents[2]
DEVICE = "hd2-1"
KEYS = Keys("rehab", DEVICE)
ROUTER_PORT = 7447
API_PORT = 8080


#: the settings file deploy/<host role>/ ships for each service (tests/adapters/test_deploy_files.py
#: checks each parses and names only real options)
DEPLOY = ROOT / "deploy"
DEPLOY_FILES = {"router": "router.toml", "gateway": f"gateway-{DEVICE}.toml",
                "assist": f"assist-{DEVICE}.toml", "learner": "learner.toml", "api": "api.toml"}


def port_open_in(netns: str, host: str, port: int) -> bool:
    """True if something accepts TCP connections on ``host:port`` inside ``netns`` now."""
    with in_netns(netns):
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    with sock:
        sock.settimeout(0.2)
        return sock.connect_ex((host, port)) == 0


class Watch:
    """The device's states, session events and statuses as the api sees them. The state callback
    only keeps raw bytes; samples are decoded when read."""

    def __init__(self, session) -> None:
        self._raw: deque[bytes] = deque(maxlen=20_000)  # ~80 s of 250 Hz messages
        self.received = 0  # state messages ever received (the deque stops growing when full)
        self._flag_scans: dict[tuple, int | bool] = {}  # flagged_since: scanned up to / found
        self.events: list[SessionEvent] = []
        self.status: list[DeviceStatus] = []
        self.assist: list[ServiceStatus] = []
        self.counters = DecodeCounters()
        self.lock = threading.Lock()
        self.subs = [
            session.declare_subscriber(KEYS.state, self._on_state),
            session.declare_subscriber(KEYS.session, lambda s: self._keep(s, SessionEvent, self.events)),
            session.declare_subscriber(KEYS.status, lambda s: self._keep(s, DeviceStatus, self.status)),
            session.declare_subscriber(KEYS.assist_status,
                                       lambda s: self._keep(s, ServiceStatus, self.assist)),
        ]  # fmt: skip

    def _on_state(self, sample) -> None:
        self._raw.append(sample.payload.to_bytes())
        self.received += 1

    def _keep(self, sample, cls, into: list) -> None:
        msg = self.counters.try_decode(sample.payload.to_bytes(), cls)
        if msg is not None:
            into.append(msg)

    def n_states(self) -> int:
        """State messages received so far (keeps counting once the kept window is full)."""
        return self.received

    def last_state(self):
        """The newest sample (seq, device_time_s, trial_id, assist_force_n, flags), or None."""
        for raw in [self._raw[-i] for i in range(1, min(8, len(self._raw)) + 1)]:
            batch = self.counters.try_decode(raw, StateBatch)
            if batch is not None and batch.n:
                s = batch.states()[-1]
                return s.seq, s.device_time_s, s.trial_id, s.assist_force_n, s.flags
        return None

    def flagged_since(self, n0: int, trial_id: int, flag: int) -> bool:
        """True if a sample of ``trial_id`` with ``flag`` arrived in a state message after the
        first ``n0`` (a latch over the window: polling ``last_state`` can miss it). Each call
        decodes only the messages that came since the previous call with the same question."""
        key = (n0, trial_id, flag)
        if self._flag_scans.get(key) is True:
            return True
        received = self.received  # before the copy: a message arriving between is re-read, never skipped
        raws = list(self._raw)
        first = max(n0, self._flag_scans.get(key, n0), received - len(raws))
        for raw in raws[first - (received - len(raws)):]:
            batch = self.counters.try_decode(raw, StateBatch)
            if batch is not None and batch.trial_id == trial_id and any(
                    s.trial_id == trial_id and s.flags & flag for s in batch.states()):  # fmt: skip
                self._flag_scans[key] = True
                return True
        self._flag_scans[key] = received
        return False

    def ended(self, trial_id: int) -> SessionEvent | None:
        return next((e for e in reversed(self.events)
                     if e.event == "trial_ended" and e.trial_id == trial_id), None)  # fmt: skip

    def assist_models(self) -> dict:
        return self.assist[-1].counters.get("models", {}) if self.assist else {}

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


class ThreeHostClinic:
    """Start, watch and stop the system on ``hosts``; every run file lives under ``root``."""

    def __init__(self, hosts: Hosts, root: Path) -> None:
        self.hosts, self.root = hosts, root
        self.edge = hosts.address("edge-box")
        self.credentials = RunCredentials(root / "pki", [DEVICE], ips=("127.0.0.1", *hosts.addresses))
        self.group = ProcessGroup(root / "logs", cwd=ROOT, credentials=self.credentials)
        self.router_endpoint = self.credentials.endpoint(ROUTER_PORT, self.edge)
        self.local_endpoint = self.credentials.endpoint(ROUTER_PORT)  # a host's own loopback
        device_ns, edge_ns = hosts.netns("device-pc"), hosts.netns("edge-box")
        self.device_link = LinkProxy(("127.0.0.1", ROUTER_PORT), (self.edge, ROUTER_PORT),
                                     listen_netns=device_ns, target_netns=device_ns,
                                     name="device-link")  # fmt: skip
        self.bus_window = LinkProxy(("127.0.0.1", 0), ("127.0.0.1", ROUTER_PORT),
                                    target_netns=edge_ns, name="test-bus")  # fmt: skip
        self.api_window = LinkProxy(("127.0.0.1", 0), ("127.0.0.1", API_PORT),
                                    target_netns=hosts.netns("server"), name="test-api")  # fmt: skip
        self.sessions: dict[str, object] = {}
        self.watch: Watch | None = None
        self.http: httpx.Client | None = None
        self.data = root / "learner-data"
        self.db = root / "clinic.sqlite3"

    # -- life --------------------------------------------------------------------------------
    def start(self, timeout_s: float = 90.0) -> "ThreeHostClinic":
        # The proxies' threads share this process's GIL with the test's zenoh callbacks: hand it
        # over every 0.5 ms (default 5 ms, which showed as a 5 ms tail on the delay applied),
        # as the assist does for its hot path.
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)
        for proxy in (self.device_link, self.bus_window, self.api_window):
            proxy.start()
        self._seed_learner()
        self.start_router()
        self.start_learner()
        token = subprocess.run([sys.executable, "-m", "rehab.cli", "api", "create-admin-token",
                                "--db", str(self.db)], capture_output=True, text=True, check=True,
                               timeout=60, cwd=ROOT).stdout.strip().splitlines()[0]  # fmt: skip
        self.start_api()
        self.start_assist()
        self.start_gateway()
        self.watch = Watch(self.bus("api"))
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.api_window.port}", timeout=15.0,
                                 headers={"Authorization": f"Bearer {token}"})  # fmt: skip
        deadline = time.monotonic() + timeout_s
        left = lambda: max(1.0, deadline - time.monotonic())  # noqa: E731
        wait_until(lambda: self.http.get("/health").status_code == 200, left(), "the REST api",
                   poll_s=0.2, check=self.group.check)  # fmt: skip
        wait_until(lambda: self.get(f"/devices/{DEVICE}")["online"], left(), "the gateway online",
                   poll_s=0.2, check=self.group.check)  # fmt: skip
        self.wait_assist_model(left())
        return self

    def _seed_learner(self) -> None:
        """The learner's registry holds a promoted door model (the assist fetches it, signed)."""
        from learner.registry import ModelRegistry
        from tests.integration.conftest import door_package

        package = door_package(0)
        registry = ModelRegistry(self.data / "models")
        version = registry.add(package, metadata=package.metadata)
        registry.promote("door", version.version_id)

    def run(self, role: str, name: str, *job_args: str):
        """Start ``rehab <job_args>`` on host ``role`` as service ``name``, from the settings
        file ``deploy/`` ships for it on that host (``--config``); the flags given here — this
        run's addresses, files and the MuJoCo stand-in — and the certificates' REHAB_TLS_*
        override the file's production values, as a clinic's own overrides would."""
        shipped = DEPLOY / role / DEPLOY_FILES[job_args[0]]
        return self.group.start(name, job_args[0], "--config", str(shipped), *job_args[1:],
                                launcher=self.hosts.launcher(role))

    # Each service's start, as its host's unit would start it (a test restarts one after a kill).
    def start_router(self):
        proc = self.run("edge-box", "router", "router", "--listen", self.router_endpoint,
                        "--listen", self.local_endpoint, *self.credentials.router_args())  # fmt: skip
        self.wait_router_listening()
        return proc

    def router_listening(self) -> bool:
        return port_open_in(self.hosts.netns("edge-box"), self.edge, ROUTER_PORT)

    def wait_router_listening(self, timeout_s: float = 30.0) -> float:
        """Wait until the router accepts connections on the edge box's address; when it did.
        Only the router's own exit fails the wait (a test may have killed others on purpose)."""
        router = self.group.services["router"]

        def router_running() -> None:
            if not router.alive:
                raise ServiceDied(router.describe_exit())

        wait_until(self.router_listening, timeout_s, "the router to listen on the edge box",
                   poll_s=0.01, check=router_running)  # fmt: skip
        return time.monotonic()

    def start_learner(self):
        return self.run("server", "learner", "learner", "--data", str(self.data), "--connect",
                        self.router_endpoint)  # fmt: skip

    def start_api(self):
        return self.run("server", "api", "api", "--host", "127.0.0.1", "--port", str(API_PORT),
                        "--db", str(self.db), "--connect", self.router_endpoint)  # fmt: skip

    def start_assist(self):
        return self.run("edge-box", "assist", "assist", "--device-id", DEVICE, "--connect",
                        self.local_endpoint)  # fmt: skip

    def start_gateway(self):
        return self.run("device-pc", "gateway", "gateway", "--device", "sim", "--device-id", DEVICE,
                        "--task", "door", "--connect", self.local_endpoint)  # fmt: skip

    def restart(self, name: str):
        """Start service ``name`` again (after a kill), as its unit's restart policy would."""
        return getattr(self, f"start_{name}")()

    def wait_assist_model(self, timeout_s: float = 60.0) -> None:
        since = time.time_ns()
        wait_until(lambda: self.watch.assist and self.watch.assist[-1].stamp_ns > since
                   and "door" in self.watch.assist_models(), timeout_s,
                   "the assist to hold the door model", poll_s=0.1, check=self.group.check)  # fmt: skip

    def stop(self) -> None:
        if self.watch is not None:
            self.watch.close()
        for session in self.sessions.values():
            session.close()
        self.sessions.clear()
        if self.http is not None:
            self.http.close()
        self.group.stop_all(timeout_s=5.0)
        for proxy in (self.device_link, self.bus_window, self.api_window):
            proxy.close()
        sys.setswitchinterval(getattr(self, "_switch_interval", sys.getswitchinterval()))

    def check(self, but: str = "") -> None:
        """Raise ServiceDied if a service other than ``but`` has exited."""
        for proc in self.group.dead():
            if proc.name != but:
                raise ServiceDied(proc.describe_exit())

    # -- the test's windows ------------------------------------------------------------------
    def bus(self, identity: str):
        """A session holding ``identity``'s certificate, on the router through ``bus_window``."""
        if identity not in self.sessions:
            settings = self.credentials.settings(identity, self.credentials.endpoint(self.bus_window.port))
            session = settings.open_session()
            try:
                wait_until(lambda: session.info.routers_zid(), 30, f"{identity} to reach the router")
            except TimeoutError:
                session.close()
                raise
            self.sessions[identity] = session
        return self.sessions[identity]

    def control(self, op: str, params: dict | None = None, timeout_s: float = 5.0):
        """A device control op, as the api."""
        return call(self.bus("api"), KEYS.control, op, params or {}, timeout_s)

    def record(self, device_trial_id: int, timeout_s: float = 10.0) -> TrialRecord:
        """The gateway's own record of a trial, asked as the learner (who repairs recordings)."""
        return call(self.bus("learner"), KEYS.trial(device_trial_id), "get", {}, timeout_s,
                    payload_type=TrialRecord)  # fmt: skip

    def get(self, path: str, **kw) -> dict:
        r = self.http.get(path, **kw)
        assert r.status_code == 200, f"GET {path}: {r.status_code} {r.text}"
        return r.json()

    def post(self, path: str, body: dict | None = None, expect: int = 201) -> dict:
        r = self.http.post(path, json=body)
        assert r.status_code == expect, f"POST {path}: {r.status_code} {r.text}"
        return r.json()

    def logs(self, name: str, lines: int = 40) -> str:
        proc = self.group.services.get(name)
        return proc.log_tail(lines) if proc is not None else ""
