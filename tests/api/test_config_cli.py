"""Settings validation at start-up, and the ``rehab api`` command (create-admin-token, serve)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from clinic.config import Settings, SettingsError
from clinic.db import Database, DatabaseError
from clinic.main import create_admin_token

ROOT = Path(__file__).resolve().parents[2]


def test_env_overrides_and_flags_win(tmp_path):
    env = {"REHAB_API_DB": str(tmp_path / "a.db"), "REHAB_API_PORT": "9001",
           "REHAB_API_MIN_DEMONSTRATIONS": "5"}
    s = Settings.from_env(env, port=9002).validated()
    assert (s.db, s.port, s.min_demonstrations) == (str(tmp_path / "a.db"), 9002, 5)


@pytest.mark.parametrize("kw,needle", [
    ({"host": "0.0.0.0"}, "not a loopback address"),
    ({"port": 0}, "port must be in 1..65535"),
    ({"db": ":memory:"}, "would lose every session"),
    ({"db": "/nonexistent/dir/x.db"}, "does not exist"),
    ({"min_demonstrations": 0}, "min_demonstrations"),
    ({"telemetry_rate_hz": 1000.0}, "telemetry_rate_hz"),
])
def test_unsafe_settings_are_refused(kw, needle):
    with pytest.raises(SettingsError, match=needle):
        Settings(**kw).validated()


def test_remote_bind_needs_opt_in():
    assert Settings(host="0.0.0.0", allow_remote=True).validated().host == "0.0.0.0"


def test_bad_env_value_names_the_variable():
    with pytest.raises(SettingsError, match="REHAB_API_PORT='eighty'"):
        Settings.from_env({"REHAB_API_PORT": "eighty"})


def test_newer_schema_is_refused(tmp_path):
    db = Database(str(tmp_path / "x.db"))
    db.migrate()
    with db.connect() as conn:
        conn.execute("PRAGMA user_version = 99")
    with pytest.raises(DatabaseError, match="schema version 99"):
        db.migrate()
    with db.connect() as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_second_admin_token_needs_force(tmp_path):
    db = str(tmp_path / "x.db")
    create_admin_token(db)
    with pytest.raises(SettingsError, match="--force"):
        create_admin_token(db)
    assert create_admin_token(db, force=True).startswith("rhb_")


def _rehab(*args, **kw):
    return subprocess.run([sys.executable, "-m", "rehab.cli", "api", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, **kw)


def test_cli_create_admin_token_then_serve_with_fake_bus(tmp_path):
    db = str(tmp_path / "cli.db")
    out = _rehab("create-admin-token", "--db", db)
    assert out.returncode == 0, out.stderr
    token = out.stdout.strip()
    assert token.startswith("rhb_") and "not shown again" in out.stderr
    assert _rehab("--create-admin-token", "--db", db).returncode == 2  # one exists already
    assert _rehab("--host", "0.0.0.0", "--db", db).returncode == 2
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "rehab.cli", "api", "--db", db, "--port", str(port),
                             "--fake-bus"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/sessions",
                              headers={"Authorization": f"Bearer {token}"}, timeout=2)
                break
            except httpx.TransportError:
                assert proc.poll() is None, proc.communicate()[1].decode()
                assert time.monotonic() < deadline, "server did not come up"
                time.sleep(0.1)
        assert r.status_code == 200 and r.json() == []
    finally:
        proc.terminate()
        proc.wait(timeout=15)


def test_migration_from_version_1_keeps_rows(tmp_path):
    import sqlite3

    from clinic.db import MIGRATIONS, SCHEMA_VERSION, _statements

    path = tmp_path / "v1.db"
    with sqlite3.connect(path) as conn:
        for statement in _statements(MIGRATIONS[0]):
            conn.execute(statement)
        conn.execute("PRAGMA user_version = 1")
        conn.execute("INSERT INTO patients VALUES ('P-001', '2024-01-01T00:00:00Z', NULL)")
    db = Database(str(path))
    assert db.migrate() == 1
    with db.connect() as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert conn.execute("SELECT patient_id FROM patients").fetchall()[0][0] == "P-001"
        columns = {r[1] for r in conn.execute("PRAGMA table_info(trials)")}
    assert {"device_trial_id", "seed"} <= columns


def test_the_device_lost_deadline_is_a_validated_setting():
    from clinic.config import Settings, SettingsError

    assert Settings().device_lost_deadline_s == 30.0
    s = Settings.from_env({"REHAB_API_DEVICE_LOST_DEADLINE_S": "12.5"}, db=":memory:", allow_memory_db=True)
    assert s.validated().device_lost_deadline_s == 12.5
    for bad in ("0", "nan", "99999"):
        with pytest.raises(SettingsError, match="device_lost_deadline_s"):
            Settings.from_env({"REHAB_API_DEVICE_LOST_DEADLINE_S": bad}, db=":memory:",
                              allow_memory_db=True).validated()
