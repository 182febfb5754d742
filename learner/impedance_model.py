"""The therapist's impedance model: a GMM over ``[force r (p), hand h (q), time t]`` and its GMR.

Fit (paper eq. 3–5): the joint samples of all demonstrations are standardised per dimension
(forces in N, positions in m and time in s differ by orders of magnitude, and scikit-learn's
``reg_covar`` is absolute), EM runs in scikit-learn's ``GaussianMixture`` (full covariances,
k-means initialisation, fixed seed), and means/covariances are mapped back exactly
(``μ = m + s∘μ_z``, ``Σ = diag(s) Σ_z diag(s)``). So ``covariance_reg`` is *relative*: a
fraction of each dimension's variance.

K (when ``n_components=None``) is chosen over ``k_range`` by ``selection``: ``"heldout"``
(default) — the held-out-demonstration likelihood of :mod:`learner.selection` (leave one
demonstration out, at most ``selection_folds`` folds; lower negative log-likelihood per sample is
better); ``"bic"`` — BIC, which on 100 Hz demonstrations sits at the top of the range (see
:mod:`learner.selection`), and is what a fit on a single trial falls back to. Candidate fits use
a subsample of about ``selection_max_samples`` rows taken at the same trial-clock instants
whatever a demonstration's row count, staggered across demonstrations
(:func:`learner.selection.trial_clock_rows`; adjacent samples at 100 Hz are nearly duplicates,
so this loses little) with the looser EM tolerance ``selection_tol``; the
winner is then fitted on such a subsample of all rows and refitted on all of them at ``tol``,
warm-started from it. (sklearn's EM costs ~1 ms per component per iteration regardless of n at
these sizes, so the iteration count is what matters.) The scores are kept in
``selection_scores_`` and, with the criterion and the folds, in ``provenance_["selection"]``.

Predict (Theorem 1, eq. 6–8, exact law of total covariance): see :mod:`learner.gmr` and, for the
compiled single-sample path and the out-of-support fallback, :mod:`learner.gmr_query`.
"""

from __future__ import annotations

import platform
import time
import warnings
from datetime import datetime, timezone

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning, NotFittedError
from threadpoolctl import threadpool_limits

from learner.gmr import MIXTURE_COVARIANCES
from learner.gmr_query import DEFAULT_SUPPORT_LEVELS, ForcePredictor, Prediction
from learner.selection import CandidateMixture, heldout_scores, one_standard_error_k, trial_clock_rows
from learner.serialization import ModelFormatError, decode_model, encode_model

__all__ = ["ImpedanceModel"]

_LEARNED = ("weights_", "means_", "covariances_")
#: How K is chosen when ``n_components`` is None (module doc).
SELECTIONS = ("heldout", "bic")


def _dimension_names(p: int, q: int) -> list[str]:
    return [f"force[{i}]" for i in range(p)] + [f"hand[{i}]" for i in range(q)] + ["time"]


