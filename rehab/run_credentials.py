"""A run's bus credentials: a throwaway clinic CA in the run folder, one certificate per service
identity, and which identity each service job runs as.

``rehab demo``, ``rehab bench loop`` and the integration tests run the path a clinic runs —
mutual TLS on every link and the router's access control (docs/SECURITY.md) — so what they
show holds for the secure bus, not for an open one. A clinic makes its certificates once with
``rehab pki``; a run makes a fresh CA that lives as long as its folder.

The identity of a service (its certificate's common name, the ACL's subject) follows from its
command line, the way :mod:`wire.acl` names it: ``gateway --device-id hd2-1`` is
``gateway-hd2-1``, ``assist --device-id hd2-1`` is ``assist-hd2-1``, ``learner``, ``api``,
``router``. Jobs that never touch the bus (``sim``, ``api create-admin-token``) have none.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from wire.acl import DEVICE_ROLES

__all__ = ["RunCredentials", "identity_of", "DEFAULT_DEVICE_ID"]

#: the device id the gateway and assist use when no ``--device-id`` is given
DEFAULT_DEVICE_ID = "hd2-1"
_SERVICE_IDENTITIES = ("router", "learner", "api")
_OFF_BUS = {("api", "create-admin-token"), ("api", "config")}


def _flag(args: Sequence[str], name: str) -> str | None:
    for i, arg in enumerate(args):
        if arg == name and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith(name + "="):
            return arg.split("=", 1)[1]
    return None


def identity_of(job_args: Sequence[str]) -> str | None:
    """The certificate name of ``rehab <job_args>``, or None for a job that is not on the bus."""
    if not job_args:
        return None
    job = job_args[0]
    if len(job_args) > 1 and (job, job_args[1]) in _OFF_BUS:
        return None
    if job in DEVICE_ROLES:
        return f"{job}-{_flag(job_args, '--device-id') or DEFAULT_DEVICE_ID}"
    if job in _SERVICE_IDENTITIES:
        return job
    return None


class RunCredentials:
    """A fresh CA in ``directory`` and certificates for the router, learner, api and the
    gateway and assist of each of ``devices`` (plus ``extra`` names, e.g. a test's stranger).

    ``ips``: the IP subjectAltNames of every certificate (default: loopback only). A client
    verifies that the router's certificate names the address it connects to, so a run whose
    services reach the router across hosts (e.g. network namespaces) lists those addresses."""

    def __init__(self, directory: str | Path, devices: Sequence[str],
                 extra: Sequence[str] = (), ips: Sequence[str] | None = None) -> None:  # fmt: skip
        from wire.pki import throwaway_pki

        self.devices = tuple(dict.fromkeys(devices))
        names = [*_SERVICE_IDENTITIES, *(f"{role}-{d}" for d in self.devices for role in DEVICE_ROLES),
                 *extra]  # fmt: skip
        san = {} if ips is None else {"ips": tuple(dict.fromkeys(ips))}
        self.pki = throwaway_pki(directory, list(dict.fromkeys(names)), **san)

    @property
    def directory(self) -> Path:
        return self.pki.directory

    def has(self, identity: str) -> bool:
        return identity in self.pki.identities

    def env(self, identity: str) -> dict[str, str]:
        """``REHAB_TLS_*`` for a service running as ``identity``."""
        if not self.has(identity):
            raise KeyError(f"no certificate for {identity!r} in this run (issued: {self.pki.identities})")
        return self.pki.env(identity)

    def env_for(self, job_args: Sequence[str]) -> dict[str, str]:
        """The environment of ``rehab <job_args>``: its identity's certificate, or nothing."""
        identity = identity_of(job_args)
        return {} if identity is None else self.env(identity)

    def router_args(self) -> list[str]:
        """The access-control flags of the run's router (the devices whose certificates exist)."""
        return ["--acl-devices", ",".join(self.devices)] if self.devices else []

    def settings(self, identity: str, endpoint: str, **fields):
        """Client :class:`wire.network.NetworkSettings` of ``identity`` on ``endpoint``."""
        from wire.network import NetworkSettings

        return NetworkSettings(connect=(endpoint,), tls=self.pki.tls(identity), **fields)

    @staticmethod
    def endpoint(port: int, host: str = "127.0.0.1") -> str:
        return f"tls/{host}:{port}"
