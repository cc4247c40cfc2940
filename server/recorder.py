"""Trial storage: one SQLite file in WAL mode, written by one thread, in batches.

What is kept, per trial: the trial's record (its resolved scenario, participant, condition,
state, summary), its events (start, pause, parameter changes, disconnects, emergency stops,
each with the trial time and the wall clock), every command accepted or ignored with its
receive time (commands the rate limit dropped are counted in ``rate-limited`` events, not
stored one by one: a flood cannot fill the disk), and every tick's sample row
(``simulation.columns``), stored as float64 blobs of a batch of rows each, so that an export
gives back the very floats the simulation computed.

Nobody but the writer thread touches the database for writing: the tick thread and the event
loop only put work into a queue (``SimpleQueue.put`` never blocks), and the writer commits
whatever has arrived at most every ``COALESCE`` seconds. So a tick never waits for the disk,
and a process killed with SIGKILL loses what had not been committed yet: the runner hands
over samples every ``runner.BATCH_SECONDS``, so at most that plus ``COALESCE`` (well under
1 s). A finished trial's last samples, summary and state go in one transaction.

Reads (the REST endpoints) open their own short-lived connection: WAL lets them run beside
the writer without blocking it.

On open, trials left ``running`` or ``paused`` by a previous process (a crash, a kill) are
marked ``interrupted``: their samples up to the last committed batch remain.
"""

from __future__ import annotations

import json
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.rows import RowLayout

FloatArray = NDArray[np.float64]

#: Most seconds the writer waits to gather work into one transaction.
COALESCE = 0.05
#: Most commands one read of ``commands()`` returns (``GET .../commands?limit=``).
COMMANDS_PAGE_MAX = 10_000

_SCHEMA = """
CREATE TABLE IF NOT EXISTS trials (
    id TEXT PRIMARY KEY,
    created REAL NOT NULL,
    scenario_name TEXT NOT NULL,
    scenario TEXT NOT NULL,          -- the resolved scenario, JSON
    overrides TEXT NOT NULL,         -- JSON object
    participant TEXT,
    condition TEXT,
    operator TEXT,                   -- model spec when a model drives the trial
    autostart INTEGER NOT NULL DEFAULT 0,
    token TEXT NOT NULL,             -- the participant link's token
    observer_token TEXT NOT NULL,
    n INTEGER NOT NULL,              -- robots
    state TEXT NOT NULL,
    started REAL,
    ended REAL,
    ticks INTEGER NOT NULL DEFAULT 0,
    summary TEXT,                    -- summary.json text, once finished
    timing TEXT                      -- the real-time loop's timing (JSON), once ended
);
CREATE INDEX IF NOT EXISTS trials_participant ON trials (participant);
CREATE INDEX IF NOT EXISTS trials_condition ON trials (condition);
CREATE INDEX IF NOT EXISTS trials_state ON trials (state);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY,
    trial TEXT NOT NULL,
    wall REAL NOT NULL,              -- s since the epoch
    t REAL NOT NULL,                 -- trial time (s)
    kind TEXT NOT NULL,
    data TEXT NOT NULL               -- JSON object
);
CREATE INDEX IF NOT EXISTS events_trial ON events (trial, id);
CREATE TABLE IF NOT EXISTS commands (
    id INTEGER PRIMARY KEY,
    trial TEXT NOT NULL,
    wall REAL NOT NULL,              -- receive time, s since the epoch
    t REAL NOT NULL,                 -- trial time at receipt (s)
    seq INTEGER NOT NULL,
    vx REAL NOT NULL,                -- as sent (m/s)
    vy REAL NOT NULL,
    ux REAL NOT NULL,                -- as accepted, after clamping (m/s); 0 if dropped
    uy REAL NOT NULL,
    status TEXT NOT NULL             -- ok | clamped | ignored (rate-limited ones are counted
                                     -- in events; older databases may hold such rows)
);
CREATE INDEX IF NOT EXISTS commands_trial ON commands (trial, id);
CREATE TABLE IF NOT EXISTS samples (
    trial TEXT NOT NULL,
    k0 INTEGER NOT NULL,             -- tick of the first row
    rows INTEGER NOT NULL,
    data BLOB NOT NULL,              -- float64 little-endian, rows x (8 + 4n)
    PRIMARY KEY (trial, k0)
);
"""

