"""ImpedanceModel: estimator contract, fitting, K selection, bad input, out-of-support fallback."""

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError

from learner import Demonstration, ImpedanceModel
from learner.bench import random_mixture
from learner.synthetic import cake_demonstrations, door_demonstrations


@pytest.fixture(scope="module")
def door():
    demos = door_demonstrations(n_trials=5, n_samples=1600, seed=1)
    return demos, ImpedanceModel(random_state=0).fit(demos, created_at="2026-01-01T00:00:00+00:00")


@pytest.fixture(scope="module")
def small_cake():
    demos = cake_demonstrations(n_trials=4, n_samples=200, seed=2)
    return demos, ImpedanceModel(n_components=4, random_state=0).fit(demos)


def _demo(force, position, trial_id="x", **kw):
    n = len(force)
    position = np.asarray(position, dtype=float)
    return Demonstration(np.arange(n) * 0.01, position, np.zeros_like(position), np.zeros_like(position),
                         force, trial_id=trial_id, **kw)


# -- estimator contract -------------------------------------------------------------------------
def test_init_only_stores_and_get_params_round_trips():
    model = ImpedanceModel(n_components=3, k_range="nonsense", random_state=7)
    params = model.get_params()
    assert params["n_components"] == 3 and params["k_range"] == "nonsense" and params["random_state"] == 7
    assert set(params) >= {"n_components", "k_range", "covariance_reg", "max_iter", "random_state", "min_trials"}
    assert clone(model).get_params() == params
    assert not hasattr(model, "weights_")


def test_not_fitted_error_before_fit():
    model = ImpedanceModel()
    for call in (lambda: model.predict(np.zeros(1), 0.0), lambda: model.predict_one(np.zeros(1), 0.0),
                 lambda: model.predict_detail(np.zeros(1), 0.0), lambda: model.to_bytes(),
                 lambda: model.model_id):
        with pytest.raises(NotFittedError):
            call()


def test_fit_returns_self_and_learned_shapes(small_cake):
    demos, model = small_cake
    assert ImpedanceModel(n_components=2).fit(demos) is not None
    k, d = model.n_components_, model.p_ + model.q_ + 1
    assert (model.p_, model.q_, k) == (2, 2, 4)
    assert model.weights_.shape == (k,) and model.means_.shape == (k, d) and model.covariances_.shape == (k, d, d)
    assert np.isclose(model.weights_.sum(), 1.0)
    assert model.time_range_s_ == (0.0, pytest.approx(1.99))
    prov = model.provenance_
    assert prov["trial_ids"] == [d.trial_id for d in demos] and prov["n_samples"] == 800
    assert set(prov["versions"]) >= {"python", "numpy", "sklearn"}
    fresh = ImpedanceModel(n_components=2)
    assert fresh.fit(demos) is fresh


def test_joint_order_is_force_hand_time(small_cake):
    demos, model = small_cake
    joint = np.vstack([d.joint_samples() for d in demos])
    np.testing.assert_allclose(model.weights_ @ model.means_, joint.mean(axis=0), rtol=1e-6, atol=1e-9)


# -- fitting ------------------------------------------------------------------------------------
def test_door_fit_selects_k_by_held_out_demonstrations_and_predicts_the_demonstrated_force(door):
    from learner.selection import one_standard_error_k

    demos, model = door
    assert list(model.selection_scores_) == list(range(1, 11))
    selection = model.provenance_["selection"]
    chosen, _, _ = one_standard_error_k(model.selection_scores_, selection["per_fold"])
    assert model.n_components_ == chosen
    demo = demos[2]
    mean, cov = model.predict(demo.hand_position_m, demo.elapsed_s)
    assert mean.shape == (demo.n_samples, 1) and cov.shape == (demo.n_samples, 1, 1)
    rms = np.sqrt(np.mean((mean - demo.force_n) ** 2))
    assert rms < 0.05 * np.ptp(demo.force_n)


def test_single_and_batch_predictions_agree(door):
    demos, model = door
    h, t = demos[0].hand_position_m[::97], demos[0].elapsed_s[::97]
    batch = model.predict_detail(h, t)
    for i in range(len(t)):
        one = model.predict_detail(h[i], float(t[i]))
        np.testing.assert_allclose(one.mean, batch.mean[i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(one.covariance, batch.covariance[i], rtol=1e-10, atol=1e-12)
        assert one.support == pytest.approx(batch.support[i])
        mean, cov = model.predict_one(h[i], float(t[i]))
        np.testing.assert_array_equal(mean, one.mean)
        np.testing.assert_allclose(model.predict_std(h[i], float(t[i])), np.sqrt(np.diag(cov)))


def test_bic_chooses_three_on_three_clear_clusters():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0, 0.0], [10.0, -5.0, 4.0], [-8.0, 6.0, 9.0]])
    samples = np.vstack([c + rng.normal(size=(300, 3)) for c in centres])
    model = ImpedanceModel(k_range=(1, 6), min_trials=1, random_state=0).fit_samples(samples, p=1)
    assert model.n_components_ == 3
    assert list(model.selection_scores_) == [1, 2, 3, 4, 5, 6]


