"""Schema-driven fuzz: schemathesis generates requests from the app's own OpenAPI document
(positive and negative data), sends them to a real uvicorn server on a loopback port, and checks
that no response is a 5xx. Bounded: a few examples per operation (REHAB_API_FUZZ_EXAMPLES)."""

from __future__ import annotations

import os
import tempfile

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from clinic.app import create_app
from clinic.config import Settings
from clinic.fake_bus import FakeBus
from clinic.main import create_admin_token

from tests.api.conftest import LiveServer

MAX_EXAMPLES = int(os.environ.get("REHAB_API_FUZZ_EXAMPLES", "8"))


def _app(tmp_dir: str):
    db = os.path.join(tmp_dir, "fuzz.sqlite3")
    token = create_admin_token(db)
    bus = FakeBus(["sim-1"], telemetry_samples=200)
    app = create_app(Settings(db=db, min_demonstrations=1), bus)
    # some real resources for the fuzzer to stumble on
    from fastapi.testclient import TestClient

    client = TestClient(app)
    auth = {"Authorization": f"Bearer {token}"}
    client.post("/patients", json={"patient_id": "P-001"}, headers=auth)
    client.post("/therapists", json={"therapist_id": "T-001"}, headers=auth)
    client.post("/sessions", json={"task": "door", "patient_id": "P-001", "therapist_id": "T-001",
                                   "device_id": "sim-1"}, headers=auth)
    return app, auth


_TMP = tempfile.mkdtemp(prefix="clinic-fuzz-")
APP, AUTH = _app(_TMP)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)
CALLS = {"n": 0, "by_status": {}}


@pytest.fixture(scope="module")
def live_url(request):
    server = LiveServer(APP).start()
    yield server.url
    server.stop()
    # How much the fuzz sent, once its last case has run (whatever the tests' order); under
    # pytest-xdist a worker has no terminal and each worker's share is not worth a line.
    plugins = request.config.pluginmanager
    terminal, capture = plugins.get_plugin("terminalreporter"), plugins.get_plugin("capturemanager")
    if terminal is not None and capture is not None and CALLS["n"]:
        with capture.global_and_fixture_disabled():
            terminal.write_line(f"fuzz: {CALLS['n']} requests, statuses {sorted(CALLS['by_status'].items())}")


@pytest.mark.filterwarnings("ignore")
@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_no_server_errors(case, live_url):
    response = case.call(base_url=live_url, headers=AUTH, timeout=10)
    CALLS["n"] += 1
    CALLS["by_status"][response.status_code] = CALLS["by_status"].get(response.status_code, 0) + 1
    case.validate_response(response, checks=[not_a_server_error])


def test_openapi_documents_errors_and_summaries():
    doc = APP.openapi()
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            assert op.get("summary"), (method, path)
            if path != "/health":
                assert {"401", "403"} <= set(op["responses"]), (method, path)
    assert "hardware emergency stop is outside all software" in doc["info"]["description"]
    stop = doc["paths"]["/devices/{device_id}/protective-stop"]["post"]
    assert "hardware emergency stop" in stop["description"]
