"""The therapist's force as a function of time alone: GMR of the joint model with h marginalised.

Conditioning a Gaussian mixture on a subset of its inputs only needs the marginal over the
others, and the marginal of a mixture keeps the weights and drops the rows/columns: so from the
fitted [r, h, t] model this gives E[r | t] and Cov[r | t] (exact law of total covariance), the
force a therapist applies at this moment of the task whatever the hand position.

Why the assist uses it by default (``assist.controller``): with eq. 2's pre-selected Γ the hand
estimate is computed *from* the measured force, and on a rendered impedance (the door) force and
estimated hand position are tied by the task's own impedance, so E[r | h, t] evaluated at the
patient's own estimate reproduces the patient's force whatever it is — the comparison becomes
blind to weakness. Time indexes the task's progress independently of the patient's force.

:class:`ProgressClock` tolerates a patient who is behind the therapist's schedule by a bounded
lag: it follows the patient's progress along the therapist's mean hand path E[h | t] (the same
mixture, its hand dimensions conditioned on t: ``TimeReference.from_model(model, "hand")``) and
gives the moment of the therapist's task to compare with, never earlier than ``lag_s`` behind
the clock, never ahead of it. Progress alone would be blind again (on a rendered impedance the
force at a position is the same for anyone there); the clock bound keeps the weakness visible.
"""

from __future__ import annotations

import math

import numpy as np

from learner.gmr import condition

__all__ = ["ProgressClock", "TimeReference", "TimeTable"]


