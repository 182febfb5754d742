"""The impairment proxy's socket adapter on loopback (no namespaces needed): the delay it reports
is the delay the bytes met, a partition holds bytes and new connections, a heal releases them."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from rehab.impairment import Impairment
from rehab.link_proxy import LinkProxy

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


class Echo:
    """A loopback TCP echo server on a thread (one thread per connection)."""

    def __init__(self) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.accepted = 0
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.accepted += 1
            threading.Thread(target=self._echo, args=(conn,), daemon=True).start()

    @staticmethod
    def _echo(conn: socket.socket) -> None:
        with conn:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while data := conn.recv(4096):
                conn.sendall(data)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def echo():
    server = Echo()
    yield server
    server.close()


def connect(port: int) -> socket.socket:
    c = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return c


def round_trips(c: socket.socket, n: int) -> list[float]:
    out = []
    for i in range(n):
        t = time.perf_counter()
        c.sendall(b"%04d" % i)
        assert c.recv(16) == b"%04d" % i
        out.append(time.perf_counter() - t)
    return out


def test_the_delay_applied_is_measured_on_each_direction(echo):
    with LinkProxy(("127.0.0.1", 0), ("127.0.0.1", echo.port), Impairment(delay_s=0.004)) as proxy:
        with connect(proxy.port) as c:
            round_trips(c, 5)
            proxy.reset_measures()
            assert proxy.stats()["up"]["measured"]["chunks"] == 0
            rtts = sorted(round_trips(c, 40))
        stats = proxy.stats()
    up, down = stats["up"]["measured"], stats["down"]["measured"]
    print(f"\nround trip p50 {rtts[20] * 1e3:.2f} ms; measured up p50 {up['p50_ms']:.2f} "
          f"max {up['max_ms']:.2f} ms, down p50 {down['p50_ms']:.2f} max {down['max_ms']:.2f} ms")
    assert up["chunks"] == down["chunks"] == 40
    assert up["p50_ms"] >= 4.0 and down["p50_ms"] >= 4.0
    assert rtts[0] >= 0.008  # both directions delayed: the echo came back no sooner
    assert stats["up"]["bytes_in"] == stats["up"]["bytes_out"] == 180


def test_a_partition_holds_bytes_and_new_connections_until_the_heal(echo):
    with LinkProxy(("127.0.0.1", 0), ("127.0.0.1", echo.port)) as proxy:
        with connect(proxy.port) as c:
            round_trips(c, 3)
            started = proxy.partition()
            c.sendall(b"held")
            late = connect(proxy.port)  # accepted, but its way to the target opens at the heal
            late.sendall(b"late")
            c.settimeout(0.3)
            with pytest.raises(socket.timeout):
                c.recv(16)
            during = proxy.stats()
            assert during["up"]["bytes_held_now"] == 8 and echo.accepted == 1
            healed = proxy.heal()
            c.settimeout(5.0)
            assert c.recv(16) == b"held"
            assert late.recv(16) == b"late"
            late.close()
        stats = proxy.stats()
    assert stats["partitions"] == [(started, healed)] and healed - started >= 0.3
    assert stats["up"]["bytes_partitioned"] == 8 and stats["connections_accepted"] == 2
    assert stats["up"]["measured"]["max_ms"] >= 300.0  # the held bytes waited for the heal
    assert echo.accepted == 2
