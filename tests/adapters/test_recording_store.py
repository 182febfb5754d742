"""A finished trial recording on a real directory: round trip, a new store sees it, bad names refused."""

import numpy as np
import pytest

from learner.recording import RecordingStore, TrialRecording
from tests.unit.test_recording import fill


def test_store_round_trip_and_survives_new_instance(tmp_path):
    store = RecordingStore(tmp_path)
    rec = TrialRecording("t5", "door", "hd2-1", "s1", meta={"person": "therapist"})
    fill(rec, range(100, 300))
    store.save(rec.finish({"completed": True}))
    back = RecordingStore(tmp_path).load("t5")
    assert back.meta["person"] == "therapist" and back.metrics["completed"] is True
    np.testing.assert_array_equal(back.seq, np.arange(100, 300))
    assert RecordingStore(tmp_path).list() == ["t5"]
    header = RecordingStore(tmp_path).header("t5")
    assert header["n_samples"] == 200 and header["meta"]["person"] == "therapist"
    with pytest.raises(ValueError):
        store.load("../x")
