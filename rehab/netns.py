"""Several "hosts" on one Linux machine: network namespaces joined by veth pairs to a bridge.

A clinic runs the system on three machines (device PC, edge box, server). To run it so on one
machine, each host is a network namespace with one interface (``eth0``) whose veth peer sits on
a bridge in a namespace of its own; the addresses (a private /24) exist only inside those
namespaces, so nothing reaches or changes the machine's own network. A service starts "on a
host" with ``ip netns exec NS python -m rehab.cli ...`` (:meth:`Hosts.launcher`, given to
:meth:`rehab.processes.ProcessGroup.start`); every host has its own loopback.

* :class:`HostPlan` (pure) — the names, addresses and ``ip`` commands of one topology.
* :func:`stale_namespaces` (pure) — which namespaces an earlier, killed run left behind: names
  carry the creating process's id, a name whose process is gone is stale.
* :class:`Hosts` — builds a plan and removes it again (a context manager: also on failure);
  stale namespaces of the same prefix are removed first, with any process still in them.
* :func:`in_netns` — enter a namespace in the calling *thread* only, e.g. to open a socket on
  a host from the test process (a socket stays in the namespace it was made in).
* :func:`unavailable_reason` — why namespaces cannot be made here (None: they can), for a
  test to skip with that reason.

Needs Linux, root and iproute2's ``ip``. ``tc netem`` is not used (these kernels have no netem
qdisc): delay and partitions come from the user-space proxy in :mod:`rehab.link_proxy`.
"""

from __future__ import annotations

import ctypes
import ipaddress
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

__all__ = ["Host", "HostPlan", "Hosts", "NetnsError", "in_netns", "stale_namespaces",
           "remove_stale", "unavailable_reason", "DEFAULT_PREFIX", "DEFAULT_ROLES"]

log = logging.getLogger("rehab.netns")

DEFAULT_PREFIX = "rhnt"
DEFAULT_ROLES = ("device-pc", "edge-box", "server")
_NAME = re.compile(r"^[a-z][a-z0-9]*(-[a-z0-9]+)*$")
_CLONE_NEWNET = 0x40000000
_IP_TIMEOUT_S = 20.0


class NetnsError(RuntimeError):
    """An ``ip`` command failed; the message names the command and its error output."""


@dataclass(frozen=True)
class Host:
    """One host of a plan: its role (``server``), namespace name and IPv4 address."""

    role: str
    netns: str
    address: str
    interface: str = "eth0"


@dataclass(frozen=True)
class HostPlan:
    """Names, addresses and ``ip`` commands of one topology (pure: nothing runs here).

    Namespaces are ``<prefix>-<run_id>-<role>`` plus ``<prefix>-<run_id>-bridge``; host ``i``
    (in ``roles`` order) gets address ``i + 1`` of ``subnet``.
    """

    roles: tuple[str, ...] = DEFAULT_ROLES
    prefix: str = DEFAULT_PREFIX
    run_id: int = field(default_factory=os.getpid)
    subnet: str = "10.231.0.0/24"

    def __post_init__(self) -> None:
        object.__setattr__(self, "roles", tuple(self.roles))
        if not _NAME.match(self.prefix) or "-" in self.prefix:
            raise ValueError(f"prefix {self.prefix!r} must be lower-case letters and digits")
        bad = [r for r in self.roles if not _NAME.match(r) or r == "bridge"]
        if not self.roles or bad or len(set(self.roles)) != len(self.roles):
            raise ValueError(f"roles {self.roles!r} must be distinct names like 'edge-box' "
                             f"(not 'bridge'); bad: {bad}")  # fmt: skip
        if isinstance(self.run_id, bool) or not isinstance(self.run_id, int) or self.run_id < 0:
            raise ValueError(f"run_id={self.run_id!r} must be an int >= 0")
        net = ipaddress.ip_network(self.subnet)
        if net.version != 4 or not net.is_private or net.num_addresses < len(self.roles) + 2:
            raise ValueError(f"subnet {self.subnet!r} must be a private IPv4 network with room "
                             f"for {len(self.roles)} hosts")  # fmt: skip

    @property
    def bridge_netns(self) -> str:
        return f"{self.prefix}-{self.run_id}-bridge"

    @property
    def hosts(self) -> tuple[Host, ...]:
        net = ipaddress.ip_network(self.subnet)
        return tuple(Host(role, f"{self.prefix}-{self.run_id}-{role}", str(net.network_address + i + 1))
                     for i, role in enumerate(self.roles))  # fmt: skip

    def host(self, role: str) -> Host:
        for h in self.hosts:
            if h.role == role:
                return h
        raise KeyError(f"no host {role!r} in this plan (roles {self.roles})")

    @property
    def namespaces(self) -> tuple[str, ...]:
        return (*(h.netns for h in self.hosts), self.bridge_netns)

    def up_commands(self) -> list[list[str]]:
        """The ``ip`` commands that build the topology, in order."""
        br, plen = self.bridge_netns, ipaddress.ip_network(self.subnet).prefixlen
        cmds = [["ip", "netns", "add", br], ["ip", "-n", br, "link", "set", "lo", "up"],
                ["ip", "-n", br, "link", "add", "br0", "type", "bridge"],
                ["ip", "-n", br, "link", "set", "br0", "up"]]  # fmt: skip
        for i, h in enumerate(self.hosts):
            port = f"v{i}"
            cmds += [
                ["ip", "netns", "add", h.netns],
                ["ip", "-n", h.netns, "link", "set", "lo", "up"],
                ["ip", "-n", br, "link", "add", port, "type", "veth", "peer", "name", h.interface,
                 "netns", h.netns],
                ["ip", "-n", br, "link", "set", port, "master", "br0"],
                ["ip", "-n", br, "link", "set", port, "up"],
                ["ip", "-n", h.netns, "addr", "add", f"{h.address}/{plen}", "dev", h.interface],
                ["ip", "-n", h.netns, "link", "set", h.interface, "up"],
            ]  # fmt: skip
        return cmds

    def down_commands(self) -> list[list[str]]:
        """The commands that remove it (a namespace's veth ends go with it)."""
        return [["ip", "netns", "del", ns] for ns in self.namespaces]


