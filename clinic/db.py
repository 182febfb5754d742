"""SQLite connection handling and schema migrations (stdlib ``sqlite3``, WAL, foreign keys on).

The schema version is SQLite's ``PRAGMA user_version``; :data:`MIGRATIONS` are applied in order at
start-up inside one transaction each. A database written by a newer version is refused.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["Database", "DatabaseError", "MIGRATIONS", "SCHEMA_VERSION"]


class DatabaseError(RuntimeError):
    """The database cannot be opened or is of an unknown schema version."""


MIGRATIONS: tuple[str, ...] = (
    # 1: initial schema
    """
    CREATE TABLE tokens (
        token_id   TEXT PRIMARY KEY,              -- public prefix, part of the token string
        role       TEXT NOT NULL CHECK (role IN ('admin','therapist','integration','viewer')),
        label      TEXT NOT NULL,
        salt       TEXT NOT NULL,
        hash       TEXT NOT NULL,                 -- sha256(salt || secret), hex
        created_at TEXT NOT NULL,
        created_by TEXT,
        revoked_at TEXT
    );
    CREATE TABLE patients (
        patient_id TEXT PRIMARY KEY, created_at TEXT NOT NULL, created_by TEXT
    );
    CREATE TABLE therapists (
        therapist_id TEXT PRIMARY KEY, created_at TEXT NOT NULL, created_by TEXT
    );
    CREATE TABLE sessions (
        session_id    TEXT PRIMARY KEY,
        task          TEXT NOT NULL,
        patient_id    TEXT NOT NULL REFERENCES patients(patient_id),
        therapist_id  TEXT NOT NULL REFERENCES therapists(therapist_id),
        device_id     TEXT NOT NULL,
        state         TEXT NOT NULL,
        parameters    TEXT NOT NULL DEFAULT '{}',
        model_version TEXT,
        last_error    TEXT,
        created_at    TEXT NOT NULL,
        updated_at    TEXT NOT NULL,
        ended_at      TEXT
    );
    CREATE INDEX sessions_patient ON sessions(patient_id);
    CREATE TABLE trials (
        trial_id           TEXT PRIMARY KEY,
        session_id         TEXT NOT NULL REFERENCES sessions(session_id),
        seq                INTEGER NOT NULL,
        kind               TEXT NOT NULL CHECK (kind IN ('demonstration','reproduction')),
        person             TEXT NOT NULL,
        impairment         REAL,
        assist             INTEGER NOT NULL,
        model_version      TEXT,
        device_id          TEXT NOT NULL,
        status             TEXT NOT NULL,
        reason             TEXT,
        metrics            TEXT NOT NULL DEFAULT '{}',
        recording_accepted INTEGER,
        recording_reason   TEXT,
        started_at         TEXT NOT NULL,
        ended_at           TEXT,
        UNIQUE (session_id, seq)
    );
    CREATE INDEX trials_status ON trials(status);
    CREATE TABLE jobs (
        job_id        TEXT PRIMARY KEY,
        session_id    TEXT NOT NULL REFERENCES sessions(session_id),
        trial_ids     TEXT NOT NULL,
        state         TEXT NOT NULL,
        progress      REAL NOT NULL DEFAULT 0,
        model_version TEXT,
        error         TEXT,
        promote       INTEGER NOT NULL DEFAULT 0,
        created_at    TEXT NOT NULL,
        updated_at    TEXT NOT NULL
    );
    CREATE TABLE model_versions (
        task TEXT NOT NULL, version_id TEXT NOT NULL, body TEXT NOT NULL, seen_at TEXT NOT NULL,
        PRIMARY KEY (task, version_id)
    );
    CREATE TABLE audit (
        audit_id   INTEGER PRIMARY KEY AUTOINCREMENT,
        at         TEXT NOT NULL,
        request_id TEXT NOT NULL,
        token_id   TEXT,
        role       TEXT,
        method     TEXT NOT NULL,
        path       TEXT NOT NULL,
        action     TEXT,
        outcome    INTEGER NOT NULL,
        detail     TEXT
    );
    """,
    # 2: the device's own trial number (to match its events after a restart) and the sim seed
    """
    ALTER TABLE trials ADD COLUMN device_trial_id INTEGER;
    ALTER TABLE trials ADD COLUMN seed INTEGER;
    CREATE INDEX trials_device ON trials(device_id, device_trial_id);
    """,
    # 3: the assist control law asked for, and the learner's id of the trial's recording
    """
    ALTER TABLE trials ADD COLUMN controller TEXT;
    ALTER TABLE trials ADD COLUMN recording_id TEXT;
    """,
    # 4: every token expires (those of older versions one shift after the upgrade, so an upgrade
    # locks nobody out mid-session), and a rotated token names its successor
    """
    ALTER TABLE tokens ADD COLUMN expires_at TEXT;
    ALTER TABLE tokens ADD COLUMN replaced_by TEXT;
    UPDATE tokens SET expires_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now', '+12 hours')
        WHERE expires_at IS NULL;
    """,
    # 5: the start of the gateway's record of the trial: with the device number it names the
    # trial across a gateway restart (numbers restart at 1), so a late stop cannot hit another
    """
    ALTER TABLE trials ADD COLUMN device_started_ns INTEGER;
    """,
)
SCHEMA_VERSION = len(MIGRATIONS)


class Database:
    """A SQLite database file; hands out short-lived connections (one per unit of work)."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._scratch: str | None = None
        if path == ":memory:":
            # A throwaway file, not SQLite's shared-cache memory database: shared cache takes
            # table-level locks that fail at once with "database table is locked" (busy_timeout
            # does not apply) whenever the event thread writes while a request reads. A private
            # WAL file behaves exactly like production and is removed by close().
            self._scratch = tempfile.mkdtemp(prefix="clinic-db-")
            self.path = os.path.join(self._scratch, "clinic.sqlite3")
        self._migrate_lock = threading.Lock()

    def _open(self) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(self.path, isolation_level=None, timeout=10)
        except sqlite3.Error as exc:
            raise DatabaseError(f"cannot open database {self.path!r}: {exc}") from exc
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA busy_timeout = 10000")
        return conn

    @contextmanager
    def connect(self) -> Iterator[sqlite3.Connection]:
        """A connection in autocommit mode; use :meth:`transaction` for multi-statement writes."""
        conn = self._open()
        try:
            yield conn
        finally:
            conn.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` (rollback on error): serialises writers."""
        with self.connect() as conn:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    def migrate(self) -> int:
        """Bring the schema up to :data:`SCHEMA_VERSION`; returns the version found before."""
        with self._migrate_lock, self.connect() as conn:
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise DatabaseError(f"cannot enable WAL on {self.path!r} (journal_mode={mode})")
            found = conn.execute("PRAGMA user_version").fetchone()[0]
            if found > SCHEMA_VERSION:
                raise DatabaseError(f"database {self.path!r} has schema version {found}, newer than "
                                    f"this service's {SCHEMA_VERSION}; upgrade the service")
            for version in range(found, SCHEMA_VERSION):
                conn.execute("BEGIN IMMEDIATE")
                try:
                    for statement in _statements(MIGRATIONS[version]):
                        conn.execute(statement)
                    conn.execute(f"PRAGMA user_version = {version + 1}")
                except BaseException:
                    conn.execute("ROLLBACK")
                    raise
                conn.execute("COMMIT")
            return found

    def close(self) -> None:
        if self._scratch is not None:
            shutil.rmtree(self._scratch, ignore_errors=True)
            self._scratch = None


def _statements(script: str) -> list[str]:
    return [s.strip() for s in script.split(";") if s.strip()]
