"""MuJoCo physics of the HD2 stand-in, behind named accessors (dm_control's ``Physics`` idea).

The model (``hd2.xml``, next to this file) is the hand side of eq. 2 made physical: an
end-effector body on three slide joints (the device's low effective mass, 0.3 kg assumed) with a
welded 1 kg ``hand_side`` child — eq. 2's unit mass, the hand + handle. The person's coupling
force is applied to ``hand_side`` (``set_hand_force``); the robot's force goes through three motors
(``set_motor_force``, clipped to ``ctrlrange``). The ``force`` sensor on the hand side reads
the force the device applies to the hand side — eq. 2's ``f_sensor`` — so, with ``F_h`` the
person's force, ``1 kg · ä_r = F_h + f_sensor`` holds exactly and eq. 2 is consistent.
Project convention: ``interaction_force_n()`` is the force the hand applies to the robot,
``= −f_sensor`` (rotated to the world frame; the site frame is the world frame here).

Timing. The data always hold a *consistent snapshot*: after ``reset``, and after every
``integrate`` followed by ``forward``, position, velocity, acceleration (``qacc``) and sensor
force all belong to the same instant ``time_s()``, evaluated under the motor command currently
held (zero-order hold, as a real force sensor samples the motors' last command). ``integrate``
first re-evaluates the acceleration under the newest command (``mj_forwardSkip`` from the
velocity stage: position/velocity work is reused) and then takes one explicit-Euler step
(``eulerdamp`` off, so ``v⁺ = v + dt·qacc`` exactly).

All accessors return copies, never views of MuJoCo's buffers.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from simulator.errors import NonFiniteStateError, WorkspaceExceededError

__all__ = ["HapticPhysics", "MODEL_PATH", "AXES"]

MODEL_PATH = Path(__file__).with_name("hd2.xml")
AXES = ("x", "y", "z")
# How far past a joint stop the soft limit may give before we call it a divergence (m).
STOP_GIVE_M = 0.02


class HapticPhysics:
    """The MuJoCo model and data of the three-axis HD2 stand-in.

    ``model_path`` defaults to ``simulator/hd2.xml``. Vectors are (3,) arrays in the world
    frame, ordered x, y, z; SI units (m, m/s, m/s², N, s).
    """

    def __init__(self, model_path: str | Path | None = None) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(model_path or MODEL_PATH))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._joint_ids = [m.joint(name).id for name in AXES]
        self._qpos_adr = np.array([m.jnt_qposadr[j] for j in self._joint_ids])
        self._dof_adr = np.array([m.jnt_dofadr[j] for j in self._joint_ids])
        if not (np.array_equal(self._qpos_adr, [0, 1, 2]) and np.array_equal(self._dof_adr, [0, 1, 2])):
            raise ValueError(f"hd2.xml must declare slides x, y, z first; got qpos {self._qpos_adr}")
        self._hand_body = m.body("hand_side").id
        self._site = m.site("hand_site").id
        sensor = m.sensor("hand_force")
        self._sensor_slice = slice(int(sensor.adr[0]), int(sensor.adr[0]) + 3)
        self.dt_s = float(m.opt.timestep)
        self.hand_mass_kg = float(m.body_mass[self._hand_body])
        self.device_mass_kg = float(m.body_mass[m.body("end_effector").id])
        self.max_force_n = np.array([m.actuator_ctrlrange[m.actuator(n).id, 1] for n in ("fx", "fy", "fz")])
        self.workspace_m = np.array([m.jnt_range[j] for j in self._joint_ids])  # (3, 2) lower/upper
        self._bound_lo = self.workspace_m[:, 0] - STOP_GIVE_M
        self._bound_hi = self.workspace_m[:, 1] + STOP_GIVE_M
        self._lo = self._bound_lo.tolist()
        self._hi = self._bound_hi.tolist()
        self._true_hand = (0.0, 0.0, 0.0)
        self._hand_xfrc = self.data.xfrc_applied[self._hand_body]  # a view: written each step
        # Slides only: the sensor site's frame never rotates, so rotate only if it is not world.
        self._site_rotation = None
        self._skip_stage = int(mujoco.mjtStage.mjSTAGE_VEL)
        d = self.data  # MjData's arrays are stable views of its buffer (reset does not reallocate)
        self._snapshot_views = (d.qpos, d.qvel, d.qacc, d.sensordata[self._sensor_slice], d.actuator_force)
        self._ctrl = d.ctrl
        # Held, not looked up each step: MjData's array properties build a new view per access
        # (~5x the cost of a held one).
        self._qpos, self._qvel = d.qpos, d.qvel
        self.reset()
        rot = self.data.site_xmat[self._site].reshape(3, 3).copy()
        if not np.allclose(rot, np.eye(3)):
            self._site_rotation = rot

    # --- state changes -------------------------------------------------------------------
    def reset(self, position_m=(0.0, 0.0, 0.0)) -> None:
        """Zero time, velocity, forces; put the end effector at ``position_m`` (3,) m."""
        mujoco.mj_resetData(self.model, self.data)
        pos = np.asarray(position_m, dtype=float).reshape(3)
        if np.any(pos < self.workspace_m[:, 0]) or np.any(pos > self.workspace_m[:, 1]):
            raise ValueError(f"start position {pos.tolist()} m is outside the workspace {self.workspace_m.tolist()}")
        self.data.qpos[:3] = pos
        self._true_hand = tuple(pos.tolist())
        mujoco.mj_forward(self.model, self.data)

    def set_motor_force(self, force_n) -> None:
        """Hold robot force (3,) N on the motors from the next ``integrate``; clipped to the limit."""
        fx, fy, fz = force_n
        # x − x is 0.0 only for finite x: NaN/inf fail (MuJoCo would zero them with a warning).
        if fx - fx != 0.0 or fy - fy != 0.0 or fz - fz != 0.0:
            raise ValueError(f"motor force must be finite; got {[float(fx), float(fy), float(fz)]}")
        # MuJoCo clamps ctrl to ctrlrange itself (ctrllimited); applied_force_n shows the result.
        # Three item stores: a slice store converts the sequence to an array first (the 1 kHz path).
        ctrl = self._ctrl
        ctrl[0], ctrl[1], ctrl[2] = fx, fy, fz

    def set_hand_force(self, force_n, hand_position_m=None) -> None:
        """Apply the person's force (3,) N to the hand side; optionally record the true hand point."""
        xfrc = self._hand_xfrc
        xfrc[0], xfrc[1], xfrc[2] = force_n
        if hand_position_m is not None:
            self._true_hand = hand_position_m

    def integrate(self) -> None:
        """Advance one timestep (1 ms) under the held motor and hand forces.

        Leaves the data mid-cycle: call ``forward`` (after setting the new hand force) before
        reading accelerations or forces.
        """
        m, d = self.model, self.data
        mujoco.mj_forwardSkip(m, d, self._skip_stage, 1)  # sensors: the snapshot has them
        mujoco.mj_Euler(m, d)
        x, y, z = self._qpos.tolist()
        lo, hi = self._lo, self._hi
        # Comparisons with NaN are False, so one test catches divergence and NaN alike.
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            self._raise_divergence()

    def forward(self) -> None:
        """Recompute the snapshot (acceleration, sensor) at the current state and held forces."""
        mujoco.mj_forward(self.model, self.data)

    def _raise_divergence(self) -> None:
        q = self.data.qpos[:3].copy()
        v = self.data.qvel[:3].copy()
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            raise NonFiniteStateError(f"state is not finite at t={self.time_s():.3f} s: q={q.tolist()}, v={v.tolist()}")
        raise WorkspaceExceededError(
            f"end effector at {q.tolist()} m is beyond the workspace {self.workspace_m.tolist()} "
            f"(+{STOP_GIVE_M} m give) at t={self.time_s():.3f} s"
        )

    def snapshot(self) -> np.ndarray:
        """(15,) copy: position, velocity, acceleration, interaction force, applied force.

        One allocation for the device's per-cycle reading; the named accessors below are the
        readable way to get the same numbers.
        """
        buf = np.concatenate(self._snapshot_views)
        if self._site_rotation is not None:
            buf[9:12] = self._site_rotation @ buf[9:12]
        buf[9:12] *= -1.0
        return buf

    def joint_state(self) -> tuple[float, list[float], list[float]]:
        """(time s, position (3,) m, velocity (3,) m/s) as Python floats (the 1 kHz path)."""
        return self.data.time, self._qpos.tolist(), self._qvel.tolist()

    def snapshot_values(self) -> list[float]:
        """The 15 numbers of :meth:`snapshot`, in its order, as Python floats (the 1 kHz read).

        The gateway works on floats: one ``tolist`` per buffer and the force's sign on floats
        cost less than building an array and converting it again.
        """
        qpos, qvel, qacc, sensor, applied = self._snapshot_views
        force = sensor.tolist() if self._site_rotation is None else (self._site_rotation @ sensor).tolist()
        return [*qpos.tolist(), *qvel.tolist(), *qacc.tolist(), -force[0], -force[1], -force[2],
                *applied.tolist()]  # fmt: skip

    # --- named accessors (copies) --------------------------------------------------------
    def time_s(self) -> float:
        """Simulation time, s."""
        return float(self.data.time)

    def position_m(self) -> np.ndarray:
        """(3,) end-effector position a_r, m (the encoders)."""
        return self.data.qpos[:3].copy()

    def velocity_m_s(self) -> np.ndarray:
        """(3,) end-effector velocity ȧ_r, m/s."""
        return self.data.qvel[:3].copy()

    def acceleration_m_s2(self) -> np.ndarray:
        """(3,) end-effector acceleration ä_r, m/s²: ``qacc`` of the snapshot (see module doc)."""
        return self.data.qacc[:3].copy()

    def sensor_force_n(self) -> np.ndarray:
        """(3,) raw sensor: force the device applies to the hand side (eq. 2's f_sensor), world frame."""
        local = self.data.sensordata[self._sensor_slice]
        return local.copy() if self._site_rotation is None else self._site_rotation @ local

    def interaction_force_n(self) -> np.ndarray:
        """(3,) force the hand applies to the robot, N (project convention: ``force_n``)."""
        local = self.data.sensordata[self._sensor_slice]
        return -local if self._site_rotation is None else -(self._site_rotation @ local)

    def applied_force_n(self) -> np.ndarray:
        """(3,) force the robot's motors apply (the held, clipped command), N."""
        return self.data.actuator_force[:3].copy()

    def hand_force_n(self) -> np.ndarray:
        """(3,) the person's coupling force currently applied to the hand side, N."""
        return self.data.xfrc_applied[self._hand_body, :3].copy()

    def true_hand_position_m(self) -> np.ndarray:
        """(3,) the true hand point a_h last recorded with ``set_hand_force``, m."""
        return np.array(self._true_hand, dtype=float)
