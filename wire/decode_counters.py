"""Decoding on a loop's thread: never raise, count every rejection by its reason.

One :class:`DecodeCounters` per subscribed stream; its counts are what a service publishes in
its status (``rejections``), so a bad payload is visible and never an exception in a loop.
"""

from __future__ import annotations

from typing import Any, TypeVar

from wire.errors import DecodeError

__all__ = ["DecodeCounters"]

M = TypeVar("M")


class DecodeCounters:
    """Decode without raising, counting accepted messages and rejections by reason.

    One instance per subscribed stream; safe to update from a zenoh callback thread and read
    from another (plain int/dict updates under the GIL).
    """

    __slots__ = ("accepted", "rejected", "last_error")

    def __init__(self) -> None:
        self.accepted = 0
        self.rejected: dict[str, int] = {}
        self.last_error = ""

    def try_decode(self, payload: Any, expected_type: type[M]) -> M | None:
        """The decoded message, or None (and one more rejection counted) if invalid."""
        try:
            msg = expected_type._from_wire(payload)  # type: ignore[attr-defined]
        except DecodeError as exc:
            self.reject(exc.reason, str(exc))
            return None
        self.accepted += 1
        return msg

    def reject(self, reason: str, detail: str = "") -> None:
        """Count a rejection decided elsewhere (e.g. a wrong key, an out-of-range value)."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_error = detail or reason

    @property
    def total_rejected(self) -> int:
        """Rejections of every reason."""
        return sum(self.rejected.values())

    def snapshot(self) -> dict[str, int]:
        """A copy of the rejection counts by reason."""
        return dict(self.rejected)
