"""``SimulatedHD2``: the simulated device the gateway owns — physics plus whoever holds it.

One code path for offline and online use. Each 1 ms cycle, the owner (the gateway, or
``simulator.episode`` offline) does::

    reading = device.read()                       # consistent sample at reading.time_s
    device.apply_force(task.render(...) + assist) # total robot force, held for the next step
    device.step()                                 # advance 1 ms

``read`` returns the snapshot of ``HapticPhysics`` (position, velocity, acceleration and sensor
force at the same instant, under the command held at that instant). The person's coupling is
re-evaluated at the new state inside ``step``, before the new snapshot is taken, so
``1 kg · acceleration = hand force − force_n`` holds in every reading (eq. 2 exactly).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator.people import HandTrial, Person
from simulator.physics import HapticPhysics
from simulator.tasks import Task

__all__ = ["DeviceReading", "SimulatedHD2"]


@dataclass(frozen=True, slots=True)
class DeviceReading:
    """One device sample; every vector is a (3,) float array (x, y, z) in SI units.

    ``force_n`` is the force the hand applies to the robot; ``applied_force_n`` the motors'
    (clipped) force; ``true_hand_position_m`` the simulated hand point (a real device has none).
    """

    time_s: float
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    force_n: np.ndarray
    applied_force_n: np.ndarray
    true_hand_position_m: np.ndarray


class SimulatedHD2:
    """The MuJoCo HD2 stand-in with a simulated person holding the handle.

    ``reset(task, person, seed)`` starts a trial; ``person=None`` means nobody holds the handle
    (the hand side's 1 kg still rides on the end effector; no coupling force).
    """

    def __init__(self, physics: HapticPhysics | None = None) -> None:
        self.physics = physics or HapticPhysics()
        self.hand: HandTrial | None = None
        self._t0 = 0.0
        self._zero = np.zeros(3)

    @property
    def dt_s(self) -> float:
        """Physics timestep, s (1 ms)."""
        return self.physics.dt_s

    @property
    def max_force_n(self) -> np.ndarray:
        """(3,) motor force limit per axis, N."""
        return self.physics.max_force_n.copy()

    def reset(self, task: Task, person: Person | None, seed: int | None = None,
              start_position_m=None) -> None:
        """Start a trial at the task's start (or ``start_position_m``); draw the person's trial."""
        start = task.start_position_m if start_position_m is None else start_position_m
        self.physics.reset(start)
        self.hand = None if person is None else person.trial(seed)
        self._couple()
        self.physics.forward()

    def read(self) -> DeviceReading:
        """The current sample (copies)."""
        p = self.physics
        buf = p.snapshot()  # one fresh copy; the fields are slices of it, never MuJoCo's buffers
        return DeviceReading(
            time_s=float(p.data.time),
            position_m=buf[0:3],
            velocity_m_s=buf[3:6],
            acceleration_m_s2=buf[6:9],
            force_n=buf[9:12],
            applied_force_n=buf[12:15],
            true_hand_position_m=p.true_hand_position_m(),
        )

    def sample(self) -> tuple[float, list[float]]:
        """(time_s, the 15 floats of ``HapticPhysics.snapshot_values``): :meth:`read` without
        arrays, for the gateway's 1 kHz cycle."""
        p = self.physics
        return p.data.time, p.snapshot_values()

    def apply_force(self, force_n) -> None:
        """Total robot force (3,) N to hold from the next step; clipped to ``max_force_n``."""
        self.physics.set_motor_force(force_n)

    def step(self) -> None:
        """Advance one physics step (1 ms); raises ``PhysicsError`` on divergence."""
        self.physics.integrate()
        self._couple()
        self.physics.forward()

    def _couple(self) -> None:
        p = self.physics
        t, position, velocity = p.joint_state()
        if self.hand is None:
            p.set_hand_force(self._zero, tuple(position))
            return
        force, a_h = self.hand.coupling_xyz(t, position, velocity)
        p.set_hand_force(force, a_h)
