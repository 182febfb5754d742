"""The path channel: positional assist-as-needed beside the force band (issue 14).

The band law withholds force help while the force the task receives is inside the therapist's
force band, and it cannot see how far the hand is off the therapist's path: on the cake the help
that kept the knife on the arc was the help it withheld (docs/METHOD.md, sessions 7–8). The path
channel is the virtual tunnel of path control (Duschau-Wicke et al. 2010), its width taken from
the therapist's own positional variability: around the therapist's mean *device* path x̄, no
positional help while the device is within the channel; beyond its wall a spring on the excess,
saturating, pushes back toward the path::

    e   = x − x̄(τ*)                                 the device against the path's nearest point,
                                                    τ* from 1 s behind the trial clock to 0.5 s ahead
    e⊥  = e − (e·v̄) v̄ / (|v̄|² + v_rest²)           the part across the path (v̄ = dx̄/dτ at τ*;
                                                    where the therapist rests the whole error counts)
    w   = max(k·√(ûᵀ Σ(τ) û), w_min),  û = e⊥/|e⊥|    the channel's half-width in that direction
    F   = −F_max·tanh(K_s·max(|e⊥| − w, 0) / F_max)·û

F is zero at the wall and grows with slope K_s beyond it (no step), and never exceeds F_max.
Across the path only: where along the path the patient is belongs to the law's reference time
(its tolerance in time), not to the channel, which would otherwise pull a slow patient forward.

Why the device position and not the eq. 2 hand estimate h: h = x + Γ⁻¹(ẍ + Ψẋ + f) carries the
patient's own force (Γ⁻¹f is 23 mm in z and up to 9 mm in x-y through the quick cake's cut at
Γ = 200 N/m), so a weak patient's h is off the therapist's E[h | t] by their force deficit alone —
what the force band already judges — and the channel would hand back the very help the band
withholds. The task's path criterion (the cake's 12 mm off the arc, ``simulator.tasks``) is on
the device position. The model has no x̄: it is recovered from the same mixture. The
demonstrations' h is eq. 2 of their device rows, so by linearity their means obey
h̄ = x̄ + Γ⁻¹(x̄'' + Ψx̄' + f̄), i.e. x̄ is the unit mass of eq. 2 pulled by Γ toward E[h | t] and
pushed by −E[r | t]: integrated once when the model arrives (:func:`device_path`). The width's Σ
is Cov[h | t], the therapist's positional spread as the model holds it (that of h, not of x: the
force's spread enters it through Γ⁻¹; ``w_min`` floors it where the demonstrations all but agree).

Cost: the nearest-point search is a NumPy row search per sample (0.6–0.7 ms on a loaded 2-core
host), too slow for the live 1 kHz loop as it stands; offline it is the law study's option.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PathChannel", "channel_force", "device_path"]

#: Below about this speed the therapist's path has no direction to be off: the along-path part of
#: the error fades in (|v̄|² / (|v̄|² + v_rest²)); the cake cuts at ~40 mm/s, the door opens at ~20.
REST_SPEED_M_S = 0.005
#: How far behind and ahead of the trial clock the channel looks for the path's nearest point, s:
#: a window, so that a path that comes back near itself is not taken for its later part; on the
#: clock, which runs smoothly (the law's reference time jumps, and a window on it gave 1.3–1.7 N
#: steps in one command where a patient's lag reached its end), and behind it by more than any
#: of the law's tolerances in time (0.3–0.7 s), so that a lag they allow is not pushed along.
WINDOW_BEHIND_S, WINDOW_AHEAD_S = 1.0, 0.5


def channel_force(error_m, velocity_m_s, covariance_m2, sigmas: float, min_width_m: float,
                  stiffness_n_m: float, force_limit_n: float) -> list[float]:  # fmt: skip
    """The channel's force (q floats, N) for the device's error to the path ``error_m`` (q),
    the path's velocity (q) and positional covariance (q × q, nested lists) there (module doc)."""
    q = len(error_m)
    speed2 = sum(v * v for v in velocity_m_s)
    along = sum(e * v for e, v in zip(error_m, velocity_m_s)) / (speed2 + REST_SPEED_M_S ** 2)
    across = [e - along * v for e, v in zip(error_m, velocity_m_s)]
    distance = math.sqrt(sum(a * a for a in across))
    if distance == 0.0:
        return [0.0] * q
    u = [a / distance for a in across]
    variance = sum(u[i] * covariance_m2[i][j] * u[j] for i in range(q) for j in range(q))
    width = max(sigmas * math.sqrt(variance if variance > 0.0 else 0.0), min_width_m)
    excess = distance - width
    if excess <= 0.0 or force_limit_n <= 0.0:
        return [0.0] * q
    push = force_limit_n * math.tanh(stiffness_n_m * excess / force_limit_n)
    return [-push * c for c in u]


