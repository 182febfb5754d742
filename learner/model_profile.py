"""What a model learnt, as numbers a clinician's figures can draw (pure NumPy, no I/O).

``time_profile``: E[r | t] ± σ on a grid over the trained time range (the reference the assist
uses by default). ``hand_time_surface``: for a 1-D task, E[r | h, t] and its σ over the
demonstrated (h, t) range — the paper's Fig. 2.
"""

from __future__ import annotations

import numpy as np

from learner.time_reference import TimeReference

__all__ = ["hand_time_surface", "model_profile", "time_profile"]

#: Points per axis of the (h, t) surface.
SURFACE_POINTS = 40


def time_profile(model, points: int) -> dict:
    """``time_s`` (points,), ``mean_n`` and ``std_n`` (points, p) of E[r | t] of a fitted
    ImpedanceModel, as lists; one batch query of the conditional, not one per point."""
    lo, hi = model.time_range_s_
    grid = np.linspace(lo, hi, points)
    mean, cov = TimeReference.from_model(model).predict_batch(grid)
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None))
    return {"time_s": grid.tolist(), "mean_n": mean.tolist(), "std_n": std.tolist()}


def hand_time_surface(model) -> dict:
    """E[r | h, t] and its σ of a 1-D task's model on a grid over h ∈ the components' means ± 2σ
    and the trained time range: ``hand_m``, ``time_s`` (40,), ``mean_n``, ``std_n`` (40 t × 40 h)."""
    if model.q_ != 1:
        raise ValueError(f"a hand-time surface needs a 1-D task; the model has q={model.q_}")
    lo, hi = model.time_range_s_
    h_index = model.p_  # joint order [r, h, t]
    mu_h = model.means_[:, h_index]
    sd_h = np.sqrt(model.covariances_[:, h_index, h_index])
    h_grid = np.linspace(float(np.min(mu_h - 2 * sd_h)), float(np.max(mu_h + 2 * sd_h)), SURFACE_POINTS)
    t_grid = np.linspace(lo, hi, SURFACE_POINTS)
    hh, tt = np.meshgrid(h_grid, t_grid)
    mean, cov = model.predict(hh.reshape(-1, 1), tt.reshape(-1))
    return {"hand_m": h_grid.tolist(), "time_s": t_grid.tolist(),
            "mean_n": mean[:, 0].reshape(hh.shape).tolist(),
            "std_n": np.sqrt(np.clip(cov[:, 0, 0], 0, None)).reshape(hh.shape).tolist()}  # fmt: skip


def model_profile(model, points: int) -> dict:
    """The time profile, and for a 1-D task its ``surface`` too."""
    out = time_profile(model, points)
    if model.q_ == 1:
        out["surface"] = hand_time_surface(model)
    return out
