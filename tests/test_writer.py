"""The writer thread: a callback after each commit, once; a bad job or a bad callback
fails alone; what counts as the storage failing."""

from __future__ import annotations

import re
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from server import writer as writer_module
from server.errors import StorageFull, Unavailable
from server.writer import Writer, is_storage


def connect(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("CREATE TABLE IF NOT EXISTS t (v INTEGER UNIQUE)")
    return conn


def insert(v: int) -> Callable[[sqlite3.Connection], object]:
    return lambda c: c.execute("INSERT INTO t (v) VALUES (?)", (v,))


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


# -- when the storage fails: a database file whose page limit the test sets -------------


class File:
    """The writer's file, with a page limit the test can lower (SQLite then answers
    SQLITE_FULL, as a full disk does) and an open that can fail (read-only, broken)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.limit = 1_000_000
        self.read_only = False
        self.broken = False
        self.opens = 0

    def connect(self) -> sqlite3.Connection:
        self.opens += 1
        if self.read_only:
            conn = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, check_same_thread=False)
        else:
            conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        if self.broken:
            conn.close()  # using it now raises ProgrammingError: no storage error code
        conn.execute("CREATE TABLE IF NOT EXISTS t (v INTEGER UNIQUE, b BLOB)")
        conn.execute("INSERT OR REPLACE INTO opened VALUES (1)")  # as the recorder's open does
        conn.execute(f"PRAGMA max_page_count = {self.limit}")
        return conn

    def fill(self, writer: Writer) -> None:
        """No page more: for the writer's connection now, and for every one it opens."""
        with sqlite3.connect(self.path) as c:
            (pages,) = c.execute("PRAGMA page_count").fetchone()
        self.limit = int(pages)
        writer.submit(lambda c: c.execute(f"PRAGMA max_page_count = {self.limit}"))
        writer.flush()

    def free(self) -> None:
        self.limit = 1_000_000


def big(v: int) -> Callable[[sqlite3.Connection], object]:
    return lambda c: c.execute("INSERT INTO t VALUES (?, zeroblob(20000))", (v,))


FULL = r"^storage: {}: database or disk is full \(SQLITE_FULL\); \d+ bytes free on its disk$"


@pytest.fixture
def file(tmp_path: Path) -> File:
    f = File(tmp_path / "w.db")
    with sqlite3.connect(f.path) as c:
        c.execute("CREATE TABLE opened (k INTEGER PRIMARY KEY)")
    f.connect().close()
    return f


def test_a_full_file_keeps_the_writes_and_stores_them_once_when_it_has_room(
    file: File, caplog: pytest.LogCaptureFixture
) -> None:
    writer = Writer(file.path, file.connect)
    told: list[str | None] = []
    writer.on_failure(told.append)
    try:
        writer.submit(big(1))
        writer.flush()
        assert writer.failure is None and count(file.path) == 1
        file.fill(writer)
        seen: list[int] = []
        for v in (2, 3, 4):
            writer.submit(big(v), after=lambda v=v: seen.append(v))  # type: ignore[misc]
        writer.flush()  # does not raise: the writes are kept
        failure = writer.failure
        assert failure is not None
        assert re.match(FULL.format(re.escape(str(file.path))), failure), failure
        assert told == [failure] and seen == [] and count(file.path) == 1
        with pytest.raises(StorageFull) as err:
            writer.require_writable("create a trial")
        assert str(err.value) == f"cannot create a trial: {failure}" and err.value.status == 507
        assert f"{failure}; what was not stored is kept in memory (at most PENDING_LIMIT = " in (
            caplog.text
        )
        writer.flush()  # still full: tried again, told nothing new
        assert told == [failure] and writer.failure is not None
        assert writer.failure.split("; ")[0] == failure.split("; ")[0]  # the free bytes vary
        file.free()
        writer.flush()  # tries again at once, on a fresh connection
        assert writer.failure is None and told == [failure, None]
        assert seen == [2, 3, 4] and count(file.path) == 4  # in order, each once
        writer.require_writable("create a trial")
        assert f"{file.path}: writable again (3 writes stored" in caplog.text
    finally:
        writer.close()


def test_a_write_that_may_be_dropped_is_dropped_when_the_file_is_full(file: File) -> None:
    writer = Writer(file.path, file.connect)
    try:
        file.fill(writer)
        seen: list[str] = []
        writer.submit(big(1), after=lambda: seen.append("kept"))
        writer.submit(big(2), after=lambda: seen.append("dropped"), retry=False)
        writer.flush()
        assert writer.failure is not None
        file.free()
        writer.flush()
        assert seen == ["kept"] and count(file.path) == 1
    finally:
        writer.close()


def test_writes_over_the_pending_limit_are_dropped_and_logged(
    file: File, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(writer_module, "PENDING_LIMIT", 3)
    writer = Writer(file.path, file.connect)
    try:
        file.fill(writer)
        writer.submit(big(1))
        writer.flush()
        failure = writer.failure
        for v in (2, 3, 4, 5):
            writer.submit(big(v))
        writer.flush()
        assert "w.db: 2 writes dropped: more than PENDING_LIMIT = 3 wait for the storage" in (
            caplog.text
        )
        assert str(failure) in caplog.text
        file.free()
        writer.flush()
        assert count(file.path) == 3
    finally:
        writer.close()


def test_a_file_read_only_at_open_serves_and_recovers_at_the_next_flush(
    file: File, caplog: pytest.LogCaptureFixture
) -> None:
    file.read_only = True
    writer = Writer(file.path, file.connect)
    try:
        assert writer.read_only is not None and writer.failure == writer.read_only
        assert "(SQLITE_READONLY)" in writer.read_only
        assert writer.read_only.startswith(f"storage: {file.path}: attempt to write a readonly")
        with pytest.raises(Unavailable) as err:
            writer.require_writable("start a trial")
        assert str(err.value) == f"cannot start a trial: the server is read-only: {writer.failure}"
        assert err.value.status == 503
        assert "the server is read-only: it serves reads, and writes answer 503" in caplog.text
        writer.submit(insert(7))
        writer.flush()
        assert writer.read_only is not None and count(file.path) == 0
        file.read_only = False
        writer.flush()
        assert writer.read_only is None and writer.failure is None and count(file.path) == 1
    finally:
        writer.close()


def test_a_file_that_opens_read_only_and_is_never_written_recovers_too(file: File) -> None:
    file.read_only = True
    writer = Writer(file.path, file.connect)
    told: list[str | None] = []
    writer.on_failure(told.append)
    try:
        file.read_only = False
        writer.flush()
        assert writer.read_only is None and writer.failure is None and told == [None]
    finally:
        writer.close()


def test_an_open_that_fails_for_another_reason_is_raised(file: File) -> None:
    file.broken = True
    with pytest.raises(sqlite3.ProgrammingError):
        Writer(file.path, file.connect)


def test_a_reopen_that_fails_for_another_reason_names_its_kind_and_keeps_trying(
    file: File,
) -> None:
    writer = Writer(file.path, file.connect)
    try:
        file.fill(writer)
        writer.submit(big(1))
        writer.flush()
        file.free()
        file.broken = True
        writer.flush()
        failure = writer.failure
        assert failure is not None and "(ProgrammingError)" in failure
        with pytest.raises(Unavailable) as err:  # not full: 503, not 507
            writer.require_writable("store")
        assert str(err.value) == f"cannot store: {failure}"
        file.broken = False
        writer.flush()
        assert writer.failure is None and count(file.path) == 1
    finally:
        writer.close()


def test_a_message_leaves_out_the_free_space_when_it_cannot_be_known(file: File) -> None:
    writer = Writer(file.path.parent / "gone" / "w.db", file.connect)
    try:
        file.fill(writer)
        writer.submit(big(1))
        writer.flush()
        assert str(writer.failure).endswith("database or disk is full (SQLITE_FULL)")
    finally:
        writer.close()


def test_a_failing_storage_callback_is_logged_and_the_others_are_told(
    file: File, caplog: pytest.LogCaptureFixture
) -> None:
    writer = Writer(file.path, file.connect)
    told: list[str | None] = []

    def boom(message: str | None) -> None:
        raise ValueError("a listener that fails")

    writer.on_failure(boom)
    writer.on_failure(told.append)
    try:
        file.fill(writer)
        writer.submit(big(1))
        writer.flush()
        assert told == [writer.failure]
        assert "a storage-failure callback failed" in caplog.text
    finally:
        writer.close()


def test_close_commits_what_is_queued_and_says_what_it_could_not_store(
    file: File, caplog: pytest.LogCaptureFixture
) -> None:
    writer = Writer(file.path, file.connect)
    writer.submit(insert(1))
    writer.close()
    assert count(file.path) == 1
    writer.close()  # a second close does nothing
    writer = Writer(file.path, file.connect)
    file.fill(writer)
    writer.submit(big(2))
    writer.submit(big(3))
    writer.close()
    assert count(file.path) == 1
    assert any(
        m.startswith(f"{file.path}: closing with 2 writes not stored: storage: ")
        for m in _logged(caplog)
    )


def test_flush_says_when_the_writer_did_not_get_to_it_in_time(file: File) -> None:
    writer = Writer(file.path, file.connect)
    go = threading.Event()
    try:
        writer.submit(lambda c: go.wait(10))
        with pytest.raises(TimeoutError) as err:
            writer.flush(timeout=0.01)
        assert str(err.value) == "the trial database did not commit within 0.01 s"
    finally:
        go.set()
        writer.close()


def test_a_bad_job_is_reported_once(file: File) -> None:
    writer = Writer(file.path, file.connect)
    try:
        writer.submit(insert(1))
        writer.submit(insert(1))
        with pytest.raises(RuntimeError) as err:
            writer.flush()
        assert str(err.value).startswith("writing the trial database failed: IntegrityError(")
        assert isinstance(err.value.__cause__, sqlite3.IntegrityError)
        writer.flush()  # reported: the next flush is clean
    finally:
        writer.close()


def _logged(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "server.writer"]


def test_each_storage_event_is_logged_once_with_what_it_means(
    file: File, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(writer_module, "PENDING_LIMIT", 2)
    writer = Writer(file.path, file.connect)
    file.fill(writer)
    writer.submit(big(1))
    writer.flush()
    failure = str(writer.failure)
    writer.submit(big(2))
    writer.submit(big(3))  # over the limit of 2 kept
    writer.flush()
    file.free()
    writer.flush()
    writer.close()
    first, dropped, back = _logged(caplog)[:3]
    assert first == (
        f"{failure}; what was not stored is kept in memory (at most PENDING_LIMIT = 2 writes) "
        "and tried again every 1 s"
    )
    assert dropped.startswith(f"{file.path}: 1 writes dropped: more than PENDING_LIMIT = 2 ")
    assert dropped.endswith(")") and f"wait for the storage ({failure.split('; ')[0]}" in dropped
    assert back.startswith(f"{file.path}: writable again (2 writes stored, kept in memory ")
    assert f"; it was: {failure.split('; ')[0]}" in back


def test_a_read_only_start_is_logged_and_its_recovery_too(
    file: File, caplog: pytest.LogCaptureFixture
) -> None:
    file.read_only = True
    writer = Writer(file.path, file.connect)
    try:
        failure = str(writer.read_only)
        file.read_only = False
        writer.flush()
    finally:
        writer.close()
    opened, back = _logged(caplog)[:2]
    assert opened == (
        f"{failure}; the server is read-only: it serves reads, and writes answer 503 until "
        "one succeeds (tried every 1 s)"
    )
    assert back.startswith(f"{file.path}: writable again (0 writes stored, kept in memory ")
    assert back.endswith(f"; it was: {failure}")


def test_the_writer_tries_again_by_itself_every_second(file: File) -> None:
    # No flush: the writer's own timer (RETRY_SECONDS = 1 s) stores what it kept.
    writer = Writer(file.path, file.connect)
    try:
        file.fill(writer)
        writer.submit(big(1))
        writer.flush()
        assert writer.failure is not None
        file.free()
        end = time.monotonic() + 10
        while count(file.path) == 0:
            assert time.monotonic() < end, "nothing stored 10 s after the disk had room"
            time.sleep(0.05)
        waited = 10 - (end - time.monotonic())
        print(f"\nstored {waited:.2f} s after the storage had room again (no flush)")
        assert writer.failure is None
        writer.submit(insert(9))  # and the writer lives on
        writer.flush(timeout=5)
        assert count(file.path) == 2
    finally:
        writer.close()


def test_a_read_only_start_recovers_by_itself(file: File) -> None:
    file.read_only = True
    writer = Writer(file.path, file.connect)
    try:
        file.read_only = False
        end = time.monotonic() + 10
        while writer.read_only is not None:
            assert time.monotonic() < end, "still read-only 10 s after the file could be written"
            time.sleep(0.05)
    finally:
        writer.close()


def test_a_bad_job_met_while_recovering_fails_alone_and_the_rest_is_stored(
    file: File, caplog: pytest.LogCaptureFixture
) -> None:
    writer = Writer(file.path, file.connect)
    try:
        writer.submit(insert(1))
        writer.flush()
        file.fill(writer)
        writer.submit(big(2))
        writer.submit(insert(1))  # a duplicate: wrong by itself
        writer.submit(big(3))
        writer.flush()
        assert writer.failure is not None
        file.free()
        with pytest.raises(RuntimeError, match="UNIQUE"):
            writer.flush()
        assert count(file.path) == 3 and writer.failure is None
        assert any(
            m.startswith(f"{file.path}: writable again (3 writes stored") for m in _logged(caplog)
        )
    finally:
        writer.close()


def test_callbacks_that_fail_are_logged_naming_what_failed(
    file: File, caplog: pytest.LogCaptureFixture
) -> None:
    writer = Writer(file.path, file.connect)

    def boom(*args: object) -> None:
        raise ValueError("a callback that fails")

    writer.on_failure(boom)
    try:
        writer.submit(insert(1), after=boom)
        writer.flush()
        file.fill(writer)
        writer.submit(big(2))
        writer.flush()
    finally:
        writer.close()
    logged = _logged(caplog)
    assert "a callback after a committed write failed" in logged
    assert f"{file.path}: a storage-failure callback failed" in logged


def test_a_bad_job_and_a_full_file_in_one_batch(file: File) -> None:
    # The batch fails on the bad job; redone one by one, the next job meets the full file:
    # the bad job fails alone, the other is kept for later, as when the file is full.
    writer = Writer(file.path, file.connect)
    try:
        writer.submit(insert(1))
        writer.flush()
        file.fill(writer)
        writer.submit(insert(1))
        writer.submit(big(2))
        with pytest.raises(RuntimeError, match="UNIQUE"):
            writer.flush()
        failure = writer.failure
        assert failure is not None and "(SQLITE_FULL)" in failure
        file.free()
        writer.flush()
        assert count(file.path) == 2 and writer.failure is None
    finally:
        writer.close()
