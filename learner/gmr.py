"""Gaussian Mixture Regression with two inputs (paper Theorem 1, eq. 6–9), pure numpy.

The joint vector of every component is ordered ``[r (p), h (q), t (1)]``; the *input* is
``x = [h; t]`` of dimension ``m = q + 1`` and the output is the force ``r`` (p). Per component i
(Theorem 1, Schur-complement form)::

    G_i  = Σ_i^{r,in} (Σ_i^{in,in})⁻¹                         regression gain   (p, m) = [A_i B_i]
    μ̂_i = μ_i^r + G_i (x − μ_i^in)  = G_i x + c_i             conditional mean  (p,)
    Σ̂_i = Σ_i^{rr} − G_i Σ_i^{in,r}                           conditional cov   (p, p), constant

and the responsibilities (eq. 8) ``ϖ_i ∝ π_i N(x | μ_i^in, Σ_i^{in,in})`` are computed in log
space. The mixture moments are the exact law of total covariance::

    μ̂ = Σ ϖ_i μ̂_i,     Σ̂ = Σ ϖ_i (Σ̂_i + μ̂_i μ̂_iᵀ) − μ̂ μ̂ᵀ

(evaluated in the centred form ``Σ ϖ_i Σ̂_i + Σ ϖ_i (μ̂_i − μ̂)(μ̂_i − μ̂)ᵀ``, which cannot go
indefinite by cancellation). The common ``Σ ϖ_i² Σ̂_i`` approximation is available under the
name ``"weighted_squares_approximation"``. The paper's printed eq. 9,
``Σ ϖ_i² (μ̂_i² + Σ̂_i) − (Σ ϖ_i μ̂_i)²``, is not a moment formula and is deliberately not offered.

Everything that does not depend on the query is precomputed once in :class:`ConditionalGMM`,
so a query is two small matrix products, a log-sum-exp and the moment sums — no ``np.linalg``.

:func:`condition` is the one place a mixture is conditioned: on any subset of its dimensions,
the others marginalised (the marginal of a mixture keeps the weights and drops their rows and
columns). Every conditional the project uses is one of its cases: ``[h; t]``
(:meth:`ConditionalGMM.from_joint`, compiled for the 1 kHz loop by :mod:`learner.gmr_query`),
``t`` alone (:mod:`learner.time_reference`) and no input at all (:func:`marginal_force`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "MIXTURE_COVARIANCES",
    "ConditionalGMM",
    "condition",
    "AppendixSolution",
    "appendix_block_solution",
    "check_mixture",
    "marginal_force",
]

#: Names accepted for the mixture covariance: the exact one (default) and the approximation.
MIXTURE_COVARIANCES = ("total", "weighted_squares_approximation")

_LOG_2PI = math.log(2.0 * math.pi)


def check_mixture(weights, means, covariances, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate a joint GMM: weights (K,), means (K, D), covariances (K, D, D); p force dims."""
    w, mu, cov = _check_arrays(weights, means, covariances)
    d = mu.shape[1]
    if not 1 <= p <= d - 2:
        raise ValueError(f"need 1 <= p <= D - 2 (at least one hand axis and time); got p={p}, D={d}")
    return w, mu, cov


