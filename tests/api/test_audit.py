"""Audit rows: every state-changing call and every read of patient data, refused ones included,
committed before the response is sent (an action's row before it acts), readable by admins only."""

from __future__ import annotations

import sqlite3

import pytest
from fastapi.testclient import TestClient

from clinic.app import create_app
from clinic.fake_bus import FakeBus
from clinic.repositories import AuditRepo

from tests.api.conftest import make_settings
from tests.api.helpers import finish, new_session


def _audit(api, **params):
    r = api.call("GET", "/audit", params={"limit": 1000, **params})
    assert r.status_code == 200
    return r.json()


def test_state_changes_are_audited_with_who_what_outcome(api):
    session = new_session(api)
    sid = session["session_id"]
    r = api.call("POST", f"/sessions/{sid}/demonstrations", json={}, headers={})
    rows = _audit(api)
    create = [e for e in rows if e["action"] == "create_session"]
    assert create and create[0]["outcome"] == 201 and create[0]["role"] == "admin"
    assert create[0]["token_id"] == api.admin.split("_")[1]
    assert sid in create[0]["detail"]
    start = [e for e in rows if e["action"] == "start_demonstration"][0]
    assert start["outcome"] == 201 and start["path"] == f"/sessions/{sid}/demonstrations"
    assert start["request_id"] == r.headers["x-request-id"]
    assert all(e["method"] != "GET" for e in rows)  # no patient data was read


def test_refused_calls_are_audited(api):
    session = new_session(api)
    sid = session["session_id"]
    viewer = api.token("viewer")
    api.client.post(f"/sessions/{sid}/complete")  # 401
    api.call("POST", f"/sessions/{sid}/complete", viewer)  # 403
    api.call("POST", f"/sessions/{sid}/complete")  # 409 (state created)
    api.call("POST", "/sessions/s-nope/complete")  # 404
    api.call("POST", "/patients", json={"patient_id": "P-009", "name": "Jane"})  # 422
    outcomes = {e["outcome"]: e for e in _audit(api) if e["action"] in ("complete", "register_patient")}
    assert {401, 403, 409, 404, 422} <= set(outcomes)
    assert outcomes[401]["token_id"] is None
    assert outcomes[403]["role"] == "viewer"
    assert "cannot complete in state 'created'" in outcomes[409]["detail"]
    assert "Extra inputs are not permitted" in outcomes[422]["detail"]


def test_request_id_is_echoed(api):
    r = api.call("POST", "/patients", json={"patient_id": "P-123"}, headers={"X-Request-ID": "req-42"})
    assert r.headers["x-request-id"] == "req-42"
    assert _audit(api)[-1]["request_id"] == "req-42"


def test_audit_filters_and_paging(api):
    for i in range(5):
        api.call("POST", "/patients", json={"patient_id": f"P-10{i}"})
    first = _audit(api, limit=2)
    assert len(first) == 2
    after = _audit(api, after_id=first[-1]["audit_id"])
    assert after and after[0]["audit_id"] > first[-1]["audit_id"]
    assert all(e["outcome"] == 201 for e in _audit(api, outcome=201))


def _reads(api) -> list[dict]:
    return [e for e in _audit(api) if e["method"] == "GET"]


def test_reads_of_patient_data_are_audited_one_row_each(api):
    sid = new_session(api)["session_id"]
    tid = api.call("POST", f"/sessions/{sid}/demonstrations", json={}).json()["trial_id"]
    finish(api, tid)
    viewer = api.token("viewer")
    paths = {"list_sessions": "/sessions?patient_id=P-001", "get_session": f"/sessions/{sid}",
             "list_trials": f"/sessions/{sid}/trials", "get_trial": f"/trials/{tid}",
             "trial_samples": f"/trials/{tid}/samples?rate_hz=10",
             "export_session": f"/sessions/{sid}/export",
             "export_fhir": f"/sessions/{sid}/export/fhir", "list_patients": "/patients",
             "get_patient": "/patients/P-001"}
    before = len(_reads(api))
    for path in paths.values():
        assert api.call("GET", path, viewer).status_code == 200, path
    rows = _reads(api)[before:]
    assert [r["action"] for r in rows] == list(paths)
    assert all(r["token_id"] == viewer.split("_")[1] and r["role"] == "viewer"
               and r["outcome"] == 200 for r in rows)
    assert rows[0]["path"] == "/sessions" and rows[0]["detail"] == "?patient_id=P-001"
    assert rows[4]["detail"] == "?rate_hz=10"
    # refused reads of patient data too (404), but not unauthenticated ones (nobody to name)
    assert api.call("GET", "/sessions/s-nope", viewer).status_code == 404
    assert api.client.get(f"/sessions/{sid}").status_code == 401
    last = _reads(api)[-1]
    assert (last["action"], last["outcome"]) == ("get_session", 404)
    assert "does not exist" in last["detail"]


def test_reads_without_patient_data_are_not_audited(api):
    before = len(_audit(api))
    for path in ("/tasks", "/devices", "/devices/sim-1", "/health", "/models/door/versions",
                 "/therapists", "/audit", "/tokens"):
        assert api.call("GET", path).status_code == 200, path
    assert len(_audit(api)) == before


