"""learner — the therapist's impedance model (GMM fit, two-input GMR) and its demonstrations.

Public API::

    from learner import ImpedanceModel, Demonstration, HandEstimator, hand_position
    model = ImpedanceModel().fit(demonstrations)   # K by BIC
    mean, cov = model.predict_one(h, t)             # the 1 kHz path
    blob = model.to_bytes(); ImpedanceModel.from_bytes(blob)

The names are imported on first use: the estimator fits with scikit-learn, which the pure cores
that a service imports through this package (``learner.gmr``, ``learner.time_reference``, the
assist's controller) must not load (tests/unit/test_pure_cores.py).
"""

from __future__ import annotations

import importlib

_LAZY = {
    "Demonstration": "learner.demonstration",
    "load_demonstrations": "learner.demonstration_io",
    "save_demonstrations": "learner.demonstration_io",
    "Prediction": "learner.gmr_query",
    "ImpedanceModel": "learner.impedance_model",
    "HandEstimator": "learner.interaction",
    "hand_position": "learner.interaction",
    "ModelFormatError": "learner.serialization",
}

__all__ = [
    "Demonstration",
    "HandEstimator",
    "ImpedanceModel",
    "ModelFormatError",
    "Prediction",
    "hand_position",
    "load_demonstrations",
    "save_demonstrations",
]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'learner' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
