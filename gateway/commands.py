"""The command mailbox between zenoh's callback thread and the 1 kHz loop (pure)."""

from __future__ import annotations

import threading

from wire.messages import ForceCommand


class CommandSlot:
    """Latest-wins mailbox for ForceCommands: the zenoh callback offers, the loop takes.

    One sender is *active* at a time (``ForceCommand.sender``, random per assist instance):
    its commands pass in ``seq`` order. Another sender's newest command waits in ``candidate``
    and is adopted only once the active sender has been silent for ``takeover_s`` of the
    gateway's clock — far longer than the watchdog's 20 ms, so by then the assist is already
    zero and a restarted assist takes over smoothly, while a second publisher can never
    interleave with a live one (who may publish at all is the router's ACL's business).
    """

    __slots__ = ("latest", "candidate", "active_sender", "takeover_s", "generation", "taken",
                 "received", "superseded", "out_of_order", "foreign", "_active_seen_s",
                 "_lock")  # fmt: skip

    def __init__(self, takeover_s: float = 0.5) -> None:
        self.latest: ForceCommand | None = None
        self.candidate: ForceCommand | None = None
        self.active_sender: int | None = None
        self.takeover_s = takeover_s
        self.generation = 0
        self.taken = 0
        self.received = 0
        self.superseded = 0
        self.out_of_order = 0
        self.foreign = 0
        self._active_seen_s: float | None = None
        self._lock = threading.Lock()

    def offer(self, cmd: ForceCommand) -> None:
        """Store ``cmd`` (zenoh thread): newest of the active sender, or a candidate."""
        with self._lock:
            if self.active_sender is None:
                self.active_sender = cmd.sender
            if cmd.sender != self.active_sender:
                self.foreign += 1
                self.candidate = cmd
                return
            held = self.latest
            if held is not None and cmd.seq <= held.seq:
                self.out_of_order += 1
                return
            if self.generation != self.taken:
                self.superseded += 1
            self.received += 1
            self.latest = cmd
            self.generation += 1

    def take(self, now_s: float) -> ForceCommand | None:
        """The newest command not yet taken at gateway time ``now_s``, or None (loop thread);
        a waiting candidate's sender takes over once the active one is silent long enough."""
        # Most cycles have nothing new: peek without the lock. Under the GIL each attribute
        # read is atomic, and offer() bumps ``generation`` only after storing the command, so
        # a command missed here is taken by the next cycle's peek, never half-seen.
        if self.generation == self.taken and self.candidate is None:
            return None
        with self._lock:
            if self.generation != self.taken:
                self.taken = self.generation
                self._active_seen_s = now_s
                return self.latest
            cand, seen = self.candidate, self._active_seen_s
            if cand is None or (seen is not None and now_s - seen <= self.takeover_s):
                return None
            self.active_sender, self.latest, self.candidate = cand.sender, cand, None
            self.received += 1
            self.generation += 1
            self.taken = self.generation
            self._active_seen_s = now_s
            return cand
