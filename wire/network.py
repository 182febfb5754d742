"""One network configuration for every service: mode, endpoints, scouting, queues, lease.

Precedence: command-line flag > environment variable > settings file > default. A service's
settings file (``rehab <job> --config FILE``, :mod:`rehab.settings_file`) holds the same flags
as keys; a variable below hides the file's value of its setting (:data:`NETWORK_ENV_VARS`).
Environment variables:

=======================  ==============================================  ========================
variable                 meaning                                         default
=======================  ==============================================  ========================
REHAB_ZENOH_MODE         client | peer | router                          client (router: router)
REHAB_ZENOH_CONNECT      comma-separated endpoints                       tcp/127.0.0.1:7447
REHAB_ZENOH_LISTEN       comma-separated endpoints                       none (router: :7447)
REHAB_ZENOH_MULTICAST    1/true to enable multicast scouting             off
REHAB_ZENOH_RT_QUEUE     REAL_TIME tx queue size (notes: 16, not 2)      16
REHAB_ZENOH_LEASE_MS     transport lease (frozen-peer detection)         1000
REHAB_PREFIX             key prefix                                      rehab
REHAB_TLS_CA             clinic CA certificate (PEM)                     none
REHAB_TLS_CERT           this service's certificate (PEM, CN = identity) none
REHAB_TLS_KEY            its private key (PEM, mode 0600)                none
REHAB_INSECURE           1: plain TCP accepted on purpose (warns)        off
=======================  ==============================================  ========================

TLS (``wire.pki`` makes the certificates; docs/SECURITY.md): with the three ``REHAB_TLS_*``
(or ``--tls-ca/--tls-cert/--tls-key``) every link is ``tls/...`` with mutual authentication:
the router presents its certificate and requires the client's, clients verify the router's
name (an IP SAN when connecting by IP), ``transport/link/protocols`` is ``["tls"]`` so nothing
opens plain TCP, and the default endpoints become ``tls/127.0.0.1:7447``. A ``tcp/`` endpoint
with TLS configured, or a ``tls/`` endpoint without it, is an error. With nothing set the
settings stay plain TCP (today's default); :meth:`NetworkSettings.require_secure` refuses
them unless ``insecure`` (``--insecure``, ``REHAB_INSECURE=1``) says so explicitly.

Why these defaults (ZENOH_NOTES): the REAL_TIME queue at 16 took 1 kHz loss from 1–8 % to ~0;
a 1,000 ms lease detects a frozen peer in ~1 s instead of ~9 s; connect retry 100/500 ms brings a
session back ~0.2 s after a router restart; ``connect/timeout_ms = -1`` keeps retrying the first
connection so start-up order does not matter; endpoints are always explicit (routers and peers
otherwise listen on the wildcard address).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

from wire.errors import InvalidSettingsError
from wire.keys import validate_prefix

log = logging.getLogger("rehab.wire.network")

MODES = ("client", "peer", "router")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "vsock", "serial")
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z-]+)/(?P<addr>[^#?\s]+)(?P<rest>[#?]\S*)?$")


def validate_endpoint(endpoint: str, *, listen: bool = False) -> str:
    """Return ``endpoint`` (``proto/address``) if well formed, else raise InvalidSettingsError."""
    match = _ENDPOINT_RE.match(endpoint) if isinstance(endpoint, str) else None
    if match is None or match["proto"] not in _PROTOCOLS:
        raise InvalidSettingsError(
            f"endpoint {endpoint!r} must be '<protocol>/<address>' with protocol one of {_PROTOCOLS}"
        )
    if match["proto"] in _HOST_PORT:
        host, sep, port = match["addr"].rpartition(":")
        if not sep or not host or not port.isdigit() or not (0 if listen else 1) <= int(port) <= 65535:
            raise InvalidSettingsError(f"endpoint {endpoint!r} needs host:port with a valid port")
    return endpoint


def _split(value: str | None) -> tuple[str, ...]:
    if not value:
        return ()
    return tuple(part.strip() for part in value.split(",") if part.strip())


def _truthy(value: str) -> bool:
    lowered = value.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off", ""):
        return False
    raise InvalidSettingsError(f"boolean setting {value!r} must be 1/0, true/false, yes/no")


def _int(value: str, name: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise InvalidSettingsError(f"{name}={value!r} is not an integer") from None


@dataclass(frozen=True)
class TlsSettings:
    """PEM files of one service: the clinic CA, its own certificate and private key."""

    root_ca: str
    cert: str
    key: str

    def __post_init__(self) -> None:
        for name in ("root_ca", "cert", "key"):
            value = getattr(self, name)
            if not isinstance(value, (str, os.PathLike)) or not str(value):
                raise InvalidSettingsError(f"TLS {name} must be a file path, not {value!r}")
            path = Path(value)
            object.__setattr__(self, name, str(path))
            if not path.is_file():
                raise InvalidSettingsError(f"TLS {name} file {str(path)!r} does not exist")
            if not os.access(path, os.R_OK):
                raise InvalidSettingsError(f"TLS {name} file {str(path)!r} is not readable")

    @classmethod
    def from_values(cls, root_ca: str | None, cert: str | None, key: str | None,
                    source: str = "TLS settings") -> "TlsSettings | None":  # fmt: skip
        """None if none of the three is given; an error if only some are."""
        given = {"CA": root_ca, "certificate": cert, "key": key}
        if not any(given.values()):
            return None
        missing = [name for name, value in given.items() if not value]
        if missing:
            raise InvalidSettingsError(
                f"{source}: TLS needs the CA, the certificate and the key; missing {', '.join(missing)} "
                "(flags --tls-ca/--tls-cert/--tls-key, env REHAB_TLS_CA/REHAB_TLS_CERT/REHAB_TLS_KEY)"
            )
        return cls(str(root_ca), str(cert), str(key))


@dataclass(frozen=True)
class NetworkSettings:
    """Zenoh settings of one service; validated on construction."""

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    prefix: str = "rehab"
    realtime_queue_size: int = 16
    lease_ms: int = 1000
    connect_retry_init_ms: int = 100
    connect_retry_max_ms: int = 500
    connect_timeout_ms: int = -1
    tls: TlsSettings | None = None
    insecure: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InvalidSettingsError(f"mode {self.mode!r} must be one of {MODES}")
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        for ep in self.connect:
            validate_endpoint(ep)
        for ep in self.listen:
            validate_endpoint(ep, listen=True)
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise InvalidSettingsError("client mode needs at least one connect endpoint")
        if self.mode == "router" and not self.listen:
            raise InvalidSettingsError("router mode needs at least one listen endpoint")
        try:
            validate_prefix(self.prefix)
        except ValueError as exc:
            raise InvalidSettingsError(str(exc)) from None
        if not 1 <= self.realtime_queue_size <= 256:
            raise InvalidSettingsError(
                f"realtime_queue_size {self.realtime_queue_size} must be in [1, 256]"
            )
        if not 100 <= self.lease_ms <= 600_000:
            raise InvalidSettingsError(f"lease_ms {self.lease_ms} must be in [100, 600000]")
        if not 1 <= self.connect_retry_init_ms <= self.connect_retry_max_ms:
            raise InvalidSettingsError(
                f"connect retry {self.connect_retry_init_ms}/{self.connect_retry_max_ms} ms: "
                "need 1 <= init <= max"
            )
        if self.connect_timeout_ms < -1:
            raise InvalidSettingsError(f"connect_timeout_ms {self.connect_timeout_ms} must be >= -1")
        if self.tls is not None and not isinstance(self.tls, TlsSettings):
            raise InvalidSettingsError(f"tls must be TlsSettings or None, not {self.tls!r}")
        if self.tls is not None and self.insecure:
            raise InvalidSettingsError("TLS is configured and insecure is set: choose one")
        for ep in (*self.connect, *self.listen):
            proto = ep.split("/", 1)[0]
            if self.tls is not None and proto != "tls":
                raise InvalidSettingsError(
                    f"endpoint {ep!r} is not tls/ but TLS is configured: with TLS every endpoint "
                    "must be tls/<host>:<port> (plain links would bypass authentication)"
                )
            if self.tls is None and proto == "tls":
                raise InvalidSettingsError(
                    f"endpoint {ep!r} is tls/ but no TLS certificates are configured "
                    "(--tls-ca/--tls-cert/--tls-key or REHAB_TLS_CA/REHAB_TLS_CERT/REHAB_TLS_KEY)"
                )

    # -- security --------------------------------------------------------------------------
    @property
    def secure(self) -> bool:
        """True if every link is TLS with mutual authentication (certificates configured)."""
        return self.tls is not None

    def require_secure(self) -> "NetworkSettings":
        """Return ``self`` if TLS is configured or ``insecure`` was set explicitly (then warn
        loudly); raise :class:`InvalidSettingsError` otherwise."""
        if self.secure:
            return self
        if self.insecure:
            _warn_insecure(self)
            return self
        raise InvalidSettingsError(
            "no TLS certificates configured: anyone who reaches the bus endpoint could command "
            "the device. Give --tls-ca/--tls-cert/--tls-key (env REHAB_TLS_CA/REHAB_TLS_CERT/"
            "REHAB_TLS_KEY; make them with 'rehab pki', see docs/SECURITY.md), or pass --insecure "
            "(REHAB_INSECURE=1) to run on plain TCP on purpose"
        )

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, *, mode: str | None = None,
                 **overrides: Any) -> "NetworkSettings":  # fmt: skip
        """Settings from ``REHAB_*`` environment variables, then ``overrides`` (not None)."""
        env = os.environ if env is None else env
        chosen_mode = mode or env.get("REHAB_ZENOH_MODE") or "client"
        values: dict[str, Any] = {"mode": chosen_mode}
        if chosen_mode == "router":
            values["connect"] = ()
            values["listen"] = (DEFAULT_ENDPOINT,)
        if "REHAB_ZENOH_CONNECT" in env:
            values["connect"] = _split(env["REHAB_ZENOH_CONNECT"])
        if "REHAB_ZENOH_LISTEN" in env:
            values["listen"] = _split(env["REHAB_ZENOH_LISTEN"])
        if "REHAB_ZENOH_MULTICAST" in env:
            values["multicast_scouting"] = _truthy(env["REHAB_ZENOH_MULTICAST"])
        if "REHAB_ZENOH_RT_QUEUE" in env:
            values["realtime_queue_size"] = _int(env["REHAB_ZENOH_RT_QUEUE"], "REHAB_ZENOH_RT_QUEUE")
        if "REHAB_ZENOH_LEASE_MS" in env:
            values["lease_ms"] = _int(env["REHAB_ZENOH_LEASE_MS"], "REHAB_ZENOH_LEASE_MS")
        if "REHAB_PREFIX" in env:
            values["prefix"] = env["REHAB_PREFIX"]
        if "REHAB_INSECURE" in env:
            values["insecure"] = _truthy(env["REHAB_INSECURE"])
        tls_files = {name: overrides.pop(name, None) for name in ("tls_ca", "tls_cert", "tls_key")}
        if overrides.get("tls") is None:
            # Flags as a set, else the environment as a set: never a mix of the two.
            if any(tls_files.values()):
                values["tls"] = TlsSettings.from_values(
                    tls_files["tls_ca"], tls_files["tls_cert"], tls_files["tls_key"], "TLS flags")
            else:
                values["tls"] = TlsSettings.from_values(
                    env.get("REHAB_TLS_CA"), env.get("REHAB_TLS_CERT"), env.get("REHAB_TLS_KEY"),
                    "REHAB_TLS_* environment")  # fmt: skip
        explicit = {name for name, var in (("connect", "REHAB_ZENOH_CONNECT"),
                                           ("listen", "REHAB_ZENOH_LISTEN"))
                    if var in env or overrides.get(name) is not None}  # fmt: skip
        values.update({k: v for k, v in overrides.items() if v is not None})
        if values.get("tls") is not None:
            # Default endpoints follow the transport; explicit ones are validated as given.
            for name in {"connect", "listen"} - explicit:
                current = values.get(name, (DEFAULT_ENDPOINT,) if name == "connect" else ())
                values[name] = tuple(DEFAULT_TLS_ENDPOINT if ep == DEFAULT_ENDPOINT else ep
                                     for ep in current)  # fmt: skip
        return cls(**values)

    @classmethod
    def from_args(cls, args: argparse.Namespace, env: Mapping[str, str] | None = None,
                  *, default_mode: str = "client") -> "NetworkSettings":  # fmt: skip
        """Settings from the flags of :func:`add_network_arguments`, env, then defaults."""
        env = os.environ if env is None else env
        mode = getattr(args, "mode", None) or env.get("REHAB_ZENOH_MODE") or default_mode

        def endpoints(name: str) -> tuple[str, ...] | None:
            raw = getattr(args, name, None)
            if raw is None:
                return None
            return tuple(ep for item in raw for ep in _split(item))

        return cls.from_env(
            env,
            mode=mode,
            connect=endpoints("connect"),
            listen=endpoints("listen"),
            multicast_scouting=True if getattr(args, "multicast_scouting", False) else None,
            prefix=getattr(args, "prefix", None),
            realtime_queue_size=getattr(args, "rt_queue_size", None),
            lease_ms=getattr(args, "lease_ms", None),
            tls_ca=getattr(args, "tls_ca", None),
            tls_cert=getattr(args, "tls_cert", None),
            tls_key=getattr(args, "tls_key", None),
            insecure=True if getattr(args, "insecure", False) else None,
        )

    def with_(self, **changes: Any) -> "NetworkSettings":
        """A validated copy with some fields changed."""
        return replace(self, **changes)

    # -- zenoh -----------------------------------------------------------------------------
    def zenoh_entries(self) -> dict[str, Any]:
        """Every ``key -> value`` that :meth:`to_zenoh_config` inserts (JSON-able values)."""
        entries: dict[str, Any] = {
            "mode": self.mode,
            "connect/endpoints": list(self.connect),
            "listen/endpoints": list(self.listen),
            "scouting/multicast/enabled": self.multicast_scouting,
            "connect/timeout_ms": self.connect_timeout_ms,
            "connect/retry": {
                "period_init_ms": self.connect_retry_init_ms,
                "period_max_ms": self.connect_retry_max_ms,
                "period_increase_factor": 2,
            },
            "transport/link/tx/queue/size/real_time": self.realtime_queue_size,
            "transport/link/tx/lease": self.lease_ms,
        }
        if self.tls is not None:
            tls: dict[str, Any] = {
                "root_ca_certificate": self.tls.root_ca,
                "enable_mtls": True,  # the router requires a client certificate signed by the CA
                "verify_name_on_connect": True,  # the router's certificate must name its address
                "close_link_on_expiration": True,  # an expired certificate ends the link
            }
            if self.mode != "client":  # routers (and peers) present their certificate to callers
                tls["listen_certificate"] = self.tls.cert
                tls["listen_private_key"] = self.tls.key
            # Everyone presents it when connecting (a router to another router too).
            tls["connect_certificate"] = self.tls.cert
            tls["connect_private_key"] = self.tls.key
            entries["transport/link/protocols"] = ["tls"]
            entries["transport/link/tls"] = tls
        return entries

    def to_zenoh_config(self, extra: Mapping[str, Any] | None = None):
        """The ``zenoh.Config`` of these settings (plus ``extra`` ``key -> value`` entries,
        e.g. ``{"access_control": ...}`` for the router)."""
        import zenoh

        if self.insecure:
            _warn_insecure(self)
        cfg = zenoh.Config()
        for key, value in {**self.zenoh_entries(), **(extra or {})}.items():
            cfg.insert_json5(key, json.dumps(value))
        return cfg

    def open_session(self, extra: Mapping[str, Any] | None = None):
        """``zenoh.open`` with these settings (and ``extra`` config entries)."""
        import zenoh

        return zenoh.open(self.to_zenoh_config(extra))


# -- the direct gateway<->assist link ----------------------------------------------------------
# Each state and each command costs a TLS record, a routing step and a hop through the router per
# side; a gateway that listens for its own assist takes the router off that loop (the router
# keeps discovery, the learner's and the api's traffic, everything else). The listener is as
# secure as the router: mTLS with the clinic CA and the gateway's own access control
# (wire.acl.device_link_access_control), which zenoh enforces on every remote transport.
def _require_link_tls(settings: NetworkSettings, endpoints: tuple[str, ...], what: str) -> None:
    if not endpoints:
        raise InvalidSettingsError(f"{what}: no endpoint given")
    if not settings.secure:
        raise InvalidSettingsError(
            f"{what} needs TLS certificates: its access control knows the assist only by its "
            "certificate, and a plain listener would let anyone command the device")


def gateway_link_settings(settings: NetworkSettings, listen: tuple[str, ...], device_id: str
                          ) -> tuple[NetworkSettings, dict[str, Any]]:  # fmt: skip
    """The gateway's settings and extra zenoh entries when it listens on ``listen`` for its
    assist: peer mode (a client cannot accept links) still connected to the router, its
    certificate presented on the listener, its own access control, gossip off (nobody learns
    the listener from the router; the assist is told it)."""
    from wire.acl import device_link_access_control

    listen = tuple(listen)
    _require_link_tls(settings, listen, "--assist-listen")
    linked = settings.with_(mode="peer", listen=listen)
    return linked, {"access_control": device_link_access_control(settings.prefix, device_id),
                    "scouting/gossip/enabled": False}  # fmt: skip


def assist_link_settings(settings: NetworkSettings, connect: tuple[str, ...]
                         ) -> tuple[NetworkSettings, dict[str, Any]]:  # fmt: skip
    """The settings and extra zenoh entries of the assist's second session, connected to its
    gateway's listener at ``connect`` (state in, commands out), with the same certificate so the
    gateway knows it. A peer that gives up waiting after 0.5 s and keeps retrying in the
    background (a client's ``open`` fails, or blocks until the gateway is up): the assist
    starts in any order and follows a gateway restart (measured: back ~0.05 s after it)."""
    connect = tuple(connect)
    _require_link_tls(settings, connect, "--gateway-connect")
    linked = settings.with_(mode="peer", connect=connect, listen=(), connect_timeout_ms=500)
    return linked, {"connect/exit_on_failure": False, "scouting/gossip/enabled": False}


def _warn_insecure(settings: NetworkSettings) -> None:
    log.warning(
        "INSECURE: zenoh %s on plain %s without TLS or access control — anyone who reaches "
        "these endpoints can read patient data and command the device. Use only on an "
        "isolated test machine (see docs/SECURITY.md).",
        settings.mode, ",".join((*settings.connect, *settings.listen)) or "(no endpoints)",
    )


_TLS_VARS = ("REHAB_TLS_CA", "REHAB_TLS_CERT", "REHAB_TLS_KEY")

#: The variables that override each network flag's ``dest`` (:meth:`NetworkSettings.from_env`
#: reads them when the flag is missing). The TLS files are one set: any of the three variables
#: overrides all three, as ``from_env`` never mixes flags and environment for them.
NETWORK_ENV_VARS: dict[str, tuple[str, ...]] = {
    "mode": ("REHAB_ZENOH_MODE",),
    "connect": ("REHAB_ZENOH_CONNECT",),
    "listen": ("REHAB_ZENOH_LISTEN",),
    "multicast_scouting": ("REHAB_ZENOH_MULTICAST",),
    "prefix": ("REHAB_PREFIX",),
    "rt_queue_size": ("REHAB_ZENOH_RT_QUEUE",),
    "lease_ms": ("REHAB_ZENOH_LEASE_MS",),
    "tls_ca": _TLS_VARS,
    "tls_cert": _TLS_VARS,
    "tls_key": _TLS_VARS,
    "insecure": ("REHAB_INSECURE",),
}


def add_network_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the network flags every service takes (defaults come from env, then settings)."""
    group = parser.add_argument_group("network (env: REHAB_ZENOH_*, REHAB_PREFIX)")
    group.add_argument("--mode", choices=MODES, default=None, help="zenoh mode (default client)")
    group.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                       help=f"endpoint to connect to, repeatable or comma-separated "
                            f"(default {DEFAULT_ENDPOINT})")  # fmt: skip
    group.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                       help="endpoint to listen on, repeatable or comma-separated")
    group.add_argument("--multicast-scouting", action="store_true", default=False,
                       help="enable multicast scouting (off by default)")
    group.add_argument("--prefix", default=None, help="key-expression prefix (default rehab)")
    group.add_argument("--rt-queue-size", type=int, default=None,
                       help="REAL_TIME tx queue size (default 16)")
    group.add_argument("--lease-ms", type=int, default=None, help="transport lease (default 1000)")
    sec = parser.add_argument_group("security (env: REHAB_TLS_CA/CERT/KEY, REHAB_INSECURE)")
    sec.add_argument("--tls-ca", default=None, metavar="PEM",
                     help="clinic CA certificate; with --tls-cert/--tls-key every link is mTLS")
    sec.add_argument("--tls-cert", default=None, metavar="PEM",
                     help="this service's certificate (its CN is its identity in the ACL)")
    sec.add_argument("--tls-key", default=None, metavar="PEM", help="its private key")
    sec.add_argument("--insecure", action="store_true", default=False,
                     help="run on plain TCP without authentication on purpose (warns)")
