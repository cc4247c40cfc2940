"""The trial database's one writer thread: jobs in, transactions out, and what happens when
the storage fails.

Any thread puts a job (a function of the connection) into a queue (``SimpleQueue.put``
never blocks); the writer runs whatever has arrived, at most every ``COALESCE`` seconds, in
one transaction. A job may carry an ``after`` callback, run once that transaction has
committed, exactly once (the live metrics count stored samples with it).

When a transaction fails because the file cannot take the write (SQLite's SQLITE_FULL: the
disk or its quota is full; SQLITE_IOERR, SQLITE_READONLY, SQLITE_CANTOPEN, ...), nothing of
it is stored (SQLite rolls it back) and nothing of it is lost: the writer keeps the jobs in
memory (at most ``PENDING_LIMIT``), sets :attr:`Writer.failure` to a message naming the file
and the error, logs it once, and tells the callbacks of :meth:`Writer.on_failure`. It tries
again every ``RETRY_SECONDS``, and at each :meth:`Writer.flush`, with a fresh connection;
the first commit brings it back (``failure`` None, the callbacks told ``None``). A job that
is wrong by itself (a constraint) fails alone: the others are redone one by one.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from server.errors import StorageFull, Unavailable

log = logging.getLogger(__name__)

#: Most seconds the writer waits to gather work into one transaction.
COALESCE = 0.05
#: Seconds between two tries to write while the storage fails (a flush tries at once).
RETRY_SECONDS = 1.0
#: Most writes kept in memory while the storage fails; later ones are dropped (and logged).
PENDING_LIMIT = 100_000

#: SQLite primary result codes that mean the file cannot take a write now: SQLITE_PERM,
#: SQLITE_READONLY, SQLITE_IOERR, SQLITE_FULL, SQLITE_CANTOPEN, SQLITE_NOLFS.
_SQLITE_FULL = 13
_STORAGE_CODES = frozenset({3, 8, 10, _SQLITE_FULL, 14, 22})

Job = Callable[[sqlite3.Connection], object]


@dataclass(frozen=True, slots=True)
class _Work:
    job: Job
    after: Callable[[], None] | None
    retry: bool


#: What the writer reads when it wakes to try again (no work of its own).
_RETRY = "retry"
_Item = _Work | threading.Event | str | None


def is_storage(exc: BaseException) -> bool:
    """True when ``exc`` says the file cannot take a write (full, I/O, read-only), not
    that a job was wrong."""
    code = getattr(exc, "sqlite_errorcode", None)
    return isinstance(exc, sqlite3.Error) and code is not None and code & 0xFF in _STORAGE_CODES


class Writer:
    """The writer thread of one SQLite file.

    Parameters
    ----------
    path : Path
        The file (for the messages).
    connect : callable () -> sqlite3.Connection
        Opens the writer's connection (and readies the file); called again after a failure.
        When it fails on storage at once, the writer starts failed: :attr:`read_only` says
        why, and it keeps trying.
    """

    def __init__(self, path: Path, connect: Callable[[], sqlite3.Connection]) -> None:
        self.path = path
        self._connect = connect
        self._queue: queue.SimpleQueue[_Item] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._failure: str | None = None
        self._full = False
        self._listeners: list[Callable[[str | None], None]] = []
        self._lock = threading.Lock()
        #: Why the file could not be written when the writer started (None: it could, or it
        #: can again).
        self.read_only: str | None = None
        conn: sqlite3.Connection | None = None
        try:
            conn = connect()
        except sqlite3.Error as exc:
            if not is_storage(exc):
                raise
            self._fail(exc, at_open=True)
            self.read_only = self._failure
        self._thread = threading.Thread(
            target=self._loop, args=(conn,), name="hrn-recorder", daemon=True
        )
        self._thread.start()

    # -- failure ---------------------------------------------------------------------------

    @property
    def failure(self) -> str | None:
        """Why the file cannot be written now (``"storage: FILE: ERROR (CODE); N bytes free
        on its disk"``), or None while writes commit."""
        return self._failure

    def on_failure(self, callback: Callable[[str | None], None]) -> None:
        """Call ``callback(message)`` (writer thread) when writes start failing, and
        ``callback(None)`` when they commit again."""
        with self._lock:
            self._listeners.append(callback)

    def require_writable(self, action: str) -> None:
        """Raise StorageFull (the disk is full: 507) or Unavailable (any other write
        failure, or a server that started read-only: 503) saying why ``action`` cannot be
        stored now."""
        failure = self._failure
        if failure is None:
            return
        if self.read_only is not None:
            raise Unavailable(f"cannot {action}: the server is read-only: {failure}")
        if self._full:
            raise StorageFull(f"cannot {action}: {failure}")
        raise Unavailable(f"cannot {action}: {failure}")

    def _fail(self, exc: BaseException, at_open: bool = False) -> None:
        code = getattr(exc, "sqlite_errorname", None) or type(exc).__name__
        message = f"storage: {self.path}: {exc} ({code}){_free(self.path)}"
        was, self._failure = self._failure, message
        self._full = getattr(exc, "sqlite_errorcode", 0) & 0xFF == _SQLITE_FULL
        if was is not None:
            return
        if at_open:
            log.error(
                "%s; the server is read-only: it serves reads, and writes answer 503 until "
                "one succeeds (tried every %g s)",
                message,
                RETRY_SECONDS,
            )
        else:
            log.error(
                "%s; what was not stored is kept in memory (at most PENDING_LIMIT = %d "
                "writes) and tried again every %g s",
                message,
                PENDING_LIMIT,
                RETRY_SECONDS,
            )
        self._tell(message)

    def _recovered(self, stored: int) -> None:
        if self._failure is None:
            return
        log.warning(
            "%s: writable again (%d writes stored, kept in memory meanwhile); it was: %s",
            self.path,
            stored,
            self._failure,
        )
        self._failure = None
        self._full = False
        self.read_only = None
        self._tell(None)

    def _tell(self, message: str | None) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for callback in listeners:
            try:
                callback(message)
            except Exception:
                log.exception("%s: a storage-failure callback failed", self.path)

    # -- the thread ------------------------------------------------------------------------

    def _loop(self, conn: sqlite3.Connection | None) -> None:
        pending: list[_Work] = []
        try:
            while True:
                try:
                    wait = RETRY_SECONDS if pending or conn is None else None
                    item = self._queue.get(timeout=wait)
                except queue.Empty:
                    item = _RETRY
                items = [item]
                if isinstance(item, _Work):
                    # Gather what arrives in the next moment into the same transaction,
                    # unless someone waits for a flush.
                    time.sleep(COALESCE)
                while True:
                    try:
                        items.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
                waiters, stopping = self._take(items, pending)
                if conn is None:
                    conn = self._reopen()
                if conn is not None:
                    if pending:
                        pending = self._run(conn, pending)
                    else:
                        self._recovered(0)
                    if pending:  # failed on storage: start again with a fresh connection
                        with contextlib.suppress(sqlite3.Error):
                            conn.close()
                        conn = None
                for w in waiters:
                    w.set()
                if stopping:
                    if pending:
                        log.error(
                            "%s: closing with %d writes not stored: %s",
                            self.path,
                            len(pending),
                            self._failure,
                        )
                    return
        finally:
            if conn is not None:
                conn.close()

    def _take(self, items: list[_Item], pending: list[_Work]) -> tuple[list[threading.Event], bool]:
        waiters: list[threading.Event] = []
        stopping = False
        dropped = 0
        for it in items:
            if isinstance(it, _Work):
                if len(pending) < PENDING_LIMIT:
                    pending.append(it)
                else:
                    dropped += 1
            elif isinstance(it, threading.Event):
                waiters.append(it)
            elif it is None:
                stopping = True
        if dropped:
            log.error(
                "%s: %d writes dropped: more than PENDING_LIMIT = %d wait for the storage (%s)",
                self.path,
                dropped,
                PENDING_LIMIT,
                self._failure,
            )
        return waiters, stopping

    def _reopen(self) -> sqlite3.Connection | None:
        try:
            return self._connect()
        except sqlite3.Error as exc:  # any: the thread must live on to try again
            self._fail(exc)
            return None

    def _run(self, conn: sqlite3.Connection, work: list[_Work]) -> list[_Work]:
        """Commit ``work``; what is left when the storage fails (to try again later)."""
        try:
            _transaction(conn, work)
        except Exception as exc:
            if is_storage(exc):
                self._fail(exc)
                return _kept(work)
            return self._one_by_one(conn, work)
        # Only now, once: a batch that failed and is tried again never counts twice.
        for w in work:
            _after(w)
        self._recovered(len(work))
        return []

    def _one_by_one(self, conn: sqlite3.Connection, work: list[_Work]) -> list[_Work]:
        # One bad job must not take the others down with it: redo them one by one and
        # keep the first failure for the next flush() to report.
        for i, w in enumerate(work):
            try:
                _transaction(conn, [w])
            except Exception as exc:
                if is_storage(exc):
                    self._fail(exc)
                    return _kept(work[i:])
                self._error = self._error or exc
            else:
                _after(w)
        self._recovered(len(work))
        return []

    # -- any thread ------------------------------------------------------------------------

    def submit(self, job: Job, after: Callable[[], None] | None = None, retry: bool = True) -> None:
        """Run ``job(connection)`` in the writer thread, in order, inside a transaction;
        ``after()`` runs in the writer thread once that transaction has committed (exactly
        once, even when a failed batch is tried again). ``retry=False``: when the storage
        fails, drop the job instead of keeping it for later (``after`` never runs then)."""
        self._queue.put(_Work(job, after, retry))

    def flush(self, timeout: float = 10.0) -> None:
        """Block until everything submitted so far has been tried: committed, or (when the
        storage fails, see :attr:`failure`) kept for later. Raises what the writer met
        otherwise, if anything failed (a bad job)."""
        done = threading.Event()
        self._queue.put(done)
        if not done.wait(timeout):
            raise TimeoutError(f"the trial database did not commit within {timeout} s")
        if self._error is not None:
            exc, self._error = self._error, None
            raise RuntimeError(f"writing the trial database failed: {exc!r}") from exc

    def close(self) -> None:
        """Commit what is queued (one last try, when failing) and stop the thread."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout=30.0)


def _free(path: Path) -> str:
    """``"; N bytes free on its disk"``, or nothing when that cannot be known."""
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        return ""
    return f"; {free} bytes free on its disk"


def _transaction(conn: sqlite3.Connection, work: list[_Work]) -> None:
    conn.execute("BEGIN")
    try:
        for w in work:
            w.job(conn)
    except BaseException:
        # SQLite may have rolled back already (a full disk does): nothing to undo then.
        with contextlib.suppress(sqlite3.Error):
            conn.execute("ROLLBACK")
        raise
    conn.execute("COMMIT")


def _kept(work: list[_Work]) -> list[_Work]:
    return [w for w in work if w.retry]


def _after(w: _Work) -> None:
    if w.after is None:
        return
    try:
        w.after()
    except Exception:
        log.exception("a callback after a committed write failed")
