"""Choosing the number of mixture components K: held-out-demonstration likelihood.

BIC on 100 Hz demonstrations picks the top of any range it is given (K = 10 of 1..10 on every
door and cake set): consecutive samples are near-duplicates, so the likelihood term counts each
demonstration hundreds of times over while the penalty counts parameters once, and thinning the
samples does not cure it on smooth, nearly deterministic trajectories (BIC on one sample per
0.25 s still chose 9-10 for the door). What a model must do is predict a demonstration it has
not seen, so K is scored by exactly that: leave one demonstration out (beyond ``max_folds``
demonstrations, ``max_folds`` interleaved groups of them), fit each candidate K on the rest, and
average the log-likelihood per sample of the held-out rows. Correlated samples inside the
held-out trial weight it but cannot reward complexity: the trial played no part in the fit.
The score kept is the *negative* mean held-out log-likelihood (nats per sample, standardised
units), so that lower is better, as for BIC.

On smooth trajectories the held-out score still creeps down with every component once the shape
is captured (the pieces of a piecewise-linear fit get shorter), by less than its fold-to-fold
spread; so K is the smallest candidate whose score is within one standard error of the best one
(the one-standard-error rule of cross-validation, Hastie, Tibshirani & Friedman, *The Elements
of Statistical Learning*, 2nd ed., §7.10), the standard error being that of the best K's mean
over the folds.

The candidate fits are :class:`CandidateMixture`, an EM for full-covariance Gaussian mixtures
written with batched NumPy over the components: scikit-learn's ``GaussianMixture`` loops over
components in Python at every iteration (~1 ms per component per iteration at these sizes), and
the 10 × 5 candidate fits of a door-size set took 3.6 s CPU with it against 0.3 s with this
(same machine, same load). It is initialised deterministically by time: component i starts as
the i-th of K equal-count slices of the rows ordered by their last column (time, for the joint
``[r, h, t]`` samples), the natural first guess for a trajectory. The chosen model itself is
still fitted by scikit-learn (:class:`learner.impedance_model.ImpedanceModel`), warm-started from
the candidate fit of the winning K.

Pure: NumPy only, no clock, no I/O.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = ["CandidateMixture", "clock_stride", "demonstration_folds", "heldout_scores", "one_standard_error_k",
           "trial_clock_rows"]

_TINY = 10 * np.finfo(float).eps


def clock_stride(n_rows: int, max_rows: int) -> int:
    """The subsample's stride in samples: ``n_rows / max_rows`` rounded half up (at least 1).

    Rounded rather than ceiled so that a set whose rows are an exact multiple of ``max_rows``
    (25 six-second cake demonstrations at 100 Hz: 15 000 rows, 30 × 500) keeps its stride when
    each demonstration gains one final row (15 025 rows: ceil gives 31, half up 30). The
    subsample is therefore *about* ``max_rows`` rows (at most 1.5 × when the ratio is near 1).
    """
    return max(1, int(np.floor(int(n_rows) / max(int(max_rows), 1) + 0.5)))


def trial_clock_rows(rows: np.ndarray, trial_sizes: Sequence[int], max_rows: int) -> np.ndarray:
    """Indices of about ``max_rows`` of ``rows`` taken at instants of the trial clock.

    ``rows`` (n, D) are demonstrations one after another in the order of ``trial_sizes``, time
    in the last column (any units). With the recording's sample period dt (the median step of
    time inside a demonstration) and the stride s of :func:`clock_stride`, demonstration r of
    the m in ``rows`` is sampled at the instants t₀ + (⌊r·s/m⌋ + i·s)·dt (t₀ the earliest time
    of all), each taken as its nearest row within dt/2: the same instants whatever the row
    count, and the demonstrations staggered evenly over one stride so that together they cover
    the trial's time. The stride of a whole-array ``rows[::s]`` instead made every
    demonstration's moments depend on the row counts of those before it: with 600-row cake
    trials (s = 30) all 25 were sampled at the same 20 moments and K came out 8, with 599 or
    601 rows staggered and K = 9 (issue 14, docs/METHOD.md). Where the last column is not in
    time order inside a demonstration, each takes every s-th of its rows from row ⌊r·s/m⌋.
    """
    sizes = [int(v) for v in trial_sizes]
    n = rows.shape[0]
    if sum(sizes) != n:
        raise ValueError(f"trial_sizes {sizes} must sum to the {n} rows")
    stride = clock_stride(n, max_rows)
    if stride == 1:
        return np.arange(n)
    t = rows[:, -1]
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    bounds, m = list(zip(starts[:-1], starts[1:])), len(sizes)
    steps = [np.diff(t[a:b]) for a, b in bounds]
    if not all(np.all(d > 0) for d in steps):
        # the last column is not a clock (rows not in time order): the same stagger in rows
        return np.concatenate([np.arange(a + (r * stride) // m, b, stride) for r, (a, b) in enumerate(bounds)])
    dt = float(np.median(np.concatenate(steps))) if n > m else 1.0
    origin = float(t.min())
    picked = []
    for r, (a, b) in enumerate(bounds):
        tr = t[a:b]
        if tr.size == 1:
            picked.append(np.array([a]))
            continue
        phase = (r * stride) // m
        first = int(np.floor(((tr[0] - origin) / dt - phase) / stride)) - 1
        last = int(np.ceil(((tr[-1] - origin) / dt - phase) / stride)) + 1
        instants = origin + (phase + stride * np.arange(first, last + 1)) * dt
        k = np.clip(np.searchsorted(tr, instants), 1, tr.size - 1)
        k = k - ((instants - tr[k - 1]) < (tr[k] - instants))
        near = np.abs(tr[k] - instants) <= 0.5 * dt
        picked.append(a + np.unique(k[near]))
    return np.concatenate(picked)


class CandidateMixture:
    """K-component full-covariance Gaussian mixture fitted by EM, all components at once.

    ``reg_covar`` is added to every covariance's diagonal (as scikit-learn's); ``tol`` is on the
    change of the mean log-likelihood per sample. Learned: ``weights_`` (K,), ``means_`` (K, D),
    ``covariances_`` (K, D, D), ``precisions_`` (K, D, D), ``n_iter_``.
    """

    def __init__(self, n_components: int, reg_covar: float = 1e-6, tol: float = 1e-2, max_iter: int = 200):
        if n_components < 1:
            raise ValueError(f"n_components must be >= 1; got {n_components}")
        self.n_components, self.reg_covar, self.tol, self.max_iter = n_components, reg_covar, tol, max_iter

    def fit(self, x: np.ndarray) -> "CandidateMixture":
        """EM on rows ``x`` (n, D) from the time-slice start; returns ``self``."""
        n, k = x.shape[0], self.n_components
        if k > n:
            raise ValueError(f"More components ({k}) than samples ({n})")
        labels = np.empty(n, dtype=int)
        labels[np.argsort(x[:, -1], kind="stable")] = (np.arange(n) * k) // n
        resp = np.zeros((n, k))
        resp[np.arange(n), labels] = 1.0
        self._m_step(x, resp)
        previous = -math.inf
        for iteration in range(1, int(self.max_iter) + 1):
            log_prob = self._log_prob(x)
            top = log_prob.max(axis=0)
            log_norm = top + np.log(np.exp(log_prob - top).sum(axis=0))
            self._m_step(x, np.exp(log_prob - log_norm).T)
            current = float(log_norm.mean())
            if abs(current - previous) < self.tol:
                break
            previous = current
        self.n_iter_ = iteration
        return self

    def score(self, x: np.ndarray) -> float:
        """Mean log-likelihood per row of ``x`` (n, D) under the fitted mixture."""
        log_prob = self._log_prob(x)
        top = log_prob.max(axis=0)
        return float((top + np.log(np.exp(log_prob - top).sum(axis=0))).mean())

    def _m_step(self, x: np.ndarray, resp: np.ndarray) -> None:
        nk = resp.sum(axis=0) + _TINY
        self.weights_ = nk / nk.sum()
        self.means_ = (resp.T @ x) / nk[:, None]
        diff = x[None, :, :] - self.means_[:, None, :]  # (K, n, D)
        cov = np.matmul((diff * resp.T[:, :, None]).transpose(0, 2, 1), diff) / nk[:, None, None]
        self.covariances_ = cov + self.reg_covar * np.eye(x.shape[1])
        chol = np.linalg.cholesky(self.covariances_)
        self._inv_chol = np.linalg.inv(chol)
        self._log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
        self.precisions_ = np.matmul(self._inv_chol.transpose(0, 2, 1), self._inv_chol)

    def _log_prob(self, x: np.ndarray) -> np.ndarray:
        """(K, n) log π_k + log N(x | μ_k, Σ_k)."""
        diff = x[None, :, :] - self.means_[:, None, :]
        white = np.matmul(diff, self._inv_chol.transpose(0, 2, 1))
        const = np.log(self.weights_) - 0.5 * (x.shape[1] * math.log(2 * math.pi) + self._log_det)
        return const[:, None] - 0.5 * (white * white).sum(axis=2)


def demonstration_folds(trial_sizes: Sequence[int], max_folds: int = 5) -> list[np.ndarray]:
    """Held-out row indices per fold: one demonstration per fold (leave one out) for up to
    ``max_folds`` demonstrations, else demonstration i in fold i mod ``max_folds``.

    Raises ValueError with fewer than two demonstrations (nothing to hold out).
    """
    sizes = [int(s) for s in trial_sizes]
    if len(sizes) < 2:
        raise ValueError(f"held-out selection needs at least 2 demonstrations; got {len(sizes)}")
    if max_folds < 2:
        raise ValueError(f"max_folds must be >= 2; got {max_folds}")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    n_folds = min(len(sizes), int(max_folds))
    return [np.concatenate([np.arange(starts[i], starts[i + 1]) for i in range(len(sizes)) if i % n_folds == f])
            for f in range(n_folds)]


def heldout_scores(z: np.ndarray, trial_sizes: Sequence[int], candidates: Sequence[int], max_rows: int = 500,
                   tol: float = 1e-2, max_folds: int = 5, reg_covar: float = 1e-6) -> tuple[dict[int, float], dict]:
    """Negative mean held-out log-likelihood per sample for each K in ``candidates``.

    ``z`` (n, D) are the joint samples, demonstration after demonstration in the order of
    ``trial_sizes``. Each fit uses about ``max_rows`` training rows and each fold is scored on
    about ``max_rows`` held-out rows, both taken on the trial clock (:func:`trial_clock_rows`
    of the fold's own demonstrations), and the folds are pooled by their
    number of scored rows. Candidates stop at the first K with more components than a fold's
    training rows. Returns ({K: score}, detail): detail holds the number of folds, the
    demonstrations each holds out and ``per_fold`` (one list of fold scores per scored K).
    """
    folds = demonstration_folds(trial_sizes, max_folds)
    sizes = [int(s) for s in trial_sizes]
    n_folds = len(folds)

    def pool(trials: list[int]) -> np.ndarray:
        rows = np.vstack([z[a:a + sizes[i]] for i, a in enumerate(np.cumsum([0] + sizes[:-1])) if i in trials])
        return rows[trial_clock_rows(rows, [sizes[i] for i in trials], max_rows)]

    splits = []
    for f in range(n_folds):
        held = [i for i in range(len(sizes)) if i % n_folds == f]
        splits.append((pool([i for i in range(len(sizes)) if i % n_folds != f]), pool(held)))
    weights = [test.shape[0] for _, test in splits]
    scores: dict[int, float] = {}
    per_fold: list[list[float]] = []
    for k in candidates:
        if any(k > fit_rows.shape[0] for fit_rows, _ in splits):
            break
        fold_nll = [-CandidateMixture(k, reg_covar, tol).fit(fit_rows).score(test) for fit_rows, test in splits]
        scores[int(k)] = float(np.average(fold_nll, weights=weights))
        per_fold.append([float(v) for v in fold_nll])
    held_out = [len(range(f, len(trial_sizes), len(folds))) for f in range(len(folds))]
    return scores, {"folds": len(folds), "held_out_trials_per_fold": held_out, "per_fold": per_fold}


def one_standard_error_k(scores: dict[int, float], per_fold: Sequence[Sequence[float]]) -> tuple[int, int, float]:
    """(chosen K, best K, standard error): the smallest K whose score (lower is better) is within
    one standard error of the best's; the error is the best K's fold-to-fold spread / √folds."""
    ks = list(scores)
    if not ks or len(per_fold) != len(ks):
        raise ValueError(f"need one list of fold scores per K; got {len(per_fold)} for {len(ks)} K")
    best = min(ks, key=scores.get)
    folds = np.asarray(per_fold[ks.index(best)], dtype=float)
    se = float(folds.std(ddof=1) / math.sqrt(folds.size)) if folds.size > 1 else 0.0
    chosen = min(k for k in ks if scores[k] <= scores[best] + se)
    return int(chosen), int(best), se
