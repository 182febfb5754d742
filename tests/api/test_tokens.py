"""Token lifetime and rotation: every token expires, an admin rotates or revokes it, and an
expired, rotated or revoked token gets 401 saying which. The service's clock is injected."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime, timedelta

import pytest
from fastapi.testclient import TestClient

from clinic.app import create_app
from clinic.config import SettingsError
from clinic.db import MIGRATIONS, Database, _statements
from clinic.fake_bus import FakeBus
from clinic.main import create_admin_token
from clinic.security import format_instant, parse_instant

from tests.api.conftest import Api, make_settings


class ManualClock:
    """The service's wall clock, moved by the test."""

    def __init__(self) -> None:
        self.now = datetime.now(UTC)

    def __call__(self) -> str:
        return format_instant(self.now)

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def api(db_path, clock):
    admin = create_admin_token(str(db_path))  # real clock, 12 h
    bus = FakeBus(["sim-1"])
    app = create_app(make_settings(db_path), bus, clock=clock)
    with TestClient(app) as client:
        yield Api(client, bus, admin, db_path, app)


def _mint(api: Api, role: str = "therapist", **body) -> dict:
    r = api.call("POST", "/tokens", json={"role": role, "label": f"{role} shift", **body})
    assert r.status_code == 201, r.text
    return r.json()


def _lifetime_s(token: dict) -> float:
    return (parse_instant(token["expires_at"]) - parse_instant(token["created_at"])).total_seconds()


def test_default_lifetime_is_one_shift(api):
    assert _lifetime_s(_mint(api)) == 12 * 3600


def test_an_expired_token_is_401_saying_so(api, clock):
    token = _mint(api, lifetime_s=3600)
    assert _lifetime_s(token) == 3600
    assert api.call("GET", "/sessions", token["token"]).status_code == 200
    clock.advance(3599)
    assert api.call("GET", "/sessions", token["token"]).status_code == 200
    clock.advance(1)
    r = api.call("GET", "/sessions", token["token"])
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert f"token {token['token_id']} expired at {token['expires_at']}" in r.json()["detail"]
    assert "rotate" in r.json()["detail"]
    # refused state changes are audited with the identity that could be established
    api.call("POST", "/patients", token["token"], json={"patient_id": "P-001"})
    row = api.call("GET", "/audit", params={"outcome": 401}).json()[-1]
    assert row["token_id"] == token["token_id"] and "expired" in row["detail"]


@pytest.mark.parametrize("lifetime_s", [0, 59, 90 * 86400 + 1, "12h"])
def test_a_lifetime_out_of_bounds_is_422(api, lifetime_s):
    r = api.call("POST", "/tokens", json={"role": "viewer", "label": "x", "lifetime_s": lifetime_s})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "lifetime_s"]


def test_rotation_issues_a_successor_and_revokes_the_old_token(api, clock):
    old = _mint(api, "integration", lifetime_s=7 * 86400)
    r = api.call("POST", f"/tokens/{old['token_id']}/rotate")
    assert r.status_code == 201, r.text
    new = r.json()
    assert (new["role"], new["label"]) == ("integration", "integration shift")
    assert new["token"] != old["token"] and _lifetime_s(new) == 7 * 86400  # same lifetime
    assert api.call("GET", "/sessions", new["token"]).status_code == 200
    refused = api.call("GET", "/sessions", old["token"])
    assert refused.status_code == 401
    assert f"rotated; its successor is token {new['token_id']}" in refused.json()["detail"]
    listed = {t["token_id"]: t for t in api.call("GET", "/tokens").json()}
    assert listed[old["token_id"]]["replaced_by"] == new["token_id"]
    again = api.call("POST", f"/tokens/{old['token_id']}/rotate")
    assert again.status_code == 409 and "already rotated" in again.json()["detail"]
    audit = api.call("GET", "/audit", params={"outcome": 201}).json()[-1]
    assert audit["action"] == "rotate_token" and new["token_id"] in audit["detail"]


def test_rotation_grace_keeps_the_old_token_for_a_while(api, clock):
    old = _mint(api)
    new = api.call("POST", f"/tokens/{old['token_id']}/rotate",
                   json={"grace_s": 60, "lifetime_s": 600}).json()
    assert _lifetime_s(new) == 600
    clock.advance(59)
    assert api.call("GET", "/sessions", old["token"]).status_code == 200
    clock.advance(1)
    assert api.call("GET", "/sessions", old["token"]).status_code == 401
    assert api.call("GET", "/sessions", new["token"]).status_code == 200


def test_revoking_ends_a_grace_at_once(api):
    old = _mint(api)
    api.call("POST", f"/tokens/{old['token_id']}/rotate", json={"grace_s": 3600})
    assert api.call("GET", "/sessions", old["token"]).status_code == 200
    assert api.call("DELETE", f"/tokens/{old['token_id']}").status_code == 200
    assert api.call("GET", "/sessions", old["token"]).status_code == 401
    assert api.call("DELETE", f"/tokens/{old['token_id']}").status_code == 409


def test_a_grace_never_outlives_the_old_token(api, clock):
    old = _mint(api, lifetime_s=120)
    api.call("POST", f"/tokens/{old['token_id']}/rotate", json={"grace_s": 3600})
    clock.advance(120)
    assert api.call("GET", "/sessions", old["token"]).status_code == 401


