"""Thin repositories over :mod:`clinic.db`: SQL in, plain dicts out. No rules live here."""

from __future__ import annotations

import json
import sqlite3
from typing import Any

__all__ = ["TokenRepo", "PeopleRepo", "SessionRepo", "TrialRepo", "JobRepo", "ModelCacheRepo",
           "AuditRepo"]


def _row(row: sqlite3.Row | None) -> dict[str, Any] | None:
    return None if row is None else dict(row)


class TokenRepo:
    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def add(self, token_id: str, role: str, label: str, salt: str, hash_: str, created_at: str,
            created_by: str | None, expires_at: str) -> None:
        self.conn.execute(
            "INSERT INTO tokens (token_id, role, label, salt, hash, created_at, created_by, "
            "expires_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (token_id, role, label, salt, hash_, created_at, created_by, expires_at))

    def get(self, token_id: str) -> dict | None:
        return _row(self.conn.execute("SELECT * FROM tokens WHERE token_id = ?", (token_id,)).fetchone())

    def list(self) -> list[dict]:
        return [dict(r) for r in self.conn.execute("SELECT * FROM tokens ORDER BY created_at, token_id")]

    def with_role(self, role: str) -> list[dict]:
        return [dict(r) for r in self.conn.execute("SELECT * FROM tokens WHERE role = ?", (role,))]

    def revoke(self, token_id: str, at: str, replaced_by: str | None = None) -> bool:
        """Revoke from ``at`` on (may be later than now: a rotation's grace). A token already
        revoked later than ``at`` (in its grace) is revoked earlier; one revoked earlier is kept."""
        cur = self.conn.execute(
            "UPDATE tokens SET revoked_at = ?, replaced_by = COALESCE(?, replaced_by) "
            "WHERE token_id = ? AND (revoked_at IS NULL OR revoked_at > ?)",
            (at, replaced_by, token_id, at))
        return cur.rowcount == 1


class PeopleRepo:
    """Patients and therapists: pseudonymous ids only."""

    TABLES = {"patient": ("patients", "patient_id"), "therapist": ("therapists", "therapist_id")}

    def __init__(self, conn: sqlite3.Connection, kind: str) -> None:
        self.conn = conn
        self.table, self.key = self.TABLES[kind]

    def add(self, person_id: str, created_at: str, created_by: str | None) -> bool:
        cur = self.conn.execute(
            f"INSERT OR IGNORE INTO {self.table} ({self.key}, created_at, created_by) VALUES (?, ?, ?)",
            (person_id, created_at, created_by))
        return cur.rowcount == 1

    def get(self, person_id: str) -> dict | None:
        return _row(self.conn.execute(f"SELECT * FROM {self.table} WHERE {self.key} = ?",
                                      (person_id,)).fetchone())

    def list(self, limit: int, offset: int) -> list[dict]:
        return [dict(r) for r in self.conn.execute(
            f"SELECT * FROM {self.table} ORDER BY {self.key} LIMIT ? OFFSET ?", (limit, offset))]


def _session(row: sqlite3.Row | None) -> dict | None:
    if row is None:
        return None
    out = dict(row)
    out["parameters"] = json.loads(out["parameters"])
    return out


class SessionRepo:
    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def add(self, session: dict[str, Any]) -> None:
        self.conn.execute(
            "INSERT INTO sessions (session_id, task, patient_id, therapist_id, device_id, state, "
            "parameters, model_version, created_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (session["session_id"], session["task"], session["patient_id"], session["therapist_id"],
             session["device_id"], session["state"], json.dumps(session.get("parameters", {})),
             session.get("model_version"), session["created_at"], session["created_at"]))

    def get(self, session_id: str) -> dict | None:
        return _session(self.conn.execute("SELECT * FROM sessions WHERE session_id = ?",
                                          (session_id,)).fetchone())

    def list(self, *, state: str | None, patient_id: str | None, task: str | None,
             limit: int, offset: int) -> list[dict]:
        where, args = [], []
        for column, value in (("state", state), ("patient_id", patient_id), ("task", task)):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        sql = "SELECT * FROM sessions" + (" WHERE " + " AND ".join(where) if where else "")
        sql += " ORDER BY created_at, session_id LIMIT ? OFFSET ?"
        return [_session(r) for r in self.conn.execute(sql, (*args, limit, offset))]

    def update(self, session_id: str, at: str, **values: Any) -> None:
        values["updated_at"] = at
        columns = ", ".join(f"{k} = ?" for k in values)
        self.conn.execute(f"UPDATE sessions SET {columns} WHERE session_id = ?",
                          (*values.values(), session_id))


