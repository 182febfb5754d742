"""Choosing K by held-out demonstrations (learner.selection) and its use in ImpedanceModel."""

import numpy as np
import pytest
from sklearn.mixture import GaussianMixture

from learner import ImpedanceModel
from learner.selection import CandidateMixture, demonstration_folds, heldout_scores, one_standard_error_k
from learner.synthetic import door_demonstrations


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
