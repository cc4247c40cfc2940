"""The writer thread: a callback after each commit, once; a bad job or a bad callback
fails alone; what counts as the storage failing."""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from pathlib import Path

import pytest

from server.writer import Writer, is_storage


def connect(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("CREATE TABLE IF NOT EXISTS t (v INTEGER UNIQUE)")
    return conn


def insert(v: int) -> Callable[[sqlite3.Connection], object]:
    return lambda c: c.execute("INSERT INTO t VALUES (?)", (v,))


def count(path: Path) -> int:
    conn = sqlite3.connect(path)
    try:
        (n,) = conn.execute("SELECT count(*) FROM t").fetchone()
    finally:
        conn.close()
    return int(n)


def test_after_runs_once_the_write_is_committed(tmp_path: Path) -> None:
    path = tmp_path / "w.db"
    writer = Writer(path, lambda: connect(path))
    try:
        seen: list[int] = []
        writer.submit(insert(1), after=lambda: seen.append(count(path)))
        writer.flush()
        assert seen == [1]  # another connection already sees the row
    finally:
        writer.close()


def test_a_bad_job_and_a_bad_callback_fail_alone(tmp_path: Path) -> None:
    path = tmp_path / "w.db"
    writer = Writer(path, lambda: connect(path))
    try:
        seen: list[str] = []

        def boom() -> None:
            raise ValueError("a callback that fails")

        writer.submit(insert(1), after=boom)
        writer.submit(insert(1), after=lambda: seen.append("dup"))
        writer.submit(insert(2), after=lambda: seen.append("two"))
        with pytest.raises(RuntimeError, match="UNIQUE"):
            writer.flush()
        assert seen == ["two"] and count(path) == 2 and writer.failure is None
        writer.submit(insert(3))
        writer.flush()  # the thread lives on
        assert count(path) == 3
    finally:
        writer.close()


def test_what_counts_as_the_storage_failing(tmp_path: Path) -> None:
    conn = sqlite3.connect(tmp_path / "x.db")
    try:
        conn.execute("CREATE TABLE t (v INTEGER UNIQUE)")
        conn.execute("INSERT INTO t VALUES (1)")
        with pytest.raises(sqlite3.IntegrityError) as bad:
            conn.execute("INSERT INTO t VALUES (1)")
        assert not is_storage(bad.value)  # a wrong job, not the disk
        conn.execute("PRAGMA max_page_count = 2")
        with pytest.raises(sqlite3.OperationalError, match="full") as full:
            conn.execute("INSERT INTO t VALUES (zeroblob(100000))")
        assert is_storage(full.value)  # SQLITE_FULL
    finally:
        conn.close()
    ro = sqlite3.connect(f"file:{tmp_path / 'x.db'}?mode=ro", uri=True)
    try:
        with pytest.raises(sqlite3.OperationalError, match="readonly") as readonly:
            ro.execute("INSERT INTO t VALUES (5)")
        assert is_storage(readonly.value)  # SQLITE_READONLY
    finally:
        ro.close()
