"""The report's verdicts are computed by tested functions: each claim can hold and can fail."""

from rehab.report import task_claims, trial_entry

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