def _trial(row: sqlite3.Row | None) -> dict | None:
    if row is None:
        return None
    out = dict(row)
    out["metrics"] = json.loads(out["metrics"])
    out["assist"] = bool(out["assist"])
    if out["recording_accepted"] is not None:
        out["recording_accepted"] = bool(out["recording_accepted"])
    return out


class TrialRepo:
    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def add(self, trial: dict[str, Any]) -> None:
        seq = self.conn.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM trials WHERE session_id = ?",
                                (trial["session_id"],)).fetchone()[0]
        self.conn.execute(
            "INSERT INTO trials (trial_id, session_id, seq, kind, person, impairment, assist, "
            "model_version, device_id, status, started_at, seed, controller) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (trial["trial_id"], trial["session_id"], seq, trial["kind"], trial["person"],
             trial["impairment"], int(trial["assist"]), trial.get("model_version"),
             trial["device_id"], trial["status"], trial["started_at"], trial.get("seed"),
             trial.get("controller")))

    def set_device_trial_id(self, trial_id: str, device_trial_id: int | None,
                            device_started_ns: int | None = None) -> None:
        self.conn.execute("UPDATE trials SET device_trial_id = ?, device_started_ns = ? "
                          "WHERE trial_id = ?", (device_trial_id, device_started_ns, trial_id))

    def running_by_device_number(self, device_id: str, device_trial_id: int) -> dict | None:
        return _trial(self.conn.execute(
            "SELECT * FROM trials WHERE status = 'running' AND device_id = ? AND device_trial_id = ?",
            (device_id, device_trial_id)).fetchone())

    def get(self, trial_id: str) -> dict | None:
        return _trial(self.conn.execute("SELECT * FROM trials WHERE trial_id = ?", (trial_id,)).fetchone())

    def for_session(self, session_id: str) -> list[dict]:
        return [_trial(r) for r in self.conn.execute(
            "SELECT * FROM trials WHERE session_id = ? ORDER BY seq", (session_id,))]

    def unrecorded_demonstrations(self, reason_like: str, limit: int = 50) -> list[dict]:
        """Finished demonstrations whose recording was not confirmed for a reason matching
        ``reason_like`` (SQL LIKE), newest first."""
        return [_trial(r) for r in self.conn.execute(
            "SELECT * FROM trials WHERE kind = 'demonstration' AND status = 'finished' "
            "AND recording_accepted = 0 AND recording_reason LIKE ? ORDER BY started_at DESC LIMIT ?",
            (reason_like, limit))]  # fmt: skip

    def running(self, device_id: str | None = None) -> list[dict]:
        sql, args = "SELECT * FROM trials WHERE status = 'running'", ()
        if device_id is not None:
            sql, args = sql + " AND device_id = ?", (device_id,)
        return [_trial(r) for r in self.conn.execute(sql + " ORDER BY started_at", args)]

    def end(self, trial_id: str, status: str, reason: str, metrics: dict, ended_at: str) -> bool:
        """Mark a running trial ended; False if it was not running (late or duplicate event)."""
        cur = self.conn.execute(
            "UPDATE trials SET status = ?, reason = ?, metrics = ?, ended_at = ? "
            "WHERE trial_id = ? AND status = 'running'",
            (status, reason, json.dumps(metrics, allow_nan=False), ended_at, trial_id))
        return cur.rowcount == 1

    def set_recording(self, trial_id: str, accepted: bool, reason: str,
                      recording_id: str | None = None) -> None:
        self.conn.execute("UPDATE trials SET recording_accepted = ?, recording_reason = ?, "
                          "recording_id = ? WHERE trial_id = ?",
                          (int(accepted), reason, recording_id or None, trial_id))