def device_path(times_s, hand_mean_m, force_mean_n, stiffness_n_m, damping_n_s_m, substeps: int = 10):
    """The therapist's mean device path x̄ (n, q) and its velocity (n, q) on the grid ``times_s``.

    Eq. 2's unit mass: x̄'' = Γ(h̄ − x̄) − Ψx̄' − f̄ (module doc), from rest at h̄ − Γ⁻¹f̄ at the first
    row, semi-implicit Euler with ``substeps`` per row (h̄, f̄ linear over a row). Γ, Ψ (q, q).
    """
    t = np.asarray(times_s, dtype=float)
    h, f = np.asarray(hand_mean_m, dtype=float), np.asarray(force_mean_n, dtype=float)
    gamma_m, psi_m = np.asarray(stiffness_n_m, dtype=float), np.asarray(damping_n_s_m, dtype=float)
    q = h.shape[1]
    # plain floats: q ≤ 3, and NumPy's per-call cost on 3-vectors would be most of each substep
    gamma, psi, hs, fs = gamma_m.tolist(), psi_m.tolist(), h.tolist(), f.tolist()
    x = (h[0] - np.linalg.solve(gamma_m, f[0])).tolist()
    v = [0.0] * q
    xs, vs = [list(x)], [list(v)]
    axes = range(q)
    for i in range(1, len(t)):
        dt = float(t[i] - t[i - 1]) / substeps
        h0, h1, f0, f1 = hs[i - 1], hs[i], fs[i - 1], fs[i]
        for k in range(substeps):
            w = (k + 0.5) / substeps  # h̄ and f̄ linear over the row
            pull = [h0[j] + w * (h1[j] - h0[j]) - x[j] for j in axes]
            acc = [sum(gamma[j][m] * pull[m] - psi[j][m] * v[m] for m in axes) - (f0[j] + w * (f1[j] - f0[j]))
                   for j in axes]  # fmt: skip
            v = [v[j] + acc[j] * dt for j in axes]
            x = [x[j] + v[j] * dt for j in axes]
        xs.append(x), vs.append(v)
    xs, vs = np.array(xs), np.array(vs)
    return xs, vs


@dataclass(frozen=True)
class ChannelShape:
    """The channel's settings: ``sigmas`` (k), ``min_width_m``, ``stiffness_n_m`` (K_s), ``force_limit_n``."""

    sigmas: float
    min_width_m: float
    stiffness_n_m: float
    force_limit_n: float