def test_standardisation_maps_back_exactly():
    rng = np.random.default_rng(1)
    samples = np.vstack([c + rng.normal(size=(200, 3)) for c in ([0, 0, 0], [5, 3, 1])])
    scale = np.array([1000.0, 1e-3, 10.0])  # N vs m vs s: orders of magnitude apart
    a = ImpedanceModel(n_components=2, min_trials=1).fit_samples(samples, p=1)
    b = ImpedanceModel(n_components=2, min_trials=1).fit_samples(samples * scale, p=1)
    np.testing.assert_allclose(b.means_, a.means_ * scale, rtol=1e-6)
    np.testing.assert_allclose(b.covariances_, a.covariances_ * np.outer(scale, scale), rtol=1e-5)


def test_same_seed_same_model():
    demos = cake_demonstrations(n_trials=3, n_samples=150, seed=4)
    a = ImpedanceModel(n_components=3, random_state=5).fit(demos)
    b = ImpedanceModel(n_components=3, random_state=5).fit(demos)
    np.testing.assert_array_equal(a.means_, b.means_)


# -- bad input ----------------------------------------------------------------------------------
def test_single_trial_rejected_when_several_required():
    demo = door_demonstrations(n_trials=1, n_samples=100)
    with pytest.raises(ValueError, match=r"at least 2 trial\(s\) \(min_trials=2\); got 1"):
        ImpedanceModel().fit(demo)
    with pytest.raises(ValueError, match="got 0"):
        ImpedanceModel().fit([])


def test_more_components_than_samples():
    samples = np.random.default_rng(0).normal(size=(5, 3))
    with pytest.raises(ValueError, match=r"More components \(9\) than samples \(5\)"):
        ImpedanceModel(n_components=9, min_trials=1).fit_samples(samples, p=1)
    with pytest.raises(ValueError, match=r"More components \(7\) than samples \(5\)"):
        ImpedanceModel(k_range=(7, 9), min_trials=1).fit_samples(samples, p=1)


def test_constant_dimension_named():
    rng = np.random.default_rng(0)
    demos = [_demo(np.zeros(50), rng.normal(size=50) * 0.01, f"t{i}") for i in range(2)]
    with pytest.raises(ValueError, match=r"dimension 'force\[0\]' is constant"):
        ImpedanceModel(n_components=1).fit(demos)


def test_nan_samples_named():
    samples = np.random.default_rng(0).normal(size=(50, 3))
    samples[3, 1] = np.nan
    samples[7, 2] = np.inf
    with pytest.raises(ValueError, match=r"NaN/inf values \(hand\[0\]: 1, time: 1\)"):
        ImpedanceModel(n_components=1, min_trials=1).fit_samples(samples, p=1)


def test_wrong_shapes_and_inconsistent_trials():
    rng = np.random.default_rng(0)
    one_axis = _demo(rng.normal(size=30), rng.normal(size=30), "a")
    two_axes = _demo(rng.normal(size=(30, 2)), rng.normal(size=(30, 2)), "b")
    with pytest.raises(ValueError, match=r"trial 'b' has p=2, q=2 but trial 'a' has p=1, q=1"):
        ImpedanceModel().fit([one_axis, two_axes])
    with pytest.raises(ValueError, match="not a Demonstration"):
        ImpedanceModel().fit([one_axis, np.zeros((30, 3))])
    with pytest.raises(ValueError, match=r"shape \(n, p \+ q \+ 1\)"):
        ImpedanceModel(min_trials=1).fit_samples(np.zeros(10), p=1)
    with pytest.raises(ValueError, match="k_range"):
        ImpedanceModel(k_range=(3, 1)).fit([one_axis, one_axis])


def test_bad_queries(small_cake):
    _, model = small_cake
    with pytest.raises(ValueError, match=r"h must have shape \(2,\)"):
        model.predict_one(np.zeros(3), 0.5)
    with pytest.raises(ValueError, match=r"h must have shape \(2,\)"):
        model.predict(np.zeros((2, 1)), 0.5)
    with pytest.raises(ValueError, match="finite"):
        model.predict_one(np.array([np.nan, 0.0]), 0.5)
    with pytest.raises(ValueError, match="finite"):
        model.predict_one(np.zeros(2), float("inf"))
    with pytest.raises(ValueError, match=r"h of shape \(n, 2\) and t of shape \(n,\)"):
        model.predict(np.zeros((4, 2)), np.zeros(3))
    with pytest.raises(ValueError, match=r"got 1 NaN/inf"):
        model.predict(np.zeros((4, 2)), np.array([0.0, 0.1, np.nan, 0.2]))