def _job(row: sqlite3.Row | None) -> dict | None:
    if row is None:
        return None
    out = dict(row)
    out["trial_ids"] = json.loads(out["trial_ids"])
    out["promote"] = bool(out["promote"])
    return out


class JobRepo:
    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def add(self, job_id: str, session_id: str, trial_ids: list[str], promote: bool, at: str) -> None:
        self.conn.execute(
            "INSERT INTO jobs (job_id, session_id, trial_ids, state, promote, created_at, updated_at) "
            "VALUES (?, ?, ?, 'queued', ?, ?, ?)", (job_id, session_id, json.dumps(trial_ids),
                                                     int(promote), at, at))

    def get(self, job_id: str) -> dict | None:
        return _job(self.conn.execute("SELECT * FROM jobs WHERE job_id = ?", (job_id,)).fetchone())

    def for_session(self, session_id: str) -> list[dict]:
        return [_job(r) for r in self.conn.execute(
            "SELECT * FROM jobs WHERE session_id = ? ORDER BY created_at", (session_id,))]

    def update(self, job_id: str, at: str, **values: Any) -> None:
        values["updated_at"] = at
        columns = ", ".join(f"{k} = ?" for k in values)
        self.conn.execute(f"UPDATE jobs SET {columns} WHERE job_id = ?", (*values.values(), job_id))


class ModelCacheRepo:
    """Last seen metadata of model versions (the learner's registry is the source of truth)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def put(self, task: str, version_id: str, body: dict, at: str) -> None:
        self.conn.execute("INSERT OR REPLACE INTO model_versions (task, version_id, body, seen_at) "
                          "VALUES (?, ?, ?, ?)", (task, version_id, json.dumps(body), at))

    def get(self, task: str, version_id: str) -> dict | None:
        row = self.conn.execute("SELECT body FROM model_versions WHERE task = ? AND version_id = ?",
                                (task, version_id)).fetchone()
        return None if row is None else json.loads(row[0])


class AuditRepo:
    #: ``outcome`` of an action under way (HTTP 102 Processing): written before the action, set
    #: to the response's status before the response is sent. One left after a restart is an
    #: action the service was performing when it stopped.
    UNDER_WAY = 102

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def add(self, entry: dict[str, Any]) -> int:
        cur = self.conn.execute(
            "INSERT INTO audit (at, request_id, token_id, role, method, path, action, outcome, detail) "
            "VALUES (:at, :request_id, :token_id, :role, :method, :path, :action, :outcome, :detail)",
            entry)
        return cur.lastrowid

    def finish(self, audit_id: int, outcome: int, detail: str | None, action: str | None) -> bool:
        cur = self.conn.execute(
            "UPDATE audit SET outcome = ?, detail = ?, action = COALESCE(?, action) "
            "WHERE audit_id = ? AND outcome = ?",
            (outcome, detail, action, audit_id, self.UNDER_WAY))
        return cur.rowcount == 1

    def mark_interrupted(self, note: str) -> int:
        """Annotate the actions left under way by a previous process; returns how many."""
        cur = self.conn.execute(
            "UPDATE audit SET "
            "detail = CASE WHEN detail IS NULL THEN ? ELSE detail || '; ' || ? END "
            "WHERE outcome = ? AND (detail IS NULL OR detail NOT LIKE '%' || ? || '%')",
            (note, note, self.UNDER_WAY, note))
        return cur.rowcount

    def list(self, *, limit: int, after_id: int, token_id: str | None, outcome: int | None) -> list[dict]:
        where, args = ["audit_id > ?"], [after_id]
        if token_id is not None:
            where.append("token_id = ?")
            args.append(token_id)
        if outcome is not None:
            where.append("outcome = ?")
            args.append(outcome)
        sql = f"SELECT * FROM audit WHERE {' AND '.join(where)} ORDER BY audit_id LIMIT ?"
        return [dict(r) for r in self.conn.execute(sql, (*args, limit))]