def test_a_telemetry_stream_is_one_row_not_one_per_sample(api):
    with api.client.stream("GET", "/devices/sim-1/telemetry", params={"max_events": 30},
                           headers=api.auth(api.admin)) as r:
        assert r.status_code == 200
        events = sum(1 for line in r.iter_lines() if line.startswith("event: state"))
    assert events == 30
    rows = [e for e in _reads(api) if e["action"] == "telemetry"]
    assert len(rows) == 1 and rows[0]["outcome"] == 200 and rows[0]["detail"] == "?max_events=30"


def test_the_row_is_committed_before_the_response_starts(api):
    """Seen from the server's side of the app: at the moment the response's first message leaves
    the app, its audit row is already committed, with the outcome of that response."""
    committed: dict[str, list] = {}
    inner = api.app

    async def server(scope, receive, send):
        async def spying_send(message):
            if message["type"] == "http.response.start":
                request_id = dict(scope["headers"])[b"x-request-id"].decode()
                with sqlite3.connect(api.db_path) as conn:  # another connection: committed only
                    committed[request_id] = conn.execute(
                        "SELECT action, outcome FROM audit WHERE request_id = ?",
                        (request_id,)).fetchall()
            await send(message)
        await inner(scope, receive, spying_send)

    client = TestClient(server)  # no lifespan: the fixture's client owns the app's
    auth = api.auth(api.admin)
    assert client.post("/patients", json={"patient_id": "P-777"},
                       headers={**auth, "X-Request-ID": "change"}).status_code == 201
    assert client.post("/sessions/s-nope/complete", headers={**auth, "X-Request-ID": "refused"}
                       ).status_code == 404
    assert client.get("/patients/P-777",
                      headers={**auth, "X-Request-ID": "read"}).status_code == 200
    assert client.post("/patients", json={"patient_id": "P-778"},
                       headers={"X-Request-ID": "anonymous"}).status_code == 401
    assert committed == {"change": [("register_patient", 201)], "refused": [("complete", 404)],
                         "read": [("get_patient", 200)], "anonymous": [("register_patient", 401)]}


class _WatchingBus(FakeBus):
    """Looks at the audit table, from another connection, when the device is told to stop."""

    def __init__(self, db_path, devices) -> None:
        super().__init__(devices)
        self.db_path, self.seen = db_path, None

    def protective_stop(self, device_id):
        with sqlite3.connect(self.db_path) as conn:
            self.seen = conn.execute("SELECT action, outcome, token_id, role FROM audit "
                                     "ORDER BY audit_id DESC LIMIT 1").fetchone()
        return super().protective_stop(device_id)


def test_the_row_of_an_action_is_committed_before_it_acts(db_path):
    from clinic.main import create_admin_token

    admin = create_admin_token(str(db_path))
    bus = _WatchingBus(db_path, ["sim-1"])
    with TestClient(create_app(make_settings(db_path), bus)) as client:
        r = client.post("/devices/sim-1/protective-stop",
                        headers={"Authorization": f"Bearer {admin}"})
        assert r.status_code == 200
        assert bus.seen == ("protective_stop", AuditRepo.UNDER_WAY, admin.split("_")[1], "admin")
        row = client.get("/audit", headers={"Authorization": f"Bearer {admin}"}).json()[-1]
    assert (row["action"], row["outcome"], row["detail"]) == ("protective_stop", 200,
                                                              "device sim-1 -> protective_stop")


def test_a_change_whose_response_fails_keeps_its_row(api, monkeypatch):
    from clinic.api.routes import sessions

    def broken(row):
        raise RuntimeError("cannot serialise")

    monkeypatch.setattr(sessions, "session_public", broken)
    api.call("POST", "/patients", json={"patient_id": "P-001"})
    api.call("POST", "/therapists", json={"therapist_id": "T-001"})
    client = TestClient(api.app, raise_server_exceptions=False)
    r = client.post("/sessions", headers=api.auth(api.admin), json={
        "task": "door", "patient_id": "P-001", "therapist_id": "T-001", "device_id": "sim-1"})
    assert r.status_code == 500
    row = _audit(api)[-1]
    assert (row["action"], row["outcome"]) == ("create_session", 500)
    assert "created" in row["detail"]  # the change happened, and the record says so


@pytest.fixture
def audit_down(monkeypatch):
    """Every audit write fails (a full disk, say)."""

    def fail(self, entry):
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(AuditRepo, "add", fail)


def test_no_audit_no_action(api, audit_down):
    r = api.call("POST", "/devices/sim-1/protective-stop")
    assert r.status_code == 503 and "the action was not performed" in r.json()["detail"]
    assert not any(name == "protective_stop" for name, _ in api.bus.calls)
    assert r.headers["x-request-id"]


def test_no_audit_no_patient_data(api, audit_down):
    r = api.call("GET", "/patients")
    assert r.status_code == 503 and "patient data is not served" in r.json()["detail"]
    assert "P-" not in r.text
    with api.client.stream("GET", "/devices/sim-1/telemetry", headers=api.auth(api.admin)) as r:
        assert r.status_code == 503
    assert api.app.state.clinic.streams.open_streams(api.admin.split("_")[1]) == 0
    assert api.call("GET", "/tasks").status_code == 200  # not patient data: not audited
