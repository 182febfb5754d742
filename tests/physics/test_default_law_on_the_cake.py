"""The default law on the quick cake's patient-1, on MuJoCo (issue 14): the vertical axis's
own width in time (``vertical_lag_tolerance_s``, 0.7 s) is what lets the band law leave the
lowering of the knife to the patient — without it the default law gave this patient no more of
the work than the fixed-gain PID."""

from dataclasses import replace

import pytest

from assist.adaptive_pid import AdaptivePidSettings
from rehab import law_study
from rehab.hand_path import NO_LOSS
from rehab.report import fixed_gain_comparison

SEED = 2501  # the quick demo's cake patient-1
PERSON = "patient-1"


@pytest.fixture(scope="module")
def cake():
    task, prepared, _, profile, _ = law_study.fit_model("cake", law_study.QUICK["cake"])
    return task, prepared, profile


def _entry(cake, settings, controller):
    task, prepared, profile = cake
    rec, perf, flags = law_study.run_trial(task, prepared, PERSON, SEED, True, settings, loss=NO_LOSS)
    return law_study._entry(rec, perf, profile, PERSON, True, controller, None, flags)


def _comparison(cake, adaptive: AdaptivePidSettings) -> tuple[dict, dict]:
    a = _entry(cake, adaptive, "adaptive")
    f = _entry(cake, replace(adaptive, adaptive=False), "fixed")
    return fixed_gain_comparison([PERSON], {PERSON: a}, {PERSON: f}), a


def test_the_default_law_leaves_the_cakes_patient_1_the_margin_more_of_the_work(cake):
    claims, adaptive = _comparison(cake, AdaptivePidSettings())
    share = claims["adaptive_leaves_patient_larger_share_than_fixed"]
    assert share["holds"], share  # both complete, gain >= 0.05
    assert claims["adaptive_assists_less_inside_band_than_fixed"]["holds"]
    assert claims["adaptive_no_rougher_than_fixed"]["holds"]
    assert adaptive["completed"] and adaptive["path_error_m"] < 0.012  # on the arc: a real cut


def test_without_the_vertical_width_in_time_it_does_not(cake):
    """The same law with the vertical axis on the clock: the z help through the lowering is the
    fixed law's, and the gain falls short of the margin (why the default has the field)."""
    claims, _ = _comparison(cake, replace(AdaptivePidSettings(), vertical_lag_tolerance_s=0.0))
    assert not claims["adaptive_leaves_patient_larger_share_than_fixed"]["holds"]
