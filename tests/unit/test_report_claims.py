"""The report's verdicts are computed by tested functions: each claim can hold and can fail."""

import pytest

from rehab.report import fixed_gain_comparison, task_claims, trial_entry

PROFILE = {"axes": [0], "time_s": [0.0, 1.0], "mean_n": [[1.0], [1.0]], "sigma_n": [[0.1], [0.1]]}


def entry(person, assist, dropouts=0, trips=0, controller="adaptive", impairment=None,
          watchdog_dropouts=None, **metrics):
    trial = {"trial_id": "t", "metrics": {
        "completed": True, "assist_dropouts": dropouts, "watchdog_trips": trips,
        "watchdog_dropouts": dropouts if watchdog_dropouts is None else watchdog_dropouts,
        "max_assist_step_n": 0.4, **metrics}}
    return trial_entry(person, assist, trial, None, PROFILE, impairment=impairment, controller=controller)


def test_trial_entry_carries_the_gateway_s_continuity_measures():
    e = entry("patient-1", True, dropouts=3, trips=2)
    assert (e["assist_dropouts"], e["watchdog_trips"], e["max_assist_step_n"]) == (3, 2, 0.4)
    missing = trial_entry("patient-1", True, {"metrics": {}}, None, PROFILE)
    assert missing["assist_dropouts"] is None


def test_no_dropout_claim_holds_only_when_every_nominal_assisted_trial_has_none():
    clean = [entry("patient-1", True), entry("patient-2", True), entry("patient-1", False, dropouts=9),
             entry("patient-1", True, dropouts=5, impairment=0.9)]  # unassisted / sweep: not nominal
    assert task_claims(clean, [])["assistance_never_drops_out"]["holds"]
    one_drop = clean + [entry("patient-2", True, dropouts=1, controller="fixed")]
    verdict = task_claims(one_drop, [])["assistance_never_drops_out"]
    assert not verdict["holds"] and verdict["watchdog_dropouts"]["patient-2/fixed"] == 1
    unknown = [entry("patient-1", True), trial_entry("patient-2", True, {"metrics": {}}, None, PROFILE)]
    assert not task_claims(unknown, [])["assistance_never_drops_out"]["holds"]  # missing ≠ zero


def test_a_fall_of_the_law_s_own_is_not_a_network_dropout_but_is_reported():
    trials = [entry("patient-1", True, dropouts=1, watchdog_dropouts=0), entry("patient-2", True)]
    claims = task_claims(trials, [])
    assert claims["assistance_never_drops_out"]["holds"]
    falls = claims["assistance_never_falls_abruptly"]
    assert not falls["holds"] and falls["falls"]["patient-1/adaptive"] == 1


def test_fixed_comparison_with_a_missing_share_does_not_hold_and_does_not_crash():
    trials = [entry("patient-1", True, patient_share=None), entry("patient-1", True, controller="fixed")]
    verdict = task_claims(trials, [])["adaptive_leaves_patient_larger_share_than_fixed"]
    assert verdict["holds"] is False


def pair(share_a, share_f, inside_a=0.01, inside_f=0.1, var_a=1.0, var_f=1.0, done_a=True, done_f=True):
    a = {"person": "patient-1", "assist": True, "controller": "adaptive", "completed": done_a,
         "patient_share": share_a, "mean_assist_n": 1.0, "mean_assist_inside_band_n": inside_a,
         "assist_variation_n_per_s": var_a, "max_assist_step_n": 0.01}
    f = {**a, "controller": "fixed", "completed": done_f, "patient_share": share_f,
         "mean_assist_inside_band_n": inside_f, "assist_variation_n_per_s": var_f}
    return fixed_gain_comparison(["patient-1"], {"patient-1": a}, {"patient-1": f})


def test_adaptive_must_leave_the_patient_at_least_the_margin_more_at_equal_completion():
    share = "adaptive_leaves_patient_larger_share_than_fixed"
    assert pair(0.61, 0.55)[share]["holds"]
    assert pair(0.61, 0.55)[share]["by_patient"]["patient-1"]["gain"] == pytest.approx(0.06)
    assert not pair(0.59, 0.55)[share]["holds"]  # more, but not by the margin
    assert not pair(0.90, 0.55, done_f=False)[share]["holds"]  # not at equal completion
    assert not pair(0.90, 0.55, done_a=False)[share]["holds"]
    assert not pair(None, 0.55)[share]["holds"]


