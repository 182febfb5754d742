"""The learner's ``model_profile`` op answers from the stored version: the task, version and axes
of the package and what :func:`learner.model_profile.model_profile` makes of its model (whose
numbers are checked in tests/unit/test_model_profile.py); a bad request is refused."""

from __future__ import annotations

import numpy as np
import pytest

from learner.main import default_training_specs
from learner.model_profile import model_profile
from learner.service import LearnerService
from tests.integration.conftest import door_package
from wire.keys import Keys
from wire.messages import ControlRequest
from wire.network import NetworkSettings


@pytest.fixture
def learner(tmp_path):
    session = NetworkSettings(mode="peer", connect=(), insecure=True).open_session()  # no endpoints: nothing leaves the process
    service = LearnerService(session, Keys("rehab"), tmp_path, specs=default_training_specs())
    yield service
    service.close()
    session.close()


def _profile(service: LearnerService, **params) -> dict:
    return service.ops.model_profile(ControlRequest(1, 0, "model_profile", params), "k")


def test_the_profile_of_the_current_or_a_named_version(learner):
    package = door_package(0)
    version = learner.registry.add(package)
    with pytest.raises(LookupError, match="no current model"):
        _profile(learner, task="door")
    learner.registry.promote("door", version.version_id)
    out = _profile(learner, task="door", points=50)
    assert (out["task"], out["version_id"], out["axes"]) == ("door", version.version_id, [0])
    expected = model_profile(package.load_model(), 50)
    assert set(out) == {"task", "version_id", "axes", *expected} and "surface" in out
    for name in ("time_s", "mean_n", "std_n"):
        np.testing.assert_array_equal(out[name], expected[name])
    assert _profile(learner, task="door", version_id=version.version_id, points=50) == out


@pytest.mark.parametrize("params, error", [
    ({"task": "window"}, ValueError), ({"task": "door"}, LookupError),
    ({"task": "door", "version_id": "ab" * 32, "points": 9}, ValueError),
    ({"task": "door", "version_id": "ab" * 32, "points": 401}, ValueError),
    ({"task": "door", "version_id": "ab" * 32}, LookupError),
])  # fmt: skip
def test_a_bad_request_is_refused(learner, params, error):
    with pytest.raises(error):
        _profile(learner, **params)
