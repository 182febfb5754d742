"""Stream tickets: how a browser's ``EventSource`` opens a telemetry stream without a bearer token
in its URL (pure: the time comes in as an argument, the secret from an injected source).

``EventSource`` cannot send an ``Authorization`` header, and the bearer token must never sit in
a URL: URLs land in access logs, proxy logs and browser history, and the token lives a whole
shift and can do everything its role can. So the page, holding the token, first asks
``POST /devices/{id}/telemetry/tickets`` (bearer auth, audited) for a ticket and opens
``GET /devices/{id}/telemetry?ticket=...``. A ticket

* opens **one** stream (redeemed on first use; a second use is refused),
* of **one** device (the one it was issued for),
* within ``lifetime_s`` (30 s by default: long enough to open a connection, far too short to
  be worth reading out of a log), and
* for the token that asked, whose validity is checked again when the stream opens (a revoked
  token's unused tickets are worthless) and whose per-token stream bound applies.

A logged ticket URL is therefore dead by the time anyone reads the log. Only the SHA-256 of a
ticket is held, in memory: a restart voids every outstanding ticket, which costs a page one
reconnection. A token holds at most ``per_token`` unused tickets (the oldest is dropped), so
the store is bounded by the number of tokens.
"""

from __future__ import annotations

import hashlib
import re
import secrets
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["StreamTickets", "TicketRefused", "IssuedTicket", "TicketGrant", "TICKET_PATTERN",
           "DEFAULT_TICKET_LIFETIME_S"]

DEFAULT_TICKET_LIFETIME_S = 30.0
#: ``rst_<43 urlsafe chars>`` (256-bit secret): never mistaken for a ``rhb_`` bearer token.
TICKET_PATTERN = re.compile(r"^rst_[A-Za-z0-9_-]{43}$")


class TicketRefused(ValueError):
    """A ticket cannot open this stream; ``reason`` says why (the 401 detail)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class IssuedTicket:
    """A ticket as handed to its token's holder: ``ticket`` is the secret, shown once."""

    ticket: str
    device_id: str
    expires_in_s: float


@dataclass(frozen=True)
class TicketGrant:
    """What a redeemed ticket proves: the token that asked for it, for this device."""

    token_id: str
    device_id: str
    ticket_id: str  # the first 12 hex digits of the ticket's hash: safe to audit


@dataclass
class _Entry:
    token_id: str
    device_id: str
    expires_s: float


def _digest(ticket: str) -> str:
    return hashlib.sha256(ticket.encode()).hexdigest()


class StreamTickets:
    """Single-use, short-lived, device-bound tickets for telemetry streams (thread-safe)."""

    def __init__(self, lifetime_s: float = DEFAULT_TICKET_LIFETIME_S, per_token: int = 8, *,
                 new_secret: Callable[[], str] = lambda: secrets.token_urlsafe(32)) -> None:
        if not 1.0 <= lifetime_s <= 300.0:
            raise ValueError(f"lifetime_s must be in 1..300 s; got {lifetime_s}")
        if per_token < 1:
            raise ValueError(f"per_token must be at least 1; got {per_token}")
        self.lifetime_s, self.per_token = float(lifetime_s), per_token
        self._new_secret = new_secret
        self._entries: OrderedDict[str, _Entry] = OrderedDict()  # digest -> entry, oldest first
        self._lock = threading.Lock()

    def issue(self, token_id: str, device_id: str, now_s: float) -> IssuedTicket:
        """A new ticket for ``token_id`` to open one stream of ``device_id`` before
        ``now_s + lifetime_s``; the token's oldest unused ticket goes if it holds too many."""
        ticket = f"rst_{self._new_secret()}"
        if not TICKET_PATTERN.match(ticket):
            raise ValueError("the secret source must give 43 urlsafe characters")
        with self._lock:
            self._purge(now_s)
            held = [d for d, e in self._entries.items() if e.token_id == token_id]
            for digest in held[:max(0, len(held) - self.per_token + 1)]:
                del self._entries[digest]
            self._entries[_digest(ticket)] = _Entry(token_id, device_id, now_s + self.lifetime_s)
        return IssuedTicket(ticket, device_id, self.lifetime_s)

    def redeem(self, ticket: str, device_id: str, now_s: float) -> TicketGrant:
        """Use ``ticket`` (once) to open a stream of ``device_id``; raises :class:`TicketRefused`."""
        if not TICKET_PATTERN.match(ticket):
            raise TicketRefused("malformed stream ticket (expected rst_ and 43 characters; "
                                "get one with POST /devices/{device_id}/telemetry/tickets)")
        digest = _digest(ticket)
        with self._lock:
            self._purge(now_s)
            entry = self._entries.pop(digest, None)
        if entry is None:
            raise TicketRefused("unknown, expired or already used stream ticket (a ticket opens "
                                f"one stream within {self.lifetime_s:g} s of being issued)")
        if entry.device_id != device_id:
            raise TicketRefused(f"this stream ticket is for device {entry.device_id!r}, not "
                                f"{device_id!r}")
        return TicketGrant(entry.token_id, device_id, digest[:12])

    def outstanding(self, token_id: str | None = None) -> int:
        """Unused tickets held (by ``token_id``, or by everyone); expired ones may still count
        until the next issue or redeem."""
        with self._lock:
            return sum(1 for e in self._entries.values() if token_id in (None, e.token_id))

    def _purge(self, now_s: float) -> None:
        for digest in [d for d, e in self._entries.items() if e.expires_s <= now_s]:
            del self._entries[digest]
