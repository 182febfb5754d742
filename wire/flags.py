"""The flag bits that travel in HapticState.flags and ForceCommand.flags (pure, no I/O)."""

from __future__ import annotations

from enum import IntFlag

__all__ = ["CommandFlags", "StateFlags"]


class StateFlags(IntFlag):
    """Bits of ``HapticState.flags``: what the device-side safety and session are doing."""

    NONE = 0
    WATCHDOG_TRIPPED = 1 << 0  # assist commands stopped or went stale: assist ramped to zero
    ESTOP_LATCHED = 1 << 1  # e-stop latched: robot force is safe damping only until re-armed
    FORCE_CLIPPED = 1 << 2  # a per-axis force limit acted this cycle
    RATE_LIMITED = 1 << 3  # the force-rate limit acted this cycle
    TRIAL_ACTIVE = 1 << 4  # a trial is running (trial_id > 0)
    ASSIST_ENABLED = 1 << 5  # network assist is added to the task force in this trial
    COMMAND_STALE = 1 << 6  # the latest command is too old (by state_seq or stamp)
    NO_COMMAND = 1 << 7  # no command received since the trial (or the gateway) started
    LATE_CYCLE = 1 << 8  # this cycle started later than its deadline + tolerance
    DEVICE_FAULT = 1 << 9  # the device reported a fault or stopped answering
    REPRODUCTION = 1 << 10  # trial phase is 'reproduction' (clear: 'demonstration')
    TASK_RAMP = 1 << 11  # the task force is ramping back in after a re-arm
    COMMAND_REFUSED = 1 << 12  # a command for another device, trial or sender was refused
    NON_FINITE = 1 << 13  # a non-finite force input was replaced by zero this cycle
    COMMAND_TAKEN = 1 << 14  # a fresh command was taken this cycle: the watchdog's hold restarts


class CommandFlags(IntFlag):
    """Bits of ``ForceCommand.flags``: why the assist commands what it commands."""

    NONE = 0
    NO_MODEL = 1 << 0  # no valid model: zero assistance
    NO_SESSION = 1 << 1  # no trial running: zero assistance
    BAD_INPUT = 1 << 2  # the state it answers was invalid: zero assistance
    SATURATED = 1 << 3  # the assist force was saturated to the force limit
    MODEL_EXTRAPOLATING = 1 << 4  # (h, t) far from every component of the model
    GAIN_CLAMPED = 1 << 5  # an adaptive gain hit its bound
    MODEL_SWAPPED = 1 << 6  # a new model version took effect at this cycle
    ASSIST_DISABLED = 1 << 7  # the session says no assistance (demonstration / control trial)
