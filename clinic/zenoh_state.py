"""What :class:`clinic.zenoh_bus.ZenohBus` knows of devices, trials and who is online (plain
records, shared by the bus's parts under its one lock)."""

from __future__ import annotations

from dataclasses import dataclass, field

from clinic import state_machine as sm
from wire.messages import DeviceStatus, StateFlags


#: Faults shown on a device while active (limits that act for a cycle are counters, not faults).
_FAULT_BITS = ((int(StateFlags.WATCHDOG_TRIPPED), "watchdog"), (int(StateFlags.DEVICE_FAULT), "device"))
_FAULT_NAMES = {name for _, name in _FAULT_BITS}


@dataclass
class _Device:
    online: bool = False
    status: DeviceStatus | None = None
    last_seen_ns: int | None = None
    estop_override: tuple[bool, int] | None = None  # (latched, at_ns) until a newer status
    faults: dict[str, tuple[bool, int]] = field(default_factory=dict)  # FaultEvent reason -> (active, stamp)
    # The last trial_ended (device trial no., gateway stamp): a status older than it that still
    # names that trial is out of date (statuses come at ~2 Hz, the end event at once).
    ended: tuple[int, int] | None = None
    # Liveliness history (time.monotonic()): the last loss and the statuses around it.
    last: sm.StatusSample | None = None  # latest status received
    lost_at: float | None = None
    regained_at: float | None = None
    before: sm.StatusSample | None = None  # last status before the loss
    after: sm.StatusSample | None = None  # latest status since it came back


@dataclass
class _Trial:
    device_id: str
    session_id: str
    kind: str
    device_trial_id: int | None = None
    started_ns: int | None = None  # the gateway's trial_started stamp (the learner's uid uses it)
    record_ns: int | None = None  # the same, from the start's reply (only then the stop names it)


@dataclass
class _Live:
    """Who is online, by liveliness token: gateways (devices), learners, assists (by device)."""

    learners: set[str] = field(default_factory=set)
    assists: set[str] = field(default_factory=set)
