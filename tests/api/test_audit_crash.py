"""A crash between a change and its response cannot lose the change's audit row: a real service
process is SIGKILLed after it committed a trial start but before it answered; the row (who, what,
when) is on disk, and the next start marks it interrupted."""

from __future__ import annotations

import signal
import socket
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import httpx
from fastapi.testclient import TestClient

from clinic.api.audit import INTERRUPTED_NOTE
from clinic.app import create_app
from clinic.fake_bus import FakeBus
from clinic.main import create_admin_token
from clinic.repositories import AuditRepo

from tests.api.conftest import make_settings, wait_for

ROOT = Path(__file__).resolve().parents[2]

# The device never answers the trial start: the process is killed while the request is inside it.
SERVER = """
import sys, threading, uvicorn
from clinic.app import create_app
from clinic.config import Settings
from clinic.fake_bus import FakeBus

class StuckBus(FakeBus):
    def start_trial(self, device_id, request):
        threading.Event().wait()

app = create_app(Settings(db=sys.argv[1], min_demonstrations=1), StuckBus(["sim-1"]))
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[2]), log_level="warning")
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _up(url: str, proc: subprocess.Popen) -> bool:
    assert proc.poll() is None, proc.communicate()[1].decode()
    try:
        return httpx.get(f"{url}/health", timeout=1).status_code == 200
    except httpx.TransportError:
        return False


def _rows(db_path: Path, sql: str, *args) -> list[tuple]:
    with sqlite3.connect(db_path) as conn:
        return conn.execute(sql, args).fetchall()


def test_sigkill_after_the_change_keeps_its_audit_row(db_path):
    admin = create_admin_token(str(db_path))
    token_id = admin.split("_")[1]
    port = _free_port()
    url, auth = f"http://127.0.0.1:{port}", {"Authorization": f"Bearer {admin}"}
    proc = subprocess.Popen([sys.executable, "-c", SERVER, str(db_path), str(port)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: _up(url, proc), 30.0, "the service to start")
        with httpx.Client(base_url=url, headers=auth, timeout=10) as client:
            client.post("/patients", json={"patient_id": "P-001"})
            client.post("/therapists", json={"therapist_id": "T-001"})
            sid = client.post("/sessions", json={"task": "door", "patient_id": "P-001",
                                                 "therapist_id": "T-001", "device_id": "sim-1"}
                              ).json()["session_id"]

        def start() -> None:
            try:
                httpx.post(f"{url}/sessions/{sid}/demonstrations", json={}, headers=auth,
                           timeout=30)
            except httpx.TransportError:
                pass  # the server dies under it

        caller = threading.Thread(target=start, daemon=True)
        caller.start()
        # the change is committed (the trial row exists) and no answer has been sent
        wait_for(lambda: _rows(db_path, "SELECT 1 FROM trials WHERE status = 'running'"), 10.0,
                 "the trial start to be committed")
        assert caller.is_alive()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    caller.join(timeout=30)

    rows = _rows(db_path, "SELECT token_id, role, method, path, action, outcome, at FROM audit "
                          "WHERE action = 'start_demonstration'")
    assert len(rows) == 1
    who, role, method, path, action, outcome, at = rows[0]
    assert (who, role, method, path, outcome) == (token_id, "admin", "POST",
                                                  f"/sessions/{sid}/demonstrations",
                                                  AuditRepo.UNDER_WAY)
    assert at

    # the next start says what the row means; the trial itself is recovered as before
    with TestClient(create_app(make_settings(db_path), FakeBus(["sim-1"]))) as client:
        audit = client.get("/audit", params={"limit": 1000}, headers=auth).json()
        trials = client.get(f"/sessions/{sid}/trials", headers=auth).json()
    row = next(e for e in audit if e["action"] == "start_demonstration")
    assert row["outcome"] == AuditRepo.UNDER_WAY and row["detail"] == INTERRUPTED_NOTE
    assert [(t["status"], t["reason"]) for t in trials] == [("aborted", "service restarted")]
