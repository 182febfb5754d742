"""The headroom search's trials on MuJoCo (rehab.headroom, issue 14): on the quick cake's
patient-2 the fixed law's help along the arc can be withheld until late in the cut, with a wall
holding the knife near the arc, and the patient is left more of the work; withheld to the end,
the patient alone does not get round the arc in time — the task's time limit is what bounds it."""

import pytest

from rehab import headroom, law_study

SEED = 2503  # the quick demo's cake patient-2
PERSON = "patient-2"
WALL_M = 0.007


@pytest.fixture(scope="module")
def cake():
    task, prepared, _, profile, _ = law_study.fit_model("cake", law_study.QUICK["cake"])
    fixed = headroom.trial(task, prepared, profile, PERSON, SEED)
    return task, prepared, profile, fixed


def _withheld_until(task, t_s: float):
    along = [0.0 if t < t_s else 1.0 for t in headroom.TANGENTIAL_KNOTS_S]
    return headroom.pattern(task, along + [1.0] * len(headroom.VERTICAL_KNOTS_S), WALL_M)


def test_help_along_the_arc_withheld_until_late_leaves_the_patient_more_of_the_work(cake):
    task, prepared, profile, fixed = cake
    late = headroom.trial(task, prepared, profile, PERSON, SEED, _withheld_until(task, 4.75))
    assert fixed["completed"] and late["completed"]
    assert late["patient_share"] > fixed["patient_share"] + 0.02, (late["patient_share"], fixed["patient_share"])
    # the wall held the knife near 7 mm (3000 N/m: a millimetre past it at most), inside 12 mm
    assert WALL_M < late["path_error_m"] < WALL_M + 0.002 and late["completion_time_s"] > fixed["completion_time_s"]
    assert headroom.objective(late, fixed["patient_share"]) < headroom.objective(fixed, fixed["patient_share"])


def test_without_any_help_along_the_arc_the_cut_is_not_finished_in_time(cake):
    task, prepared, profile, fixed = cake
    never = headroom.trial(task, prepared, profile, PERSON, SEED, _withheld_until(task, 99.0))
    assert not never["completed"] and never["path_error_m"] < 0.012  # on the arc, but not round it
    assert headroom.objective(never, fixed["patient_share"]) > 1.0
