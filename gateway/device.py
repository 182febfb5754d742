"""The device seam: a ``HapticDevice`` protocol with the MuJoCo stand-in and the UDP bridge behind it.

Each 1 ms cycle the gateway does ``reading = device.read()``, ``device.apply_force(total)``,
``device.step()``; on a fault and at shutdown ``device.zero_force()``. ``step`` advances the simulator by 1 ms; on a real device it sends the frame
(the device's own clock advances by itself).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from gateway.errors import DeviceFault


@dataclass(frozen=True, slots=True)
class DeviceReading:
    """One device sample; vectors are (3,) float arrays (x, y, z), SI units.

    ``force_n`` is the force the hand applies to the robot; ``applied_force_n`` the robot force
    actually applied (after the device's own clipping).
    """

    time_s: float
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    force_n: np.ndarray
    applied_force_n: np.ndarray


@runtime_checkable
class HapticDevice(Protocol):
    """What the gateway needs from a device (``simulator.device.SimulatedHD2`` fits it)."""

    def read(self) -> Any:
        """The current sample (a DeviceReading or anything with the same attributes)."""

    def apply_force(self, force_n) -> None:
        """Total robot force (3,) N to hold from now on."""

    def step(self) -> None:
        """Advance one cycle (simulator: 1 ms of physics; real device: send the frame)."""

    def zero_force(self) -> None:
        """Command zero force now and make it take effect at once (a real device: send the
        zero frame immediately). Called on every fault and at shutdown; never raises."""


class SimDevice:
    """The MuJoCo stand-in (``simulator.device.SimulatedHD2``) with tasks and people by name.

    ``reset(task, person, impairment, fatigue, seed)`` starts a trial; physics divergence is
    turned into :class:`DeviceFault` so the loop can zero the force and recover.
    """

    def __init__(self, task: str = "door") -> None:
        from simulator.device import SimulatedHD2
        from simulator.errors import PhysicsError

        self._physics_error = PhysicsError
        self.device = SimulatedHD2()
        self.task = None
        self.reset(task, None)

    @property
    def max_force_n(self) -> np.ndarray:
        """(3,) motor limit per axis, N."""
        return self.device.max_force_n

    def reset(self, task: str, person: str | None, impairment: float | None = None,
              fatigue_rate_per_s: float = 0.0, seed: int | None = None) -> None:  # fmt: skip
        """Put the handle at the task's start with ``person`` holding it (None: nobody)."""
        from simulator.people import make_person
        from simulator.tasks import make_task

        task_obj = make_task(task)
        who = None
        if person:
            who = make_person(person, task_obj, impairment, fatigue_rate_per_s, seed)
        self.device.reset(task_obj, who, seed)
        self.task = task_obj

    def render(self, position_m, velocity_m_s, time_s: float) -> np.ndarray:
        """(3,) task impedance force, N."""
        return self.task.render(position_m, velocity_m_s, time_s)

    def read(self):
        return self.device.read()

    def apply_force(self, force_n) -> None:
        self.device.apply_force(force_n)

    def zero_force(self) -> None:
        self.device.apply_force((0.0, 0.0, 0.0))

    def step(self) -> None:
        try:
            self.device.step()
        except self._physics_error as exc:
            raise DeviceFault(f"simulation diverged: {exc}") from exc
