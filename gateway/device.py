"""The device seam: a ``HapticDevice`` protocol with the MuJoCo stand-in and the UDP bridge behind it.

The gateway drives every device through the same lifecycle (ros2_control's idea: the core never
asks a device what it can do). ``prepare(task, params)`` when a trial starts (and, with
``params=None``, after a fault); then each 1 ms cycle ``reading = device.read()``,
``device.apply_force(total)``, ``device.step()``; on a fault and at shutdown
``device.zero_force()``. ``step`` advances the simulator by 1 ms; on a real device it sends the
frame (the device's own clock advances by itself).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, Sequence, runtime_checkable

import numpy as np

from gateway.errors import DeviceFault


class DeviceReading(NamedTuple):
    """One device sample; vectors are (3,) sequences of floats (x, y, z), SI units: lists from
    the MuJoCo stand-in, arrays from the UDP bridge (the loop reads either).

    ``force_n`` is the force the hand applies to the robot; ``applied_force_n`` the robot force
    actually applied (after the device's own clipping). A NamedTuple: read-only, and four times
    cheaper to build than a frozen dataclass, once per cycle.
    """

    time_s: float
    position_m: Sequence[float]
    velocity_m_s: Sequence[float]
    acceleration_m_s2: Sequence[float]
    force_n: Sequence[float]
    applied_force_n: Sequence[float]


@runtime_checkable
class HapticDevice(Protocol):
    """What the gateway needs from a device (``SimDevice`` and ``gateway.udp_bridge.UdpDevice``)."""

    def prepare(self, task: Any, params: Any) -> None:
        """Ready the device for a trial of ``task`` with ``params`` (a ``gateway.trials.TrialParams``;
        None: no trial, nobody holding). The stand-in puts its handle at the task's start with
        the simulated person holding it, and its clock restarts; a real device has nothing to do."""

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
    """The MuJoCo stand-in (``simulator.device.SimulatedHD2``) with simulated people by name.

    Physics divergence is turned into :class:`DeviceFault` so the loop can zero the force and
    recover.
    """

    def __init__(self, task: str = "door") -> None:
        from simulator.device import SimulatedHD2
        from simulator.errors import PhysicsError
        from simulator.tasks import make_task

        self._physics_error = PhysicsError
        self.device = SimulatedHD2()
        self._physics = self.device.physics
        self.prepare(make_task(task), None)

    @property
    def max_force_n(self) -> np.ndarray:
        """(3,) motor limit per axis, N."""
        return self.device.max_force_n

    def prepare(self, task, params) -> None:
        """Put the handle at ``task``'s start with ``params.person`` holding it (None: nobody)."""
        from simulator.people import make_person

        who = None
        if params is not None and params.person:
            who = make_person(params.person, task, params.impairment, params.fatigue_rate_per_s,
                              params.seed)  # fmt: skip
        self.device.reset(task, who, None if params is None else params.seed)

    def read(self) -> DeviceReading:
        t, v = self.device.sample()
        return DeviceReading(t, v[0:3], v[3:6], v[6:9], v[9:12], v[12:15])

    def apply_force(self, force_n) -> None:
        self._physics.set_motor_force(force_n)

    def zero_force(self) -> None:
        self._physics.set_motor_force((0.0, 0.0, 0.0))

    def step(self) -> None:
        try:
            self.device.step()
        except self._physics_error as exc:
            raise DeviceFault(f"simulation diverged: {exc}") from exc
