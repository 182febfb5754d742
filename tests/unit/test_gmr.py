"""GMR core: agreement with the gmr package, the appendix's block formulas, the law of total covariance."""

import numpy as np
import pytest
from gmr import GMM

from learner.bench import random_mixture
from learner.gmr import ConditionalGMM, appendix_block_solution, marginal_force
from learner.gmr_query import ForcePredictor
from learner.impedance_model import ImpedanceModel

SHAPES = [(1, 1), (1, 2), (2, 1), (2, 2)]


def _queries(means, p, q, rng, n=40):
    centres = means[rng.integers(len(means), size=n), p:]
    return centres + 0.7 * rng.normal(size=(n, q + 1))


def _gmr_moments(weights, means, covs, p, x):
    cond = GMM(n_components=len(weights), priors=weights, means=means, covariances=covs).condition(
        np.arange(p, means.shape[1]), x
    ).to_mvn()
    return cond.mean, cond.covariance


@pytest.mark.parametrize("p,q", SHAPES)
def test_single_and_batch_agree_with_gmr_package(p, q):
    rng = np.random.default_rng(10 * p + q)
    weights, means, covs = random_mixture(5, p, q, rng)
    means[:, :p] += 25.0  # forces far from zero: the centred forms must not lose precision
    x = _queries(means, p, q, rng)
    ref = [_gmr_moments(weights, means, covs, p, xi) for xi in x]
    ref_mean = np.array([m for m, _ in ref])
    ref_cov = np.array([c for _, c in ref])

    cg_mean, cg_cov = ConditionalGMM.from_joint(weights, means, covs, p).moments(x)
    np.testing.assert_allclose(cg_mean, ref_mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cg_cov, ref_cov, rtol=0, atol=1e-9)

    predictor = ForcePredictor(weights, means, covs, p, support_levels=None)
    for xi, m_ref, c_ref in zip(x, ref_mean, ref_cov):
        mean, cov = predictor.predict_one(xi[:q], float(xi[q]))
        assert mean.shape == (p,) and cov.shape == (p, p)
        np.testing.assert_allclose(mean, m_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cov, c_ref, rtol=0, atol=1e-9)
    batch = predictor.predict_batch(x[:, :q], x[:, q])
    np.testing.assert_allclose(batch.mean, ref_mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(batch.covariance, ref_cov, rtol=0, atol=1e-9)

    model = ImpedanceModel.from_mixture(weights, means, covs, p, support_levels=None)
    mean_b, cov_b = model.predict(x[:, :q], x[:, q])
    assert mean_b.shape == (len(x), p) and cov_b.shape == (len(x), p, p)
    np.testing.assert_allclose(cov_b, ref_cov, rtol=0, atol=1e-9)


def test_appendix_block_formulas_equal_schur_form():
    rng = np.random.default_rng(3)
    for p, q in SHAPES:
        weights, means, covs = random_mixture(3, p, q, rng)
        cg = ConditionalGMM.from_joint(weights, means, covs, p)
        for i in range(3):
            sol = appendix_block_solution(means[i], covs[i], p)
            gain = cg.gain[i]
            np.testing.assert_allclose(np.hstack([sol.A, sol.B]), gain, atol=1e-12)
            np.testing.assert_allclose(np.hstack([sol.M, sol.N]), -gain, atol=1e-12)
            np.testing.assert_allclose(sol.C, cg.offset[i], atol=1e-12)
            np.testing.assert_allclose(sol.covariance, cg.cond_cov[i], atol=1e-12)


def test_appendix_printed_equivalent_variance_has_a_sign_error():
    """Σrr + MΣhhMᵀ + NΣttNᵀ + MΣhtNᵀ + NΣthMᵀ is Σrr + S; the conditional variance is Σrr − S."""
    rng = np.random.default_rng(4)
    p, q = 2, 2
    _, means, covs = random_mixture(1, p, q, rng)
    s = covs[0]
    sol = appendix_block_solution(means[0], s, p)
    r, h, t = slice(0, p), slice(p, p + q), slice(p + q, p + q + 1)
    m, n = sol.M, sol.N
    printed = s[r, r] + m @ s[h, h] @ m.T + n @ s[t, t] @ n.T + m @ s[h, t] @ n.T + n @ s[t, h] @ m.T
    mn = np.hstack([m, n])
    schur = s[r, r] - s[r, p:] @ np.linalg.solve(s[p:, p:], s[p:, r])
    np.testing.assert_allclose(printed, s[r, r] + mn @ s[p:, p:] @ mn.T, atol=1e-12)
    np.testing.assert_allclose(s[r, r] - mn @ s[p:, p:] @ mn.T, schur, atol=1e-12)
    assert np.abs(printed - schur).max() > 1e-3


def test_law_of_total_covariance_matches_sampling_the_conditional_mixture():
    rng = np.random.default_rng(5)
    p, q = 2, 1
    weights, means, covs = random_mixture(3, p, q, rng)
    cg = ConditionalGMM.from_joint(weights, means, covs, p)
    x = (means[0, p:] + means[1, p:]) / 2.0  # between components: several responsibilities matter
    resp = np.exp(cg.log_responsibilities(x[None]))[0]
    assert np.sort(resp)[-2] > 0.05
    comp_means = cg.component_means(x[None])[0]
    n = 400_000
    which = rng.choice(3, size=n, p=resp)
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(cg.cond_cov)[which], rng.standard_normal((n, p)))
    samples = comp_means[which] + noise
    mean, cov = cg.moments(x[None])
    tol = 6.0 * np.sqrt(2.0 / n) * np.abs(cov[0]).max()
    np.testing.assert_allclose(samples.mean(axis=0), mean[0], atol=6.0 * np.sqrt(cov[0].max() / n))
    np.testing.assert_allclose(np.cov(samples.T), cov[0], atol=tol)


