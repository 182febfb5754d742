"""The GMR query compiled for the 1 kHz loop, with an honest answer outside the data's support.

:class:`learner.gmr.ConditionalGMM` is the readable Schur-complement form. Here the same
quantities are rewritten as polynomials in the (standardised) input, so one query is *one*
small matrix product. For input x̃ = (x − x₀) / s and features
``φ(x̃) = [1, x̃_1..x̃_m, x̃_i x̃_j (i ≤ j)]``, every quantity GMR needs is linear in φ:

- the squared Mahalanobis distance to component i (quadratic in x̃) and with it log π_i N(x | ·);
- the component mean μ̂_i(x) − r₀ (linear in x̃);
- the component second moment Σ̂_i + (μ̂_i − r₀)(μ̂_i − r₀)ᵀ (quadratic in x̃).

So ``φ @ W`` yields them all, the responsibilities follow by log-sum-exp, and the mixture moments
are ``w @ block``: ``μ̂ = r₀ + Σ ϖ_i (μ̂_i − r₀)`` and the exact law of total covariance
``Σ ϖ_i (Σ̂_i + (μ̂_i − r₀)(μ̂_i − r₀)ᵀ) − (μ̂ − r₀)(μ̂ − r₀)ᵀ``. Centring the input at the
mixture's input mean x₀ (scaled by its spread s) and the force at the marginal force mean r₀
keeps every term O(data spread), so the expanded forms lose no meaningful precision.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from learner.gmr import MIXTURE_COVARIANCES, ConditionalGMM, check_mixture, marginal_force

__all__ = ["ForcePredictor", "Prediction", "DEFAULT_SUPPORT_LEVELS"]

#: χ² levels where the fallback starts (full GMR below) and where it is complete.
DEFAULT_SUPPORT_LEVELS = (0.999, 1.0 - 1e-9)

# Beyond this many input standard deviations the answer is the marginal without computing φ.
_FAR_LIMIT = 1e6


class Prediction(NamedTuple):
    """A force prediction with its extrapolation diagnostics (one query, or a batch of n).

    ``mean`` (p,) / (n, p) N; ``covariance`` (p, p) / (n, p, p) N²; ``std`` (p,) / (n, p) N, the
    per-axis standard deviation sqrt(diag Σ̂); ``support`` in [0, 1]: 1 inside the data's support,
    0 when the answer is entirely the marginal force distribution; ``mahalanobis`` the distance of
    the (time-clamped) input to the nearest component; ``extrapolated`` True when ``support < 1``
    or t was clamped to the trained time range.
    """

    mean: np.ndarray
    covariance: np.ndarray
    std: np.ndarray
    support: float | np.ndarray
    mahalanobis: float | np.ndarray
    extrapolated: bool | np.ndarray


def _poly_coeffs(quad: np.ndarray, lin: np.ndarray, const: np.ndarray) -> np.ndarray:
    """Coefficients on φ of ``x̃ᵀ Q x̃ + aᵀ x̃ + c``; Q (..., m, m) symmetric → (..., F)."""
    m = quad.shape[-1]
    iu, ju = np.triu_indices(m)
    cross = quad[..., iu, ju] * np.where(iu == ju, 1.0, 2.0)
    return np.concatenate([const[..., None], lin, cross], axis=-1)


class ForcePredictor:
    """GMR of force r (p) on ``[h (q), t]`` for a joint mixture, precomputed once.

    Out of support, two steps:

    1. t is clamped to ``time_range_s``: past the end of every trial the model answers as at the
       end (a component's linear extrapolation in t means nothing there).
    2. With d the Mahalanobis distance of ``[h; t]`` to the *nearest* component's input Gaussian
       and ``d_in``, ``d_out`` the square roots of the χ²_m quantiles at ``support_levels``, the
       GMR answer N(μ̂, Σ̂) is mixed with the marginal force distribution N(μ_r, Σ_r) of the whole
       mixture with weight λ = smoothstep((d − d_in)/(d_out − d_in)); the result is that two-part
       mixture's moments, ``(1−λ) μ̂ + λ μ_r`` and
       ``(1−λ) Σ̂ + λ Σ_r + λ(1−λ)(μ̂ − μ_r)(μ̂ − μ_r)ᵀ``. Inside the support it is exactly GMR;
       far away exactly the marginal — "the therapist applied forces like these; which one, the
       model cannot say" — finite and as wide as all demonstrated forces, instead of the nearest
       component's narrow Σ̂_i and its unbounded linear extrapolation. ``support = 1 − λ``.

    ``support_levels=None`` disables step 2 and ``time_range_s=None`` step 1 (pure GMR; only
    inputs beyond 10⁶ input standard deviations, where the polynomial form would overflow, still
    get the marginal).
    ``covariance`` is ``"total"`` (exact, default) or ``"weighted_squares_approximation"``.
    """

    def __init__(
        self,
        weights,
        means,
        covariances,
        p: int,
        time_range_s: tuple[float, float] | None = None,
        support_levels: tuple[float, float] | None = DEFAULT_SUPPORT_LEVELS,
        covariance: str = "total",
    ):
        if covariance not in MIXTURE_COVARIANCES:
            raise ValueError(f"covariance must be one of {MIXTURE_COVARIANCES}; got {covariance!r}")
        w, mu, cov = check_mixture(weights, means, covariances, p)
        cg = ConditionalGMM.from_joint(w, mu, cov, p)
        self.conditional = cg
        self.p, self.q, self.covariance = p, cg.q, covariance
        self.marginal_mean, self.marginal_cov = marginal_force(w, mu, cov, p)
        self._set_time_range(time_range_s)
        self._set_support(support_levels, cg.m)
        # Input reference: mixture input mean and spread (both only for conditioning numbers).
        self._x0 = w @ mu[:, p:]
        self._s = np.sqrt(np.einsum("k,kii->i", w, cov[:, p:, p:]) + w @ (mu[:, p:] - self._x0) ** 2)
        self._x0_list, self._s_list = self._x0.tolist(), self._s.tolist()
        self._pairs = [(i, j) for i in range(cg.m) for j in range(i, cg.m)]
        self._weight_sq = covariance != "total"
        self._k = cg.n_components
        self._width = 1 + p + p * p
        self._w = self._compile(cg)

    def _set_time_range(self, time_range_s) -> None:
        if time_range_s is None:
            self.time_range_s = None
            self._t_lo, self._t_hi = -math.inf, math.inf
            return
        lo, hi = float(time_range_s[0]), float(time_range_s[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"time_range_s must be finite with lo <= hi; got {time_range_s!r}")
        self.time_range_s = (lo, hi)
        self._t_lo, self._t_hi = lo, hi

    def _set_support(self, support_levels, m: int) -> None:
        self.support_levels = None if support_levels is None else tuple(float(v) for v in support_levels)
        if support_levels is None:
            self._d_in = self._d_out = math.inf
            return
        from scipy.stats import chi2

        lo, hi = self.support_levels
        if not 0.0 < lo < hi < 1.0:
            raise ValueError(f"support_levels must satisfy 0 < lo < hi < 1; got {support_levels!r}")
        self._d_in, self._d_out = math.sqrt(chi2.ppf(lo, m)), math.sqrt(chi2.ppf(hi, m))

    def _compile(self, cg: ConditionalGMM) -> np.ndarray:
        """W (F, 2K + K(1 + p + p²)): columns [maha² (K) | log π N (K) | per component block]."""
        k, p, m = cg.n_components, cg.p, cg.m
        scale = np.diag(self._s)
        prec = cg.input_precision
        delta = self._x0 - cg.input_mean
        maha = _poly_coeffs(
            scale @ prec @ scale,
            2.0 * np.einsum("ij,kjl,kl->ki", scale, prec, delta),
            np.einsum("ki,kij,kj->k", delta, prec, delta),
        )
        log_pdf = -0.5 * maha
        log_pdf[:, 0] += cg.log_norm
        gain = cg.gain @ scale  # (K, p, m)
        lin0 = np.einsum("kpm,m->kp", cg.gain, self._x0) + cg.offset - self.marginal_mean
        zeros_q, n_f = np.zeros((k, m, m)), maha.shape[1]
        block = np.empty((k, self._width, n_f))
        block[:, 0] = _poly_coeffs(zeros_q, np.zeros((k, m)), np.ones(k))
        block[:, 1 : 1 + p] = _poly_coeffs(np.zeros((k, p, m, m)), gain, lin0)
        outer = np.einsum("kai,kbj->kabij", gain, gain)
        block[:, 1 + p :] = _poly_coeffs(
            0.5 * (outer + np.swapaxes(outer, 3, 4)),
            np.einsum("kai,kb->kabi", gain, lin0) + np.einsum("ka,kbi->kabi", lin0, gain),
            np.einsum("ka,kb->kab", lin0, lin0) + cg.cond_cov,
        ).reshape(k, p * p, n_f)
        cols = np.concatenate([maha.T, log_pdf.T, block.reshape(k * self._width, n_f).T], axis=1)
        return np.ascontiguousarray(cols)

    # -- single query: the control loop's path ---------------------------------------------
    def predict_one(self, h, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean (p,) N and covariance (p, p) N² of the force at hand position h (q,) m, time t s."""
        out = self._one(h, t)
        return out[0], out[1]

    def predict_detail(self, h, t: float) -> Prediction:
        """Like :meth:`predict_one`, plus per-axis std, support score and extrapolation flag."""
        mean, cov, support, dist, clamped = self._one(h, t)
        std = np.sqrt(np.maximum(np.diagonal(cov), 0.0))
        return Prediction(mean, cov, std, support, dist, clamped or support < 1.0)

    def _one(self, h, t):
        hs = h.tolist() if isinstance(h, np.ndarray) else h
        if not isinstance(hs, (list, tuple)) or len(hs) != self.q or np.ndim(h) != 1:
            raise ValueError(f"h must have shape ({self.q},); got shape {np.shape(h)}")
        tf = float(t)
        clamped = tf < self._t_lo or tf > self._t_hi
        tc = self._t_hi if tf > self._t_hi else (self._t_lo if tf < self._t_lo else tf)
        x0, s = self._x0_list, self._s_list
        xs = [(float(v) - x0[i]) / s[i] for i, v in enumerate(hs)]
        xs.append((tc - x0[-1]) / s[-1])
        if not math.isfinite(sum(xs)) or not math.isfinite(tf):
            if not all(math.isfinite(v) for v in (*hs, tf)):
                raise ValueError(f"h and t must be finite; got h={list(hs)}, t={t!r}")
        if max(map(abs, xs)) > _FAR_LIMIT:
            return self._marginal_one(hs, tc, clamped)
        phi = [1.0, *xs]
        phi.extend([xs[i] * xs[j] for i, j in self._pairs])
        row = np.array(phi) @ self._w
        k = self._k
        d2 = max(min(row[:k].tolist()), 0.0)
        dist = math.sqrt(d2)
        if dist >= self._d_out:
            return self.marginal_mean.copy(), self.marginal_cov.copy(), 0.0, dist, clamped
        log_pdf = row[k : 2 * k]
        w = np.exp(log_pdf - max(log_pdf.tolist()))
        blocks = row[2 * k :].reshape(k, self._width)
        mom = w @ blocks
        mom *= 1.0 / mom[0]
        p = self.p
        dmean = mom[1 : 1 + p]
        if self._weight_sq:
            wn = w * (1.0 / w.sum())
            cov = ((wn * wn) @ self.conditional.cond_cov.reshape(k, p * p)).reshape(p, p)
        else:
            cov = mom[1 + p :].reshape(p, p) - dmean[:, None] * dmean
        if dist <= self._d_in:
            return dmean + self.marginal_mean, cov, 1.0, dist, clamped
        lam = _smoothstep((dist - self._d_in) / (self._d_out - self._d_in))
        mean = dmean * (1.0 - lam) + self.marginal_mean
        cov = (1.0 - lam) * cov + lam * self.marginal_cov + (lam * (1.0 - lam)) * np.outer(dmean, dmean)
        return mean, cov, 1.0 - lam, dist, clamped

    def _marginal_one(self, hs, tc, clamped):
        x = np.array([[*hs, tc]], dtype=float)
        with np.errstate(over="ignore", invalid="ignore"):
            d2 = float(np.min(self.conditional.mahalanobis2(x)))
        dist = math.sqrt(d2) if d2 == d2 else math.inf
        return self.marginal_mean.copy(), self.marginal_cov.copy(), 0.0, dist, clamped

    # -- batch -----------------------------------------------------------------------------
    def predict_batch(self, h, t, chunk: int = 16384) -> Prediction:
        """Batch query: h (n, q) m, t (n,) s → :class:`Prediction` with (n, ...) fields."""
        hh = np.asarray(h, dtype=float)
        tt = np.asarray(t, dtype=float)
        if hh.ndim != 2 or hh.shape[1] != self.q or tt.shape != (hh.shape[0],):
            raise ValueError(
                f"batch needs h of shape (n, {self.q}) and t of shape (n,); got h {hh.shape}, t {tt.shape}"
            )
        bad = int(np.count_nonzero(~np.isfinite(hh)) + np.count_nonzero(~np.isfinite(tt)))
        if bad:
            raise ValueError(f"h and t must be finite; got {bad} NaN/inf value(s)")
        parts = [self._batch(hh[i : i + chunk], tt[i : i + chunk]) for i in range(0, max(len(tt), 1), chunk)]
        return Prediction(*(np.concatenate([part[j] for part in parts]) for j in range(6)))

    def _batch(self, h, t):
        n, k, p = t.shape[0], self._k, self.p
        clamped = (t < self._t_lo) | (t > self._t_hi)
        x = (np.column_stack([h, np.clip(t, self._t_lo, self._t_hi)]) - self._x0) / self._s
        near = np.max(np.abs(x), axis=1, initial=0.0) <= _FAR_LIMIT
        xn = x[near]
        iu, ju = np.triu_indices(xn.shape[1])
        phi = np.concatenate([np.ones((xn.shape[0], 1)), xn, xn[:, iu] * xn[:, ju]], axis=1)
        rows = phi @ self._w
        dist = np.full(n, math.inf)
        dist[near] = np.sqrt(np.maximum(rows[:, :k].min(axis=1), 0.0))
        log_pdf = rows[:, k : 2 * k]
        w = np.exp(log_pdf - log_pdf.max(axis=1, keepdims=True))
        mom = np.einsum("nk,nkc->nc", w, rows[:, 2 * k :].reshape(-1, k, self._width))
        mom /= mom[:, :1]
        dmean = mom[:, 1 : 1 + p]
        if self._weight_sq:
            wn = w / w.sum(axis=1, keepdims=True)
            cov_n = np.einsum("nk,kpq->npq", wn * wn, self.conditional.cond_cov)
        else:
            cov_n = mom[:, 1 + p :].reshape(-1, p, p) - dmean[:, :, None] * dmean[:, None, :]
        if math.isfinite(self._d_in):
            lam = _smoothstep((dist[near] - self._d_in) / (self._d_out - self._d_in))
        else:
            lam = np.zeros(xn.shape[0])
        l1, l2 = lam[:, None], lam[:, None, None]
        mean = np.broadcast_to(self.marginal_mean, (n, p)).copy()
        cov = np.broadcast_to(self.marginal_cov, (n, p, p)).copy()
        mean[near] += (1.0 - l1) * dmean
        cov[near] = (1.0 - l2) * cov_n + l2 * self.marginal_cov
        cov[near] += (l2 * (1.0 - l2)) * dmean[:, :, None] * dmean[:, None, :]
        support = np.zeros(n)
        support[near] = 1.0 - lam
        std = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
        return mean, cov, std, support, dist, clamped | (support < 1.0)


def _smoothstep(u):
    """C¹ ramp from 0 (u ≤ 0) to 1 (u ≥ 1); works on floats and arrays."""
    u = np.clip(u, 0.0, 1.0)
    out = u * u * (3.0 - 2.0 * u)
    return float(out) if np.ndim(out) == 0 else out