# -- out of support -----------------------------------------------------------------------------
def test_far_from_every_demonstration_falls_back_to_the_marginal(door):
    demos, model = door
    h_in, t_in = demos[0].hand_position_m[600], float(demos[0].elapsed_s[600])
    inside = model.predict_detail(h_in, t_in)
    assert inside.support == 1.0 and not inside.extrapolated
    marginal_mean, marginal_cov = model.marginal_force_
    for h_far in (h_in + 2.0, h_in - 50.0, np.array([1e300])):
        far = model.predict_detail(h_far, t_in)
        assert far.extrapolated and far.support == 0.0
        assert np.all(np.isfinite(far.mean)) and np.all(np.isfinite(far.covariance))
        np.testing.assert_allclose(far.mean, marginal_mean)
        np.testing.assert_allclose(far.covariance, marginal_cov)
        assert far.std[0] > 10 * inside.std[0]
    batch = model.predict_detail(np.array([h_in, h_in + 2.0, [1e300]]), np.array([t_in, t_in, t_in]))
    np.testing.assert_array_equal(batch.support, [1.0, 0.0, 0.0])
    assert np.all(np.isfinite(batch.covariance))


def test_naive_gmr_far_away_is_overconfident(door):
    """Why the fallback exists: pure GMR keeps the nearest component's narrow covariance."""
    demos, model = door
    naive = ImpedanceModel.from_mixture(model.weights_, model.means_, model.covariances_, model.p_,
                                        support_levels=None, clamp_time=False)
    h_far, t = demos[0].hand_position_m[600] + 2.0, float(demos[0].elapsed_s[600])
    assert naive.predict_std(h_far, t)[0] < 0.2 * model.predict_std(h_far, t)[0]


def test_blend_is_monotone_and_single_matches_batch(door):
    demos, model = door
    h0, t0 = demos[0].hand_position_m[600], float(demos[0].elapsed_s[600])
    offsets = np.linspace(0.0, 1.0, 60)  # far enough to leave the broadest component's support
    hs, ts = h0 + offsets[:, None], np.full(60, t0)
    batch = model.predict_detail(hs, ts)
    assert batch.support[0] == 1.0 and batch.support[-1] == 0.0
    # Support is a non-increasing function of the distance to the nearest component (the
    # distance itself need not grow along a line: the line can pass another component).
    order = np.argsort(batch.mahalanobis)
    assert np.all(np.diff(batch.support[order]) <= 1e-12)
    blended = np.flatnonzero((batch.support > 0) & (batch.support < 1))
    assert blended.size > 0
    for i in blended:
        one = model.predict_detail(hs[i], t0)
        np.testing.assert_allclose(one.mean, batch.mean[i], rtol=1e-10)
        np.testing.assert_allclose(one.covariance, batch.covariance[i], rtol=1e-8)
    assert np.all(np.linalg.eigvalsh(batch.covariance) > 0)


def test_time_past_the_end_behaves_like_the_end(door):
    demos, model = door
    t_end = model.time_range_s_[1]
    h = demos[0].hand_position_m[-1]
    at_end = model.predict_detail(h, t_end)
    late = model.predict_detail(h, t_end + 100.0)
    early = model.predict_detail(h, -5.0)
    np.testing.assert_array_equal(late.mean, at_end.mean)
    np.testing.assert_array_equal(late.covariance, at_end.covariance)
    assert late.extrapolated and not at_end.extrapolated and early.extrapolated
    batch = model.predict_detail(np.array([h, h]), np.array([t_end, t_end + 1e6]))
    np.testing.assert_allclose(batch.mean[1], batch.mean[0])
    np.testing.assert_array_equal(batch.extrapolated, [False, True])


def test_from_mixture_and_set_params_rebuild():
    rng = np.random.default_rng(3)
    weights, means, covs = random_mixture(3, 1, 1, rng)
    model = ImpedanceModel.from_mixture(weights, means, covs, 1, time_range_s=(-1.0, 1.0))
    exact = model.predict_one(np.array([0.2]), 0.1)[1]
    model.set_params(mixture_covariance="weighted_squares_approximation")
    assert not np.allclose(model.predict_one(np.array([0.2]), 0.1)[1], exact)
