"""The 1 kHz schedule (pure: clocks and sleep are injected).

* :class:`DeadlineSchedule` — absolute deadlines (``next += period``; never ``sleep(period)``),
  late cycles (start > deadline + tolerance), resynchronisation after a long stall.
* :class:`CycleStats` — rate, period jitter and worst lateness over a status window.
* :func:`run_loop` / :func:`run_guarded` — a core's ``cycle`` on those deadlines; the guarded
  run zeroes the force whatever ends it.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable


class DeadlineSchedule:
    """Absolute-deadline scheduling of a periodic loop (times in s, any monotonic clock)."""

    def __init__(self, period_s: float, start_s: float, late_tolerance_s: float = 0.0005,
                 max_behind_s: float = 0.005) -> None:  # fmt: skip
        if not period_s > 0:
            raise ValueError(f"period_s={period_s} must be > 0")
        self.period_s = period_s
        self.next_s = start_s
        self.late_tolerance_s = late_tolerance_s
        self.max_behind_s = max_behind_s
        self.late_cycles = 0
        self.skipped_cycles = 0

    def wait_s(self, now_s: float) -> float:
        """Seconds until the next deadline (<= 0: due now)."""
        return self.next_s - now_s

    def begin(self, now_s: float) -> float:
        """Start the due cycle at ``now_s``; returns its lateness (s) and advances the deadline."""
        lateness = now_s - self.next_s
        if lateness > self.late_tolerance_s:
            self.late_cycles += 1
        self.next_s += self.period_s
        if now_s - self.next_s > self.max_behind_s:
            # A stall: do not fire a burst of catch-up cycles (the assist could not answer them,
            # its commands would go stale and trip the watchdog); resynchronise. Bursts are
            # bounded to max_behind_s (5 cycles at 1 kHz); skipped deadlines are counted.
            missed = int((now_s - self.next_s) / self.period_s)
            self.skipped_cycles += missed
            self.next_s += missed * self.period_s
        return lateness


class CycleStats:
    """Rate, period jitter (std) and worst lateness over a window; ``window()`` resets it."""

    def __init__(self) -> None:
        self.cycles = 0
        self._reset(None)

    def _reset(self, now_s: float | None) -> None:
        self._n = 0
        self._sum = 0.0
        self._sumsq = 0.0
        self._max_late = 0.0
        self._window_start = now_s
        self._last_start: float | None = None if now_s is None else self._last_start

    def record(self, start_s: float, lateness_s: float) -> None:
        """One cycle started at ``start_s`` with ``lateness_s``."""
        self.cycles += 1
        if self._window_start is None:
            self._window_start = start_s
        if self._last_start is not None:
            period = start_s - self._last_start
            self._n += 1
            self._sum += period
            self._sumsq += period * period
        self._last_start = start_s
        if lateness_s > self._max_late:
            self._max_late = lateness_s

    def window(self, now_s: float) -> dict[str, float]:
        """Figures since the previous call: rate_hz, period_jitter_us, max_lateness_us."""
        span = now_s - (self._window_start if self._window_start is not None else now_s)
        n = self._n
        mean = self._sum / n if n else 0.0
        var = max(0.0, self._sumsq / n - mean * mean) if n else 0.0
        figures = {
            "loop_rate_hz": n / span if span > 0 else 0.0,
            "period_jitter_us": math.sqrt(var) * 1e6,
            "max_lateness_us": self._max_late * 1e6,
        }
        self._reset(now_s)
        return figures


def run_loop(core, schedule: DeadlineSchedule, stats: CycleStats,
             should_stop: Callable[[], bool], clock: Callable[[], float] = time.perf_counter,
             sleep: Callable[[float], Any] = time.sleep) -> None:  # fmt: skip
    """Run ``core.cycle`` on ``schedule``'s absolute deadlines until ``should_stop()``."""
    while not should_stop():
        wait = schedule.wait_s(clock())
        if wait > 0:
            sleep(wait)
        start = clock()
        lateness = schedule.begin(start)
        stats.record(start, lateness)
        core.cycle(start, late=lateness > schedule.late_tolerance_s)


def run_guarded(core, schedule: DeadlineSchedule, stats: CycleStats,
                should_stop: Callable[[], bool], clock: Callable[[], float] = time.perf_counter,
                sleep: Callable[[float], Any] = time.sleep) -> None:  # fmt: skip
    """:func:`run_loop`, and whatever ends it — a stop, or an exception that would otherwise
    leave the device holding its last force — the force is zeroed and sent; an exception then
    propagates, so the process exits non-zero and its supervisor restarts it."""
    try:
        run_loop(core, schedule, stats, should_stop, clock, sleep)
    except BaseException:
        core.zero_force()
        raise
    core.zero_force()
