"""A TCP forwarder that impairs the link it carries: delay, jitter, stalls, partition and heal.

The asyncio adapter around :class:`rehab.impairment.DelayLine` (which decides *when* bytes go
out): every connection accepted on ``listen`` is forwarded to ``target``, each direction through
its own line; the loop runs in a thread of its own, so a test drives it from its main thread
(:meth:`LinkProxy.partition`, :meth:`LinkProxy.heal`, :meth:`LinkProxy.set_impairment`) and
reads what was really applied (:meth:`LinkProxy.stats`: bytes held, the delay each chunk met
from read to write, measured on the loop's monotonic clock).

Either side may live in another network namespace (``listen_netns``, ``target_netns``: the
socket is made there, :func:`rehab.netns.in_netns`), so one proxy can sit on a host's way out
(device PC → server) or let the test process reach a service inside a host. A connection made
while partitioned is accepted and held: its way to ``target`` opens at the heal.

The proxy carries bytes, not messages: over TLS it cannot tell a command from a keep-alive, and
"loss" on TCP is a stall (see :mod:`rehab.impairment`). Directions: ``up`` is client → target,
``down`` target → client.
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import socket
import threading
import time
from collections import deque
from dataclasses import asdict

from rehab.impairment import DelayLine, Impairment, LineCounters
from rehab.netns import in_netns

__all__ = ["LinkProxy"]

log = logging.getLogger("rehab.link_proxy")

DIRECTIONS = ("up", "down")
_READ_BYTES = 1 << 16
_CLOSE_GRACE_S = 2.0


class _Measured:
    """Delays met by the chunks written (s), kept for percentiles (the last ``keep``)."""

    def __init__(self, keep: int = 50_000) -> None:
        self.samples: deque[float] = deque(maxlen=keep)
        self.reset()

    def reset(self) -> None:
        self.samples.clear()
        self.n = 0
        self.total_s = 0.0
        self.max_s = 0.0
        self.last_write_s: float | None = None

    def add(self, delay_s: float, at_s: float) -> None:
        self.samples.append(delay_s)
        self.n += 1
        self.total_s += delay_s
        self.max_s = max(self.max_s, delay_s)
        self.last_write_s = at_s

    def summary(self) -> dict:
        s = sorted(self.samples)

        def pct(q: float) -> float:
            return s[min(len(s) - 1, int(q * len(s)))] * 1e3 if s else math.nan

        return {"chunks": self.n, "mean_ms": self.total_s / self.n * 1e3 if self.n else math.nan,
                "p50_ms": pct(0.5), "p99_ms": pct(0.99), "max_ms": self.max_s * 1e3}


class _Connection:
    """One forwarded connection: two lines, two readers, two pumps."""

    def __init__(self, proxy: "LinkProxy", client_reader, client_writer) -> None:
        self.proxy = proxy
        self.lines = {d: DelayLine(proxy.impairment, proxy._rng, proxy.partitioned) for d in DIRECTIONS}
        self.wake = {d: asyncio.Event() for d in DIRECTIONS}
        self.writers: dict[str, asyncio.Future] = {d: asyncio.get_running_loop().create_future()
                                                   for d in DIRECTIONS}  # fmt: skip
        self.writers["down"].set_result(client_writer)
        self.client_reader = client_reader
        self.tasks: list[asyncio.Task] = []

    async def run(self) -> None:
        p = self.proxy
        self.tasks = [asyncio.create_task(self._read(self.client_reader, "up")),
                      asyncio.create_task(self._pump("up")), asyncio.create_task(self._pump("down"))]
        try:
            await p._healed.wait()  # a partition holds new connections too: open at the heal
            reader, writer = await p._open_target()
        except OSError as exc:
            log.info("%s: cannot reach %s: %s", p.name, p.target, exc)
            await self.close()
            return
        self.writers["up"].set_result(writer)
        self.tasks.append(asyncio.create_task(self._read(reader, "down")))
        pumps = self.tasks[1:3]
        _, pending = await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        if pending:  # one side closed: the other end follows once it reads the EOF
            await asyncio.wait(pending, timeout=_CLOSE_GRACE_S)
        await self.close()

    async def _read(self, reader: asyncio.StreamReader, direction: str) -> None:
        line, wake, p = self.lines[direction], self.wake[direction], self.proxy
        while True:
            while line.queued_bytes > p.max_held_bytes:  # back-pressure onto the sender
                await asyncio.sleep(0.005)
            try:
                data = await reader.read(_READ_BYTES)
            except (ConnectionError, OSError):
                data = b""
            line.push(time.monotonic(), data)
            wake.set()
            if not data:
                if all(self.lines[d].ended for d in DIRECTIONS) and p.partitioned:
                    await self.close()  # both ends gave up: nobody left to deliver to
                return

    async def _pump(self, direction: str) -> None:
        line, wake = self.lines[direction], self.wake[direction]
        measured = self.proxy._measured[direction]
        writer: asyncio.StreamWriter = await self.writers[direction]
        loop = asyncio.get_running_loop()
        try:
            while True:
                now = time.monotonic()
                for chunk in line.due(now):
                    if not chunk.data:
                        writer.close()
                        return
                    writer.write(chunk.data)
                    measured.add(now - chunk.arrival_s, now)
                await writer.drain()
                wake.clear()
                release = line.next_release_s()
                if release is None:
                    await wake.wait()
                else:
                    handle = loop.call_at(loop.time() + max(0.0, release - time.monotonic()), wake.set)
                    try:
                        await wake.wait()
                    finally:
                        handle.cancel()
        except (ConnectionError, OSError):
            return

    async def close(self) -> None:
        for d in DIRECTIONS:
            self.lines[d].discard()
            fut = self.writers[d]
            if fut.done() and not fut.cancelled():
                fut.result().close()
        current = asyncio.current_task()
        for task in self.tasks:
            if task is not current:
                task.cancel()

    def wake_all(self) -> None:
        for event in self.wake.values():
            event.set()


class LinkProxy:
    """Forward TCP connections from ``listen`` (host, port) to ``target`` through an impairment.

    ``start()`` returns once listening (port 0: :attr:`port` is the one chosen); ``close()``
    drops every connection. Thread-safe: the loop runs in its own thread.
    """

    def __init__(self, listen: tuple[str, int], target: tuple[str, int],
                 impairment: Impairment | None = None, *, listen_netns: str | None = None,
                 target_netns: str | None = None, seed: int = 0, name: str = "link",
                 max_held_bytes: int = 8 << 20) -> None:  # fmt: skip
        self.listen, self.target = listen, target
        self.listen_netns, self.target_netns = listen_netns, target_netns
        self.impairment = impairment or Impairment()
        self.name = name
        self.max_held_bytes = max_held_bytes
        self.partitioned = False
        self.port = listen[1]
        self._rng = random.Random(seed)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._conns: set[_Connection] = set()
        self._handlers: set[asyncio.Task] = set()
        self._closed = LineCounters(), LineCounters()
        self._measured = {d: _Measured() for d in DIRECTIONS}
        self._partitions: list[list[float | None]] = []  # [start_s, end_s or None], monotonic
        self._accepted = 0
        self._healed: asyncio.Event | None = None
        self._stop: asyncio.Event | None = None

    # -- life ------------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> "LinkProxy":
        started = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            try:
                asyncio.run(self._main(started))
            except BaseException as exc:  # noqa: BLE001 - reported to start()
                failure.append(exc)
                started.set()

        self._thread = threading.Thread(target=run, name=f"link-proxy-{self.name}", daemon=True)
        self._thread.start()
        if not started.wait(timeout_s):
            raise TimeoutError(f"{self.name}: proxy did not start within {timeout_s} s")
        if failure:
            raise failure[0]
        return self

    async def _main(self, started: threading.Event) -> None:
        self._loop = asyncio.get_running_loop()
        self._healed, self._stop = asyncio.Event(), asyncio.Event()
        self._healed.set()
        with in_netns(self.listen_netns):
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(self.listen)
        sock.listen(64)
        sock.setblocking(False)
        self.port = sock.getsockname()[1]
        server = await asyncio.start_server(self._on_client, sock=sock)
        started.set()
        async with server:
            await self._stop.wait()
            server.close()
            for conn in list(self._conns):
                await conn.close()
            handlers = list(self._handlers)
            for task in handlers:
                task.cancel()
            if handlers:
                await asyncio.wait(handlers, timeout=2.0)

    async def _on_client(self, reader, writer) -> None:
        _nodelay(writer)
        self._accepted += 1
        conn = _Connection(self, reader, writer)
        self._conns.add(conn)
        task = asyncio.current_task()
        self._handlers.add(task)
        try:
            await conn.run()
        except asyncio.CancelledError:
            await conn.close()  # the proxy is closing: end quietly (asyncio logs a cancelled handler)
        finally:
            self._handlers.discard(task)
            self._conns.discard(conn)
            for total, d in zip(self._closed, DIRECTIONS):
                total.add(conn.lines[d].counters)

    async def _open_target(self):
        with in_netns(self.target_netns):
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        try:
            await asyncio.wait_for(asyncio.get_running_loop().sock_connect(sock, self.target), 5.0)
        except (OSError, asyncio.TimeoutError) as exc:
            sock.close()
            raise OSError(f"connect {self.target}: {exc}") from None
        reader, writer = await asyncio.open_connection(sock=sock)
        _nodelay(writer)
        return reader, writer

    def close(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(10.0)
        self._loop = None

    def __enter__(self) -> "LinkProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- control (any thread) ----------------------------------------------------------------
    def _call(self, fn, timeout_s: float = 5.0):
        if self._loop is None:
            raise RuntimeError(f"{self.name}: proxy not running")

        async def run():
            return fn()

        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout_s)

    def set_impairment(self, impairment: Impairment) -> None:
        """Impair both directions so from now on (queued bytes keep their times)."""

        def apply():
            self.impairment = impairment
            for conn in self._conns:
                for line in conn.lines.values():
                    line.set_impairment(impairment)

        self._call(apply)

    def partition(self) -> float:
        """Stop forwarding (hold everything); returns when it took effect (monotonic s)."""

        def apply():
            self.partitioned = True
            self._healed.clear()
            for conn in self._conns:
                for line in conn.lines.values():
                    line.partition()
            at = time.monotonic()
            self._partitions.append([at, None])
            return at

        return self._call(apply)

    def heal(self) -> float:
        """Forward again (held bytes first); returns when it took effect (monotonic s)."""

        def apply():
            at = time.monotonic()
            self.partitioned = False
            for conn in self._conns:
                for line in conn.lines.values():
                    line.heal(at)
                conn.wake_all()
            self._healed.set()
            if self._partitions and self._partitions[-1][1] is None:
                self._partitions[-1][1] = at
            return at

        return self._call(apply)

    def reset_measures(self) -> None:
        """Forget the delays measured so far (e.g. before a trial)."""

        def apply():
            for measured in self._measured.values():
                measured.reset()  # in place: the pumps hold them

        self._call(apply)

    def stats(self) -> dict:
        """What the proxy applied: per direction the line counters (bytes in/out/held/...)
        and the delay each chunk met from read to write (``measured``); connections; the
        partitions (start, end on the monotonic clock); the impairment now."""

        def snapshot():
            out = {"impairment": asdict(self.impairment), "partitioned": self.partitioned,
                   "connections_accepted": self._accepted, "connections_open": len(self._conns),
                   "partitions": [tuple(p) for p in self._partitions]}  # fmt: skip
            for total, d in zip(self._closed, DIRECTIONS):
                counters = LineCounters().add(total)
                for conn in self._conns:
                    counters.add(conn.lines[d].counters)
                held = sum(conn.lines[d].queued_bytes for conn in self._conns)
                out[d] = {**asdict(counters), "bytes_held_now": held,
                          "measured": self._measured[d].summary(),
                          "last_write_s": self._measured[d].last_write_s}  # fmt: skip
            return out

        return self._call(snapshot)


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