def _check_arrays(weights, means, covariances) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shapes, finiteness, normalised weights and symmetric covariances of any mixture."""
    w = np.asarray(weights, dtype=float)
    mu = np.asarray(means, dtype=float)
    cov = np.asarray(covariances, dtype=float)
    if w.ndim != 1 or w.size == 0:
        raise ValueError(f"weights must have shape (K,) with K >= 1; got shape {w.shape}")
    k = w.size
    if mu.ndim != 2 or mu.shape[0] != k:
        raise ValueError(f"means must have shape ({k}, D); got shape {mu.shape}")
    d = mu.shape[1]
    if cov.shape != (k, d, d):
        raise ValueError(f"covariances must have shape ({k}, {d}, {d}); got shape {cov.shape}")
    for name, arr in (("weights", w), ("means", mu), ("covariances", cov)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contain NaN/inf values")
    if np.any(w < 0) or abs(w.sum() - 1.0) > 1e-8:
        raise ValueError(f"weights must be non-negative and sum to 1; got sum {w.sum()!r}")
    if not np.allclose(cov, np.swapaxes(cov, 1, 2), rtol=1e-10, atol=0.0):
        raise ValueError("covariances must be symmetric")
    return w, mu, cov


@dataclass(frozen=True, eq=False)
class ConditionalGMM:
    """The precomputed conditional form of a GMM: outputs r (p dims) given inputs x (m dims).

    Made by :func:`condition`; for the joint model's ``x = [h; t]`` (m = q + 1) by
    :meth:`from_joint`. Shapes, with K components:
    ``input_mean`` (K, m) the μ_i^in; ``log_norm`` (K,) = log π_i − ½ (m log 2π + log det Σ_i^{in,in});
    ``whiten`` (K·m, m) stacks the L_i⁻¹ with Σ_i^{in,in} = L_i L_iᵀ, ``whiten_offset`` (K·m,)
    stacks L_i⁻¹ μ_i^in, so ``z_i = L_i⁻¹ (x − μ_i^in)``;
    ``gain`` (K, p, m) the G_i, ``offset`` (K, p) the c_i = μ_i^r − G_i μ_i^in,
    ``cond_cov`` (K, p, p) the Σ̂_i. With m = 0 it is the marginal of r: the ϖ_i are the π_i.
    """

    p: int
    m: int
    input_mean: np.ndarray
    log_norm: np.ndarray
    whiten: np.ndarray
    whiten_offset: np.ndarray
    gain: np.ndarray
    offset: np.ndarray
    cond_cov: np.ndarray

    @property
    def n_components(self) -> int:
        return int(self.log_norm.size)

    @property
    def q(self) -> int:
        """Hand dimensions m − 1, when the inputs are ``[h; t]``."""
        return self.m - 1

    @property
    def input_precision(self) -> np.ndarray:
        """(Σ_i^{in,in})⁻¹ = L_i⁻ᵀ L_i⁻¹: (K, m, m)."""
        white = self.whiten.reshape(self.n_components, self.m, self.m)
        return np.einsum("kji,kjl->kil", white, white)

    @classmethod
    def from_joint(cls, weights, means, covariances, p: int) -> "ConditionalGMM":
        """Condition a joint GMM (order ``[r, h, t]``) on its last D − p dimensions."""
        w, mu, cov = check_mixture(weights, means, covariances, p)
        d = mu.shape[1]
        return condition(w, mu, cov, range(p), range(p, d))

    def mahalanobis2(self, x: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance of inputs x (n, m) to each component's input part: (n, K)."""
        z = x @ self.whiten.T - self.whiten_offset
        z = z.reshape(x.shape[0], self.n_components, self.m)
        return np.einsum("nkm,nkm->nk", z, z)

    def log_responsibilities(self, x: np.ndarray) -> np.ndarray:
        """Normalised log ϖ (n, K) for inputs x (n, m), by log-sum-exp (eq. 8)."""
        shifted = self._shifted_log_pdf(x)
        return shifted - np.log(np.sum(np.exp(shifted), axis=1, keepdims=True))

    def responsibilities(self, x: np.ndarray) -> np.ndarray:
        """ϖ (n, K) for inputs x (n, m) (eq. 8); the log-sum-exp's shift, without its log."""
        resp = np.exp(self._shifted_log_pdf(x))
        return resp / np.sum(resp, axis=1, keepdims=True)

    def _shifted_log_pdf(self, x: np.ndarray) -> np.ndarray:
        """log π_i N(x | ·) − its largest value per row (so the largest term is exp(0) = 1)."""
        log_p = self.log_norm - 0.5 * self.mahalanobis2(x)
        top = np.max(log_p, axis=1, keepdims=True)
        with np.errstate(invalid="ignore"):
            return log_p - top

    def component_means(self, x: np.ndarray) -> np.ndarray:
        """μ̂_i(x) = G_i x + c_i for inputs x (n, m): (n, K, p)."""
        return np.einsum("kpm,nm->nkp", self.gain, x) + self.offset

    def moments(self, x: np.ndarray, covariance: str = "total") -> tuple[np.ndarray, np.ndarray]:
        """Mixture mean (n, p) and covariance (n, p, p) of r given inputs x (n, m)."""
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise ValueError(f"inputs must have shape (n, {self.m}); got shape {x.shape}")
        return self.moments_from(self.responsibilities(x), self.component_means(x), covariance)

    def moments_from(self, resp, comp_means, covariance: str = "total"):
        """Mixture moments from responsibilities (n, K) and component means (n, K, p)."""
        # matmul rather than einsum: a three-operand einsum is not BLAS, and this sum is most of
        # the cost of tabulating E[r | t] when a model arrives (learner.time_reference.TimeTable).
        n, k, p = comp_means.shape
        mean = np.matmul(resp[:, None, :], comp_means)[:, 0]
        flat_cov = self.cond_cov.reshape(k, p * p)
        if covariance == "total":
            dev = comp_means - mean[:, None, :]
            cov = (resp @ flat_cov).reshape(n, p, p)
            cov += np.matmul(np.swapaxes(dev * resp[:, :, None], 1, 2), dev)
        elif covariance == "weighted_squares_approximation":
            cov = ((resp * resp) @ flat_cov).reshape(n, p, p)
        else:
            raise ValueError(f"covariance must be one of {MIXTURE_COVARIANCES}; got {covariance!r}")
        return mean, cov