def stale_namespaces(names: Iterable[str], prefix: str, alive: Callable[[int], bool],
                     own_pid: int) -> list[str]:  # fmt: skip
    """The names among ``names`` that a run of ``prefix`` made in a process that is gone."""
    pattern = re.compile(rf"^{re.escape(prefix)}-(\d+)-[a-z0-9-]+$")
    out = []
    for name in names:
        m = pattern.match(name)
        if m and int(m[1]) != own_pid and not alive(int(m[1])):
            out.append(name)
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _ip(args: Sequence[str], check: bool = True) -> subprocess.CompletedProcess:
    try:
        done = subprocess.run(list(args), capture_output=True, text=True, timeout=_IP_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NetnsError(f"{' '.join(args)}: {exc}") from None
    if check and done.returncode != 0:
        raise NetnsError(f"{' '.join(args)} failed ({done.returncode}): {done.stderr.strip()}")
    return done


def list_namespaces() -> list[str]:
    """The names ``ip netns list`` shows."""
    out = _ip(["ip", "netns", "list"]).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def namespace_pids(netns: str) -> list[int]:
    """Processes running in ``netns`` (``ip netns pids``)."""
    done = _ip(["ip", "netns", "pids", netns], check=False)
    return [int(p) for p in done.stdout.split() if p.isdigit()]


def _delete(netns: str) -> None:
    """Delete ``netns`` after SIGKILLing what still runs in it (this harness's own processes:
    nothing else is ever started in its namespaces)."""
    for pid in namespace_pids(netns):
        log.warning("netns %s: process %d still running, killed", netns, pid)
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    _ip(["ip", "netns", "del", netns], check=False)


def remove_stale(prefix: str = DEFAULT_PREFIX) -> list[str]:
    """Remove the namespaces (and their processes) a killed earlier run of ``prefix`` left."""
    stale = stale_namespaces(list_namespaces(), prefix, _pid_alive, os.getpid())
    for name in stale:
        log.warning("removing stale namespace %s (its run is gone)", name)
        _delete(name)
    return stale


def unavailable_reason(prefix: str = DEFAULT_PREFIX) -> str | None:
    """Why network namespaces cannot be made here, or None if a probe namespace could be."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    if shutil.which("ip") is None:
        return "iproute2's 'ip' is not installed"
    probe = f"{prefix}-{os.getpid()}-probe"
    try:
        _ip(["ip", "netns", "add", probe])
    except NetnsError as exc:
        return f"cannot make a network namespace: {exc}"
    _ip(["ip", "netns", "del", probe], check=False)
    return None


def _setns(fd: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, _CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"setns: {os.strerror(err)}")


@contextmanager
def in_netns(netns: str | None) -> Iterator[None]:
    """Run the block in network namespace ``netns`` — this thread only — and come back
    (None: stay). Sockets made inside belong to ``netns`` for good; never await inside."""
    if netns is None:
        yield
        return
    own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        target = os.open(f"/run/netns/{netns}", os.O_RDONLY)
    except OSError:
        os.close(own)
        raise NetnsError(f"no network namespace {netns!r}") from None
    try:
        _setns(target)
        try:
            yield
        finally:
            _setns(own)
    finally:
        os.close(target)
        os.close(own)


class Hosts:
    """The hosts of a :class:`HostPlan`, built on :meth:`up` and removed on :meth:`close`."""

    def __init__(self, plan: HostPlan | None = None) -> None:
        self.plan = plan or HostPlan()
        self._made: list[str] = []

    def up(self) -> "Hosts":
        """Remove stale namespaces of the prefix, then build the plan (undone on failure)."""
        remove_stale(self.plan.prefix)
        try:
            for cmd in self.plan.up_commands():
                _ip(cmd)
                if cmd[1:3] == ["netns", "add"]:
                    self._made.append(cmd[3])
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Remove every namespace this object made (and whatever still runs in it)."""
        while self._made:
            _delete(self._made.pop())

    def __enter__(self) -> "Hosts":
        return self.up()

    def __exit__(self, *exc) -> None:
        self.close()

    def host(self, role: str) -> Host:
        return self.plan.host(role)

    def address(self, role: str) -> str:
        return self.plan.host(role).address

    def netns(self, role: str) -> str:
        return self.plan.host(role).netns

    def set_link(self, role: str, up: bool) -> None:
        """Take host ``role``'s interface down (the host is off the network: its connections
        stall, new ones fail) or bring it up again (the kernel restores its subnet's route)."""
        h = self.plan.host(role)
        _ip(["ip", "-n", h.netns, "link", "set", h.interface, "up" if up else "down"])

    def launcher(self, role: str) -> list[str]:
        """The command prefix that runs a program on host ``role``."""
        return ["ip", "netns", "exec", self.plan.host(role).netns]

    @property
    def addresses(self) -> tuple[str, ...]:
        return tuple(h.address for h in self.plan.hosts)
