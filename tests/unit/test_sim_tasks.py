"""Tasks and people: pure-Python rules, no MuJoCo (tests/unit/test_pure_cores.py proves they load none)."""

import math

import numpy as np
import pytest

from simulator.errors import UnknownNameError
from simulator.people import PRESETS, Patient, Therapist, make_person, min_jerk
from simulator.tasks import CakeTask, DoorTask, make_task


def test_registry():
    assert isinstance(make_task("door"), DoorTask) and make_task("door").axes == (0,)
    assert isinstance(make_task("cake"), CakeTask) and make_task("cake").axes == (0, 1, 2)
    assert make_task("door", preload_n=6.0).preload_n == 6.0
    with pytest.raises(UnknownNameError, match="'window'"):
        make_task("window")
    with pytest.raises(ValueError):  # UnknownNameError is also a ValueError
        make_person("nurse", "door")


def test_door_render_preload_stop_and_constraints():
    door = DoorTask()
    closed = door.render(np.zeros(3), np.zeros(3), 0.0)
    np.testing.assert_allclose(closed, [-door.preload_n, 0.0, 0.0])  # the minimum opening force
    at_target = door.render(np.array([0.1, 0.0, 0.0]), np.zeros(3), 0.0)
    assert at_target[0] == pytest.approx(-(door.preload_n + door.closer_stiffness_n_m * 0.1))
    behind_stop = door.render(np.array([-0.002, 0.0, 0.0]), np.zeros(3), 0.0)
    assert behind_stop[0] > 0  # the stop pushes back out
    off_line = door.render(np.array([0.05, 0.01, -0.01]), np.zeros(3), 0.0)
    assert off_line[1] == pytest.approx(-20.0) and off_line[2] == pytest.approx(20.0)


def test_cake_render_depth_and_cutting():
    cake = CakeTask()
    assert not np.any(cake.render(np.zeros(3), np.array([0.1, 0.1, -0.1]), 0.0))  # above the cake
    z_target = cake.surface_height_m - cake.target_depth_m
    f = cake.render(np.array([0.0, 0.0, z_target]), np.array([0.0, 0.05, 0.0]), 0.0)
    assert f[2] == pytest.approx(cake.crust_force_n + cake.depth_stiffness_n_m * cake.target_depth_m)
    assert f[1] == pytest.approx(-cake.cutting_damping_n_s_m * 0.05)


def _arc_trial(cake, angles, depth):
    t = np.linspace(0.0, 5.0, angles.size)
    cx, cy = cake.arc_center_m
    pos = np.column_stack([cx + cake.arc_radius_m * np.cos(angles), cy + cake.arc_radius_m * np.sin(angles),
                           np.full(angles.size, cake.surface_height_m - depth)])
    return t, pos, np.zeros_like(pos)


def test_cake_metrics():
    cake = CakeTask()
    done = cake.evaluate(*_arc_trial(cake, np.linspace(0, math.pi / 2, 500), 0.02))
    assert done.completed and done.score == 1.0 and done.path_error_m < 1e-9
    shallow = cake.evaluate(*_arc_trial(cake, np.linspace(0, math.pi / 2, 500), 0.01))
    assert not shallow.completed and shallow.score < 1.0
    short = cake.evaluate(*_arc_trial(cake, np.linspace(0, 0.8, 500), 0.02))
    assert not short.completed and 0.5 < short.score < 1.0


def test_door_metrics():
    door = DoorTask()
    t = np.linspace(0.0, 16.0, 1601)
    pos = np.zeros((t.size, 3))
    pos[:, 0] = 0.12 * t / 16.0
    m = door.evaluate(t, pos, np.ones_like(pos))
    assert m.completed and m.completion_time_s == pytest.approx(16.0 * 0.10 / 0.12, abs=0.011)
    late = door.evaluate(t * 2.0, pos, np.ones_like(pos))  # same path, twice as slow: too late
    assert not late.completed and late.score < 1.0


