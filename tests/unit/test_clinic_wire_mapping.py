"""clinic.wire_mapping: end reasons, gateway start params, merged metrics, learner dicts."""

from __future__ import annotations

import pytest

from clinic import bus as busmod
from clinic import wire_mapping as wm


def _request(kind="demonstration", **kw):
    base = dict(trial_id="t-1", session_id="s-1", task="door", kind=kind, person="therapist",
                impairment=None, assist=False, duration_s=16.0, seed=3)
    return busmod.TrialRequest(**{**base, **kw})


def test_outcomes():
    assert [wm.outcome_of(r) for r in ("success", "timeout", "stopped", "estop", "device_fault", "")] == [
        "finished", "finished", "stopped", "aborted", "aborted", "aborted"]


def test_demonstrations_run_full_length_reproductions_end_on_success():
    demo = wm.start_trial_params(_request())
    assert demo == {"task": "door", "phase": "demonstration", "assist": False, "session_id": "s-1",
                    "end_on_success": False, "controller": "adaptive", "person": "therapist",
                    "seed": 3, "duration_s": 16.0}
    repro = wm.start_trial_params(_request("reproduction", assist=True, controller="fixed"))
    assert repro["end_on_success"] is True and repro["controller"] == "fixed"
    with pytest.raises(busmod.Refused, match="bang"):
        wm.start_trial_params(_request(controller="bang"))


def test_gateway_accepts_the_params():
    from gateway.trials import TrialParams

    params = TrialParams.from_request(wm.start_trial_params(_request("reproduction", controller="fixed")))
    assert params.controller == "fixed" and params.end_on_success is True


def test_merge_metrics_keeps_task_metrics_and_adds_assist_measures():
    task = {"completed": True, "score": 1.0, "end_reason": "success", "n_rows": 9000}
    summary = {"trial_id": 4, "session_id": "s-1", "task": "door", "assist": True,
               "controller": "adaptive", "model_version": 2, "model_id": "ab", "samples": 9000,
               "force_rmse_n": 0.5, "patient_share": 0.7}
    m = wm.merge_metrics(task, summary)
    assert m == {"completed": True, "score": 1.0, "end_reason": "success", "n_rows": 9000,
                 "n_samples": 9000, "controller": "adaptive", "assist_model_version": 2,
                 "assist_model_id": "ab", "assist_samples": 9000, "force_rmse_n": 0.5,
                 "patient_share": 0.7}
    missing = wm.merge_metrics(task, None, "no assist")
    assert missing["assist_summary_missing"] == "no assist" and missing["completed"] is True


def test_learner_dicts():
    entry = {"task": "door", "version_id": "f" * 64, "version": 3, "size_bytes": 10,
             "trials": ["hd2-1-1-5", "hd2-1-2-6"], "n_components": 4, "created_at": 1.5,
             "device_id": "hd2-1", "therapist_id": "T-001"}
    v = wm.model_version(entry, "f" * 64, {"hd2-1-1-5": "t-a"})
    assert (v.current, v.trial_ids, v.n_components, v.created_ns) == (True, ("t-a", "hd2-1-2-6"), 4, 1_500_000_000)
    assert v.metadata["recording_ids"] == ["hd2-1-1-5", "hd2-1-2-6"] and v.metadata["version"] == 3
    ok = wm.job_status({"job_id": "j", "state": "succeeded", "progress": 1.0, "message": "v3",
                        "version": {"version_id": "abc"}})
    assert (ok.state, ok.model_version, ok.error) == ("succeeded", "abc", None)
    bad = wm.job_status({"job_id": "j", "state": "failed", "message": "too few trials", "version": None})
    assert (bad.state, bad.error) == ("failed", "too few trials")
    assert wm.learner_uid("hd2.1", 7, 1_717_000_000_123_456_789) == "hd2_1-7-1717000000123"


def test_remote_errors():
    assert isinstance(wm.bus_error_of("LookupError: no job 'x'"), busmod.UnknownModel)
    refused = wm.bus_error_of("TrialError: e-stop latched; rearm first", busmod.Refused)
    assert type(refused) is busmod.Refused and refused.reason == "e-stop latched; rearm first"
    assert wm.device_state(True, True, 3, ()) == "protective_stop"
    assert wm.device_state(True, False, 3, ()) == "running"
    assert wm.device_state(False, False, 0, ()) == "unknown"


def test_a_recording_still_being_stored_is_pending_not_unknown():
    pending = wm.bus_error_of("TimeoutError: the recording of trial 'x' is still being stored; retry shortly")
    assert isinstance(pending, busmod.RecordingPending) and isinstance(pending, busmod.BusTimeout)


def test_a_job_event_is_the_status_the_job_op_would_answer():
    """The learner's JobEvent and its ``job`` op's dict give the session the same end."""
    from wire.messages import JobEvent

    told = wm.job_ended(JobEvent(seq=1, stamp_ns=2, job_id="j", task="door", state="succeeded",
                                 version_id="abc"))
    asked = wm.job_status({"job_id": "j", "state": "succeeded", "progress": 1.0, "message": "v3",
                           "version": {"version_id": "abc"}})
    assert (told.job_id, told.state, told.progress, told.model_version, told.error) == (
        asked.job_id, asked.state, asked.progress, asked.model_version, asked.error)
    failed = wm.job_ended(JobEvent(seq=2, stamp_ns=3, job_id="k", task="door", state="failed",
                                   error="too few trials"))
    asked = wm.job_status({"job_id": "k", "state": "failed", "message": "too few trials", "version": None})
    assert (failed.state, failed.model_version, failed.error) == (asked.state, asked.model_version, asked.error)