def condition(weights, means, covariances, outputs, inputs) -> ConditionalGMM:
    """The GMM of dimensions ``outputs`` given dimensions ``inputs`` (both index sequences into D).

    Dimensions in neither are marginalised; ``x``'s columns follow the order of ``inputs``, which
    may be empty (then the result is the marginal of the outputs). Raises ValueError on an
    invalid mixture, bad indices or an input block that is not positive definite.
    """
    w, mu, cov = _check_arrays(weights, means, covariances)
    k, d = mu.shape
    out, inp = _dimensions(outputs, inputs, d)
    p, m = out.size, inp.size
    s_rr, s_ri, s_ii = (cov[:, rows][:, :, cols] for rows, cols in ((out, out), (out, inp), (inp, inp)))
    try:
        chol = np.linalg.cholesky(s_ii)
    except np.linalg.LinAlgError:
        raise ValueError("an input block Σ^{in,in} is not positive definite") from None
    eye = np.broadcast_to(np.eye(m), (k, m, m))
    chol_inv = np.linalg.solve(chol, eye)
    # G = Σ_ri Σ_ii⁻¹ via two triangular solves: Σ_ii⁻¹ = L⁻ᵀ L⁻¹.
    gain = np.einsum("kpm,kjm,kjn->kpn", s_ri, chol_inv, chol_inv)
    cond_cov = s_rr - np.einsum("kpm,kqm->kpq", gain, s_ri)
    cond_cov = 0.5 * (cond_cov + np.swapaxes(cond_cov, 1, 2))
    with np.errstate(divide="ignore"):
        log_w = np.log(w)
    log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
    mu_in = mu[:, inp]
    return ConditionalGMM(
        p=p,
        m=m,
        input_mean=mu_in.copy(),
        log_norm=log_w - 0.5 * (m * _LOG_2PI + log_det),
        whiten=chol_inv.reshape(k * m, m),
        whiten_offset=np.einsum("kij,kj->ki", chol_inv, mu_in).reshape(k * m),
        gain=gain,
        offset=mu[:, out] - np.einsum("kpm,km->kp", gain, mu_in),
        cond_cov=cond_cov,
    )


