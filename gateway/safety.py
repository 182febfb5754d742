"""Device-side safety, independent of the network (pure: time comes in as an argument).

``now_s`` is always the GATEWAY's own monotonic clock, never the device's reported time: a
device whose clock freezes or jumps must not be able to hold a force or skip a ramp (the loop
turns a frozen device clock into a fault, see ``gateway.loop``). Per cycle :meth:`Safety.step`
turns the task force (rendered locally) and the latest network assist command into the force
to apply:

1. **Watchdog** on the assist. A command is held until its *expiry*: the cycle that first saw it
   plus its own ``hold_s``, capped by ``command_timeout_s``; it goes stale at once if it answers
   a state more than ``max_state_lag`` samples old (or one from the future), or one taken more
   than ``max_state_age_s`` ago on the gateway's clock (a loop that skips cycles makes a sample
   span more than a period: counted in samples alone, a command answering a state 60 ms old
   was taken on a loaded host, docs/FAULTS.md). After expiry the
   assist's *ceiling* falls linearly from 1 to 0 over ``ramp_time_s`` — computed from absolute
   time, so a stalled loop's next cycle is already at zero: the assist is zero at most
   ``command_timeout_s + ramp_time_s`` (12 + 8 <= 20 ms, checked) after the last valid command,
   whatever the loop or the network does. Fresh commands bring the gain back up over
   ``reengage_time_s``, so a trip and its recovery are both smooth at the hand.
2. **Force-rate limit** on the assist command, on the vector (N/s). Every rate (the rate limit,
   the re-engage ramp, the task ramp after a re-arm) integrates over ``dt`` capped at
   ``max_dt_s``: after a stall the force moves by one ordinary period's worth, never by the
   stall's length. Moves toward zero by the watchdog are never slowed by it.
3. **Force limits**: the task force is clipped first (per axis, the motors' limit, and on the
   norm); the assist is limited on its norm and may only use the headroom the task force leaves
   (per axis and norm): with no assist, the applied assist is exactly zero. A norm limit, not
   only a per-axis one, so a diagonal command cannot reach √3 × the limit.
4. **E-stop**, latched (synchronously, by the loop, before any other request of its cycle) until
   :meth:`rearm`. While latched the robot renders only a safe damping ``-b · v`` clipped to
   ``estop_max_force_n`` per axis: it only takes energy out of a moving handle (zero force would
   let a heavy arm drop it) and never pushes. A re-arm restarts with assist gain 0, needs a fresh
   command, and ramps the task force back in over ``rearm_ramp_s`` (no step at the hand).
5. **Non-finite inputs** (a NaN command is refused by :meth:`set_command`; a NaN task force or
   velocity) are replaced by zero and flagged, never passed to the motors.

Flags (``wire.StateFlags`` bits) say which of these acted — and ``COMMAND_TAKEN`` marks the
cycle a fresh command started a hold, so a trial's record shows when the last valid command
came before a withdrawal; counters count cycles and trips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from wire.flags import StateFlags

_WATCHDOG = int(StateFlags.WATCHDOG_TRIPPED)
_ESTOP = int(StateFlags.ESTOP_LATCHED)
_CLIPPED = int(StateFlags.FORCE_CLIPPED)
_RATE = int(StateFlags.RATE_LIMITED)
_STALE = int(StateFlags.COMMAND_STALE)
_NO_CMD = int(StateFlags.NO_COMMAND)
_TASK_RAMP = int(StateFlags.TASK_RAMP)
_NON_FINITE = int(StateFlags.NON_FINITE)
_TAKEN = int(StateFlags.COMMAND_TAKEN)

#: The budget from the last valid command to zero assist at the hand (IEC 80601-2-78 style
#: "protective stop" reaction we hold ourselves to).
ZERO_WITHIN_S = 0.020
_RING = 256  # samples whose time is kept (> any max_state_lag worth keeping: 20 at 1 kHz)


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}={value!r} must be finite and > 0")
    return value


@dataclass(frozen=True)
class SafetyLimits:
    """Safety parameters. ``max_force_n`` is per axis (x, y, z); the rest are norms or times."""

    max_force_n: tuple[float, float, float] = (20.0, 20.0, 20.0)
    max_force_norm_n: float = 20.0
    max_assist_n: float = 15.0  # norm of the assist vector
    max_rate_n_per_s: float = 3000.0  # norm of the assist's rate of change
    # Longest a command is held; its own hold_s may shorten it. 12 ms: three 250 Hz stream
    # periods, so two lost messages in a row cost nothing, and + ramp 8 ms is the 20 ms budget.
    command_timeout_s: float = 0.012
    ramp_time_s: float = 0.008
    # After a trip (or at a trial's start) fresh commands bring the assist back in over this
    # long instead of at once: a network hiccup must not become a jolt at the patient's hand.
    # 20 ms: the full 15 N returns at 750 N/s at most (a quarter of the rate limit), and a trip
    # of a few lost messages costs half the assist it cost at 50 ms (docs/SAFETY.md, "What a
    # trip costs"): on a loaded box trips are frequent enough for that to decide a trial.
    reengage_time_s: float = 0.020
    max_dt_s: float = 0.002  # the longest step any rate integrates over (stalls)
    max_state_lag: int = 20
    # The same bound in time (20 samples at 1 kHz), on the gateway's clock: when each sample was
    # taken is known here, so no clock is shared with the assist's machine.
    max_state_age_s: float = 0.020
    estop_damping_n_s_m: float = 5.0
    estop_max_force_n: float = 3.0
    rearm_ramp_s: float = 0.5  # task force ramps back in over this long after a re-arm

    def __post_init__(self) -> None:
        axes = tuple(float(v) for v in self.max_force_n)
        if len(axes) != 3 or not all(math.isfinite(v) and v > 0 for v in axes):
            raise ValueError(f"max_force_n={self.max_force_n!r} must be 3 finite values > 0")
        object.__setattr__(self, "max_force_n", axes)
        for name in ("max_force_norm_n", "max_assist_n", "max_rate_n_per_s", "command_timeout_s",
                     "ramp_time_s", "max_dt_s", "rearm_ramp_s", "max_state_age_s"):  # fmt: skip
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        if not (math.isfinite(self.reengage_time_s) and self.reengage_time_s >= 0):
            raise ValueError(f"reengage_time_s={self.reengage_time_s} must be finite and >= 0")
        if self.command_timeout_s + self.ramp_time_s > ZERO_WITHIN_S + 1e-12:
            raise ValueError(
                f"command_timeout_s + ramp_time_s = "
                f"{self.command_timeout_s + self.ramp_time_s:.4f} s exceeds the 20 ms budget"
            )
        if isinstance(self.max_state_lag, bool) or not isinstance(self.max_state_lag, int) \
                or self.max_state_lag < 1:  # fmt: skip
            raise ValueError(f"max_state_lag={self.max_state_lag!r} must be an int >= 1")
        for name in ("estop_damping_n_s_m", "estop_max_force_n"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} must be finite and >= 0")


class SafetyOutput:
    """Preallocated result of one :meth:`Safety.step` (lists of 3 floats, reused)."""

    __slots__ = ("applied_force_n", "assist_force_n", "flags")

    def __init__(self) -> None:
        self.applied_force_n = [0.0, 0.0, 0.0]
        self.assist_force_n = [0.0, 0.0, 0.0]
        self.flags = 0


def _finite3(v) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


class Safety:
    """Watchdog, rate and force limits, latched e-stop. One instance per device, owned by the
    loop thread; other threads only ever call :meth:`request_estop`."""

    def __init__(self, limits: SafetyLimits | None = None) -> None:
        self.limits = limits or SafetyLimits()
        self.out = SafetyOutput()
        self._cmd_force = (0.0, 0.0, 0.0)
        self._cmd_state_seq = 0
        self._cmd_expiry_s: float | None = None  # None: no command since the trial started
        self._pending: tuple | None = None  # (force, state_seq, expiry) offered, not yet taken
        self._limited = [0.0, 0.0, 0.0]  # rate-limited assist command
        self._gain = 0.0
        self._task_scale = 1.0
        self._last_time_s: float | None = None
        # when each of the last _RING samples was taken (gateway clock), by state_seq % _RING
        self._ring_seq = [-1] * _RING
        self._ring_t = [0.0] * _RING
        self._was_fresh = False
        self.estop_latched = False
        self.estop_reason = ""
        self._estop_request: str | None = None
        # counters
        self.watchdog_trips = 0
        self.stale_cycles = 0
        self.clip_cycles = 0
        self.rate_cycles = 0
        self.estops = 0
        self.invalid_commands = 0
        self.non_finite_cycles = 0

    # -- inputs ---------------------------------------------------------------------------
    def set_command(self, force_n, state_seq: int, hold_s: float, now_s: float) -> bool:
        """A new command, first seen by the cycle at ``now_s``, answering state ``state_seq``;
        held for ``hold_s`` at most (capped by ``command_timeout_s``). The next :meth:`step`
        takes it only if that state is recent (``max_state_lag``): a stale command never
        refreshes the watchdog. False (and counted) if it is not finite."""
        if not (_finite3(force_n) and math.isfinite(hold_s) and hold_s > 0):
            self.invalid_commands += 1
            return False
        self._pending = ((float(force_n[0]), float(force_n[1]), float(force_n[2])), state_seq,
                         now_s + min(hold_s, self.limits.command_timeout_s))  # fmt: skip
        return True

    def clear_command(self) -> None:
        """Forget the last command (new trial): assist needs a fresh one."""
        self._cmd_expiry_s = None
        self._pending = None
        self._was_fresh = False

    def request_estop(self, reason: str) -> None:
        """Ask for the e-stop (any thread); the loop latches it before anything else it does."""
        self._estop_request = reason or "estop"

    @property
    def estop_pending(self) -> bool:
        """True once an e-stop was requested, latched or not yet."""
        return self.estop_latched or self._estop_request is not None

    def latch_requested(self) -> bool:
        """Latch a requested e-stop now (loop thread); True if one was latched by this call."""
        reason = self._estop_request
        if reason is None:
            return False
        self._estop_request = None
        if not self.estop_latched:
            self.estops += 1
        self.estop_latched, self.estop_reason = True, reason
        return True

    def rearm(self) -> bool:
        """Clear a latched e-stop; False if none was latched. Assist restarts from zero with a
        fresh command; the task force ramps back in over ``rearm_ramp_s``."""
        self.latch_requested()
        if not self.estop_latched:
            return False
        self.estop_latched = False
        self.estop_reason = ""
        self._gain = 0.0
        self._limited[:] = (0.0, 0.0, 0.0)
        self._task_scale = 0.0
        self.clear_command()
        return True

    # -- the cycle ------------------------------------------------------------------------
    def step(self, now_s: float, state_seq: int, task_force_n, velocity_m_s,
             assist_enabled: bool) -> SafetyOutput:  # fmt: skip
        """Safe applied and assist force for this cycle at gateway time ``now_s`` (see module
        doc). Never raises."""
        lim, out = self.limits, self.out
        last = self._last_time_s
        dt_raw = 0.0 if last is None or now_s < last else now_s - last
        dt = dt_raw if dt_raw < lim.max_dt_s else lim.max_dt_s
        self._last_time_s = now_s
        ring = state_seq % _RING
        self._ring_seq[ring] = state_seq
        self._ring_t[ring] = now_s
        if self._estop_request is not None:
            self.latch_requested()
        if self.estop_latched:
            self._pending = None
            return self._estop_output(velocity_m_s)

        flags = 0
        task = self._safe_task(task_force_n, dt)
        if self._task_scale < 1.0:
            flags |= _TASK_RAMP
        if task is None:
            task, flags = [0.0, 0.0, 0.0], flags | _NON_FINITE
            self.non_finite_cycles += 1
        flags |= self._clip_task(task)

        ceiling, fresh, flags = self._watchdog(now_s, state_seq, assist_enabled, dt_raw, flags)
        step_up = 1.0 if lim.reengage_time_s == 0 else self._gain + dt / lim.reengage_time_s
        self._gain = min(step_up, ceiling, 1.0)

        target = self._cmd_force if self._cmd_expiry_s is not None else (0.0, 0.0, 0.0)
        flags |= self._rate_limit(target, dt)
        gain, limited = self._gain, self._limited
        assist = [gain * limited[0], gain * limited[1], gain * limited[2]]
        flags |= self._headroom(task, assist)
        ax, ay, az = assist
        tx, ty, tz = task
        out.assist_force_n[:] = assist
        applied = out.applied_force_n
        applied[0], applied[1], applied[2] = tx + ax, ty + ay, tz + az
        if flags & _CLIPPED:
            self.clip_cycles += 1
        if flags & _RATE:
            self.rate_cycles += 1
        out.flags = flags
        return out

    # -- the parts of a cycle -------------------------------------------------------------
    def _estop_output(self, velocity_m_s) -> SafetyOutput:
        lim, out = self.limits, self.out
        b, fmax = lim.estop_damping_n_s_m, lim.estop_max_force_n
        flags = _ESTOP
        for i in range(3):
            v = velocity_m_s[i]
            if not math.isfinite(v):
                v, flags = 0.0, flags | _NON_FINITE
            f = -b * v
            out.applied_force_n[i] = fmax if f > fmax else (-fmax if f < -fmax else f)
            out.assist_force_n[i] = 0.0
        self._gain = 0.0
        self._limited[:] = (0.0, 0.0, 0.0)
        self._task_scale = 0.0
        self._was_fresh = False
        out.flags = flags
        return out

    def _safe_task(self, task_force_n, dt: float) -> list[float] | None:
        """The task force scaled by the re-arm ramp; None if it is not finite."""
        if not _finite3(task_force_n):
            return None
        if self._task_scale >= 1.0:  # the usual case: k = 1 would change nothing
            return [float(task_force_n[0]), float(task_force_n[1]), float(task_force_n[2])]
        self._task_scale = k = min(1.0, self._task_scale + dt / self.limits.rearm_ramp_s)
        return [k * float(task_force_n[0]), k * float(task_force_n[1]), k * float(task_force_n[2])]

    def _clip_task(self, task: list[float]) -> int:
        """Clip the task force in place, per axis then on the norm; the flags it raised."""
        lim, flags = self.limits, 0
        for i, fmax in enumerate(lim.max_force_n):
            f = task[i]
            if f > fmax:
                task[i], flags = fmax, _CLIPPED
            elif f < -fmax:
                task[i], flags = -fmax, _CLIPPED
        norm = math.hypot(task[0], task[1], task[2])  # hypot: no overflow on huge inputs
        if norm > lim.max_force_norm_n:
            k = lim.max_force_norm_n / norm
            task[0], task[1], task[2] = task[0] * k, task[1] * k, task[2] * k
            flags = _CLIPPED
        return flags

    def _watchdog(self, now_s: float, state_seq: int, assist_enabled: bool, dt_raw: float,
                  flags: int) -> tuple[float, bool, int]:  # fmt: skip
        """(gain ceiling, fresh, flags) for this cycle."""
        lim = self.limits
        expiry = self._cmd_expiry_s
        if not assist_enabled:
            # No assistance in this trial (or no trial): whatever was applied ramps out.
            self._was_fresh = False
            return max(0.0, self._gain - dt_raw / lim.ramp_time_s), False, flags
        pending = self._pending
        if pending is not None:
            self._pending = None
            lag = state_seq - pending[1]
            if 0 <= lag <= lim.max_state_lag and not self._state_too_old(pending[1], now_s):
                self._cmd_force, self._cmd_state_seq, self._cmd_expiry_s = pending
                expiry = self._cmd_expiry_s
                flags |= _TAKEN  # the record shows when each hold started (fault analysis)
            else:  # answers a state too old (or from the future): refused, the hold runs on
                flags |= _STALE
                self.stale_cycles += 1
        if expiry is None:
            return 0.0, False, flags | _NO_CMD
        if expiry > now_s and (state_seq - self._cmd_state_seq > lim.max_state_lag
                               or self._state_too_old(self._cmd_state_seq, now_s)):  # fmt: skip
            expiry = self._cmd_expiry_s = now_s  # the held command went stale: expired now
            flags |= _STALE
        fresh = now_s <= expiry
        if fresh:
            self._was_fresh = True
            return 1.0, True, flags
        if self._was_fresh:
            self.watchdog_trips += 1
            self._was_fresh = False
        ceiling = 1.0 - (now_s - expiry) / lim.ramp_time_s
        return (ceiling if ceiling > 0.0 else 0.0), False, flags | _WATCHDOG

    def _state_too_old(self, seq: int, now_s: float) -> bool:
        """True if sample ``seq`` was taken more than ``max_state_age_s`` before ``now_s`` (a
        sample this object never stepped is judged by ``max_state_lag`` alone)."""
        ring = seq % _RING
        return self._ring_seq[ring] == seq and now_s - self._ring_t[ring] > self.limits.max_state_age_s

    def _rate_limit(self, target, dt: float) -> int:
        """Move the limited command toward ``target`` (norm-clipped) by at most rate·dt."""
        lim, limited = self.limits, self._limited
        flags = 0
        wx, wy, wz = target  # scalars, not 3-lists: this runs every cycle
        norm = math.hypot(wx, wy, wz)
        if norm > lim.max_assist_n:
            k = lim.max_assist_n / norm  # 0 for an infinite norm: such a command asks for nothing
            wx, wy, wz = wx * k, wy * k, wz * k
            flags = _CLIPPED
        lx, ly, lz = limited
        dx, dy, dz = wx - lx, wy - ly, wz - lz
        size = math.hypot(dx, dy, dz)
        step_max = lim.max_rate_n_per_s * dt
        if size > step_max:
            k = step_max / size
            dx, dy, dz = dx * k, dy * k, dz * k
            flags |= _RATE
        limited[0], limited[1], limited[2] = lx + dx, ly + dy, lz + dz
        return flags

    def _headroom(self, task: list[float], assist: list[float]) -> int:
        """Shrink ``assist`` in place so task + assist is inside the per-axis and norm limits
        (the task force, already inside them, keeps its share)."""
        lim, flags = self.limits, 0
        tx, ty, tz = task
        ax, ay, az = assist
        mx, my, mz = lim.max_force_n
        if tx + ax > mx:
            ax, flags = mx - tx, _CLIPPED
        elif tx + ax < -mx:
            ax, flags = -mx - tx, _CLIPPED
        if ty + ay > my:
            ay, flags = my - ty, _CLIPPED
        elif ty + ay < -my:
            ay, flags = -my - ty, _CLIPPED
        if tz + az > mz:
            az, flags = mz - tz, _CLIPPED
        elif tz + az < -mz:
            az, flags = -mz - tz, _CLIPPED
        # x * x: the correctly rounded square, without a call to pow per term
        t2 = tx * tx + ty * ty + tz * tz
        ta = tx * ax + ty * ay + tz * az
        a2 = ax * ax + ay * ay + az * az
        f2 = lim.max_force_norm_n ** 2
        if a2 > 0.0 and t2 + 2 * ta + a2 > f2:
            # the largest s in [0, 1] with |task + s·assist| = max_force_norm_n (|task| <= it)
            s = (-ta + math.sqrt(max(0.0, ta * ta - a2 * (t2 - f2)))) / a2
            s = min(1.0, max(0.0, s * (1.0 - 1e-12)))
            ax, ay, az = ax * s, ay * s, az * s
            flags = _CLIPPED
        assist[0], assist[1], assist[2] = ax, ay, az
        return flags