class ImpedanceModel(BaseEstimator):
    """GMM/GMR model of the force a therapist applies given hand position and time.

    Parameters are only stored by ``__init__`` (scikit-learn contract). Learned, after
    :meth:`fit` or :meth:`from_bytes`: ``weights_`` (K,), ``means_`` (K, D), ``covariances_``
    (K, D, D) with D = p + q + 1 in the order ``[force (p), hand (q), time]``, ``n_components_``,
    ``p_``, ``q_``, ``time_range_s_`` (lo, hi), ``selection_scores_`` {K: BIC} and
    ``provenance_`` (trials, sizes, timings, library versions: kept with the model but not part
    of :attr:`model_id`).

    ``mixture_covariance`` is ``"total"`` (exact law of total covariance, default) or
    ``"weighted_squares_approximation"`` (Σ ϖ_i² Σ̂_i). ``support_levels`` (χ² levels) and
    ``clamp_time`` control the out-of-support fallback of :class:`learner.gmr_query.ForcePredictor`.
    ``random_state=None`` means seed 0: fits are reproducible unless a seed is given.
    """

    def __init__(
        self,
        n_components: int | None = None,
        k_range: tuple[int, int] = (1, 10),
        covariance_reg: float = 1e-6,
        max_iter: int = 200,
        tol: float = 1e-3,
        random_state: int | None = None,
        min_trials: int = 2,
        selection_max_samples: int = 500,
        selection_tol: float = 1e-2,
        selection: str = "heldout",
        selection_folds: int = 5,
        mixture_covariance: str = "total",
        support_levels: tuple[float, float] | None = DEFAULT_SUPPORT_LEVELS,
        clamp_time: bool = True,
    ):
        self.n_components = n_components
        self.k_range = k_range
        self.covariance_reg = covariance_reg
        self.max_iter = max_iter
        self.tol = tol
        self.random_state = random_state
        self.min_trials = min_trials
        self.selection_max_samples = selection_max_samples
        self.selection_tol = selection_tol
        self.selection = selection
        self.selection_folds = selection_folds
        self.mixture_covariance = mixture_covariance
        self.support_levels = support_levels
        self.clamp_time = clamp_time

    # -- fitting ---------------------------------------------------------------------------
    def fit(self, demonstrations, y=None, *, created_at: str | None = None) -> "ImpedanceModel":
        """Fit on a sequence of :class:`learner.Demonstration`; returns ``self``."""
        demos = list(demonstrations) if demonstrations is not None else []
        if len(demos) < max(int(self.min_trials), 1):
            raise ValueError(
                f"ImpedanceModel needs at least {self.min_trials} trial(s) (min_trials={self.min_trials}); "
                f"got {len(demos)}"
            )
        first = demos[0]
        for i, demo in enumerate(demos):
            if not hasattr(demo, "joint_samples"):
                raise ValueError(f"trial {i} is a {type(demo).__name__}, not a Demonstration")
            if (demo.p, demo.q) != (first.p, first.q):
                raise ValueError(
                    f"trial {demo.trial_id or i!r} has p={demo.p}, q={demo.q} but trial "
                    f"{first.trial_id or 0!r} has p={first.p}, q={first.q}"
                )
        samples = np.vstack([demo.joint_samples() for demo in demos])
        ids = [demo.trial_id or f"trial-{i}" for i, demo in enumerate(demos)]
        sizes = [demo.n_samples for demo in demos]
        return self.fit_samples(samples, first.p, trial_ids=ids, trial_sizes=sizes, created_at=created_at)

    def fit_samples(self, samples, p: int, trial_ids=None, trial_sizes=None, *, created_at=None):
        """Fit on joint samples (n, p + q + 1) ordered ``[force, hand, time]``; returns ``self``.

        ``trial_ids``/``trial_sizes`` are provenance; without them the rows count as one trial.
        """
        start = time.perf_counter()
        x = np.asarray(samples, dtype=float)
        if x.ndim != 2 or x.shape[1] < p + 2 or p < 1:
            raise ValueError(f"samples must have shape (n, p + q + 1) with p={p}, q >= 1; got shape {x.shape}")
        q = x.shape[1] - p - 1
        names = _dimension_names(p, q)
        ids = list(trial_ids) if trial_ids is not None else ["samples"]
        sizes = [int(s) for s in trial_sizes] if trial_sizes is not None else [x.shape[0]]
        if sum(sizes) != x.shape[0] or len(sizes) != len(ids):
            raise ValueError(f"trial_sizes {sizes} must sum to the {x.shape[0]} samples, one per trial id")
        if len(ids) < max(int(self.min_trials), 1):
            raise ValueError(
                f"ImpedanceModel needs at least {self.min_trials} trial(s) (min_trials={self.min_trials}); got {len(ids)}"
            )
        self._check_params()
        center, scale = self._check_samples(x, names)
        z = (x - center) / scale
        candidates = self._candidate_ks(x.shape[0])
        # One BLAS/OpenMP thread: at these sizes threads gain nothing, and on a shared machine
        # their spin-waiting made the door fit ~10x slower (9.5 s vs 0.9 s measured here).
        with threadpool_limits(limits=1):
            gm, scores, selection = self._select_and_fit(z, candidates, sizes)
        self.weights_ = gm.weights_.copy()
        self.means_ = center + gm.means_ * scale
        cov = gm.covariances_ * np.outer(scale, scale)
        self.covariances_ = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        self.n_components_ = int(gm.n_components)
        self.p_, self.q_ = int(p), int(q)
        self.time_range_s_ = (float(x[:, -1].min()), float(x[:, -1].max()))
        self.selection_scores_ = scores
        self.provenance_ = {
            "trial_ids": [str(i) for i in ids],
            "trial_samples": sizes,
            "n_samples": int(x.shape[0]),
            "selection": selection,
            "em": {"converged": bool(gm.converged_), "iterations": int(gm.n_iter_),
                   "seed": self._seed()},
            "fit_time_s": time.perf_counter() - start,
            "created_at": created_at or datetime.now(timezone.utc).isoformat(),
            "versions": _versions(),
        }
        self._build()
        return self

    def _seed(self) -> int:
        return 0 if self.random_state is None else int(self.random_state)

    def _check_params(self) -> None:
        lo, hi = self.k_range
        if not (isinstance(lo, (int, np.integer)) and isinstance(hi, (int, np.integer)) and 1 <= lo <= hi):
            raise ValueError(f"k_range must be two integers 1 <= lo <= hi; got {self.k_range!r}")
        if self.n_components is not None and int(self.n_components) < 1:
            raise ValueError(f"n_components must be None or >= 1; got {self.n_components!r}")
        if not self.covariance_reg >= 0:
            raise ValueError(f"covariance_reg must be >= 0; got {self.covariance_reg!r}")
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}; got {self.selection!r}")
        if self.mixture_covariance not in MIXTURE_COVARIANCES:
            raise ValueError(f"mixture_covariance must be one of {MIXTURE_COVARIANCES}; got {self.mixture_covariance!r}")

    @staticmethod
    def _check_samples(x: np.ndarray, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
        finite = np.isfinite(x)
        if not finite.all():
            per_dim = (~finite).sum(axis=0)
            where = ", ".join(f"{names[j]}: {int(c)}" for j, c in enumerate(per_dim) if c)
            raise ValueError(f"samples contain NaN/inf values ({where})")
        center = x.mean(axis=0)
        scale = x.std(axis=0)
        for j, name in enumerate(names):
            if not scale[j] > 1e-12 * max(1.0, abs(center[j])):
                raise ValueError(f"dimension {name!r} is constant (value {center[j]!r}); it cannot be modelled")
        return center, scale

    def _candidate_ks(self, n: int) -> list[int]:
        if self.n_components is not None:
            k = int(self.n_components)
            if k > n:
                raise ValueError(f"More components ({k}) than samples ({n})")
            return [k]
        lo, hi = (int(v) for v in self.k_range)
        if lo > n:
            raise ValueError(f"More components ({lo}) than samples ({n})")
        return list(range(lo, min(hi, n) + 1))

    def _mixture(self, k: int, tol: float, **init):
        from sklearn.mixture import GaussianMixture

        return GaussianMixture(
            n_components=k, covariance_type="full", reg_covar=float(self.covariance_reg),
            max_iter=int(self.max_iter), tol=float(tol), n_init=1, init_params="kmeans",
            random_state=self._seed(), **init,
        )

    def _select_and_fit(self, z: np.ndarray, candidates: list[int], sizes: list[int]):
        """Score ``candidates`` (held-out demonstrations, or BIC), then fit the winner on all rows.

        Returns (fitted mixture, {K: score}, the provenance of the choice).
        """
        sub = z[trial_clock_rows(z, sizes, self.selection_max_samples)]
        # A looser tolerance while comparing K; the winner's refit uses ``tol``.
        tol = self.tol if sub.shape[0] == z.shape[0] else max(float(self.tol), float(self.selection_tol))
        heldout = self.selection == "heldout" and len(candidates) > 1 and len(sizes) >= 2
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            if heldout:
                scores, detail = heldout_scores(z, sizes, candidates, self.selection_max_samples, tol,
                                                int(self.selection_folds), float(self.covariance_reg))
                best, lowest, se = one_standard_error_k(scores, detail["per_fold"])
                warm = CandidateMixture(best, float(self.covariance_reg), tol).fit(sub)
                selection = {"criterion": "heldout_nll", "rule": "one_standard_error", "n_samples": int(sub.shape[0]),
                             "k": list(scores), "heldout_nll": list(scores.values()), "chosen_k": best,
                             "lowest_nll_k": lowest, "standard_error": se, **detail}
            else:
                scores, fits = {}, {}
                for k in candidates:
                    if k > sub.shape[0]:
                        break
                    fits[k] = self._mixture(k, tol).fit(sub)
                    scores[k] = float(fits[k].bic(sub))
                best = min(scores, key=scores.get)
                warm = fits[best]
                selection = {"criterion": "bic", "n_samples": int(sub.shape[0]), "k": list(scores),
                             "bic": list(scores.values()), "chosen_k": int(best)}
            if sub.shape[0] == z.shape[0] and not heldout:
                return warm, scores, selection
            gm = self._mixture(
                best, self.tol, weights_init=warm.weights_, means_init=warm.means_,
                precisions_init=warm.precisions_,
            ).fit(z)
        return gm, scores, selection

    # -- construction without EM -------------------------------------------------------------
    @classmethod
    def from_mixture(cls, weights, means, covariances, p: int, time_range_s=None, **params) -> "ImpedanceModel":
        """A fitted model from a given joint mixture (order ``[force, hand, time]``), no EM."""
        model = cls(**params)
        w = np.array(weights, dtype=float)
        model.weights_, model.means_ = w, np.array(means, dtype=float)
        model.covariances_ = np.array(covariances, dtype=float)
        if model.means_.ndim != 2:
            raise ValueError(f"means must have shape (K, D); got shape {model.means_.shape}")
        model.n_components_ = int(w.size)
        model.p_, model.q_ = int(p), int(model.means_.shape[1] - p - 1)
        model.time_range_s_ = None if time_range_s is None else (float(time_range_s[0]), float(time_range_s[1]))
        model.selection_scores_ = {}
        model.provenance_ = {"source": "from_mixture", "versions": _versions()}
        model._build()
        return model

    def _build(self) -> None:
        """Precompute the query structure from the learned arrays (after fit, load, set_params)."""
        self._blob = None
        self._predictor = ForcePredictor(
            self.weights_, self.means_, self.covariances_, self.p_,
            time_range_s=self.time_range_s_ if self.clamp_time else None,
            support_levels=self.support_levels,
            covariance=self.mixture_covariance,
        )

    def set_params(self, **params) -> "ImpedanceModel":
        """scikit-learn ``set_params``; a fitted model rebuilds its query structure."""
        super().set_params(**params)
        if hasattr(self, "_predictor"):
            self._build()
        return self

    # -- prediction --------------------------------------------------------------------------
    def _fitted(self) -> ForcePredictor:
        try:
            return self._predictor
        except AttributeError:
            raise NotFittedError(
                "This ImpedanceModel is not fitted yet; call fit(demonstrations) or from_bytes(blob)."
            ) from None

    def predict_one(self, h, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Fast single query: mean (p,) N and covariance (p, p) N² at hand h (q,) m, time t s."""
        return self._fitted().predict_one(h, t)

    def predict(self, h, t) -> tuple[np.ndarray, np.ndarray]:
        """Expected force and its covariance: h (q,), t float → (p,), (p, p); h (n, q), t (n,) → (n, p), (n, p, p)."""
        predictor = self._fitted()
        if np.ndim(t) == 0:
            return predictor.predict_one(h, t)
        out = predictor.predict_batch(h, t)
        return out.mean, out.covariance

    def predict_detail(self, h, t) -> Prediction:
        """Mean, covariance, per-axis std, support score in [0, 1] and extrapolation flag."""
        predictor = self._fitted()
        return predictor.predict_detail(h, t) if np.ndim(t) == 0 else predictor.predict_batch(h, t)

    def predict_std(self, h, t) -> np.ndarray:
        """Per-axis standard deviation sqrt(diag Σ̂) of the force, N: (p,) or (n, p)."""
        return self.predict_detail(h, t).std

    @property
    def marginal_force_(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean (p,) and total covariance (p, p) of the force over all demonstrations (the fallback)."""
        predictor = self._fitted()
        return predictor.marginal_mean.copy(), predictor.marginal_cov.copy()

    # -- serialization -----------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """The model as a versioned, hashed msgpack blob (see :mod:`learner.serialization`)."""
        self._fitted()
        if self._blob is None:
            state = {"n_components": self.n_components_, "p": self.p_, "q": self.q_,
                     "time_range_s": self.time_range_s_,
                     "selection_k": list(self.selection_scores_),
                     "selection_bic": list(self.selection_scores_.values())}
            arrays = {"weights": self.weights_, "means": self.means_, "covariances": self.covariances_}
            self._blob = encode_model(arrays, self.get_params(), state, self.provenance_)
        return self._blob[0]

    @property
    def model_id(self) -> str:
        """sha256 hex of the canonical payload (arrays, settings, state; not ``provenance_``): the
        model's content id, the same for two identical fits whenever and wherever they ran."""
        self.to_bytes()
        return self._blob[1]

    @classmethod
    def from_bytes(cls, blob: bytes) -> "ImpedanceModel":
        """Load a blob written by :meth:`to_bytes`; raises :class:`ModelFormatError` if invalid."""
        arrays, params, state, provenance, model_id = decode_model(blob)
        try:
            model = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in params.items()})
            model.weights_ = arrays["weights"]
            model.means_ = arrays["means"]
            model.covariances_ = arrays["covariances"]
            model.n_components_ = int(state["n_components"])
            model.p_, model.q_ = int(state["p"]), int(state["q"])
            tr = state["time_range_s"]
            model.time_range_s_ = None if tr is None else (float(tr[0]), float(tr[1]))
            model.selection_scores_ = dict(zip(state["selection_k"], state["selection_bic"]))
            model.provenance_ = provenance
            if model.means_.shape[1:] != (model.p_ + model.q_ + 1,) or model.weights_.shape != (model.n_components_,):
                raise ValueError(f"array shapes {model.means_.shape} do not match K={model.n_components_}, "
                                 f"p={model.p_}, q={model.q_}")
            model._build()
        except ModelFormatError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(f"model blob has valid framing but invalid content: {exc!r}") from None
        model._blob = (bytes(blob), model_id)
        return model


def _versions() -> dict[str, str]:
    import scipy
    import sklearn

    return {"python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "sklearn": sklearn.__version__}
