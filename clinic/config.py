"""Settings of the REST service: one frozen object, overridable from the environment, validated
at start-up (unsafe combinations are refused with a message naming the setting)."""

from __future__ import annotations

import ipaddress
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path

from clinic.security import MAX_TOKEN_LIFETIME_S, MIN_TOKEN_LIFETIME_S

__all__ = ["Settings", "SettingsError", "ENV_PREFIX"]

ENV_PREFIX = "REHAB_API_"


class SettingsError(ValueError):
    """A setting is invalid or unsafe; the message names it and its value."""


@dataclass(frozen=True)
class Settings:
    """REST service settings (env: ``REHAB_API_<FIELD>``, e.g. ``REHAB_API_DB``)."""

    #: SQLite database file (WAL). ``:memory:`` only with ``allow_memory_db`` (tests).
    db: str = "rehab-clinic.sqlite3"
    host: str = "127.0.0.1"
    port: int = 8080
    #: Bearer tokens travel in clear over plain HTTP: binding a non-loopback address needs an
    #: explicit opt-in (put a TLS-terminating proxy in front).
    allow_remote: bool = False
    allow_memory_db: bool = False
    #: Finished demonstrations a session needs before training.
    min_demonstrations: int = 3
    #: Telemetry stream rate for a clinician's screen.
    telemetry_rate_hz: float = 50.0
    #: Longest a single bus call may take before the request fails with 503.
    bus_timeout_s: float = 5.0
    #: Lifetime of a token when its creator names none: one clinical shift (see
    #: :data:`clinic.security.DEFAULT_TOKEN_LIFETIME_S`).
    token_lifetime_h: float = 12.0
    #: Telemetry (SSE) streams one token may hold open at once; the next is refused with 429.
    #: Four covers a clinician's screens; a leaked or buggy client cannot pin the service.
    telemetry_streams_per_token: int = 4
    #: How long a device that lost its liveliness may stay away before its running trial ends
    #: 'interrupted' (a blip shorter than this, with the same gateway still running the trial,
    #: keeps it; a restarted gateway ends it 'device_lost' as soon as it is back).
    device_lost_deadline_s: float = 30.0
    log_level: str = "info"

    def validated(self) -> "Settings":
        """Return self if every setting is safe, else raise :class:`SettingsError`."""
        if not 1 <= self.port <= 65535:
            raise SettingsError(f"port must be in 1..65535; got {self.port}")
        if not self.host:
            raise SettingsError("host must not be empty")
        if not self.allow_remote and not _is_loopback(self.host):
            raise SettingsError(
                f"host {self.host!r} is not a loopback address; bearer tokens would cross the "
                "network in clear. Put a TLS proxy in front and set REHAB_API_ALLOW_REMOTE=1")
        if self.db == ":memory:":
            if not self.allow_memory_db:
                raise SettingsError("db ':memory:' would lose every session on restart; "
                                    "use a file (REHAB_API_DB)")
        else:
            parent = Path(self.db).expanduser().resolve().parent
            if not parent.is_dir():
                raise SettingsError(f"db directory {str(parent)!r} does not exist")
        if not 1 <= self.min_demonstrations <= 1000:
            raise SettingsError(f"min_demonstrations must be in 1..1000; got {self.min_demonstrations}")
        if not 1.0 <= self.telemetry_rate_hz <= 200.0:
            raise SettingsError(f"telemetry_rate_hz must be in 1..200; got {self.telemetry_rate_hz}")
        if not 0.1 <= self.bus_timeout_s <= 120.0:
            raise SettingsError(f"bus_timeout_s must be in 0.1..120; got {self.bus_timeout_s}")
        lifetime_s = self.token_lifetime_h * 3600.0
        if not MIN_TOKEN_LIFETIME_S <= lifetime_s <= MAX_TOKEN_LIFETIME_S:
            raise SettingsError(f"token_lifetime_h must be in {MIN_TOKEN_LIFETIME_S / 3600:g}.."
                                f"{MAX_TOKEN_LIFETIME_S / 3600:g}; got {self.token_lifetime_h}")
        if not 1 <= self.telemetry_streams_per_token <= 64:
            raise SettingsError(f"telemetry_streams_per_token must be in 1..64; "
                                f"got {self.telemetry_streams_per_token}")
        if not (math.isfinite(self.device_lost_deadline_s) and 1.0 <= self.device_lost_deadline_s <= 3600.0):
            raise SettingsError(f"device_lost_deadline_s must be in 1..3600; got {self.device_lost_deadline_s}")
        if self.log_level not in {"critical", "error", "warning", "info", "debug"}:
            raise SettingsError(f"log_level must be one of critical/error/warning/info/debug; "
                                f"got {self.log_level!r}")
        return self

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides) -> "Settings":
        """Defaults, then ``REHAB_API_*`` variables, then explicit ``overrides`` (CLI flags)."""
        environ = os.environ if environ is None else environ
        values = {}
        for f in fields(cls):
            raw = environ.get(ENV_PREFIX + f.name.upper())
            if raw is not None:
                values[f.name] = _parse(f.name, f.type, raw)
        settings = replace(cls(), **values)
        return replace(settings, **{k: v for k, v in overrides.items() if v is not None})


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _parse(name: str, type_: str, raw: str):
    try:
        if type_ == "int":
            return int(raw)
        if type_ == "float":
            return float(raw)
        if type_ == "bool":
            if raw.lower() in {"1", "true", "yes", "on"}:
                return True
            if raw.lower() in {"0", "false", "no", "off", ""}:
                return False
            raise ValueError(raw)
    except ValueError:
        raise SettingsError(f"{ENV_PREFIX}{name.upper()}={raw!r} is not a valid {type_}") from None
    return raw
