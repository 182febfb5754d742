"""Main flows through a REAL uvicorn server on a free loopback port (httpx over TCP), and
restart persistence: stop the server, start a new app on the same database file."""

from __future__ import annotations

import sqlite3

from clinic.fake_bus import FakeBus

from tests.api.conftest import wait_for
from tests.api.helpers import demonstrate, finish, new_session, train


def test_clinical_flow_over_http(live_factory):
    api = live_factory(min_demonstrations=5)
    therapist = api.token("therapist")
    sid = new_session(api, token=therapist)["session_id"]
    demos = demonstrate(api, sid, 5)
    job = train(api, sid, promote=True)
    assert job["state"] == "succeeded" and job["trial_ids"] == demos
    assert api.call("GET", "/models/door/versions").json()["current"] == job["model_version"]
    for person, assist in (("patient-1", False), ("patient-1", True), ("healthy", True)):
        r = api.call("POST", f"/sessions/{sid}/reproductions", therapist,
                     json={"person": person, "assist": assist})
        assert r.status_code == 201, r.text
        ended = finish(api, r.json()["trial_id"])
        assert ended["metrics"]["completed"] is True and ended["metrics"]["assist"] is assist
    assert api.call("POST", f"/sessions/{sid}/complete", therapist).json()["state"] == "completed"
    export = api.call("GET", f"/sessions/{sid}/export").json()
    assert export["session"]["state"] == "completed"
    assert export["model_version"]["version_id"] == job["model_version"]
    assert [t["kind"] for t in export["trials"]] == ["demonstration"] * 5 + ["reproduction"] * 3
    assert export["jobs"][0]["job_id"] == job["job_id"]


def test_state_survives_restart_and_running_trial_is_recovered(live_factory):
    first = live_factory()
    sid = new_session(first)["session_id"]
    done = demonstrate(first, sid, 2)
    running = first.call("POST", f"/sessions/{sid}/demonstrations", json={}).json()["trial_id"]
    therapist = first.token("therapist")
    live_factory.servers[0].stop()  # the "crash": the trial never gets its end

    bus = FakeBus(["sim-1"])
    second = live_factory(bus)
    assert second.call("GET", "/health").status_code == 200
    session = second.call("GET", f"/sessions/{sid}").json()
    assert session["state"] == "demonstrating"  # documented: the session keeps its state
    trials = {t["trial_id"]: t for t in second.call("GET", f"/sessions/{sid}/trials").json()}
    assert [trials[t]["status"] for t in done] == ["finished", "finished"]
    assert trials[running]["status"] == "aborted" and trials[running]["reason"] == "service restarted"
    wait_for(lambda: ("stop_trial", running) in bus.calls, what="device asked to stop the trial")
    # named by the device's number and the start of its record, as stored at the start (device
    # numbers restart with the gateway: the number alone could name another trial)
    with sqlite3.connect(first.db_path) as conn:
        number, record_ns = conn.execute("SELECT device_trial_id, device_started_ns FROM trials "
                                         "WHERE trial_id = ?", (running,)).fetchone()
    assert number == 3 and record_ns is not None
    assert (running, number, record_ns) in bus.stops
    assert second.call("GET", "/sessions", therapist).status_code == 200  # tokens persisted
    audit = second.call("GET", "/audit", params={"limit": 1000}).json()
    assert any(e["action"] == "start_demonstration" and e["outcome"] == 201 for e in audit)
    # the therapist repeats the interrupted trial and carries on
    demonstrate(second, sid, 1)
    assert train(second, sid)["state"] == "succeeded"
