"""Choosing K by held-out demonstrations (learner.selection) and its use in ImpedanceModel."""

import numpy as np
import pytest
from sklearn.mixture import GaussianMixture

from learner import ImpedanceModel
from learner.selection import CandidateMixture, demonstration_folds, heldout_scores, one_standard_error_k, trial_clock_rows
from learner.synthetic import cake_demonstrations, door_demonstrations


def clusters(rng, n=300, d=3):
    centres = np.array([[0.0, 0.0, 0.0], [6.0, -4.0, 3.0], [-5.0, 5.0, 7.0]])[:, :d]
    return np.vstack([c + rng.normal(size=(n, d)) for c in centres])


def test_folds_leave_one_demonstration_out_then_interleave():
    folds = demonstration_folds([3, 2, 4])
    assert [f.tolist() for f in folds] == [[0, 1, 2], [3, 4], [5, 6, 7, 8]]
    seven = demonstration_folds([1] * 7, max_folds=5)
    assert [f.tolist() for f in seven] == [[0, 5], [1, 6], [2], [3], [4]]
    with pytest.raises(ValueError, match="at least 2 demonstrations"):
        demonstration_folds([10])


def test_candidate_mixture_reaches_the_same_likelihood_as_scikit_learn():
    x = clusters(np.random.default_rng(0))
    ours = CandidateMixture(3, tol=1e-6).fit(x)
    theirs = GaussianMixture(3, covariance_type="full", reg_covar=1e-6, tol=1e-6, random_state=0).fit(x)
    assert ours.score(x) == pytest.approx(theirs.score(x), abs=1e-3)
    assert np.isclose(ours.weights_.sum(), 1.0)
    np.testing.assert_allclose(np.einsum("kij,kjl->kil", ours.precisions_, ours.covariances_),
                               np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-8)
    with pytest.raises(ValueError, match="More components"):
        CandidateMixture(5).fit(x[:4])


def test_held_out_score_prefers_the_true_number_of_clusters():
    rng = np.random.default_rng(1)
    demos = [clusters(rng, n=100) for _ in range(4)]  # every "demonstration" visits all three
    z = np.vstack(demos)
    scores, detail = heldout_scores(z, [d.shape[0] for d in demos], range(1, 7), max_rows=300)
    assert list(scores) == [1, 2, 3, 4, 5, 6] and detail["folds"] == 4
    assert len(detail["per_fold"]) == 6 and all(len(f) == 4 for f in detail["per_fold"])
    chosen, best, se = one_standard_error_k(scores, detail["per_fold"])
    assert chosen == 3 and scores[3] < scores[2] < scores[1]


def test_one_standard_error_rule_takes_the_smallest_k_within_one_error_of_the_best():
    scores = {1: 5.0, 2: 2.0, 3: 1.05, 4: 1.0}
    per_fold = [[5, 5], [2, 2], [1.0, 1.1], [0.8, 1.2]]  # best K=4: SE = std([0.8, 1.2], ddof=1)/√2 = 0.2
    assert one_standard_error_k(scores, per_fold) == (3, 4, pytest.approx(0.2))
    with pytest.raises(ValueError, match="one list of fold scores per K"):
        one_standard_error_k(scores, per_fold[:2])


def test_door_fit_does_not_sit_at_the_top_of_the_range_and_records_its_curve():
    # 100 Hz door-like demonstrations: BIC picks K = 10 of 1..10 here; the held-out criterion
    # finds the shape well before that.
    demos = door_demonstrations(n_trials=5, n_samples=1600, seed=1)
    model = ImpedanceModel(random_state=0).fit(demos)
    bic = ImpedanceModel(random_state=0, selection="bic").fit(demos)
    assert bic.n_components_ == 10
    selection = model.provenance_["selection"]
    assert selection["criterion"] == "heldout_nll" and selection["folds"] == 5
    assert selection["k"] == list(range(1, 11)) and len(selection["heldout_nll"]) == 10
    assert model.n_components_ == selection["chosen_k"] < 10
    assert model.selection_scores_ == dict(zip(selection["k"], selection["heldout_nll"]))


def test_a_single_trial_falls_back_to_bic():
    samples = clusters(np.random.default_rng(2))
    model = ImpedanceModel(k_range=(1, 5), min_trials=1, random_state=0).fit_samples(samples, p=1)
    assert model.provenance_["selection"]["criterion"] == "bic" and model.n_components_ == 3


def test_selection_setting_is_validated():
    with pytest.raises(ValueError, match="selection must be one of"):
        ImpedanceModel(selection="aic").fit(door_demonstrations(n_trials=2, n_samples=200, seed=0))


def _with_final_row(z, sizes):
    """Each demonstration with one more row at its end, one sample period later (as the live
    recorder's t = 6.00 s row of a 6 s trial)."""
    out, start = [], 0
    for n in sizes:
        trial = z[start:start + n]
        dt = trial[1, -1] - trial[0, -1]
        out.append(np.vstack([trial, np.r_[trial[-1, :-1], trial[-1, -1] + dt][None]]))
        start += n
    return np.vstack(out), [n + 1 for n in sizes]


def test_trial_clock_subsample_does_not_move_with_one_extra_final_row():
    # 25 six-second demonstrations at 100 Hz: 15 000 rows, an exact multiple of the 500 asked
    # for; with 601 rows each, an evenly strided subsample changed stride (30 -> 31) and every
    # demonstration's moments with it.
    sizes = [600] * 25
    t = np.tile(np.arange(600) / 100.0, 25)
    z = np.column_stack([np.sin(t), t])
    longer, longer_sizes = _with_final_row(z, sizes)
    short = z[trial_clock_rows(z, sizes, 500)]
    long = longer[trial_clock_rows(longer, longer_sizes, 500)]
    assert short.shape[0] == 500
    extra = long[long[:, -1] > 5.995]  # the appended rows only
    assert 0 < extra.shape[0] <= 25
    np.testing.assert_array_equal(long[long[:, -1] <= 5.995], short)
    # the demonstrations are staggered: together they are sampled at 500 distinct moments
    assert np.unique(np.round(short[:, -1], 6)).size == 500
    # the moments are the trial clock's, not the rows': a demonstration that starts one sample
    # late is sampled at the same instants as the others
    late = np.vstack([z[600:], z[:600][1:]])
    picked = late[trial_clock_rows(late, [600] * 24 + [599], 500)]
    assert set(np.round(picked[:, -1], 6)) <= set(np.round(short[:, -1], 6)) | {0.0}


def test_one_extra_final_row_per_demonstration_leaves_k_unchanged():
    # 25 cake-like demonstrations of 600 rows: the strided subsample chose K = 8, and K = 9 with
    # 601 rows; on the trial clock both see the same instants.
    demos = cake_demonstrations(n_trials=25, n_samples=600, seed=2)
    z = np.vstack([d.joint_samples() for d in demos])
    sizes = [d.n_samples for d in demos]
    longer, longer_sizes = _with_final_row(z, sizes)
    fit = [ImpedanceModel(random_state=0, k_range=(6, 10)).fit_samples(x, p=2, trial_ids=list(range(25)),
                                                                     trial_sizes=s)
           for x, s in ((z, sizes), (longer, longer_sizes))]
    assert fit[0].n_components_ == fit[1].n_components_
    curves = [np.array(m.provenance_["selection"]["heldout_nll"]) for m in fit]
    np.testing.assert_allclose(curves[0], curves[1], atol=0.02)
