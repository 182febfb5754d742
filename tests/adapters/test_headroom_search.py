"""The headroom search (rehab.headroom) without physics: what it minimises and what it keeps."""

import pytest

from rehab import headroom


def test_a_trial_that_does_not_complete_ranks_below_every_one_that_does():
    done = headroom.objective({"patient_share": 0.80, "completed": True, "score": 1.0}, fixed_share=0.85)
    best_done = headroom.objective({"patient_share": 0.99, "completed": True, "score": 1.0}, fixed_share=0.85)
    failed = headroom.objective({"patient_share": 0.99, "completed": False, "score": 0.999}, fixed_share=0.85)
    assert best_done < done < failed
    assert best_done == pytest.approx(-0.14)
    # among the failed, the one nearer to completing ranks better: the search is led back
    nearer = headroom.objective({"patient_share": 0.90, "completed": False, "score": 0.99}, fixed_share=0.85)
    further = headroom.objective({"patient_share": 0.90, "completed": False, "score": 0.90}, fixed_share=0.85)
    assert nearer < further


class _Task:
    arc_center_m, arc_radius_m = (-0.06, 0.0), 0.06


def test_the_search_keeps_the_best_completed_trial_and_stays_in_its_budget(monkeypatch):
    """A stand-in trial: the less help along the arc the more share, and below a total of 8 (of
    the scales, 17 at the start) the cut is not finished: the best kept is a completed one."""
    calls = []

    def fake_trial(task, prepared, profile, person, seed, reshape=None):
        calls.append(reshape)
        if reshape is None:
            return {"patient_share": 0.85, "completed": True, "score": 1.0, "completion_time_s": 4.9,
                    "path_error_m": 0.005, "mean_assist_n": 1.0}
        help_along = sum(reshape.tangential_scale)
        return {"patient_share": 0.85 + 0.01 * (17 - help_along), "completed": help_along >= 8.0,
                "score": min(1.0, help_along / 8.0), "completion_time_s": 5.5, "path_error_m": 0.009,
                "mean_assist_n": 0.5}

    monkeypatch.setattr(headroom, "trial", fake_trial)
    out = headroom.search(_Task(), None, None, "patient-2", 2503, 0.007, evals=120)
    assert calls[0] is None  # the fixed law's trial first: the baseline
    assert out["evaluations"] == len(calls) - 1 <= 120 + 40  # Powell may finish its line search
    assert out["gain"] is not None and sum(out["tangential_scale"]) >= 8.0 - 1e-9
    assert out["gain"] == pytest.approx(0.01 * (17 - sum(out["tangential_scale"])), abs=0.011)
    assert out["gain"] > 0.05 and out["fixed_share"] == 0.85


def test_the_command_line_refuses_a_wall_outside_the_tolerance():
    with pytest.raises(SystemExit):
        headroom.main(["--wall-mm", "12"])
    with pytest.raises(SystemExit):
        headroom.main(["--evals", "0"])


def test_a_law_is_also_tried_along_the_arc_only_with_the_same_wall(monkeypatch):
    from assist.adaptive_pid import TIME_BAND

    seen = []

    def fake_trial(task, prepared, profile, person, seed, reshape=None, settings=headroom.FIXED):
        seen.append((reshape, settings))
        along = reshape is not None and settings is TIME_BAND
        return {"patient_share": 0.90 if along else 0.85, "completed": reshape is None or along, "score": 1.0,
                "completion_time_s": 5.0, "path_error_m": 0.0075, "mean_assist_n": 1.0}

    monkeypatch.setattr(headroom, "trial", fake_trial)
    out = headroom.search(_Task(), None, None, "patient-2", 2503, 0.007, evals=5, law=TIME_BAND)
    reshape, settings = seen[1]
    assert settings is TIME_BAND and reshape.wall_m == 0.007
    assert reshape.tangential_scale == (1.0,) and reshape.vertical_scale == (1.0,)  # the law's own, along the arc
    assert out["law_along_gain"] == pytest.approx(0.05) and out["law_along_path_error_m"] == 0.0075
    assert out["gain"] is None  # no pattern of the search completed in this stand-in
