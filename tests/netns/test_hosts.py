"""The three hosts themselves (rehab.netns): they reach each other across the bridge and nothing
else; what a killed earlier run left is removed; nothing is left behind. Skipped, saying why,
where namespaces cannot be made."""

from __future__ import annotations

import socket
import subprocess
import threading

import pytest

from rehab.netns import HostPlan, Hosts, in_netns, list_namespaces, namespace_pids, unavailable_reason

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

#: a prefix of its own, so these never meet the namespaces of another module's hosts
PREFIX = "rhntt"


@pytest.fixture(autouse=True)
def namespaces_available():
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(f"needs network namespaces: {reason}")


def accept_once(sock: socket.socket, got: list) -> None:
    sock.settimeout(5.0)
    try:
        conn, _ = sock.accept()
        with conn:
            got.append(conn.recv(16))
    except OSError as exc:
        got.append(exc)


def test_hosts_reach_each_other_on_their_addresses_only():
    with Hosts(HostPlan(prefix=PREFIX)) as hosts:
        server = hosts.address("server")
        with in_netns(hosts.netns("server")):
            listener = socket.create_server((server, 9100))
            local = socket.create_server(("127.0.0.1", 9101))  # the server's own loopback
        got: list = []
        thread = threading.Thread(target=accept_once, args=(listener, got))
        thread.start()
        with in_netns(hosts.netns("device-pc")):
            client = socket.create_connection((server, 9100), timeout=5.0)
            loopback = socket.socket()
        with client:
            client.sendall(b"hello")
        thread.join(10)
        assert got == [b"hello"]
        with loopback:  # another host's loopback is its own: the server's is not reachable
            loopback.settimeout(1.0)
            assert loopback.connect_ex(("127.0.0.1", 9101)) != 0
        listener.close()
        local.close()
    assert not [n for n in list_namespaces() if n in hosts.plan.namespaces]


def test_what_a_killed_run_left_is_removed_with_its_processes():
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = HostPlan(prefix=PREFIX, run_id=dead.pid)
    stale_ns = stale.host("server").netns
    subprocess.run(["ip", "netns", "add", stale_ns], check=True)
    orphan = subprocess.Popen(["ip", "netns", "exec", stale_ns, "sleep", "30"])
    try:
        assert namespace_pids(stale_ns) == [orphan.pid]
        with Hosts(HostPlan(prefix=PREFIX)) as hosts:
            assert stale_ns not in list_namespaces()
            assert orphan.wait(5) == -9  # SIGKILLed: it was the dead run's
            assert set(hosts.plan.namespaces) <= set(list_namespaces())
    finally:
        if orphan.poll() is None:
            orphan.kill()
        subprocess.run(["ip", "netns", "del", stale_ns], capture_output=True)