#: Columns of ``trials`` that ``update_trial`` may set.
_UPDATABLE = frozenset({"state", "started", "ended", "ticks", "summary", "scenario", "timing"})
#: Of those, the ones stored as JSON text.
_JSON_COLUMNS = frozenset({"scenario", "timing"})
#: Columns added to ``trials`` since its first version: added to an older database on open.
_ADDED_COLUMNS = {"timing": "TEXT"}

Job = Callable[[sqlite3.Connection], object]


@dataclass(frozen=True)
class TrialRecord:
    """One row of ``trials``, as stored."""

    id: str
    created: float
    scenario_name: str
    scenario: dict[str, Any]
    overrides: dict[str, Any]
    participant: str | None
    condition: str | None
    operator: str | None
    autostart: bool
    token: str
    observer_token: str
    n: int
    state: str
    started: float | None = None
    ended: float | None = None
    ticks: int = 0
    summary: str | None = None
    timing: dict[str, Any] | None = None
    """How the real-time loop kept its deadlines (``runner.Timing.as_dict``), once ended."""


class Recorder:
    """The trial database and its writer thread.

    Parameters
    ----------
    path : Path
        The SQLite file (created with its folder if missing).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._queue: queue.SimpleQueue[Job | threading.Event | None] = queue.SimpleQueue()
        self._error: BaseException | None = None
        conn = self._connect()
        try:
            conn.executescript(_SCHEMA)
            _migrate(conn)
            self.interrupted = self._mark_interrupted(conn)
            conn.commit()
        finally:
            conn.close()
        self._thread = threading.Thread(target=self._write_loop, name="hrn-recorder", daemon=True)
        self._thread.start()

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(
            self.path, timeout=30.0, isolation_level=None, check_same_thread=False
        )
        conn.execute("PRAGMA journal_mode=WAL")
        # NORMAL in WAL mode: a committed transaction survives the process dying (SIGKILL);
        # only a power cut can lose the last ones. FULL would fsync every commit.
        conn.execute("PRAGMA synchronous=NORMAL")
        return conn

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

    # -- the writer ------------------------------------------------------------------------

    def _write_loop(self) -> None:
        conn = self._connect()
        try:
            while True:
                item = self._queue.get()
                jobs: list[Job | threading.Event | None] = [item]
                if item is not None and not isinstance(item, threading.Event):
                    # Gather what arrives in the next moment into the same transaction,
                    # unless someone waits for a flush.
                    time.sleep(COALESCE)
                while True:
                    try:
                        jobs.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
                done = self._run(conn, [j for j in jobs if callable(j)])
                for j in jobs:
                    if isinstance(j, threading.Event):
                        j.set()
                if not done or None in jobs:
                    return
        finally:
            conn.close()

    def _run(self, conn: sqlite3.Connection, jobs: list[Job]) -> bool:
        if not jobs:
            return True
        try:
            self._transaction(conn, jobs)
        except Exception:
            # One bad job must not take the others down with it: redo them one by one and
            # keep the first failure for the next flush() to report.
            for job in jobs:
                try:
                    self._transaction(conn, [job])
                except Exception as exc:
                    self._error = self._error or exc
        return True

    @staticmethod
    def _transaction(conn: sqlite3.Connection, jobs: list[Job]) -> None:
        conn.execute("BEGIN")
        try:
            for job in jobs:
                job(conn)
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def submit(self, job: Job) -> None:
        """Run ``job(connection)`` in the writer thread, in order, inside a transaction."""
        self._queue.put(job)

    def flush(self, timeout: float = 10.0) -> None:
        """Block until everything submitted so far is committed. Raises what the writer
        met, if anything failed."""
        done = threading.Event()
        self._queue.put(done)
        if not done.wait(timeout):
            raise TimeoutError(f"the trial database did not commit within {timeout} s")
        if self._error is not None:
            exc, self._error = self._error, None
            raise RuntimeError(f"writing the trial database failed: {exc!r}") from exc

    def close(self) -> None:
        """Commit what is queued and stop the writer."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout=30.0)

    # -- writes (any thread; never block) --------------------------------------------------

    def create_trial(self, rec: TrialRecord) -> None:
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
        )
        self.submit(
            lambda c: c.execute(
                "INSERT INTO trials (id, created, scenario_name, scenario, overrides, "
                "participant, condition, operator, autostart, token, observer_token, n, state) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                values,
            )
        )

    def update_trial(self, trial: str, **fields: Any) -> None:
        """Set columns of a trial's record (``scenario``: the resolved scenario as a dict,
        e.g. with the initial positions measured on real robots at the start)."""
        bad = set(fields) - _UPDATABLE
        if bad:
            raise ValueError(f"cannot update {sorted(bad)}; allowed: {sorted(_UPDATABLE)}")
        cols = ", ".join(f"{k} = ?" for k in fields)
        values = (
            *(json.dumps(v) if k in _JSON_COLUMNS else v for k, v in fields.items()),
            trial,
        )
        self.submit(lambda c: c.execute(f"UPDATE trials SET {cols} WHERE id = ?", values))

    def event(self, trial: str, t: float, kind: str, data: Mapping[str, Any] | None = None) -> None:
        values = (trial, time.time(), float(t), kind, json.dumps(dict(data or {})))
        self.submit(
            lambda c: c.execute(
                "INSERT INTO events (trial, wall, t, kind, data) VALUES (?, ?, ?, ?, ?)", values
            )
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
        """Append rows (shape (k, 8 + 4n)) starting at tick k0; ``then(rows)`` runs in the
        writer thread once they are stored (the live metrics use it)."""
        blob = np.ascontiguousarray(rows, dtype="<f8").tobytes()
        count = len(rows)

        def job(c: sqlite3.Connection) -> None:
            c.execute(
                "INSERT INTO samples (trial, k0, rows, data) VALUES (?, ?, ?, ?)",
                (trial, k0, count, blob),
            )
            c.execute("UPDATE trials SET ticks = ? WHERE id = ?", (k0 + count, trial))
            if then is not None:
                then(rows)

        self.submit(job)

    # -- reads (any thread) ----------------------------------------------------------------

    def _read(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=30.0, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        return conn

    def trial(self, trial: str) -> TrialRecord | None:
        conn = self._read()
        try:
            row = conn.execute("SELECT * FROM trials WHERE id = ?", (trial,)).fetchone()
        finally:
            conn.close()
        return None if row is None else _record(row)

    def trial_by_token(self, token: str) -> TrialRecord | None:
        """The trial whose participant or observer link carries this token."""
        conn = self._read()
        try:
            row = conn.execute(
                "SELECT * FROM trials WHERE token = ? OR observer_token = ?", (token, token)
            ).fetchone()
        finally:
            conn.close()
        return None if row is None else _record(row)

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
        return [_record(r) for r in rows]

    def events(self, trial: str) -> list[dict[str, Any]]:
        conn = self._read()
        try:
            rows = conn.execute(
                "SELECT wall, t, kind, data FROM events WHERE trial = ? ORDER BY id", (trial,)
            ).fetchall()
        finally:
            conn.close()
        return [
            {"wall": r["wall"], "t": r["t"], "kind": r["kind"], **json.loads(r["data"])}
            for r in rows
        ]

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

    def sample_chunks(self, trial: str, n: int) -> Iterator[FloatArray]:
        """The stored rows of a trial in tick order, one array (k, 8 + 4n) per batch."""
        conn = self._read()
        try:
            cur = conn.execute(
                "SELECT rows, data FROM samples WHERE trial = ? ORDER BY k0", (trial,)
            )
            for count, data in cur:
                yield np.frombuffer(data, dtype="<f8").reshape(count, RowLayout(n).width)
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


def _record(row: sqlite3.Row) -> TrialRecord:
    return TrialRecord(
        id=row["id"],
        created=row["created"],
        scenario_name=row["scenario_name"],
        scenario=json.loads(row["scenario"]),
        overrides=json.loads(row["overrides"]),
        participant=row["participant"],
        condition=row["condition"],
        operator=row["operator"],
        autostart=bool(row["autostart"]),
        token=row["token"],
        observer_token=row["observer_token"],
        n=row["n"],
        state=row["state"],
        started=row["started"],
        ended=row["ended"],
        ticks=row["ticks"],
        summary=row["summary"],
        timing=json.loads(row["timing"]) if row["timing"] else None,
    )


def _migrate(conn: sqlite3.Connection) -> None:
    """Add the columns a database made by an older version lacks."""
    have = {r[1] for r in conn.execute("PRAGMA table_info(trials)")}
    for name, kind in _ADDED_COLUMNS.items():
        if name not in have:
            conn.execute(f"ALTER TABLE trials ADD COLUMN {name} {kind}")


def _scenario_dt(conn: sqlite3.Connection, trial: str) -> float:
    (text,) = conn.execute("SELECT scenario FROM trials WHERE id = ?", (trial,)).fetchone()
    try:
        return float(json.loads(text)["sim"]["dt"])
    except (KeyError, TypeError, ValueError):
        return 0.0
