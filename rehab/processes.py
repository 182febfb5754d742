"""Start, watch and stop the system's services as separate OS processes.

Used by ``rehab demo`` and by the integration tests, so both run the real topology the same
way: each service is ``python -m rehab.cli <job> ...`` in its own process group with its log in
a file; readiness is polled with a timeout, never a fixed sleep; a dead service is reported with
its exit code and the tail of its log; stopping sends SIGTERM in reverse start order and
SIGKILL only to what does not exit in time.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from collections.abc import Sequence
from pathlib import Path
from typing import Callable, TypeVar

__all__ = ["free_port", "port_open", "cpu_seconds", "nice_of", "ServiceProcess", "ProcessGroup",
           "ServiceDied", "wait_until", "DEVICE_PATH_NICE"]

#: The niceness of the 1 kHz device path (router, gateway, assist): what the clinic's systemd
#: units give them (``Nice=-10`` in deploy/), so the demo and the benchmarks run the priorities a
#: clinic runs. Only root (or CAP_SYS_NICE) may raise a priority; elsewhere the service runs at
#: the ordinary priority and :meth:`ServiceProcess.nice` says so.
DEVICE_PATH_NICE = -10

T = TypeVar("T")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """True if something accepts TCP connections on ``host:port`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex((host, port)) == 0


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process has used so far (Linux ``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat", "rb") as fh:
        stat = fh.read().decode(errors="replace")
    # The command name (field 2) may hold spaces; the fields after its closing ')' are fixed.
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def nice_of(pid: int) -> int:
    """The niceness a process (its main thread) runs at now (Linux ``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat", "rb") as fh:
        stat = fh.read().decode(errors="replace")
    return int(stat[stat.rindex(")") + 2:].split()[16])


class ServiceDied(RuntimeError):
    """A service process exited while it was needed; the message says which and why."""


def wait_until(predicate: Callable[[], T], timeout_s: float, what: str, poll_s: float = 0.05,
               check: Callable[[], None] | None = None) -> T:
    """Poll ``predicate`` until it returns a truthy value, and return that value.

    ``check`` may raise (e.g. a service died). A predicate that raises counts as "not yet" (a
    probe failing with connection refused...); the last such error is named in the
    ``TimeoutError`` raised after ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    last_error: Exception | None = None
    while True:
        if check is not None:
            check()
        try:
            value = predicate()
            if value:
                return value
        except Exception as exc:  # noqa: BLE001 - see the docstring
            last_error = exc
        if time.monotonic() > deadline:
            hint = f" (last error: {type(last_error).__name__}: {last_error})" if last_error else ""
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}{hint}")
        time.sleep(poll_s)


@dataclass
class ServiceProcess:
    """One running service: its name, command line, log file and process."""

    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen = field(repr=False)

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def nice(self) -> int | None:
        """The niceness the service runs at (None once it has exited)."""
        if not self.alive:
            return None
        try:
            return nice_of(self.popen.pid)
        except (OSError, ValueError, IndexError):
            return None

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def describe_exit(self) -> str:
        code = self.popen.returncode
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return f"{self.name} stopped ({how}); last log lines:\n{self.log_tail()}"


class ProcessGroup:
    """A set of service processes started in order and stopped in reverse."""

    def __init__(self, log_dir: str | Path, env: dict[str, str] | None = None,
                 cwd: str | Path | None = None, credentials=None):
        """``credentials`` (a :class:`rehab.run_credentials.RunCredentials`) gives each service
        the certificate of its identity (``REHAB_TLS_*``), so the group runs the secure bus."""
        self.log_dir = Path(log_dir)
        self.cwd = cwd
        self.credentials = credentials
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.services: dict[str, ServiceProcess] = {}

    def start(self, name: str, *job_args: str, env: dict[str, str] | None = None,
              launcher: Sequence[str] = (), nice: int = 0) -> ServiceProcess:  # fmt: skip
        """Start ``rehab <job_args>`` as service ``name`` (its output goes to ``<name>.log``).

        ``env`` adds variables for this service only. ``launcher`` is a command that runs the
        service in place (it must exec it, so the process is the service), e.g. ``ip netns exec
        NS`` to start it on another "host" (:mod:`rehab.netns`). Starting a name again after
        its process exited reuses the name (and appends to its log). ``nice`` (e.g.
        :data:`DEVICE_PATH_NICE`) starts it at that niceness through ``nice(1)``, so every thread
        it ever makes has it from the first instruction (``setpriority`` after the start would
        miss threads made meanwhile: Linux keeps a niceness per thread); where the raise is not
        permitted, ``nice(1)`` says so in the service's log and runs it at the ordinary priority.
        """
        if name in self.services and self.services[name].alive:
            raise RuntimeError(f"service {name!r} is already running")
        renice = ("nice", "-n", str(nice)) if nice and shutil.which("nice") else ()
        argv = [*launcher, *renice, sys.executable, "-m", "rehab.cli", *job_args]
        tls = self.credentials.env_for(job_args) if self.credentials is not None else {}
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "ab")
        popen = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 env={**self.env, **tls, **(env or {})}, cwd=self.cwd, start_new_session=True)
        log.close()
        proc = ServiceProcess(name, argv, log_path, popen)
        self.services[name] = proc
        return proc

    def check(self) -> None:
        """Raise :class:`ServiceDied` if any started service has exited."""
        for proc in self.services.values():
            if not proc.alive:
                raise ServiceDied(proc.describe_exit())

    def dead(self) -> list[ServiceProcess]:
        return [p for p in self.services.values() if not p.alive]

    def stop(self, name: str, timeout_s: float = 10.0, sig: int = signal.SIGTERM) -> int | None:
        """Stop one service (SIGTERM, then SIGKILL after ``timeout_s``); returns its exit code."""
        proc = self.services.get(name)
        if proc is None or not proc.alive:
            return None if proc is None else proc.popen.returncode
        try:
            os.killpg(proc.popen.pid, sig)
        except ProcessLookupError:
            pass
        try:
            return proc.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.popen.pid, signal.SIGKILL)
            return proc.popen.wait(5)

    def kill(self, name: str) -> None:
        """SIGKILL a service at once (for failure tests)."""
        self.stop(name, timeout_s=5.0, sig=signal.SIGKILL)

    def stop_all(self, timeout_s: float = 10.0) -> dict[str, int | None]:
        codes = {}
        for name in reversed(list(self.services)):
            codes[name] = self.stop(name, timeout_s)
        return codes

    def __enter__(self) -> "ProcessGroup":
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