class TimeReference:
    """E[r | t] and Cov[r | t] of a joint mixture ordered [r (p), h (q), t]; t clamped to its range.

    The conditioning is :func:`learner.gmr.condition` with the time as the only input.
    """

    def __init__(self, weights, means, covariances, p: int, time_range_s: tuple[float, float] | None = None):
        mu = np.asarray(means, dtype=float)
        cov = np.asarray(covariances, dtype=float)
        if mu.ndim != 2 or cov.shape != (mu.shape[0], mu.shape[1], mu.shape[1]) or not 1 <= p <= mu.shape[1] - 1:
            raise ValueError(f"inconsistent mixture: means {mu.shape}, covariances {cov.shape}, p={p}")
        var_t = cov[:, -1, -1]
        if np.any(var_t <= 0) or not np.all(np.isfinite(cov)):
            raise ValueError("every component needs a positive, finite time variance")
        self.p = p
        self.conditional = condition(weights, mu, cov, range(p), (mu.shape[1] - 1,))
        mu_t = mu[:, -1]
        lo, hi = time_range_s if time_range_s is not None else (float(np.min(mu_t)), float(np.max(mu_t)))
        self.time_range_s = (float(lo), float(hi))

    @classmethod
    def from_model(cls, model, outputs: str = "force") -> "TimeReference":
        """From a fitted ImpedanceModel (uses its trained time range for clamping).

        ``outputs`` "force": E[r | t] (the default); "hand": E[h | t], the therapist's mean hand
        path — the same mixture with its hand dimensions moved in front (a marginal keeps the
        weights, so the reordering is all it takes).
        """
        w, mu, cov, p = model.weights_, np.asarray(model.means_), np.asarray(model.covariances_), model.p_
        if outputs == "hand":
            q = mu.shape[1] - p - 1
            order = [*range(p, p + q), *range(p), p + q]
            mu, cov, p = mu[:, order], cov[:, order][:, :, order], q
        elif outputs != "force":
            raise ValueError(f"outputs must be 'force' or 'hand'; got {outputs!r}")
        return cls(w, mu, cov, p, getattr(model, "time_range_s_", None))

    def predict_one(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean (p,) N and covariance (p, p) N² of the therapist's force at time t s."""
        mean, cov = self.predict_batch(np.array([t], dtype=float))
        return mean[0], cov[0]

    def predict_batch(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Means (n, p) and covariances (n, p, p) at times (n,), vectorised (same maths)."""
        lo, hi = self.time_range_s
        tc = np.clip(np.asarray(t, dtype=float).reshape(-1), lo, hi)
        return self.conditional.moments(tc[:, None])


class TimeTable:
    """E[r | t] and σ(t) tabulated once when a model arrives, for the 1 kHz loop.

    The time reference depends on t alone, so it is computed on a grid over the trained range
    (``step_s``, 1 ms by default, at most ``max_rows`` rows) and a query is a linear
    interpolation between two rows of plain floats — no array work per sample.
    """

    #: Rows computed per call: each call into numpy holds the GIL, and a table is built on a
    #: worker thread beside a hot path that must answer every few ms, so no call may be long.
    CHUNK_ROWS = 256

    def __init__(self, reference: TimeReference, step_s: float = 1e-3, max_rows: int = 200_000):
        lo, hi = reference.time_range_s
        n = int(min(max_rows, max(2, math.ceil((hi - lo) / step_s) + 1)))
        grid = np.linspace(lo, hi, n)
        self.p = reference.p
        self.t0 = float(lo)
        self.inv_step = (n - 1) / (hi - lo) if hi > lo else 0.0
        self.last = n - 1
        self.mean, self.std = [], []
        for start in range(0, n, self.CHUNK_ROWS):
            mean, cov = reference.predict_batch(grid[start:start + self.CHUNK_ROWS])
            self.mean += mean.tolist()
            self.std += np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None)).tolist()

    def lookup(self, t: float) -> tuple[list[float], list[float]]:
        """Mean (p,) N and σ (p,) N at time t s (clamped to the trained range)."""
        x = (t - self.t0) * self.inv_step
        if not x > 0.0:  # also NaN
            return self.mean[0], self.std[0]
        if x >= self.last:
            return self.mean[-1], self.std[-1]
        i = int(x)
        w = x - i
        m0, m1, s0, s1 = self.mean[i], self.mean[i + 1], self.std[i], self.std[i + 1]
        return ([a + w * (b - a) for a, b in zip(m0, m1)], [a + w * (b - a) for a, b in zip(s0, s1)])


class ProgressClock:
    """The moment of the therapist's task a patient is compared with: their progress along the
    therapist's mean hand path, bounded by the clock (module doc).

    ``path`` is a :class:`TimeTable` of E[h | t] (its ``mean`` rows are hand points, one per
    ``1/path.inv_step`` s). :meth:`time` gives ``clamp(progress, t − lag_s, t)``: a patient up to
    ``lag_s`` behind the therapist's schedule is compared with where they are; further behind,
    with the therapist ``lag_s`` ago; never with a moment ahead of the clock. ``progress`` is the
    time of the path's point nearest the patient's hand estimate among the moments that clamp
    can give (t − lag_s .. t) and not before the progress already found (it never goes back).
    It is searched once per row of the path (10 ms rows: a few µs per search), not per sample;
    in between, the reference runs with the clock at the lag last found.
    ``lag_s`` = 0 is the clock itself. Pure; ``reset`` per trial.
    """

    def __init__(self, path: TimeTable, lag_s: float):
        if not (math.isfinite(lag_s) and lag_s >= 0.0):
            raise ValueError(f"lag_s must be finite and >= 0; got {lag_s!r}")
        self.path, self.lag_s = path, float(lag_s)
        self._points = np.asarray(path.mean, dtype=float)  # (rows, q)
        self._step_s = 1.0 / path.inv_step if path.inv_step > 0 else math.inf
        self.reset()

    def reset(self, progress_s: float | None = None) -> None:
        """Back to the start of the path (a new trial), or to ``progress_s`` (a new model mid-trial)."""
        self._row = 0 if progress_s is None else self._row_at(progress_s)
        self._next_search_s = -math.inf
        self._lag = 0.0  # how far behind the clock the reference runs, s (0 .. lag_s)

    def _row_at(self, t: float) -> int:
        path = self.path
        row = int((t - path.t0) * path.inv_step) if path.inv_step > 0 else 0
        return min(max(row, 0), path.last)

    @property
    def lateness(self) -> float:
        """How far behind the clock the reference runs, as a fraction of ``lag_s`` (0 on or
        ahead of schedule, 1 pinned at the tolerance: the patient is at least ``lag_s`` behind)."""
        return self._lag / self.lag_s if self.lag_s > 0.0 else 0.0

    @property
    def progress_s(self) -> float:
        """Where along the therapist's schedule the patient's progress was last found, s."""
        return self.path.t0 + self._row * self._step_s if self.path.inv_step > 0 else self.path.t0

    def time(self, t: float, hand) -> float:
        """The reference time (s) for clock time ``t`` and the hand estimate ``hand`` (q floats)."""
        if self.lag_s == 0.0:
            return t
        if t >= self._next_search_s:
            self._next_search_s = t + self._step_s
            lo, hi = max(self._row, self._row_at(t - self.lag_s)), self._row_at(t)
            if hi > lo:
                gap = self._points[lo:hi + 1] - np.asarray(hand, dtype=float)
                self._row = lo + int(np.argmin(np.einsum("ij,ij->i", gap, gap)))
            # nearest at the clock's own row: on schedule or ahead of it, compared at the clock
            behind = 0.0 if self._row >= hi else t - self.progress_s
            self._lag = self.lag_s if behind > self.lag_s else (behind if behind > 0.0 else 0.0)
        # between two searches the reference runs with the clock at the lag last found
        return t - self._lag
