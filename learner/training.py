"""Training a model version from recorded trials: checks, fit, package (pure: no I/O).

A training set is refused, with the reason, when it cannot give a model worth announcing:
too few trials, a trial with no motion or no force along the task axes, a trial too short,
non-finite samples (refused by :class:`Demonstration` itself), or a fit that fails.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from learner.demonstration import Demonstration
from learner.model_package import ModelPackage
from learner.recording import RecordedTrial, RecordingRefused

__all__ = ["TrainingSpec", "TrainingRefused", "train_package"]


class TrainingRefused(Exception):
    """The set of trials cannot be trained on; the message names the problem."""


@dataclass(frozen=True)
class TrainingSpec:
    """What to fit: the task, its axes, eq. 2's Γ/Ψ and the fit settings."""

    task: str
    axes: tuple[int, ...]
    stiffness_n_m: float | list
    damping_n_s_m: float | list
    min_trials: int = 2
    rate_hz: float = 100.0
    n_components: int | None = None
    random_state: int = 0
    min_motion_m: float = 0.005
    min_duration_s: float = 0.5


Progress = Callable[[float, str], None]


def _check(trials: Sequence[RecordedTrial], spec: TrainingSpec) -> None:
    if len(trials) < spec.min_trials:
        raise TrainingRefused(f"{len(trials)} trial(s) given; at least {spec.min_trials} are needed")
    ix = np.array(spec.axes, dtype=int)
    for trial in trials:
        if trial.task != spec.task:
            raise TrainingRefused(f"trial {trial.trial_uid} is a {trial.task!r} trial, not {spec.task!r}")
        duration = float(trial.trial_time_s[-1] - trial.trial_time_s[0]) if trial.n_samples else 0.0
        if duration < spec.min_duration_s:
            raise TrainingRefused(f"trial {trial.trial_uid} lasts {duration:.3f} s (< {spec.min_duration_s} s)")
        travel = np.ptp(trial.position_m[:, ix], axis=0)
        if float(np.max(travel)) < spec.min_motion_m:
            raise TrainingRefused(
                f"trial {trial.trial_uid} shows no motion on axes {spec.axes} "
                f"(travel {travel.round(4).tolist()} m < {spec.min_motion_m} m)"
            )
        if not np.all(np.isfinite(trial.force_n)) or not np.all(np.isfinite(trial.position_m)):
            raise TrainingRefused(f"trial {trial.trial_uid} contains NaN/inf samples")


def train_package(
    trials: Sequence[RecordedTrial],
    spec: TrainingSpec,
    metadata: dict | None = None,
    progress: Progress | None = None,
) -> ModelPackage:
    """Fit an ImpedanceModel on ``trials`` and wrap it as a ModelPackage; raises TrainingRefused."""
    from learner.impedance_model import ImpedanceModel

    report = progress or (lambda fraction, message: None)
    report(0.05, "checking trials")
    _check(trials, spec)
    try:
        demos: list[Demonstration] = [
            t.to_demonstration(spec.axes, spec.stiffness_n_m, spec.damping_n_s_m, spec.rate_hz) for t in trials
        ]
    except (RecordingRefused, ValueError) as exc:
        raise TrainingRefused(str(exc)) from None
    report(0.2, f"fitting on {sum(d.n_samples for d in demos)} samples from {len(demos)} trials")
    started = time.perf_counter()
    model = ImpedanceModel(n_components=spec.n_components, random_state=spec.random_state,
                           min_trials=spec.min_trials)
    try:
        model.fit(demos)
    except ValueError as exc:
        raise TrainingRefused(f"fit refused: {exc}") from None
    fit_s = time.perf_counter() - started
    report(0.9, f"fitted K={model.n_components_} in {fit_s:.2f} s")
    meta = {
        "task": spec.task,
        "trials": [t.trial_uid for t in trials],
        "n_components": int(model.n_components_),
        "selection_scores": {str(k): float(v) for k, v in getattr(model, "selection_scores_", {}).items()},
        # how K was chosen: the criterion, its curve over K, the folds (the figure draws it)
        "selection": getattr(model, "provenance_", {}).get("selection"),
        "fit_time_s": round(fit_s, 4),
        "rate_hz": spec.rate_hz,
        **(metadata or {}),
    }
    package = ModelPackage(
        task=spec.task,
        axes=tuple(spec.axes),
        stiffness_n_m=spec.stiffness_n_m,
        damping_n_s_m=spec.damping_n_s_m,
        model_blob=model.to_bytes(),
        metadata=meta,
    )
    report(1.0, "done")
    return package