def test_exact_covariance_matches_rejection_sampling_of_the_joint_and_printed_eq9_does_not():
    """Condition by sampling the joint mixture near x; the paper's printed eq. 9 misses badly."""
    rng = np.random.default_rng(6)
    p = q = 1
    weights = np.array([0.5, 0.5])
    means = np.array([[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    covs = np.array([np.diag([0.3, 1.0, 1.0])] * 2)
    n = 2_000_000
    which = rng.choice(2, size=n, p=weights)
    joint = means[which] + rng.standard_normal((n, 3)) * np.sqrt(np.diag(covs[0]))
    near = np.all(np.abs(joint[:, 1:] - [0.1, -0.1]) < 0.05, axis=1)
    r = joint[near, 0]
    assert r.size > 1000
    predictor = ForcePredictor(weights, means, covs, p, support_levels=None)
    mean, cov = predictor.predict_one(np.array([0.1]), -0.1)
    assert abs(r.mean() - mean[0]) < 0.15
    assert abs(r.var() - cov[0, 0]) < 0.1 * cov[0, 0]
    w = np.array([0.5, 0.5])
    mu_i, sig_i = means[:, 0], covs[:, 0, 0]
    printed = np.sum(w**2 * (mu_i**2 + sig_i)) - np.sum(w * mu_i) ** 2
    assert abs(r.var() - printed) > 0.4 * r.var()


def test_weighted_squares_approximation_is_an_explicit_option():
    rng = np.random.default_rng(7)
    weights, means, covs = random_mixture(4, 2, 2, rng)
    cg = ConditionalGMM.from_joint(weights, means, covs, 2)
    x = _queries(means, 2, 2, rng, n=5)
    resp = np.exp(cg.log_responsibilities(x))
    expected = np.einsum("nk,kpq->npq", resp**2, cg.cond_cov)
    predictor = ForcePredictor(weights, means, covs, 2, support_levels=None,
                               covariance="weighted_squares_approximation")
    np.testing.assert_allclose(predictor.predict_batch(x[:, :2], x[:, 2]).covariance, expected, atol=1e-12)
    np.testing.assert_allclose(predictor.predict_one(x[0, :2], x[0, 2])[1], expected[0], atol=1e-12)
    with pytest.raises(ValueError, match="covariance must be one of"):
        ForcePredictor(weights, means, covs, 2, covariance="paper_eq9")


def test_log_space_responsibilities_stay_finite_far_away():
    rng = np.random.default_rng(8)
    weights, means, covs = random_mixture(4, 1, 1, rng)
    cg = ConditionalGMM.from_joint(weights, means, covs, 1)
    log_resp = cg.log_responsibilities(np.array([[1e4, -1e4]]))
    assert not np.any(np.isnan(log_resp)) and np.all(log_resp <= 0)
    assert np.isclose(np.exp(log_resp).sum(), 1.0)


def test_marginal_force_is_the_mixture_moments_of_r():
    rng = np.random.default_rng(9)
    weights, means, covs = random_mixture(3, 2, 1, rng)
    mean, cov = marginal_force(weights, means, covs, 2)
    # gmr has no GMM.marginalize: a mixture of the components' r-blocks, collapsed, is the same.
    full = GMM(n_components=3, priors=weights, means=means[:, :2], covariances=covs[:, :2, :2]).to_mvn()
    np.testing.assert_allclose(mean, full.mean, atol=1e-12)
    np.testing.assert_allclose(cov, full.covariance, atol=1e-12)
    second = np.einsum("k,kpq->pq", weights, covs[:, :2, :2] + np.einsum("kp,kq->kpq", means[:, :2], means[:, :2]))
    np.testing.assert_allclose(cov, second - np.outer(mean, mean), atol=1e-12)


def test_invalid_mixtures_are_rejected():
    rng = np.random.default_rng(11)
    weights, means, covs = random_mixture(2, 1, 1, rng)
    with pytest.raises(ValueError, match="sum to 1"):
        ConditionalGMM.from_joint(weights * 2, means, covs, 1)
    with pytest.raises(ValueError, match="covariances must have shape"):
        ConditionalGMM.from_joint(weights, means, covs[:, :2, :2], 1)
    with pytest.raises(ValueError, match="p <= D - 2"):
        ConditionalGMM.from_joint(weights, means, covs, 2)
    bad = covs.copy()
    bad[0, 1:, 1:] = np.array([[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="not positive definite"):
        ConditionalGMM.from_joint(weights, means, bad, 1)


@pytest.mark.parametrize("outputs,inputs", [((1,), (0, 3)), ((0, 2), (4,)), ((3,), (2, 0)), ((0, 1), ())])
def test_condition_on_any_subset_agrees_with_gmr_package(outputs, inputs):
    """The one kernel: any outputs given any inputs (in their order), the rest marginalised."""
    from learner.gmr import condition

    rng = np.random.default_rng(len(inputs) + 7 * outputs[0])
    weights, means, covs = random_mixture(4, 2, 2, rng)
    keep = list(outputs) + list(inputs)
    marginal = GMM(n_components=4, priors=weights, means=means[:, keep],
                   covariances=covs[:, keep][:, :, keep])
    cg = condition(weights, means, covs, outputs, inputs)
    x = means[rng.integers(4, size=6)][:, list(inputs)] + 0.5 * rng.normal(size=(6, len(inputs)))
    mean, cov = cg.moments(x)
    for xi, m, c in zip(x, mean, cov):
        ref = (marginal.condition(np.arange(len(outputs), len(keep)), xi).to_mvn() if inputs
               else marginal.to_mvn())
        np.testing.assert_allclose(m, ref.mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(c, ref.covariance, rtol=0, atol=1e-9)


def test_condition_refuses_overlapping_or_missing_dimensions():
    from learner.gmr import condition

    weights, means, covs = random_mixture(2, 1, 1, np.random.default_rng(5))
    for outputs, inputs in (((0,), (0, 1)), ((), (1,)), ((0,), (3,)), ((-1,), (1,))):
        with pytest.raises(ValueError, match="distinct dimensions of 0..2"):
            condition(weights, means, covs, outputs, inputs)