class PathChannel:
    """The channel of one model, tabulated on its time grid for the per-sample path.

    ``force(t, position)`` interpolates x̄, v̄ and Σ linearly between rows (so the force is
    continuous in time too) and applies :func:`channel_force`; t is clamped to the grid.
    """

    def __init__(self, times_s, path_m, velocity_m_s, covariance_m2, shape: ChannelShape):
        t = np.asarray(times_s, dtype=float)
        if t.ndim != 1 or t.size < 2 or not np.all(np.diff(t) > 0):
            raise ValueError("times_s must be increasing, at least two rows")
        self.shape = shape
        self.t0, self.last = float(t[0]), t.size - 1
        self.inv_step = self.last / float(t[-1] - t[0])
        self._points = np.asarray(path_m, dtype=float)
        self._x = self._points.tolist()
        self._v = np.asarray(velocity_m_s, dtype=float).tolist()
        self._cov = np.asarray(covariance_m2, dtype=float).reshape(t.size, -1).tolist()
        self.q = len(self._x[0])

    @classmethod
    def from_model(cls, model, stiffness_n_m, damping_n_s_m, shape: ChannelShape, step_s: float = 0.01):
        """From a fitted mixture over [r, h, t] and the Γ, Ψ its hand dimensions were estimated with."""
        from learner.interaction import as_axis_matrix
        from learner.time_reference import TimeReference

        hand, force = TimeReference.from_model(model, "hand"), TimeReference.from_model(model)
        lo, hi = hand.time_range_s
        grid = np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) / step_s)) + 1))
        h, cov = hand.predict_batch(grid)
        f, _ = force.predict_batch(grid)
        q = h.shape[1]
        x, v = device_path(grid, h, f, as_axis_matrix(stiffness_n_m, q, "Γ"), as_axis_matrix(damping_n_s_m, q, "Ψ"))
        return cls(grid, x, v, cov, shape)

    def _row(self, t: float) -> tuple[int, float]:
        x = (t - self.t0) * self.inv_step
        if not x > 0.0:  # also NaN
            return 0, 0.0
        if x >= self.last:
            return self.last - 1, 1.0
        i = int(x)
        return i, x - i

    def _at(self, t: float, covariance: bool = False):
        """x̄ (q) and v̄ (q) at time t, linearly interpolated (and Σ, q × q flat, if asked)."""
        i, w = self._row(t)

        def at(rows):
            a, b = rows[i], rows[i + 1]
            return [p + w * (r - p) for p, r in zip(a, b)]

        return at(self._x), at(self._v), (at(self._cov) if covariance else None)

    def nearest_moment(self, t: float, position) -> float:
        """The moment of the path's point nearest ``position`` (q floats) in the window about the
        clock time t:
        the nearest row, then the nearest point of the two segments beside it (the distance to
        a polyline is continuous in the position, whatever the reference time does)."""
        lo, _ = self._row(t - WINDOW_BEHIND_S)
        hi, _ = self._row(t + WINDOW_AHEAD_S)
        hi += 1
        gap = self._points[lo:hi + 1] - np.asarray(position, dtype=float)
        i = lo + int(np.argmin(np.einsum("ij,ij->i", gap, gap)))
        best, best_d2 = float(i), math.inf
        for a in (i - 1, i):
            if a < lo or a + 1 > hi:
                continue
            pa, pb = self._x[a], self._x[a + 1]
            seg = [b - c for b, c in zip(pb, pa)]
            rel = [p - c for p, c in zip(position, pa)]
            length2 = sum(c * c for c in seg)
            u = min(max(sum(r * c for r, c in zip(rel, seg)) / length2, 0.0), 1.0) if length2 > 0.0 else 0.0
            d2 = sum((r - u * c) ** 2 for r, c in zip(rel, seg))
            if d2 < best_d2:
                best, best_d2 = a + u, d2
        return self.t0 + best / self.inv_step

    def force(self, t: float, position_m) -> list[float]:
        """The channel's force (q floats, N) at trial time ``t`` s for the device position (q).

        Measured from the path's point nearest the device (:meth:`nearest_moment`): the channel is
        about the distance to the path, not to where the therapist was at some moment. (A first
        version took two Gauss-Newton steps along the path from the law's reference time, which
        jumps with ``ProgressClock``'s search: a 2.5 N step in one command on the quick cake's
        patient-2, seed 2506, where the path slows at the arc's end.)
        """
        q, s = self.q, self.shape
        position = [float(p) for p in position_m]
        x, v, flat = self._at(self.nearest_moment(t, position), covariance=True)
        cov = [flat[r * q:(r + 1) * q] for r in range(q)]
        error = [p - m for p, m in zip(position, x)]
        return channel_force(error, v, cov, s.sigmas, s.min_width_m, s.stiffness_n_m, s.force_limit_n)
