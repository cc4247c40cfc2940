"""Trial storage: one SQLite file in WAL mode, written by one thread, in batches.

What is kept, per trial: the trial's record (its resolved scenario, participant, condition,
state, summary), its events (start, pause, parameter changes, disconnects, emergency stops,
each with the trial time and the wall clock), every command accepted or ignored with its
receive time (commands the rate limit dropped are counted in ``rate-limited`` events, not
stored one by one: a flood cannot fill the disk), and every tick's sample row
(``simulation.columns``), stored as float64 blobs of a batch of rows each, so that an export
gives back the very floats the simulation computed.

Nobody but the writer thread (:mod:`server.writer`) touches the database for writing: the
tick thread and the event loop only put work into a queue (``SimpleQueue.put`` never
blocks), and the writer commits whatever has arrived at most every ``writer.COALESCE``
seconds. So a tick never waits for the disk, and a process killed with SIGKILL loses what
had not been committed yet: the runner hands over samples every ``runner.BATCH_SECONDS``, so
at most that plus ``COALESCE`` (well under 1 s). A finished trial's last samples, summary
and state go in one transaction.

When the disk fills up, what was committed stays; what was not is kept in memory and
stored once there is space again (the writer's ``failure`` says why meanwhile, and its
callbacks tell the trials, which end ``interrupted``).

Reads (the REST endpoints) open their own short-lived connection: WAL lets them run beside
the writer without blocking it. On a disk too full for the WAL index a reader needs, they
read the file as immutable when there is no write-ahead log left to read.

On open, trials left ``running`` or ``paused`` by a previous process (a crash, a kill) are
marked ``interrupted``: their samples up to the last committed batch remain. A file that
cannot be written then opens read-only (``read_only``) until a write commits.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server import tables
from server.errors import Unavailable
from server.rows import RowLayout, layout_of
from server.tables import TrialRecord as TrialRecord
from server.writer import Writer, is_storage

FloatArray = NDArray[np.float64]

log = logging.getLogger(__name__)
#: Most commands one read of ``commands()`` returns (``GET .../commands?limit=``).
COMMANDS_PAGE_MAX = 10_000
#: The largest ``offset`` into a trial's commands: SQLite's integers are 64-bit, and
#: offset + limit (the next page's link) must be one.
COMMANDS_OFFSET_MAX = 2**62


class Recorder:
    """The trial database and its writer thread (:class:`server.writer.Writer`:
    ``submit``, ``flush``, ``close``, ``failure``, ``on_failure``, ``require_writable``).

    Parameters
    ----------
    path : Path
        The SQLite file (created with its folder if missing).

    When the database cannot be written (the disk or its quota is full, an I/O error), the
    writer keeps what it could not store and tries again (:mod:`server.writer`). A recorder
    that cannot write when it opens starts read-only (:attr:`read_only` says why): reads
    work, trials left running by a previous process are shown ``interrupted``, and they are
    marked so once a write commits.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        #: Trials a previous process left running or paused, marked ``interrupted`` now
        #: (or, when the file cannot be written, shown so until they are).
        self.interrupted: list[str] = []
        self._unmarked: frozenset[str] = frozenset()
        self._marked = False
        self._lock = threading.Lock()
        #: Events submitted and not committed yet, per trial (shown by ``events``).
        self._unstored: dict[str, list[dict[str, Any]]] = {}
        self._writer = Writer(self.path, self._open)
        if self._writer.read_only is not None:
            self.interrupted = self._left_running()
            self._unmarked = frozenset(self.interrupted)
        self.submit = self._writer.submit
        self.flush = self._writer.flush
        self.close = self._writer.close
        self.on_failure = self._writer.on_failure
        self.require_writable = self._writer.require_writable

    @property
    def failure(self) -> str | None:
        """Why the database cannot be written now (``"storage: FILE: ERROR (CODE)"``), or
        None while writes commit (:mod:`server.writer`)."""
        return self._writer.failure

    @property
    def read_only(self) -> str | None:
        """Why the database could not be written when it opened, until a write commits."""
        return self._writer.read_only

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(
            self.path, timeout=30.0, isolation_level=None, check_same_thread=False
        )
        conn.execute("PRAGMA journal_mode=WAL")
        # NORMAL in WAL mode: a committed transaction survives the process dying (SIGKILL);
        # only a power cut can lose the last ones. FULL would fsync every commit.
        conn.execute("PRAGMA synchronous=NORMAL")
        return conn

    def _open(self) -> sqlite3.Connection:
        """The writer's connection, with the schema made and the trials a previous process
        left running marked ``interrupted``."""
        conn = self._connect()
        try:
            tables.create(conn)
            if not self._marked:
                # Once per process: later reconnects (after a write failure) must not touch
                # this process's own running trials.
                marked = self._mark_interrupted(conn)
                conn.commit()
                self._marked = True
                if self._unmarked:
                    log.warning(
                        "%s: %d trial(s) a previous process left running are marked "
                        "interrupted now",
                        self.path,
                        len(marked),
                    )
                self.interrupted = marked
                self._unmarked = frozenset()
        except BaseException:
            conn.close()
            raise
        return conn

    def _left_running(self) -> list[str]:
        try:
            conn = self._read()
            try:
                rows = conn.execute(
                    "SELECT id FROM trials WHERE state IN ('running', 'paused') ORDER BY created"
                ).fetchall()
            finally:
                conn.close()
        except (sqlite3.Error, Unavailable) as exc:
            log.error("%s: cannot read which trials were left running: %s", self.path, exc)
            return []
        return [r[0] for r in rows]

    @staticmethod
    def _mark_interrupted(conn: sqlite3.Connection) -> list[str]:
        ids = [
            r[0]
            for r in conn.execute(
                "SELECT id FROM trials WHERE state IN ('running', 'paused') ORDER BY created"
            )
        ]
        now = time.time()
        conn.execute("BEGIN")
        # A write even when no trial needs marking: a file that cannot take one makes the
        # server start read-only rather than fail at the first trial.
        conn.execute("INSERT OR REPLACE INTO server (key, value) VALUES ('opened', ?)", (now,))
        for tid in ids:
            ticks, last_t = conn.execute(
                "SELECT COALESCE(SUM(rows), 0), COALESCE(MAX(k0 + rows), 0) FROM samples "
                "WHERE trial = ?",
                (tid,),
            ).fetchone()
            conn.execute(
                "UPDATE trials SET state = 'interrupted', ticks = ?, ended = ? WHERE id = ?",
                (int(ticks), now, tid),
            )
            dt = _scenario_dt(conn, tid)
            conn.execute(
                "INSERT INTO events (trial, wall, t, kind, data) VALUES (?, ?, ?, ?, ?)",
                (
                    tid,
                    now,
                    last_t * dt,
                    "interrupted",
                    json.dumps({"reason": "the server stopped without ending the trial"}),
                ),
            )
        return ids

    # -- writes (any thread; never block) --------------------------------------------------

    def create_trial(
        self,
        rec: TrialRecord,
        created: Mapping[str, Any] | None = None,
        after: Callable[[], None] | None = None,
        retry: bool = True,
    ) -> None:
        """Insert a trial's record and, with ``created``, its ``created`` event (at t = 0,
        with that data), in one transaction; ``after`` and ``retry`` as :meth:`submit`."""
        values = (
            rec.id,
            rec.created,
            rec.scenario_name,
            json.dumps(rec.scenario),
            json.dumps(rec.overrides),
            rec.participant,
            rec.condition,
            rec.operator,
            int(rec.autostart),
            rec.token,
            rec.observer_token,
            rec.n,
            rec.state,
            None if rec.columns is None else json.dumps(list(rec.columns)),
        )
        event = None if created is None else (rec.id, time.time(), json.dumps(dict(created)))

        def job(c: sqlite3.Connection) -> None:
            c.execute(
                "INSERT INTO trials (id, created, scenario_name, scenario, overrides, "
                "participant, condition, operator, autostart, token, observer_token, n, state, "
                "columns) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                values,
            )
            if event is not None:
                c.execute(
                    "INSERT INTO events (trial, wall, t, kind, data) "
                    "VALUES (?, ?, 0.0, 'created', ?)",
                    event,
                )

        self.submit(job, after=after, retry=retry)

    def update_trial(self, trial: str, **fields: Any) -> None:
        """Set columns of a trial's record (``scenario``: the resolved scenario as a dict,
        e.g. with the initial positions measured on real robots at the start)."""
        bad = set(fields) - tables.UPDATABLE
        if bad:
            raise ValueError(f"cannot update {sorted(bad)}; allowed: {sorted(tables.UPDATABLE)}")
        cols = ", ".join(f"{k} = ?" for k in fields)
        values = (
            *(json.dumps(v) if k in tables.JSON_COLUMNS else v for k, v in fields.items()),
            trial,
        )
        self.submit(lambda c: c.execute(f"UPDATE trials SET {cols} WHERE id = ?", values))

    def event(self, trial: str, t: float, kind: str, data: Mapping[str, Any] | None = None) -> None:
        """Record an event; until it is committed, :meth:`events` shows it from memory (so
        a trial's events say what happened while the disk is full)."""
        wall, body = time.time(), dict(data or {})
        values = (trial, wall, float(t), kind, json.dumps(body))
        entry = {"wall": wall, "t": float(t), "kind": kind, **body}
        with self._lock:
            self._unstored.setdefault(trial, []).append(entry)

        def stored() -> None:
            with self._lock:
                waiting = self._unstored.get(trial, [])
                for i, e in enumerate(waiting):
                    if e is entry:
                        del waiting[i]
                        break
                if not waiting:
                    self._unstored.pop(trial, None)

        self.submit(
            lambda c: c.execute(
                "INSERT INTO events (trial, wall, t, kind, data) VALUES (?, ?, ?, ?, ?)", values
            ),
            after=stored,
        )

    def command(
        self,
        trial: str,
        wall: float,
        t: float,
        seq: int,
        sent: tuple[float, float],
        accepted: tuple[float, float],
        status: str,
    ) -> None:
        values = (trial, wall, t, seq, sent[0], sent[1], accepted[0], accepted[1], status)
        self.submit(
            lambda c: c.execute(
                "INSERT INTO commands (trial, wall, t, seq, vx, vy, ux, uy, status) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                values,
            )
        )

    def samples(
        self,
        trial: str,
        k0: int,
        rows: FloatArray,
        then: Callable[[FloatArray], None] | None = None,
    ) -> None:
        """Append rows (shape (k, the trial's layout.width)) starting at tick k0;
        ``then(rows)`` runs in the writer thread once they are committed, exactly once (the
        live metrics use it)."""
        blob = np.ascontiguousarray(rows, dtype="<f8").tobytes()
        count = len(rows)

        def job(c: sqlite3.Connection) -> None:
            c.execute(
                "INSERT INTO samples (trial, k0, rows, data) VALUES (?, ?, ?, ?)",
                (trial, k0, count, blob),
            )
            c.execute("UPDATE trials SET ticks = ? WHERE id = ?", (k0 + count, trial))

        self.submit(job, after=None if then is None else lambda: then(rows))

    # -- reads (any thread) ----------------------------------------------------------------

    def reader(self) -> sqlite3.Connection:
        """A short-lived read connection (rows as ``sqlite3.Row``; the caller closes it),
        that also reads a disk too full for the WAL index (see :meth:`_read`)."""
        return self._read()

    def _read(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=30.0, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        try:
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
        except sqlite3.Error as exc:
            conn.close()
            if not is_storage(exc):
                raise
            # A full disk has no room for the WAL index (-shm) a reader needs. With no
            # write-ahead log to read (the last writer checkpointed it), the file alone is
            # the whole database and reads open it as immutable; otherwise they must wait.
            wal = self.path.with_name(self.path.name + "-wal")
            if wal.exists() and wal.stat().st_size > 0:
                raise Unavailable(
                    f"cannot read the trial database: {self.path}: {exc}, and its "
                    f"write-ahead log {wal} is not empty"
                ) from exc
            conn = sqlite3.connect(
                f"{self.path.resolve().as_uri()}?mode=ro&immutable=1",
                uri=True,
                timeout=30.0,
                check_same_thread=False,
            )
            conn.row_factory = sqlite3.Row
        return conn

    def _shown(self, row: sqlite3.Row) -> TrialRecord:
        rec = tables.record(row)
        if rec.id in self._unmarked:
            # Left running by a previous process, not marked yet (the file cannot be written).
            return dataclasses.replace(rec, state="interrupted")
        return rec

    def trial(self, trial: str) -> TrialRecord | None:
        conn = self._read()
        try:
            row = conn.execute("SELECT * FROM trials WHERE id = ?", (trial,)).fetchone()
        finally:
            conn.close()
        return None if row is None else self._shown(row)

    def trial_by_token(self, token: str) -> TrialRecord | None:
        """The trial whose participant or observer link carries this token."""
        conn = self._read()
        try:
            row = conn.execute(
                "SELECT * FROM trials WHERE token = ? OR observer_token = ?", (token, token)
            ).fetchone()
        finally:
            conn.close()
        return None if row is None else self._shown(row)

    def trials(
        self,
        participant: str | None = None,
        condition: str | None = None,
        state: str | None = None,
    ) -> list[TrialRecord]:
        """Trials, oldest first, filtered by exact participant, condition and state."""
        where, args = [], []
        for col, value in (
            ("participant", participant),
            ("condition", condition),
            ("state", state),
        ):
            if value is not None:
                where.append(f"{col} = ?")
                args.append(value)
        sql = "SELECT * FROM trials" + (" WHERE " + " AND ".join(where) if where else "")
        conn = self._read()
        try:
            rows = conn.execute(sql + " ORDER BY created, id", args).fetchall()
        finally:
            conn.close()
        return [self._shown(r) for r in rows]

    def events(self, trial: str) -> list[dict[str, Any]]:
        conn = self._read()
        try:
            rows = conn.execute(
                "SELECT wall, t, kind, data FROM events WHERE trial = ? ORDER BY id", (trial,)
            ).fetchall()
        finally:
            conn.close()
        with self._lock:
            unstored = list(self._unstored.get(trial, ()))
        return [
            {"wall": r["wall"], "t": r["t"], "kind": r["kind"], **json.loads(r["data"])}
            for r in rows
        ] + [dict(e) for e in unstored]

    def commands(
        self, trial: str, offset: int = 0, limit: int = COMMANDS_PAGE_MAX
    ) -> list[dict[str, Any]]:
        """The trial's stored commands in the order received, ``limit`` of them from the
        ``offset``-th (0-based). Commands dropped by the rate limit are not stored one by
        one: the trial's ``rate-limited`` events count them."""
        conn = self._read()
        try:
            rows = conn.execute(
                "SELECT wall, t, seq, vx, vy, ux, uy, status FROM commands WHERE trial = ? "
                "ORDER BY id LIMIT ? OFFSET ?",
                (trial, limit, offset),
            ).fetchall()
        finally:
            conn.close()
        return [dict(r) for r in rows]

    def sample_chunks(self, trial: str, layout: RowLayout | int) -> Iterator[FloatArray]:
        """The stored rows of a trial in tick order, one array (k, layout.width) per batch.
        ``layout``: the trial's (``TrialRecord.layout``); an int n reads rows without
        extras."""
        width = layout_of(layout).width
        conn = self._read()
        try:
            cur = conn.execute(
                "SELECT rows, data FROM samples WHERE trial = ? ORDER BY k0", (trial,)
            )
            for count, data in cur:
                yield np.frombuffer(data, dtype="<f8").reshape(count, width)
        finally:
            conn.close()

    def sample_count(self, trial: str) -> int:
        conn = self._read()
        try:
            (count,) = conn.execute(
                "SELECT COALESCE(SUM(rows), 0) FROM samples WHERE trial = ?", (trial,)
            ).fetchone()
        finally:
            conn.close()
        return int(count)


def _scenario_dt(conn: sqlite3.Connection, trial: str) -> float:
    (text,) = conn.execute("SELECT scenario FROM trials WHERE id = ?", (trial,)).fetchone()
    try:
        return float(json.loads(text)["sim"]["dt"])
    except (KeyError, TypeError, ValueError):
        return 0.0
