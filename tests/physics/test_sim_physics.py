"""HapticPhysics: the MJCF defaults, eq. 2's sign on the sensor, copies, divergence errors."""

import numpy as np
import pytest

from simulator.errors import NonFiniteStateError, PhysicsError, WorkspaceExceededError
from simulator.physics import HapticPhysics


@pytest.fixture(scope="module")
def physics():
    return HapticPhysics()


def test_model_defaults(physics):
    assert physics.dt_s == pytest.approx(1e-3)
    assert physics.hand_mass_kg == pytest.approx(1.0)  # eq. 2's unit mass
    assert physics.device_mass_kg == pytest.approx(0.3)
    np.testing.assert_allclose(physics.model.opt.gravity, 0.0)
    np.testing.assert_allclose(physics.max_force_n, [20.0, 20.0, 20.0])
    np.testing.assert_allclose(physics.workspace_m, [[-0.2, 0.2], [-0.2, 0.2], [-0.15, 0.15]])


def test_sensor_sign_matches_eq2(physics):
    """The sensor reads f_sensor (device on hand side); force_n = −f_sensor = F_h − 1 kg·ä."""
    physics.reset()
    hand = np.array([2.0, -1.0, 0.5])
    motor = np.array([1.0, 1.0, -3.0])
    physics.set_motor_force(motor)
    physics.set_hand_force(hand)
    physics.forward()
    acc = physics.acceleration_m_s2()
    total_mass = physics.hand_mass_kg + physics.device_mass_kg
    np.testing.assert_allclose(acc, (hand + motor) / total_mass, rtol=1e-12)
    # eq. 2 with f_sensor = force on the hand side: 1 kg · ä = F_h + f_sensor
    np.testing.assert_allclose(physics.hand_mass_kg * acc, hand + physics.sensor_force_n(), atol=1e-12)
    np.testing.assert_allclose(physics.interaction_force_n(), -physics.sensor_force_n())
    np.testing.assert_allclose(physics.interaction_force_n(), hand - physics.hand_mass_kg * acc, atol=1e-12)
    np.testing.assert_allclose(physics.applied_force_n(), motor)


def test_integrate_is_explicit_euler_on_the_snapshot(physics):
    physics.reset()
    physics.set_motor_force([3.0, 0.0, 0.0])
    physics.set_hand_force([0.0, 0.0, 0.0])
    physics.forward()
    v0, acc = physics.velocity_m_s(), physics.acceleration_m_s2()
    physics.integrate()
    np.testing.assert_allclose(physics.velocity_m_s(), v0 + 1e-3 * acc, atol=1e-15)
    assert physics.time_s() == pytest.approx(1e-3)


def test_motor_force_is_clipped(physics):
    physics.reset()
    physics.set_motor_force([100.0, -100.0, 5.0])
    physics.forward()
    np.testing.assert_allclose(physics.applied_force_n(), [20.0, -20.0, 5.0])


def test_accessors_return_copies(physics):
    physics.reset([0.01, 0.02, 0.03])
    for getter in (physics.position_m, physics.velocity_m_s, physics.acceleration_m_s2,
                   physics.interaction_force_n, physics.applied_force_n, physics.true_hand_position_m):
        value = getter()
        value += 1.0
        assert not np.shares_memory(value, physics.data.qpos)
    np.testing.assert_allclose(physics.position_m(), [0.01, 0.02, 0.03])
    snap = physics.snapshot()
    snap[:] = 7.0
    np.testing.assert_allclose(physics.position_m(), [0.01, 0.02, 0.03])


def test_reset_outside_workspace_is_refused(physics):
    with pytest.raises(ValueError, match="outside the workspace"):
        physics.reset([0.5, 0.0, 0.0])


def test_non_finite_motor_command_is_refused(physics):
    physics.reset()
    with pytest.raises(ValueError, match="finite"):
        physics.set_motor_force([np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        physics.set_motor_force([0.0, np.inf, 0.0])


def test_nan_force_raises_physics_error(physics):
    physics.reset()
    physics.set_hand_force([np.nan, 0.0, 0.0])
    physics.forward()
    with pytest.raises(NonFiniteStateError):
        for _ in range(5):
            physics.integrate()
            physics.forward()


def test_leaving_workspace_raises_physics_error(physics):
    physics.reset()
    physics.data.qvel[0] = 100.0  # 10 cm per step: far through the stop
    with pytest.raises(WorkspaceExceededError, match="beyond the workspace"):
        for _ in range(10):
            physics.integrate()
            physics.forward()
    assert issubclass(WorkspaceExceededError, PhysicsError)
