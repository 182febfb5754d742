"""Bearer tokens (stored as salted SHA-256 only), their lifetime, and the role → permission table
(pure: the current time comes in as an argument)."""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from enum import StrEnum

__all__ = ["Role", "Permission", "ROLE_PERMISSIONS", "allowed", "NewToken", "mint_token",
           "parse_token", "hash_secret", "verify_secret", "TOKEN_PATTERN",
           "DEFAULT_TOKEN_LIFETIME_S", "MIN_TOKEN_LIFETIME_S", "MAX_TOKEN_LIFETIME_S",
           "MAX_ROTATION_GRACE_S", "parse_instant", "format_instant", "expiry_after",
           "token_refusal", "active_tokens"]

#: A token lives one clinical shift by default: long enough that a therapist is not logged out
#: mid-session, short enough that a token left on a ward PC is dead by the next shift.
DEFAULT_TOKEN_LIFETIME_S = 12 * 3600
MIN_TOKEN_LIFETIME_S = 60
#: An integration system may get a longer-lived token (rotated by an admin), never an eternal one.
MAX_TOKEN_LIFETIME_S = 90 * 86400
#: How long a rotated token may keep working, so a client can swap tokens without a failed call.
MAX_ROTATION_GRACE_S = 3600


class Role(StrEnum):
    ADMIN = "admin"
    THERAPIST = "therapist"
    INTEGRATION = "integration"  # a clinical system driving sessions
    VIEWER = "viewer"


class Permission(StrEnum):
    READ = "read"  # every GET except audit and tokens
    REGISTER_PEOPLE = "register_people"  # pseudonymous patients / therapists
    RUN_SESSIONS = "run_sessions"  # create sessions, start/stop trials, train, complete, abort
    MANAGE_MODELS = "manage_models"  # promote / roll back model versions (a clinical decision)
    PROTECTIVE_STOP = "protective_stop"  # anyone who can see the robot may stop it
    REARM = "rearm"
    ADMIN = "admin"  # tokens, audit log


_A, _T, _I, _V = Role.ADMIN, Role.THERAPIST, Role.INTEGRATION, Role.VIEWER
ROLE_PERMISSIONS: dict[Permission, frozenset[Role]] = {
    Permission.READ: frozenset({_A, _T, _I, _V}),
    Permission.REGISTER_PEOPLE: frozenset({_A, _T, _I}),
    Permission.RUN_SESSIONS: frozenset({_A, _T, _I}),
    Permission.MANAGE_MODELS: frozenset({_A, _T}),
    Permission.PROTECTIVE_STOP: frozenset({_A, _T, _I, _V}),
    Permission.REARM: frozenset({_A, _T}),
    Permission.ADMIN: frozenset({_A}),
}


def allowed(role: Role | str, permission: Permission) -> bool:
    """Whether ``role`` holds ``permission``."""
    return Role(role) in ROLE_PERMISSIONS[permission]


#: ``rhb_<token id: 12 hex>_<secret: 43 urlsafe chars>``; the id is public, the secret is not.
TOKEN_PATTERN = re.compile(r"^rhb_([0-9a-f]{12})_([A-Za-z0-9_-]{43})$")


@dataclass(frozen=True)
class NewToken:
    """A freshly minted token: ``token`` is shown once; only ``salt`` and ``hash`` are stored."""

    token_id: str
    token: str
    salt: str
    hash: str


def hash_secret(salt: str, secret: str) -> str:
    return hashlib.sha256(f"{salt}:{secret}".encode()).hexdigest()


def verify_secret(salt: str, secret: str, expected_hash: str) -> bool:
    return hmac.compare_digest(hash_secret(salt, secret), expected_hash)


def mint_token() -> NewToken:
    """A new random token (256-bit secret; a fast hash is enough for secrets this long)."""
    token_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    salt = secrets.token_hex(16)
    return NewToken(token_id, f"rhb_{token_id}_{secret}", salt, hash_secret(salt, secret))


def parse_token(token: str) -> tuple[str, str] | None:
    """(token id, secret) of a well-formed token string, else None."""
    match = TOKEN_PATTERN.match(token)
    return (match.group(1), match.group(2)) if match else None


def parse_instant(text: str) -> datetime:
    """An ISO 8601 instant as stored (``...Z`` or with an offset) -> aware UTC datetime."""
    instant = datetime.fromisoformat(text)
    if instant.tzinfo is None:
        raise ValueError(f"instant {text!r} has no time zone")
    return instant.astimezone(UTC)


def format_instant(instant: datetime) -> str:
    """The stored form of an instant: UTC, milliseconds, ``Z`` (as ``clinic.service.utc_now``)."""
    return instant.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def expiry_after(now: str, lifetime_s: float) -> str:
    """The stored instant ``lifetime_s`` seconds after ``now`` (both stored forms)."""
    if not MIN_TOKEN_LIFETIME_S <= lifetime_s <= MAX_TOKEN_LIFETIME_S:
        raise ValueError(f"token lifetime must be in {MIN_TOKEN_LIFETIME_S}.."
                         f"{MAX_TOKEN_LIFETIME_S} s; got {lifetime_s}")
    return format_instant(parse_instant(now) + timedelta(seconds=lifetime_s))


def token_refusal(row: Mapping, now: str) -> str | None:
    """Why the stored token ``row`` is not valid at ``now`` (the 401 detail), or None if it is.

    ``revoked_at`` may lie in the future: a rotated token keeps working until the end of its
    grace. A token without an expiry is refused (none is written so; never trust one that is).
    """
    at = parse_instant(now)
    token_id = row["token_id"]
    if row["revoked_at"] is not None and parse_instant(row["revoked_at"]) <= at:
        successor = row.get("replaced_by")
        why = f" (rotated; its successor is token {successor})" if successor else ""
        return f"token {token_id} was revoked at {row['revoked_at']}{why}"
    if row.get("expires_at") is None or parse_instant(row["expires_at"]) <= at:
        return (f"token {token_id} expired at {row.get('expires_at')}; ask an admin for a new "
                f"one (POST /tokens/{token_id}/rotate)")
    return None


def active_tokens(rows: Iterable[Mapping], now: str) -> list[Mapping]:
    """The rows of ``rows`` that are valid at ``now``."""
    return [row for row in rows if token_refusal(row, now) is None]