def test_min_jerk():
    assert min_jerk(-1.0) == 0.0 and min_jerk(0.5) == pytest.approx(0.5) and min_jerk(2.0) == 1.0


@pytest.mark.parametrize("task", ["door", "cake"])
def test_therapist_array_is_symmetric_and_nominal(task):
    therapist = make_person("therapist", task)
    assert isinstance(therapist, Therapist)
    np.testing.assert_allclose(therapist.stiffness_n_m, 200.0 * np.eye(3), atol=1e-9)
    np.testing.assert_allclose(therapist.nominal_damping_n_s_m, 10.0 * np.eye(3))


@pytest.mark.parametrize("task", ["door", "cake"])
@pytest.mark.parametrize("name", ["patient-1", "patient-2"])
def test_patient_arrays_are_asymmetric_and_weaker(task, name):
    patient = make_person(name, task)
    assert isinstance(patient, Patient)
    gamma = patient.stiffness_n_m
    off_diagonal = gamma - np.diag(np.diag(gamma))
    assert np.max(np.abs(off_diagonal)) > 10.0  # a lateral component
    assert np.min(np.diag(gamma)[list(make_task(task).axes)]) < 0.8 * 200.0  # weaker along a task axis
    np.testing.assert_allclose(patient.nominal_stiffness_n_m, 200.0 * np.eye(3), atol=1e-9)
    order, lost = PRESETS[task][name]
    assert patient.impairment == pytest.approx(lost / len(order))


@pytest.mark.parametrize("task", ["door", "cake"])
def test_impairment_path_is_monotone_and_ends_with_no_force(task):
    previous = None
    for level in np.linspace(0.0, 1.0, 11):
        weights = np.array(make_person("patient-1", task, impairment=level).weights)
        if previous is not None:
            assert np.all(weights <= previous + 1e-12)
        previous = weights
    axes = list(make_task(task).axes)
    gamma = make_person("patient-1", task, impairment=1.0).stiffness_n_m
    assert np.allclose(gamma[np.ix_(axes[:2], axes[:2])], 0.0)  # nothing left in the task plane
    np.testing.assert_allclose(make_person("patient-2", task, impairment=0.0).stiffness_n_m, 200 * np.eye(3), atol=1e-9)


def test_person_validation():
    with pytest.raises(ValueError, match="impairment"):
        make_person("patient-1", "door", impairment=1.5)
    with pytest.raises(ValueError, match="fatigue"):
        make_person("patient-1", "door", fatigue_rate_per_s=-0.1)


def test_trials_are_seeded():
    therapist = make_person("therapist", "door")
    a, b, c = therapist.trial(3), therapist.trial(3), therapist.trial(4)
    assert np.array_equal(a.damping_n_s_m, b.damping_n_s_m) and a.plan == b.plan
    assert not np.array_equal(a.damping_n_s_m, c.damping_n_s_m)
    dampers = [therapist.trial(s).damping_n_s_m[0, 0] for s in range(50)]
    assert 5.0 <= min(dampers) < 7.0 and 13.0 < max(dampers) <= 15.0  # ±50 % about 10 N·s/m


def test_coupling_force_and_fatigue():
    trial = make_person("healthy", "door", fatigue_rate_per_s=0.1).trial(0)
    x, v = np.array([0.01, 0.0, 0.0]), np.array([0.02, 0.0, 0.0])
    f0 = trial.coupling_force_n(0.0, x, v)
    np.testing.assert_allclose(f0, [200.0 * -0.01 - 10.0 * 0.02, 0.0, 0.0], atol=1e-12)
    t = 12.0  # end of the pull: a_h = 0.15
    ft = trial.coupling_force_n(t, x, np.zeros(3))
    assert ft[0] == pytest.approx(200.0 * (0.15 - 0.01) * math.exp(-0.1 * t), rel=1e-6)
