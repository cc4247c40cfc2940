"""The session tables' reads and writes: one SQL statement each, and each change a session
makes as one job for the recorder's writer thread (one transaction). The tables themselves
are in :mod:`server.tables`; :mod:`server.sessions` decides what changes when.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Callable, Mapping
from typing import Any

from server.steps import SessionRecord, session_record

Job = Callable[[sqlite3.Connection], None]

# -- the SQL: one statement each (tables in server/tables.py) -----------------------------------

SQL_SESSION = "SELECT * FROM sessions WHERE id = ?"
SQL_STEPS = "SELECT * FROM steps WHERE session = ?"
SQL_TOKEN = "SELECT token FROM sessions WHERE id = ?"
SQL_IDS = (
    "SELECT id FROM sessions WHERE (?1 IS NULL OR study = ?1) AND (?2 IS NULL OR state = ?2) "
    "ORDER BY study, number, id"
)
SQL_ATTEMPTS = "SELECT trial, attempt, repeat_of FROM session_trials WHERE session = ?"
SQL_OF_STUDY = "SELECT id, row, state, updated, participant FROM sessions WHERE study = ?"
SQL_NEW_SESSION = (
    "INSERT INTO sessions (id, study, study_doc, participant, token, row, number, conditions, "
    "state, current, scripted, created, updated) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'active', 0, 0, ?, ?)"
)
SQL_NEW_STEP = "INSERT INTO steps (session, idx, kind, state, spec) VALUES (?, ?, ?, ?, ?)"
SQL_MADE = "SELECT COUNT(*) FROM session_trials WHERE session = ? AND step = ?"
SQL_NEW_ATTEMPT = (
    "INSERT INTO session_trials (trial, session, step, attempt, repeat_of) VALUES (?, ?, ?, ?, ?)"
)
SQL_STEP_TRIAL = "UPDATE steps SET trial = ?, state = 'current' WHERE session = ? AND idx = ?"
SQL_STEP_STATE = "UPDATE steps SET state = ?, completed = ? WHERE session = ? AND idx = ?"
SQL_SKIP_REST = "UPDATE steps SET state = 'skipped' WHERE session = ? AND idx > ?"
SQL_TOUCH = "UPDATE sessions SET updated = ? WHERE id = ? AND state = 'active'"
SQL_SESSION_STATE = "UPDATE sessions SET state = ?, updated = ? WHERE id = ? AND state = 'active'"
SQL_MOVE = (
    "UPDATE sessions SET current = ?, updated = ?, scripted = MAX(scripted, ?) "
    "WHERE id = ? AND current = ? AND state = 'active'"
)
SQL_ANSWER = (
    "INSERT OR REPLACE INTO answers (session, step, questionnaire, trial, item, value, wall) "
    "VALUES (?, ?, ?, ?, ?, ?, ?)"
)


def read(conn: sqlite3.Connection, session: str) -> SessionRecord | None:
    row = conn.execute(SQL_SESSION, (session,)).fetchone()
    if row is None:
        return None
    steps = conn.execute(SQL_STEPS, (session,)).fetchall()
    return session_record(row, steps)


# -- the writes (each one transaction in the writer thread) -------------------------------------


def set_step(session: str, index: int, state: str) -> Job:
    def job(c: sqlite3.Connection) -> None:
        c.execute(SQL_STEP_STATE, (state, None, session, index))

    return job


def finish(session: str, index: int, now: float) -> Job:
    def job(c: sqlite3.Connection) -> None:
        c.execute(SQL_STEP_STATE, ("done", now, session, index))
        c.execute(SQL_SESSION_STATE, ("finished", now, session))

    return job


def advance(s: SessionRecord, now: float, scripted: bool = False) -> Job:
    """The current step done, the next one current (the done step: the session finished)."""
    sid, index = s.id, s.current
    nxt = index + 1

    def job(c: sqlite3.Connection) -> None:
        if not c.execute(SQL_MOVE, (nxt, now, int(scripted), sid, index)).rowcount:
            return  # moved on already
        c.execute(SQL_STEP_STATE, ("done", now, sid, index))
        c.execute(SQL_STEP_STATE, ("current", None, sid, nxt))

    return job


def decline(s: SessionRecord, now: float) -> Job:
    sid, index = s.id, s.current

    def job(c: sqlite3.Connection) -> None:
        c.execute(SQL_STEP_STATE, ("declined", now, sid, index))
        c.execute(SQL_SKIP_REST, (sid, index))
        c.execute(SQL_SESSION_STATE, ("declined", now, sid))

    return job


def answer(s: SessionRecord, answers: Mapping[str, Any], now: float) -> Job:
    """The answers of the current (questionnaire) step, stored with the step's completion."""
    step = s.step
    about = step.spec.get("for_step")
    trial = s.steps[about].trial if isinstance(about, int) else None
    name = str(step.spec.get("questionnaire") or f"step-{step.index}")
    rows = [
        (s.id, step.index, name, trial, item, json.dumps(value), now)
        for item, value in answers.items()
    ]
    then = advance(s, now)

    def job(c: sqlite3.Connection) -> None:
        c.executemany(SQL_ANSWER, rows)
        then(c)

    return job