def test_an_expired_token_can_be_rotated_a_revoked_one_cannot(api, clock):
    expired, revoked = _mint(api, lifetime_s=60), _mint(api)
    clock.advance(61)
    r = api.call("POST", f"/tokens/{expired['token_id']}/rotate")
    assert r.status_code == 201
    assert api.call("GET", "/sessions", r.json()["token"]).status_code == 200
    api.call("DELETE", f"/tokens/{revoked['token_id']}")
    r = api.call("POST", f"/tokens/{revoked['token_id']}/rotate")
    assert r.status_code == 409 and "is revoked" in r.json()["detail"]
    assert api.call("POST", "/tokens/0123456789ab/rotate").status_code == 404


def test_only_admins_rotate(api):
    therapist = _mint(api)
    r = api.call("POST", f"/tokens/{therapist['token_id']}/rotate", therapist["token"])
    assert r.status_code == 403


def test_the_last_admin_may_rotate_but_not_revoke_itself(api):
    admin_id = api.admin.split("_")[1]
    assert api.call("DELETE", f"/tokens/{admin_id}").status_code == 409
    new = api.call("POST", f"/tokens/{admin_id}/rotate").json()
    assert new["role"] == "admin"
    assert api.call("GET", "/tokens", api.admin).status_code == 401
    assert api.call("GET", "/tokens", new["token"]).status_code == 200


def test_an_expired_admin_does_not_count_as_active(api, clock):
    second = _mint(api, "admin", lifetime_s=60)
    clock.advance(61)
    # only the first admin is active now: it is the last one
    r = api.call("DELETE", f"/tokens/{api.admin.split('_')[1]}")
    assert r.status_code == 409 and "last active admin" in r.json()["detail"]
    assert api.call("GET", "/tokens", second["token"]).status_code == 401


def test_bootstrap_admin_token_expires_and_can_be_made_again(db_path):
    token = create_admin_token(str(db_path), lifetime_s=3600)
    with pytest.raises(SettingsError, match="--force"):
        create_admin_token(str(db_path))
    db = Database(str(db_path))
    with db.connect() as conn:
        row = conn.execute("SELECT created_at, expires_at FROM tokens WHERE token_id = ?",
                           (token.split("_")[1],)).fetchone()
        assert _lifetime_s(dict(row)) == 3600
        conn.execute("UPDATE tokens SET expires_at = created_at")  # an hour later
    assert create_admin_token(str(db_path)).startswith("rhb_")  # no --force needed
    with pytest.raises(ValueError, match="token lifetime"):
        create_admin_token(str(db_path), force=True, lifetime_s=10)


def test_settings_bound_the_default_lifetime():
    from clinic.config import Settings

    assert Settings(token_lifetime_h=24).validated().token_lifetime_h == 24
    for bad in (0.0, 2161.0, float("nan")):
        with pytest.raises(SettingsError, match="token_lifetime_h"):
            Settings(token_lifetime_h=bad).validated()


def test_settings_lifetime_is_the_rest_default(db_path):
    admin = create_admin_token(str(db_path))
    app = create_app(make_settings(db_path, token_lifetime_h=1.5), FakeBus(["sim-1"]))
    with TestClient(app) as client:
        r = client.post("/tokens", json={"role": "viewer", "label": "v"},
                        headers={"Authorization": f"Bearer {admin}"})
    assert _lifetime_s(r.json()) == 1.5 * 3600


def test_tokens_of_an_older_schema_get_an_expiry(tmp_path):
    path = tmp_path / "v3.db"
    with sqlite3.connect(path) as conn:
        for script in MIGRATIONS[:3]:
            for statement in _statements(script):
                conn.execute(statement)
        conn.execute("PRAGMA user_version = 3")
        conn.execute("INSERT INTO tokens (token_id, role, label, salt, hash, created_at) "
                     "VALUES ('0123456789ab', 'admin', 'old', 's', 'h', "
                     "'2020-01-01T00:00:00.000Z')")
    before = datetime.now(UTC)
    Database(str(path)).migrate()
    with sqlite3.connect(path) as conn:
        expires_at = conn.execute("SELECT expires_at FROM tokens").fetchone()[0]
    # one shift after the upgrade, not after its creation: the upgrade locks nobody out
    left_s = (parse_instant(expires_at) - before).total_seconds()
    assert 12 * 3600 - 5 < left_s <= 12 * 3600 + 1


def test_cli_lifetime_flag(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    db = str(tmp_path / "cli.db")
    root = Path(__file__).resolve().parents[2]
    cli = [sys.executable, "-m", "rehab.cli", "api", "create-admin-token", "--db", db]
    out = subprocess.run([*cli, "--lifetime-h", "2"], cwd=root, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert "expires in 2 h" in out.stderr
    with sqlite3.connect(db) as conn:
        row = conn.execute("SELECT created_at, expires_at FROM tokens").fetchone()
    assert _lifetime_s({"created_at": row[0], "expires_at": row[1]}) == 2 * 3600
    bad = subprocess.run([*cli, "--force", "--lifetime-h", "0"], cwd=root, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "token_lifetime_h" in bad.stderr
