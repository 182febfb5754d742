"""The path from the assist to the hand, offline (issue 14): the gateway's safety and a lossy link.

Live, a command reaches the hand through the gateway (``gateway.loop.GatewayCore.cycle``): it
is offered to :class:`gateway.safety.Safety` (``set_command(force, state_seq, hold_s, now)``)
by the first cycle after it arrives, and that cycle's ``Safety.step`` holds it for ``hold_s``
(capped by the watchdog's timeout), ramps the assist out when no fresh command follows, and
back in over ``reengage_time_s`` when one does. Under load the link loses (or delays past the
hold) whole runs of messages, and each run longer than the hold costs a trip: the assist near
zero for a while, then the re-engage ramp. ``rehab.law_study`` without this path hands the
command straight to the hand; with it, its trials pay what live trials pay.

:class:`LinkLoss` is the seeded loss model: outages arriving as a Poisson process of
``outages_per_s``, each lasting a length drawn uniformly from ``outage_ms``; every message (a
state batch to the assist, a command to the gateway) sent during one is lost. :class:`HandPath`
is the gateway's side of one trial, on the simulated clock (one cycle per device sample).

Pure: no clock, no I/O (the random draws come from the seed).
"""

from __future__ import annotations

import bisect
import collections
import math
from dataclasses import dataclass

import numpy as np

from gateway.safety import Safety, SafetyLimits

__all__ = ["HandPath", "LinkLoss", "NO_LOSS"]


@dataclass(frozen=True)
class LinkLoss:
    """Outages of the assist's link: ``outages_per_s`` (Poisson), each ``outage_ms`` (lo, hi) long."""

    outages_per_s: float = 0.0
    outage_ms: tuple[float, float] = (12.0, 40.0)
    seed: int = 0

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.outage_ms)
        if not (math.isfinite(self.outages_per_s) and self.outages_per_s >= 0):
            raise ValueError(f"outages_per_s={self.outages_per_s!r} must be finite and >= 0")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"outage_ms={self.outage_ms!r} must be 0 < lo <= hi")
        object.__setattr__(self, "outage_ms", (lo, hi))

    def outages(self, duration_s: float, trial_seed: int) -> list[tuple[float, float]]:
        """The (start, end) times (s) of the outages in a trial of ``duration_s``, the same for
        every law run on ``trial_seed`` (the adaptive and fixed trials of one seed meet the same
        link)."""
        if self.outages_per_s == 0:
            return []
        rng = np.random.default_rng([self.seed, trial_seed])
        out, t = [], 0.0
        lo, hi = self.outage_ms
        while True:
            t += rng.exponential(1.0 / self.outages_per_s)
            if t >= duration_s:
                return out
            length = rng.uniform(lo, hi) / 1e3
            out.append((t, t + length))
            t += length  # outages do not overlap: the next one arrives after this one ends


NO_LOSS = LinkLoss()


class HandPath:
    """One trial's gateway side: commands arrive ``delay`` stream periods after the state batch
    they answer, are offered to a real :class:`Safety` (its ``limits``, default
    ``SafetyLimits()``) as the gateway's loop offers them, and the safety layer's assist is what
    reaches the hand; messages sent during an outage are lost.

    Per device cycle ``seq`` (1, 2, …) at gateway time ``now_s``: :meth:`cycle` first, then, at a
    batch's last sample, :meth:`state_arrives` (does the batch reach the assist?) and, if it
    does, :meth:`send` with the command that answers it.
    """

    def __init__(self, limits: SafetyLimits | None = None, outages: list[tuple[float, float]] | None = None,
                 hold_s: float = 0.012, batch: int = 4, delay: int = 1, rate_hz: float = 1000.0) -> None:  # fmt: skip
        self.safety = Safety(limits)
        self.hold_s, self.batch, self.delay, self.rate_hz = hold_s, batch, delay, rate_hz
        self._starts = [a for a, _ in outages or ()]
        self._ends = [b for _, b in outages or ()]
        self._in_flight: collections.deque = collections.deque()  # (arrival seq, force, state seq)
        self.states_lost = 0
        self.commands_lost = 0

    def lost(self, now_s: float) -> bool:
        """True if a message sent at ``now_s`` falls in an outage."""
        i = bisect.bisect_right(self._starts, now_s) - 1
        return i >= 0 and now_s < self._ends[i]

    def cycle(self, seq: int, now_s: float, task_force_n, velocity_m_s, assist_on: bool):
        """The commands arriving by this cycle offered to safety, then its step: the
        ``SafetyOutput`` (applied force = task + assist, both limited)."""
        flight = self._in_flight
        while flight and flight[0][0] <= seq:
            _, force, state_seq = flight.popleft()
            if self.lost(now_s):
                self.commands_lost += 1
            else:
                self.safety.set_command(force, state_seq, self.hold_s, now_s)
        return self.safety.step(now_s, seq, task_force_n, velocity_m_s, assist_on)

    def state_arrives(self, now_s: float) -> bool:
        """Whether the state batch published at ``now_s`` reaches the assist."""
        if self.lost(now_s):
            self.states_lost += 1
            return False
        return True

    def send(self, seq: int, force_n) -> None:
        """The command answering the batch whose last sample is ``seq``: it arrives ``delay``
        stream periods later."""
        self._in_flight.append((seq + self.delay * self.batch, tuple(float(f) for f in force_n), seq))

    @property
    def watchdog_trips(self) -> int:
        return self.safety.watchdog_trips
