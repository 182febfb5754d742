"""The clinic's SQLite handling under the concurrency the service has: its event thread writes
while request threads read. ``Database(":memory:")`` (the tests' database) once used SQLite's
shared-cache memory mode, whose table locks fail at once ("database table is locked") instead
of waiting; it failed a fresh-clone CI run in tests/api/test_device_lost.py."""

from __future__ import annotations

import os
import threading

import pytest

from clinic.db import Database

ROUNDS = 400


@pytest.mark.parametrize("where", ["memory", "file"])
def test_reads_never_fail_while_another_thread_writes(tmp_path, where):
    db = Database(":memory:" if where == "memory" else str(tmp_path / "clinic.sqlite3"))
    db.migrate()
    with db.transaction() as conn:
        conn.execute("CREATE TABLE beat (n INTEGER)")
        conn.execute("INSERT INTO beat VALUES (0)")
    errors: list[BaseException] = []
    writing = threading.Event()

    def writer() -> None:
        try:
            for n in range(1, ROUNDS + 1):
                with db.transaction() as conn:
                    conn.execute("UPDATE beat SET n = ?", (n,))
                    writing.set()
        except BaseException as exc:  # noqa: BLE001 - reported by the test thread
            errors.append(exc)
        finally:
            writing.set()

    thread = threading.Thread(target=writer)
    thread.start()
    writing.wait(10)
    seen = []
    while thread.is_alive() or not seen:
        with db.connect() as conn:
            seen.append(conn.execute("SELECT n FROM beat").fetchone()[0])
    thread.join()
    with db.connect() as conn:
        last = conn.execute("SELECT n FROM beat").fetchone()[0]
    db.close()
    assert not errors
    assert seen == sorted(seen) and last == ROUNDS


def test_memory_database_is_a_private_file_removed_on_close():
    a, b = Database(":memory:"), Database(":memory:")
    a.migrate(), b.migrate()
    assert a.path != b.path and os.path.exists(a.path)
    with a.transaction() as conn:
        conn.execute("CREATE TABLE only_in_a (n INTEGER)")
    with b.connect() as conn:
        assert not conn.execute("SELECT name FROM sqlite_master WHERE name = 'only_in_a'").fetchall()
    a.close(), b.close()
    assert not os.path.exists(a.path)
