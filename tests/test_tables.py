"""The trial database's tables: a row read back as its record, and an older file's columns."""

from __future__ import annotations

import json
import sqlite3

import pytest

from server import tables
from server.rows import RowLayout


def _conn() -> sqlite3.Connection:
    conn = sqlite3.connect(":memory:")
    conn.row_factory = sqlite3.Row
    return conn


def _insert(conn: sqlite3.Connection, **over: object) -> sqlite3.Row:
    row: dict[str, object] = {
        "id": "t1",
        "created": 12.5,
        "scenario_name": "ring",
        "scenario": json.dumps({"name": "ring", "graph": {"a": 2.0}}),
        "overrides": json.dumps({"sim.duration": 3.0}),
        "participant": "P01",
        "condition": "delay-0.5",
        "operator": "proportional",
        "autostart": 1,
        "token": "tok",
        "observer_token": "obs",
        "n": 6,
        "state": "finished",
        "started": 13.0,
        "ended": 16.0,
        "ticks": 300,
        "summary": '{"samples": 300}',
        "timing": json.dumps({"ticks": 300, "overruns": 0}),
        **over,
    }
    names = ", ".join(row)
    marks = ", ".join("?" * len(row))
    conn.execute(f"INSERT INTO trials ({names}) VALUES ({marks})", [*row.values()])
    got: sqlite3.Row = conn.execute("SELECT * FROM trials WHERE id = ?", (row["id"],)).fetchone()
    return got


def test_a_row_reads_back_as_the_record_it_was() -> None:
    conn = _conn()
    tables.create(conn)
    assert tables.record(_insert(conn)) == tables.TrialRecord(
        id="t1",
        created=12.5,
        scenario_name="ring",
        scenario={"name": "ring", "graph": {"a": 2.0}},
        overrides={"sim.duration": 3.0},
        participant="P01",
        condition="delay-0.5",
        operator="proportional",
        autostart=True,
        token="tok",
        observer_token="obs",
        n=6,
        state="finished",
        started=13.0,
        ended=16.0,
        ticks=300,
        summary='{"samples": 300}',
        timing={"ticks": 300, "overruns": 0},
    )


def test_a_trial_not_yet_run_has_no_times_timing_or_summary() -> None:
    conn = _conn()
    tables.create(conn)
    row = _insert(
        conn,
        id="t2",
        participant=None,
        condition=None,
        operator=None,
        autostart=0,
        state="created",
        started=None,
        ended=None,
        ticks=0,
        summary=None,
        timing=None,
    )
    rec = tables.record(row)
    assert rec.autostart is False and rec.timing is None and rec.summary is None
    assert (rec.participant, rec.condition, rec.operator) == (None, None, None)
    assert (rec.started, rec.ended, rec.ticks, rec.state) == (None, None, 0, "created")


def test_an_older_file_gains_the_timing_column_and_keeps_its_rows() -> None:
    conn = _conn()
    old = tables.SCHEMA.replace(",\n    timing TEXT", "").replace(
        "summary TEXT,                    -- summary.json text, once finished",
        "summary TEXT",
    )
    conn.executescript(old)
    assert "timing" not in {r[1] for r in conn.execute("PRAGMA table_info(trials)")}
    names = "id, created, scenario_name, scenario, overrides, token, observer_token, n, state"
    conn.execute(
        f"INSERT INTO trials ({names}) VALUES ('old', 1.0, 'ring', '{{}}', '{{}}', 'a', 'b', 6, "
        "'finished')"
    )
    tables.create(conn)
    columns = {r[1]: r[2] for r in conn.execute("PRAGMA table_info(trials)")}
    assert columns["timing"] == "TEXT"
    rec = tables.record(conn.execute("SELECT * FROM trials").fetchone())
    assert rec.id == "old" and rec.timing is None and rec.autostart is False
    tables.create(conn)  # a second open adds nothing and fails on nothing
    assert [r[1] for r in conn.execute("PRAGMA table_info(trials)")].count("timing") == 1


def test_every_table_is_made_in_a_new_file() -> None:
    conn = _conn()
    tables.create(conn)
    made = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    trial_tables = {"trials", "events", "commands", "samples", "server"}
    session_tables = {"sessions", "steps", "session_trials", "answers"}  # docs/server.md
    assert made == trial_tables | session_tables


def _without_columns(conn: sqlite3.Connection) -> None:
    """The trials table as a file from before the rows' columns were stored."""
    old = tables.SCHEMA.replace(
        "    timing TEXT,                     -- the real-time loop's timing (JSON), once ended\n"
        "    columns TEXT                     -- the sample rows' column names (JSON list); NULL:\n"
        "                                     -- a trial from before them, rows of RowLayout(n)\n",
        "    timing TEXT\n",
    )
    assert old != tables.SCHEMA
    conn.executescript(old)
    assert "columns" not in {r[1] for r in conn.execute("PRAGMA table_info(trials)")}


def test_a_trial_stores_its_columns_and_is_read_by_its_layout() -> None:
    conn = _conn()
    tables.create(conn)
    live = RowLayout(6, ("D", "zshown"))
    rec = tables.record(_insert(conn, columns=json.dumps(live.columns())))
    assert rec.columns == tuple(live.columns()) and rec.layout == live
    assert tables.trial_layout(conn, "t1") == live
    plain = tables.record(_insert(conn, id="t2", columns=None))
    assert plain.columns is None and plain.layout == RowLayout(6)
    assert tables.trial_layout(conn, "t2") == RowLayout(6)
    with pytest.raises(KeyError, match="no trial with id 'nope'"):
        tables.trial_layout(conn, "nope")


def test_an_older_file_gains_the_columns_column_and_its_trials_read_as_rows_of_n() -> None:
    conn = _conn()
    _without_columns(conn)
    row = _insert(conn, id="old", n=3)
    # read before migrating (a file opened read-only): the column reads as NULL
    assert tables.record(row).columns is None and tables.record(row).layout == RowLayout(3)
    assert tables.trial_layout(conn, "old") == RowLayout(3)
    tables.create(conn)
    assert {r[1]: r[2] for r in conn.execute("PRAGMA table_info(trials)")}["columns"] == "TEXT"
    rec = tables.record(conn.execute("SELECT * FROM trials").fetchone())
    assert rec.id == "old" and rec.columns is None and rec.layout == RowLayout(3)
    assert tables.trial_layout(conn, "old") == RowLayout(3)


def test_a_stored_layout_no_layout_has_is_refused_naming_the_column() -> None:
    conn = _conn()
    tables.create(conn)
    bad = [*RowLayout(2).columns()[:-1], "w"]
    rec = tables.record(_insert(conn, columns=json.dumps(bad), n=2))
    with pytest.raises(ValueError, match=r"column 16 is 'w', expected 'W'"):
        _ = rec.layout