def _dimensions(outputs, inputs, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Output and input indices as int arrays: distinct, within 0..D−1, at least one output."""
    out = np.asarray(list(outputs), dtype=int).reshape(-1)
    inp = np.asarray(list(inputs), dtype=int).reshape(-1)
    both = np.concatenate([out, inp])
    if out.size == 0 or np.any(both < 0) or np.any(both >= d) or np.unique(both).size != both.size:
        raise ValueError(f"outputs {out.tolist()} and inputs {inp.tolist()} must be distinct dimensions "
                         f"of 0..{d - 1}, with at least one output")
    return out, inp


def marginal_force(weights, means, covariances, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean (p,) and total covariance (p, p) of r under the whole mixture, ignoring the inputs."""
    w, mu, cov = check_mixture(weights, means, covariances, p)
    mean, total = condition(w, mu, cov, range(p), ()).moments(np.empty((1, 0)))
    # An array of its own, not a row of a (1, p) one: the 1 kHz predictor adds it every query.
    return mean[0].copy(), 0.5 * (total[0] + total[0].T)


class AppendixSolution(NamedTuple):
    """The appendix's block quantities for one Gaussian (shapes with p force dims, q hand dims).

    ``M`` (p, q), ``N`` (p, 1) solve ``Σ_rh + M Σ_hh + N Σ_th = 0``, ``Σ_rt + M Σ_ht + N Σ_tt = 0``;
    ``A = −M``, ``B = −N``, ``C = μ^r + M μ^h + N μ^t`` (p,); ``covariance`` = var(z) (p, p).
    """

    M: np.ndarray
    N: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    covariance: np.ndarray


def appendix_block_solution(mean, covariance, p: int) -> AppendixSolution:
    """Theorem 1 by the appendix's block formulas for one Gaussian, mean (D,), cov (D, D).

    Used only to test the Schur form. The printed M and N are correct::

        N = (Σ_rt − Σ_rh Σ_hh⁻¹ Σ_ht)(Σ_th Σ_hh⁻¹ Σ_ht − Σ_tt)⁻¹
        M = (Σ_rh − Σ_rt Σ_tt⁻¹ Σ_th)(Σ_ht Σ_tt⁻¹ Σ_th − Σ_hh)⁻¹

    i.e. ``[M N] = −Σ_{r,in} Σ_{in,in}⁻¹ = −G``. The variance is not as printed. With
    ``z = r + M h + N t`` independent of (h, t), ``Σ̂ = var(z) = [I M N] Σ [I M N]ᵀ``. Expanding,
    the cross terms ``Σ_{r,in}[M N]ᵀ + [M N]Σ_{in,r} = −2 G Σ_{in,r}`` are what the appendix drops,
    so its final "equivalently" form
    ``Σ_rr + M Σ_hh Mᵀ + N Σ_tt Nᵀ + M Σ_ht Nᵀ + N Σ_th Mᵀ = Σ_rr + [M N] Σ_in [M N]ᵀ``
    has the wrong sign: the correct value is ``Σ_rr − [M N] Σ_in [M N]ᵀ`` (= the Schur complement
    ``Σ_rr − G Σ_{in,r}``). The intermediate "var(z) + M Σ_ht Nᵀ + N Σ_th Mᵀ" is also wrong; var(z)
    alone is the answer. This function returns var(z) computed from its definition.
    """
    mu = np.asarray(mean, dtype=float)
    s = np.asarray(covariance, dtype=float)
    d = mu.size
    r, h, t = slice(0, p), slice(p, d - 1), slice(d - 1, d)
    s_hh_inv = np.linalg.inv(s[h, h])
    s_tt_inv = np.linalg.inv(s[t, t])
    n_mat = (s[r, t] - s[r, h] @ s_hh_inv @ s[h, t]) @ np.linalg.inv(
        s[t, h] @ s_hh_inv @ s[h, t] - s[t, t]
    )
    m_mat = (s[r, h] - s[r, t] @ s_tt_inv @ s[t, h]) @ np.linalg.inv(
        s[h, t] @ s_tt_inv @ s[t, h] - s[h, h]
    )
    c = mu[r] + m_mat @ mu[h] + n_mat @ mu[t]
    lin = np.hstack([np.eye(p), m_mat, n_mat])
    return AppendixSolution(m_mat, n_mat, -m_mat, -n_mat, c, lin @ s @ lin.T)

