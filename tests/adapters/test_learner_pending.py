"""A samples request for a trial that has just ended is answered "still being stored" (which the
REST service retries), never "no such trial" — the race that made the clinical flow's samples
request fail one CI run in a few."""

from __future__ import annotations

import numpy as np
import pytest

from learner.recording import TrialRecording
from learner.service import LearnerService
from wire.keys import Keys
from wire.network import NetworkSettings
from wire.messages import ControlRequest


@pytest.fixture
def learner(tmp_path):
    session = NetworkSettings(mode="peer", connect=(), insecure=True).open_session()  # no endpoints: nothing leaves the process
    service = LearnerService(session, Keys("rehab", "hd2-1"), tmp_path, specs={})
    yield service
    service.close()
    session.close()


def _ask(service: LearnerService, uid: str):
    return service.ops.trial_samples(ControlRequest(1, 0, "trial_samples", {"trial_uid": uid}), "k")


def _recording(uid: str, n: int = 50) -> TrialRecording:
    rec = TrialRecording(uid, "door", "hd2-1", "s-1", {"trial_id": 3})
    z = np.zeros(3)
    for i in range(n):
        rec.add(i, i * 0.001, z, z, z, z, z)
    return rec


def test_a_trial_still_recording_or_being_stored_is_pending_then_served(learner):
    uid = "hd2-1-3-100"
    rec = _recording(uid)
    learner.recorder._recordings["hd2-1"] = rec
    with pytest.raises(TimeoutError, match="still being stored"):
        _ask(learner, uid)
    del learner.recorder._recordings["hd2-1"]
    learner.recorder._finishing.add(uid)
    with pytest.raises(TimeoutError, match="still being stored"):
        _ask(learner, uid)
    learner.store.save(rec.finish({}))
    learner.recorder._finishing.discard(uid)
    out = _ask(learner, uid)
    assert out["trial_uid"] == uid and len(out["trial_time_s"]) > 0


def test_an_unknown_trial_is_unknown_and_a_refused_one_says_why(learner):
    with pytest.raises(LookupError, match="no recorded trial"):
        _ask(learner, "nope-1-1")
    learner.recorder.refusals["hd2-1-4-5"] = "3 sample(s) missing and the device record is unavailable"
    with pytest.raises(LookupError, match="was not kept: 3 sample"):
        _ask(learner, "hd2-1-4-5")
