"""The trial database's tables: their SQL, a ``trials`` row as a :class:`TrialRecord`,
and the columns an older file gains on open (``create``).

:mod:`server.recorder` writes and reads the trials' tables; :mod:`server.sessions` the
studies' (``sessions``, ``steps``, ``session_trials``, ``answers``), made if missing, so an
older file gains them on open.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from dataclasses import dataclass
from typing import Any

from server.rows import RowLayout

#: Every table and index, made if missing (``create``).
SCHEMA = """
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
    timing TEXT,                     -- the real-time loop's timing (JSON), once ended
    columns TEXT                     -- the sample rows' column names (JSON list); NULL:
                                     -- a trial from before them, rows of RowLayout(n)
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
    data BLOB NOT NULL,              -- float64 little-endian, rows x the trial's columns
    PRIMARY KEY (trial, k0)
);
CREATE TABLE IF NOT EXISTS server (
    key TEXT PRIMARY KEY,            -- opened: when a server last opened the file to write
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS sessions (   -- a participant's whole session of a study
    id TEXT PRIMARY KEY,
    study TEXT NOT NULL,              -- the study's name
    study_doc TEXT NOT NULL,          -- the study as it was at enrolment (JSON)
    participant TEXT NOT NULL,
    token TEXT NOT NULL,              -- the session link's token
    row INTEGER,                      -- the design's order row (NULL for order = "random")
    number INTEGER NOT NULL,          -- 1-based enrolment number within the study
    conditions TEXT NOT NULL,         -- JSON list: the condition order, repetitions included
    state TEXT NOT NULL,              -- active | finished | declined | abandoned
    current INTEGER NOT NULL,         -- index of the current step
    scripted INTEGER NOT NULL DEFAULT 0,
    created REAL NOT NULL,
    updated REAL NOT NULL             -- last activity (any step, any poll), s since the epoch
);
CREATE INDEX IF NOT EXISTS sessions_study ON sessions (study, state);
CREATE TABLE IF NOT EXISTS steps (
    session TEXT NOT NULL,
    idx INTEGER NOT NULL,
    kind TEXT NOT NULL,               -- consent | instructions | practice | trial | questionnaire
                                      -- | done
    state TEXT NOT NULL,              -- pending | current | done | interrupted | declined
                                      -- | skipped
    spec TEXT NOT NULL,               -- StepSpec.as_dict() JSON
    trial TEXT,                       -- the trial of this step's latest attempt
    completed REAL,
    PRIMARY KEY (session, idx)
);
CREATE TABLE IF NOT EXISTS session_trials (   -- every trial a session made, repeats included
    trial TEXT PRIMARY KEY,
    session TEXT NOT NULL,
    step INTEGER NOT NULL,
    attempt INTEGER NOT NULL,         -- 1 for the first, 2 for the first repeat ...
    repeat_of TEXT                    -- the interrupted trial this one repeats
);
CREATE INDEX IF NOT EXISTS session_trials_session ON session_trials (session, step);
CREATE TABLE IF NOT EXISTS answers (
    session TEXT NOT NULL,
    step INTEGER NOT NULL,
    questionnaire TEXT NOT NULL,
    trial TEXT,                       -- the trial the answers are about (NULL after="study")
    item TEXT NOT NULL,
    value TEXT NOT NULL,              -- JSON
    wall REAL NOT NULL,
    PRIMARY KEY (session, step, item)
);
"""

#: Columns of ``trials`` that ``update_trial`` may set.
UPDATABLE = frozenset({"state", "started", "ended", "ticks", "summary", "scenario", "timing"})
#: Of those, the ones stored as JSON text.
JSON_COLUMNS = frozenset({"scenario", "timing"})
#: Columns added to ``trials`` since its first version: added to an older database on open.
ADDED_COLUMNS = {"timing": "TEXT", "columns": "TEXT"}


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
    columns: tuple[str, ...] | None = None
    """The column names of the trial's sample rows (``RowLayout.columns``); None for a
    trial stored before they were (its rows are ``RowLayout(n)``'s)."""

    @property
    def layout(self) -> RowLayout:
        """The layout the trial's stored rows are read by."""
        if self.columns is None:
            return RowLayout(self.n)
        return RowLayout.of_columns(self.columns)


#: The ``trials`` columns a record reads: TrialRecord's fields, by name, so the record and
#: the table cannot drift apart.
RECORD_COLUMNS = tuple(f.name for f in dataclasses.fields(TrialRecord))


def record(row: sqlite3.Row) -> TrialRecord:
    """A ``trials`` row (``sqlite3.Row``) as its record: the JSON columns parsed,
    ``autostart`` a bool."""
    have = row.keys()
    # A file opened read-only is not migrated: a column added since reads as NULL.
    values: dict[str, Any] = {
        name: row[name] if name in have or name not in ADDED_COLUMNS else None
        for name in RECORD_COLUMNS
    }
    values["scenario"] = json.loads(values["scenario"])
    values["overrides"] = json.loads(values["overrides"])
    values["autostart"] = bool(values["autostart"])
    values["timing"] = json.loads(values["timing"]) if values["timing"] else None
    values["columns"] = tuple(json.loads(values["columns"])) if values["columns"] else None
    return TrialRecord(**values)


def trial_layout(conn: sqlite3.Connection, trial: str) -> RowLayout:
    """The layout of a stored trial's rows (``TrialRecord.layout``), read from its record:
    ``RowLayout(n)`` for a trial stored before its columns were, also in a file too old to
    have the column and opened without migrating it (read-only)."""
    have = {r[1] for r in conn.execute("PRAGMA table_info(trials)")}
    cols = "n, columns" if "columns" in have else "n, NULL"
    found = conn.execute(f"SELECT {cols} FROM trials WHERE id = ?", (trial,)).fetchone()
    if found is None:
        raise KeyError(f"no trial with id {trial!r}")
    n, columns = found[0], found[1]
    return RowLayout(int(n)) if not columns else RowLayout.of_columns(json.loads(columns))


def create(conn: sqlite3.Connection) -> None:
    """Make the tables a file lacks, and add the columns a file of an older version lacks."""
    conn.executescript(SCHEMA)
    migrate(conn)


def migrate(conn: sqlite3.Connection) -> None:
    """Add the columns a database made by an older version lacks."""
    have = {r[1] for r in conn.execute("PRAGMA table_info(trials)")}
    for name, kind in ADDED_COLUMNS.items():
        if name not in have:
            conn.execute(f"ALTER TABLE trials ADD COLUMN {name} {kind}")
