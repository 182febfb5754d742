"""The model profile a clinician's figures draw (learner.model_profile): E[r | t] ± σ as one batch
query, the same numbers as the per-point queries the learner used to make (to 1e-12), and the
(h, t) surface of a 1-D task only."""

from __future__ import annotations

import numpy as np
import pytest

from learner.bench import random_mixture
from learner.model_profile import hand_time_surface, model_profile, time_profile
from learner.time_reference import TimeReference


def _model(seed: int, p: int, q: int):
    """What the profile reads of a fitted ImpedanceModel: a random joint mixture [r, h, t]."""
    w, means, covs = random_mixture(4, p, q, np.random.default_rng(seed))

    class Model:
        weights_, means_, covariances_, p_, q_, time_range_s_ = w, means, covs, p, q, (-1.5, 2.5)

    return Model


def _per_point(model, points: int) -> tuple[list, list]:
    """E[r | t] and σ one point at a time (``TimeReference.predict_one``), as the learner did."""
    by_time = TimeReference.from_model(model)
    moments = [by_time.predict_one(t) for t in np.linspace(*model.time_range_s_, points)]
    return ([m.tolist() for m, _ in moments],
            [np.sqrt(np.clip(np.diagonal(c), 0, None)).tolist() for _, c in moments])  # fmt: skip


@pytest.mark.parametrize("seed, p, q, points", [(0, 1, 1, 120), (1, 3, 3, 120), (2, 2, 1, 10), (3, 1, 1, 400)])
def test_the_batch_profile_is_the_per_point_one(seed, p, q, points):
    model = _model(seed, p, q)
    profile = time_profile(model, points)
    mean, std = _per_point(model, points)
    assert len(profile["time_s"]) == points and profile["time_s"][0] == -1.5 and profile["time_s"][-1] == 2.5
    np.testing.assert_allclose(profile["mean_n"], mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(profile["std_n"], std, rtol=1e-12, atol=1e-12)


def test_a_fitted_door_model_profiles_as_before_and_has_its_surface():
    from learner.impedance_model import ImpedanceModel
    from learner.synthetic import door_demonstrations

    demos = door_demonstrations(n_trials=2, seed=0, stiffness_n_m=200.0, damping_n_s_m=5.0)
    model = ImpedanceModel(n_components=3, random_state=0).fit(demos)
    out = model_profile(model, 120)
    mean, std = _per_point(model, 120)
    np.testing.assert_allclose(out["mean_n"], mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out["std_n"], std, rtol=1e-12, atol=1e-12)
    surface = out["surface"]
    assert len(surface["hand_m"]) == len(surface["time_s"]) == 40
    assert np.shape(surface["mean_n"]) == np.shape(surface["std_n"]) == (40, 40)
    h, t = surface["hand_m"][7], surface["time_s"][11]  # row: time, column: hand
    expected, cov = model.predict(np.array([[h]]), np.array([t]))
    assert surface["mean_n"][11][7] == pytest.approx(float(expected[0, 0]), rel=1e-12, abs=1e-12)
    assert surface["std_n"][11][7] == pytest.approx(float(np.sqrt(cov[0, 0, 0])), rel=1e-12, abs=1e-12)


def test_only_a_one_dimensional_task_has_a_surface():
    assert "surface" not in model_profile(_model(4, 3, 3), 10)
    with pytest.raises(ValueError, match="q=3"):
        hand_time_surface(_model(4, 3, 3))