def test_adaptive_must_give_at_most_half_the_fixed_help_inside_the_band():
    inside = "adaptive_assists_less_inside_band_than_fixed"
    assert pair(0.7, 0.5, inside_a=0.05, inside_f=0.1)[inside]["holds"]
    assert not pair(0.7, 0.5, inside_a=0.06, inside_f=0.1)[inside]["holds"]
    assert not pair(0.7, 0.5, inside_a=None, inside_f=0.1)[inside]["holds"]  # never inside: no evidence
    assert not pair(0.7, 0.5, inside_a=0.0, inside_f=0.0)[inside]["holds"]  # nothing to halve


def test_adaptive_must_be_no_rougher_than_fixed():
    rough = "adaptive_no_rougher_than_fixed"
    assert pair(0.7, 0.5, var_a=1.5, var_f=1.0)[rough]["holds"]
    assert not pair(0.7, 0.5, var_a=1.6, var_f=1.0)[rough]["holds"]
    assert pair(0.7, 0.5)[rough]["by_patient"]["patient-1"]["adaptive_max_assist_step_n"] == 0.01


def test_roughness_is_the_laws_own_when_the_record_gives_it():
    """Two laws compared on the assist they commanded, not on the watchdog's trips: the fixed
    trial ran on a quiet host, the adaptive one on a loaded one (its record's variation with the
    trips is 3x (the 100 Hz series), without them 0.9x)."""
    rough = "adaptive_no_rougher_than_fixed"
    a = {"person": "patient-1", "assist": True, "controller": "adaptive", "completed": True, "patient_share": 0.7,
         "mean_assist_n": 1.0, "mean_assist_inside_band_n": 0.01, "assist_variation_n_per_s": 3.0,
         "law_assist_variation_n_per_s": 0.9, "watchdog_trips": 12, "max_assist_step_n": 0.5}
    f = {**a, "controller": "fixed", "patient_share": 0.5, "assist_variation_n_per_s": 1.0,
         "law_assist_variation_n_per_s": 1.0, "watchdog_trips": 1}
    verdict = fixed_gain_comparison(["patient-1"], {"patient-1": a}, {"patient-1": f})[rough]
    by = verdict["by_patient"]["patient-1"]
    assert verdict["holds"] and by["measure"] == "law_assist_variation_n_per_s"
    assert by["ratio"] == pytest.approx(0.9) and by["series_ratio"] == pytest.approx(3.0)
    assert (by["adaptive_watchdog_trips"], by["fixed_watchdog_trips"]) == (12, 1)
    # the law itself rougher: does not hold, whatever the trips
    worse = fixed_gain_comparison(["patient-1"], {"patient-1": {**a, "law_assist_variation_n_per_s": 1.6}},
                                  {"patient-1": f})[rough]
    assert not worse["holds"]
    # one side without the record's measure (an older gateway): both on the series' measure
    old = fixed_gain_comparison(["patient-1"], {"patient-1": a},
                                {"patient-1": {**f, "law_assist_variation_n_per_s": None}})[rough]
    assert old["by_patient"]["patient-1"]["measure"] == "assist_variation_n_per_s" and not old["holds"]


def test_no_comparison_without_a_fixed_gain_trial():
    assert fixed_gain_comparison(["patient-1"], {"patient-1": {}}, {"patient-1": None}) == {}


def test_healthy_control_must_get_under_a_tenth_of_the_patients_help():
    def claims(healthy_assist):
        trials = [entry("patient-1", True, mean_assist_n=1.0), entry("patient-2", True, mean_assist_n=1.0),
                  entry("healthy", True, mean_assist_n=healthy_assist)]
        return task_claims(trials, [])["healthy_receives_little_assistance"]
    assert claims(0.09)["holds"] and claims(0.09)["ratio"] == pytest.approx(0.09)
    assert not claims(0.11)["holds"]


def test_claims_over_no_patient_do_not_hold():
    """A run that failed before its trials reported 'holds' for both completion claims (all() of
    nothing): a verdict needs evidence."""
    claims = task_claims([], [])
    assert not claims["patients_fail_unassisted"]["holds"]
    assert not claims["patients_complete_assisted"]["holds"]
    assert not claims["assistance_larger_outside_band"]["holds"]
    healthy_only = task_claims([entry("healthy", True), entry("healthy", False)], [])
    assert not healthy_only["patients_complete_assisted"]["holds"]
