"""When a state reaches the assist too late to answer: pure (no I/O, standard library only)."""

from __future__ import annotations

__all__ = ["ArrivalDelay"]


class ArrivalDelay:
    """Tells a state that reaches us late, without trusting the device's clock to match ours.

    ``offset = arrival − stamp`` (our wall clock against the gateway's, in ns) is the clocks'
    difference plus the delay the state met; its running minimum is the reference of an
    undelayed state, which may rise by ``drift`` s per s (clock drift). A state whose offset
    exceeds the reference by more than ``max_delay_s`` is late. A backlog drains within a few
    ms once late states are skipped, so a long unbroken run of late states means the gateway's
    clock stepped back (or a new gateway): the reference restarts then. (Device time is not
    used: the simulator's time falls behind the wall clock whenever its loop runs late.)
    """

    __slots__ = ("max_delay_ns", "drift", "max_run", "_ref", "_last_arrival", "_run")

    def __init__(self, max_delay_s: float, drift: float = 1e-3, max_run: int = 500) -> None:
        self.max_delay_ns, self.drift, self.max_run = max_delay_s * 1e9, drift, max_run
        self._ref: float | None = None
        self._last_arrival = 0
        self._run = 0

    def late(self, stamp_ns: int, arrival_ns: int) -> bool:
        """True if this state (sent at ``stamp_ns``, here at ``arrival_ns``) is too late to answer."""
        offset = arrival_ns - stamp_ns
        ref = self._ref
        if ref is None or self._run >= self.max_run:
            ref, self._run = offset, 0
        else:
            ref = min(offset, ref + self.drift * (arrival_ns - self._last_arrival))
        self._ref, self._last_arrival = ref, arrival_ns
        if offset - ref > self.max_delay_ns:
            self._run += 1
            return True
        self._run = 0
        return False
