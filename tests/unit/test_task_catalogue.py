"""One task catalogue (wire.tasks) that the simulator, gateway, learner and clinic all read."""

from __future__ import annotations

import numpy as np
import pytest

from wire import tasks as catalogue
from wire.tasks import CONTROLLERS, HAND_DAMPING_N_S_M, HAND_STIFFNESS_N_M, TASK_NAMES, TASKS, TaskSpec


def test_the_catalogue_holds_the_papers_two_tasks():
    assert TASK_NAMES == ("door", "cake")
    assert (TASKS["door"].axes, TASKS["cake"].axes) == ((0,), (0, 1, 2))
    assert all(spec.name == name for name, spec in TASKS.items())


@pytest.mark.parametrize("kw, match", [
    (dict(axes=()), "axes"), (dict(axes=(0, 0)), "axes"), (dict(axes=(3,)), "axes"),
    (dict(min_duration_s=0.0), "min_duration_s"), (dict(time_limit_s=100.0), "time_limit_s"),
])  # fmt: skip
def test_a_task_spec_refuses_what_no_service_could_use(kw, match):
    args = dict(name="x", axes=(0,), time_limit_s=10.0, min_duration_s=1.0, max_duration_s=20.0) | kw
    with pytest.raises(ValueError, match=match):
        TaskSpec(**args)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_the_simulator_s_task_physics_is_the_catalogue_s_task(name):
    from simulator.tasks import TASKS as PHYSICS
    from simulator.tasks import make_task

    assert set(PHYSICS) == set(TASKS)
    task = make_task(name)
    assert (task.name, task.axes, task.time_limit_s) == (name, TASKS[name].axes, TASKS[name].time_limit_s)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_the_simulated_therapist_is_eq_2_s_nominal_hand(name):
    from simulator.people import NOMINAL_DAMPING_N_S_M, NOMINAL_STIFFNESS_N_M, make_person

    assert (NOMINAL_STIFFNESS_N_M, NOMINAL_DAMPING_N_S_M) == (HAND_STIFFNESS_N_M, HAND_DAMPING_N_S_M)
    therapist = make_person("therapist", name)
    axes = list(TASKS[name].axes)
    gamma = therapist.nominal_stiffness_n_m[np.ix_(axes, axes)]
    np.testing.assert_allclose(np.diag(gamma), HAND_STIFFNESS_N_M)
    np.testing.assert_allclose(therapist.nominal_damping_n_s_m, HAND_DAMPING_N_S_M * np.eye(3))


def test_the_learner_trains_every_catalogue_task_with_its_axes_and_eq_2_s_constants():
    from learner.main import default_training_specs

    specs = default_training_specs()
    assert list(specs) == list(TASK_NAMES)
    for name, spec in specs.items():
        assert (spec.task, spec.axes) == (name, TASKS[name].axes)
        assert (spec.stiffness_n_m, spec.damping_n_s_m) == (HAND_STIFFNESS_N_M, HAND_DAMPING_N_S_M)


def test_the_clinic_offers_every_catalogue_task_with_its_limits():
    from clinic.tasks import TASKS as OFFERED

    assert list(OFFERED) == list(TASK_NAMES)
    for name, task in OFFERED.items():
        spec = TASKS[name]
        (duration,) = task.parameters
        assert task.nominal_duration_s == duration.default == spec.time_limit_s
        assert (duration.minimum, duration.maximum) == (spec.min_duration_s, spec.max_duration_s)
        assert task.title and task.description and task.recommended_demonstrations > 0


def test_the_controllers_a_trial_may_ask_for_are_listed_once():
    from clinic import wire_mapping
    from gateway import trials

    assert trials.CONTROLLERS is wire_mapping.CONTROLLERS is catalogue.CONTROLLERS == CONTROLLERS


def test_the_rest_schemas_offer_the_catalogue_s_tasks_and_controllers():
    """A task or control law added to the catalogue is one a REST request may name, and no other."""
    import typing

    from clinic.api.schemas import ReproductionCreate, SessionCreate, TaskId

    assert typing.get_args(TaskId) == TASK_NAMES
    assert SessionCreate.model_json_schema()["properties"]["task"]["enum"] == list(TASK_NAMES)
    controller = ReproductionCreate.model_json_schema()["properties"]["controller"]
    assert controller["enum"] == list(CONTROLLERS) and controller["default"] == catalogue.DEFAULT_CONTROLLER
    assert all(law in controller["description"] for law in catalogue.CONTROLLER_LAWS.values())


def test_the_fhir_export_names_every_catalogue_task():
    from clinic.fhir import _TASK_TEXT

    assert set(_TASK_TEXT) == set(TASK_NAMES)
