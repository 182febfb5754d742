"""Sessions through the API (in-process): the state machine's 409s, trials, training, models."""

from __future__ import annotations

from clinic.bus import ModelVersion

from tests.api.helpers import demonstrate, finish, new_session, train


def test_people_are_pseudonymous_only(api):
    r = api.call("POST", "/patients", json={"patient_id": "P-001", "name": "Jane Doe"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "name"]
    r = api.call("POST", "/patients", json={"patient_id": "Jane Doe"})
    assert r.status_code == 422 and "pattern" in r.json()["detail"][0]["msg"]
    assert api.call("POST", "/patients", json={"patient_id": "P-001"}).status_code == 201
    assert api.call("POST", "/patients", json={"patient_id": "P-001"}).status_code == 200
    assert api.call("GET", "/patients/P-001").json()["patient_id"] == "P-001"
    assert api.call("GET", "/patients/P-999").status_code == 404
    r = api.call("POST", "/therapists", json={"therapist_id": "T-001", "birthdate": "1970-01-01"})
    assert r.status_code == 422


def test_session_needs_registered_people_and_known_device(api):
    body = {"task": "door", "patient_id": "P-001", "therapist_id": "T-001", "device_id": "sim-1"}
    r = api.call("POST", "/sessions", json=body)
    assert r.status_code == 422 and "patient 'P-001' is not registered" in r.json()["detail"][0]["msg"]
    api.call("POST", "/patients", json={"patient_id": "P-001"})
    api.call("POST", "/therapists", json={"therapist_id": "T-001"})
    r = api.call("POST", "/sessions", json={**body, "device_id": "ghost"})
    assert r.status_code == 422 and "never been seen" in r.json()["detail"][0]["msg"]
    r = api.call("POST", "/sessions", json={**body, "parameters": {"speed": 2.0}})
    assert r.status_code == 422 and "no parameter(s) ['speed']" in r.json()["detail"][0]["msg"]
    r = api.call("POST", "/sessions", json={**body, "parameters": {"duration_s": 1000}})
    assert r.status_code == 422 and "must be in [4.0, 60.0]" in r.json()["detail"][0]["msg"]
    r = api.call("POST", "/sessions", json={**body, "task": "piano"})
    assert r.status_code == 422
    r = api.call("POST", "/sessions", json=body)
    assert r.status_code == 201
    s = r.json()
    assert s["state"] == "created" and s["parameters"] == {"duration_s": 16.0}
    assert s["allowed_actions"] == ["abort", "adopt_model", "start_demonstration"]


def test_invalid_actions_in_created_are_409_with_reason(api):
    sid = new_session(api)["session_id"]
    for action, body, needle in [
        ("train", {}, "cannot train in state 'created'"),
        ("reproductions", {"person": "patient-1"}, "reproduction trials need a model"),
        ("complete", None, "cannot complete in state 'created'"),
    ]:
        r = api.call("POST", f"/sessions/{sid}/{action}", json=body)
        assert r.status_code == 409, (action, r.text)
        assert needle in r.json()["detail"]


def test_full_flow_demonstrate_train_reproduce_complete(api):
    sid = new_session(api)["session_id"]
    first = api.call("POST", f"/sessions/{sid}/demonstrations", json={}).json()
    assert first["status"] == "running" and first["person"] == "therapist"
    r = api.call("POST", f"/sessions/{sid}/demonstrations", json={})
    assert r.status_code == 409 and "still running" in r.json()["detail"]
    finish(api, first["trial_id"])
    r = api.call("POST", f"/sessions/{sid}/train", json={})
    assert r.status_code == 409 and "at least 3 finished demonstrations; 1 available" in r.json()["detail"]
    demonstrate(api, sid, 2)
    assert [c for c in api.bus.calls if c[0] == "stop_recording"].__len__() == 3
    api.bus.train_polls = 3  # GET /sessions polls once too
    job = api.call("POST", f"/sessions/{sid}/train", json={"promote": True}).json()
    assert api.call("GET", f"/sessions/{sid}").json()["state"] == "training"
    r = api.call("POST", f"/sessions/{sid}/demonstrations", json={})
    assert r.status_code == 409
    assert api.call("GET", f"/jobs/{job['job_id']}").json()["state"] == "running"
    done = api.call("GET", f"/jobs/{job['job_id']}").json()
    assert done["state"] == "succeeded" and done["model_version"]
    session = api.call("GET", f"/sessions/{sid}").json()
    assert session["state"] == "trained" and session["model_version"] == done["model_version"]
    versions = api.call("GET", "/models/door/versions").json()
    assert versions["current"] == done["model_version"]  # promote=True

    trial = api.call("POST", f"/sessions/{sid}/reproductions",
                     json={"person": "patient-1", "impairment": 0.5, "assist": True}).json()
    assert trial["model_version"] == done["model_version"]
    request = api.bus.started[-1]
    assert (request.kind, request.person, request.impairment, request.assist) == (
        "reproduction", "patient-1", 0.5, True)
    r = api.call("POST", f"/sessions/{sid}/complete")
    assert r.status_code == 409 and "still running" in r.json()["detail"]
    ended = finish(api, trial["trial_id"], metrics={"completed": True, "force_rmse_n": 0.7,
                                                   "patient_share": float("nan")})
    assert ended["status"] == "finished" and ended["metrics"]["patient_share"] is None
    assert api.call("GET", f"/sessions/{sid}").json()["state"] == "reproducing"
    done = api.call("POST", f"/sessions/{sid}/complete").json()
    assert done["state"] == "completed" and done["ended_at"] and done["allowed_actions"] == []
    r = api.call("POST", f"/sessions/{sid}/abort", json={"reason": "late"})
    assert r.status_code == 409 and "already ended" in r.json()["detail"]
    trials = api.call("GET", f"/sessions/{sid}/trials").json()
    assert [t["seq"] for t in trials] == [1, 2, 3, 4]


def test_failed_training_returns_to_demonstrating_with_reason(api):
    sid = new_session(api)["session_id"]
    demonstrate(api, sid, 3)
    api.bus.fail_next_training = "no motion in trial t-1"
    job = train(api, sid)
    assert job["state"] == "failed" and job["error"] == "no motion in trial t-1"
    s = api.call("GET", f"/sessions/{sid}").json()
    assert s["state"] == "demonstrating" and s["last_error"] == "no motion in trial t-1"


def test_rejected_recording_does_not_count(api):
    sid = new_session(api)["session_id"]
    ids = demonstrate(api, sid, 2)
    trial = api.call("POST", f"/sessions/{sid}/demonstrations", json={}).json()
    api.bus.rejected_recordings[trial["trial_id"]] = "sequence gap 120-180 not repairable"
    ended = finish(api, trial["trial_id"])
    assert ended["recording_accepted"] is False and "sequence gap" in ended["recording_reason"]
    r = api.call("POST", f"/sessions/{sid}/train", json={"trial_ids": [*ids, trial["trial_id"]]})
    assert r.status_code == 409 and "not finished demonstrations" in r.json()["detail"]


def test_device_refusal_leaves_no_trace_but_the_audit(api):
    sid = new_session(api)["session_id"]
    api.bus.set_online("sim-1", False)
    r = api.call("POST", f"/sessions/{sid}/demonstrations", json={})
    assert r.status_code == 409 and "offline" in r.json()["detail"]
    assert api.call("GET", f"/sessions/{sid}/trials").json() == []
    assert api.call("GET", f"/sessions/{sid}").json()["state"] == "created"


def test_device_busy_across_sessions(api):
    a = new_session(api)["session_id"]
    b = new_session(api)["session_id"]
    api.call("POST", f"/sessions/{a}/demonstrations", json={})
    r = api.call("POST", f"/sessions/{b}/demonstrations", json={})
    assert r.status_code == 409 and "busy" in r.json()["detail"]


def test_abort_stops_running_trial(api):
    sid = new_session(api)["session_id"]
    trial = api.call("POST", f"/sessions/{sid}/demonstrations", json={}).json()
    s = api.call("POST", f"/sessions/{sid}/abort", json={"reason": "patient tired"}).json()
    assert s["state"] == "aborted" and s["last_error"] == "patient tired"
    api.drain()
    t = api.call("GET", f"/trials/{trial['trial_id']}").json()
    assert t["status"] == "aborted" and "patient tired" in t["reason"]
    assert ("stop_trial", trial["trial_id"]) in api.bus.calls


def test_stop_trial_and_protective_stop(api):
    sid = new_session(api)["session_id"]
    trial = api.call("POST", f"/sessions/{sid}/demonstrations", json={}).json()
    assert api.call("POST", f"/trials/{trial['trial_id']}/stop").status_code == 202
    # the stop names the device's number and record start given in the start's reply
    (stopped, number, record_ns), = api.bus.stops
    assert (stopped, number) == (trial["trial_id"], 1) and record_ns is not None
    api.drain()
    assert api.call("GET", f"/trials/{trial['trial_id']}").json()["status"] == "stopped"
    assert api.call("POST", f"/trials/{trial['trial_id']}/stop").status_code == 409
    trial = api.call("POST", f"/sessions/{sid}/demonstrations", json={}).json()
    assert api.call("POST", "/devices/sim-1/protective-stop").json()["state"] == "protective_stop"
    api.drain()
    t = api.call("GET", f"/trials/{trial['trial_id']}").json()
    assert t["status"] == "aborted" and t["reason"] == "protective stop"
    r = api.call("POST", f"/sessions/{sid}/demonstrations", json={})
    assert r.status_code == 409 and "protective_stop" in r.json()["detail"]
    api.call("POST", "/devices/sim-1/rearm")
    assert api.call("POST", f"/sessions/{sid}/demonstrations", json={}).status_code == 201


def test_adopt_existing_model(api):
    api.bus.add_model_version(ModelVersion("v-old", "door", 1), current=True)
    sid = new_session(api)["session_id"]
    s = api.call("POST", f"/sessions/{sid}/model", json={"version_id": "current"}).json()
    assert s["state"] == "trained" and s["model_version"] == "v-old"
    r = api.call("POST", f"/sessions/{sid}/model", json={"version_id": "current"})
    assert r.status_code == 409
    other = new_session(api)["session_id"]
    assert api.call("POST", f"/sessions/{other}/model", json={"version_id": "v-nope"}).status_code == 404


def test_models_promote_and_rollback(api):
    api.bus.add_model_version(ModelVersion("v1", "cake", 1), current=True)
    api.bus.add_model_version(ModelVersion("v2", "cake", 2, n_components=5))
    assert api.call("POST", "/models/cake/rollback").status_code == 409
    assert api.call("POST", "/models/cake/promote", json={"version_id": "v2"}).json()["current"]
    listed = api.call("GET", "/models/cake/versions").json()
    assert listed["current"] == "v2" and [v["version_id"] for v in listed["versions"]] == ["v2", "v1"]
    assert api.call("GET", "/models/cake/versions/v2").json()["n_components"] == 5
    assert api.call("GET", "/models/cake/versions/v9").status_code == 404
    assert api.call("POST", "/models/cake/rollback").json()["version_id"] == "v1"
    assert api.call("GET", "/models/piano/versions").status_code == 422


def test_tasks_and_devices(api):
    tasks = api.call("GET", "/tasks").json()
    assert [t["task_id"] for t in tasks] == ["door", "cake"]
    assert api.call("GET", "/tasks/cake").json()["recommended_demonstrations"] == 25
    assert api.call("GET", "/tasks/piano").status_code == 404
    devices = api.call("GET", "/devices").json()
    assert [d["device_id"] for d in devices] == ["sim-1", "sim-2"] and devices[0]["online"]
    assert api.call("GET", "/devices/ghost").status_code == 404


def test_telemetry_is_sse_decimated_to_about_50_hz(api):
    api.bus.telemetry_samples = 1000  # 1 s of 1 kHz samples
    with api.client.stream("GET", "/devices/sim-1/telemetry", headers=api.auth(api.admin)) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        body = "".join(r.iter_text())
    events = [e for e in body.split("\n\n") if e.startswith("id:")]
    assert 48 <= len(events) <= 51
    assert body.rstrip().endswith('data: {"device_id":"sim-1"}')
    assert api.call("GET", "/devices/ghost/telemetry").status_code == 404


def test_trial_end_matched_by_device_number_and_seed_recorded(api):
    sid = new_session(api)["session_id"]
    trial = api.call("POST", f"/sessions/{sid}/demonstrations", json={"seed": 7}).json()
    assert trial["device_trial_id"] == 1 and trial["seed"] == 7
    assert api.bus.started[-1].seed == 7
    api.bus.finish_trial(trial["trial_id"], by_device_number=True)  # event carries only "#1"
    api.drain()
    assert api.call("GET", f"/trials/{trial['trial_id']}").json()["status"] == "finished"
