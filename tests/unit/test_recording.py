"""Trial recording: gap detection and repair from the device record (its crash-safe storage:
tests/adapters/test_recording_store.py)."""

import numpy as np
import pytest

from learner.recording import RecordingRefused, TrialRecording


def fill(rec: TrialRecording, seqs):
    for s in seqs:
        t = (s - 100) * 1e-3
        rec.add(s, t, (0.01 * t, 0, 0), (0.01, 0, 0), (0, 0, 0), (5.0 + t, 0, 0))


def device_record(n, start=100):
    seq = np.arange(start, start + n)
    t = (seq - start) * 1e-3
    z = np.zeros((n, 3))
    pos = z.copy(); pos[:, 0] = 0.01 * t
    vel = z.copy(); vel[:, 0] = 0.01
    force = z.copy(); force[:, 0] = 5.0 + t
    return {"seq": seq, "trial_time_s": t, "position_m": pos, "velocity_m_s": vel, "acceleration_m_s2": z,
            "force_n": force, "assist_force_n": z}


def test_complete_recording_finishes():
    rec = TrialRecording("t1", "door", "hd2-1", "s1")
    fill(rec, range(100, 1100))
    trial = rec.finish({"completed": True})
    assert trial.n_samples == 1000 and trial.source == "stream"
    demo = trial.to_demonstration(axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0, rate_hz=100)
    assert demo.n_samples == 100 and demo.q == 1


def test_gaps_are_detected_and_refused_unless_repaired():
    rec = TrialRecording("t2", "door", "hd2-1", "s1")
    fill(rec, [s for s in range(100, 1100) if not 400 <= s < 410 and s != 700])
    assert rec.missing == 11 and rec.gaps == 2
    with pytest.raises(RecordingRefused, match="11 sample"):
        rec.finish()
    repaired = rec.repaired(device_record(1000))
    assert repaired.source == "device" and repaired.n_samples == 1000


def test_bad_device_record_is_refused():
    rec = TrialRecording("t3", "door", "hd2-1", "s1")
    bad = device_record(50)
    bad["force_n"][3, 0] = np.nan
    with pytest.raises(RecordingRefused, match="NaN"):
        rec.repaired(bad)
    with pytest.raises(RecordingRefused):
        rec.repaired({"seq": [1, 2]})


def test_empty_recording_is_refused():
    with pytest.raises(RecordingRefused, match="no samples"):
        TrialRecording("t4", "door", "d", "s").finish()


@pytest.mark.parametrize("lost", ["last message", "first message"])
def test_a_lost_end_of_the_stream_is_no_gap_but_the_device_s_row_count_tells(lost):
    """A clinic-flow run stored 15,998 of a demonstration's 16,002 rows: its last 4-sample
    message reached the learner after the trial's end event. No gap shows in the sequence."""
    rec = TrialRecording("t5", "door", "hd2-1", "s1")
    fill(rec, range(100, 1096) if lost == "last message" else range(104, 1100))
    device = {"completed": True, "n_rows": 1000}
    assert rec.complete and rec.missing == 0  # the sequence alone cannot tell
    assert not rec.complete_for(device)
    with pytest.raises(RecordingRefused, match="996 sample.*1000 the device recorded"):
        rec.finish(device)
    assert rec.repaired(device_record(1000), device).n_samples == 1000


def test_the_device_s_row_count_confirms_a_whole_stream():
    rec = TrialRecording("t6", "door", "hd2-1", "s1")
    fill(rec, range(100, 1100))
    assert rec.complete_for({"n_rows": 1000}) and rec.finish({"n_rows": 1000}).n_samples == 1000
    assert rec.complete_for({}) and rec.complete_for(None)  # an older gateway: the sequence alone
    assert rec.complete_for({"n_rows": True})  # not a count


def test_a_recording_missing_its_first_rows_is_sampled_on_the_same_moments():
    # A recording stored before the learner checked the device's row count may begin a few ms
    # into the trial: its 100 Hz samples must fall on the moments of a complete recording's
    # (t = k·10 ms of the trial clock), not every 10th row from wherever it began — that put the
    # full demo's door demonstrations 4–8 ms off each other's grid and moved the held-out choice
    # of K (issue 14).
    complete = TrialRecording("t7", "door", "hd2-1", "s1")
    fill(complete, range(100, 1100))
    late = TrialRecording("t8", "door", "hd2-1", "s1")
    fill(late, range(104, 1100))
    kw = dict(axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0, rate_hz=100)
    full = complete.finish().to_demonstration(**kw)
    part = late.finish().to_demonstration(**kw)
    assert np.allclose(full.time_s, np.arange(100) * 0.01)
    assert np.allclose(part.time_s, np.arange(1, 100) * 0.01)  # t = 0 was not recorded
    assert np.array_equal(part.force_n, full.force_n[1:])
