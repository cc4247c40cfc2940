"""A recorded trial keeps its real-time quality (issue 8, repro 10): the trial's timing is
stored with it and written into summary.json, and GET /api/trials/{id} shows it after the
end, also from a later server process."""

from __future__ import annotations

import json
import re
import sqlite3
import time
from pathlib import Path

from server import tables
from server.recorder import Recorder, TrialRecord
from tests.servers import process_server

TIMING_KEYS = {"ticks", "overruns", "resyncs", "lateness_p50", "lateness_p99", "lateness_max"}


def test_the_timing_outlives_the_trial_and_the_server(tmp_path: Path) -> None:
    with process_server(tmp_path) as (live, _):
        trial = live.create(operator="proportional:gain=1.0", overrides={"sim.duration": 1.0})
        tid = trial["id"]
        live.act(tid, "start")
        live.wait_state(tid, "finished")
        # Past the half second a finished trial stays in memory for its last messages.
        end = time.monotonic() + 10
        while any(t["params"] is not None for t in live.http.get("/api/trials").json()):
            assert time.monotonic() < end
            time.sleep(0.05)
        view = live.trial(tid)
        timing = view["timing"]
        assert timing is not None and set(timing) >= TIMING_KEYS, view
        assert timing["ticks"] == view["ticks"] == 100
        assert 0 <= timing["lateness_p50"] <= timing["lateness_p99"] <= timing["lateness_max"]
        summary = live.http.get(f"/api/trials/{tid}/summary.json").json()
        assert summary["timing"] == timing
        print(
            f"stored timing: p50 {timing['lateness_p50'] * 1e3:.2f} ms, p99 "
            f"{timing['lateness_p99'] * 1e3:.2f} ms, max {timing['lateness_max'] * 1e3:.2f} ms, "
            f"overruns {timing['overruns']}, resyncs {timing['resyncs']}"
        )
    with process_server(tmp_path) as (again, _):
        assert again.trial(tid)["timing"] == timing


def test_a_trial_stopped_before_it_started_has_no_timing(tmp_path: Path) -> None:
    with process_server(tmp_path) as (live, _):
        tid = live.create()["id"]
        live.act(tid, "stop")
        summary = live.http.get(f"/api/trials/{tid}/summary.json").json()
        assert "timing" in summary and summary["timing"] is None


def test_an_older_database_gains_the_timing_column(tmp_path: Path) -> None:
    db = tmp_path / "old.db"
    old_schema, count = re.subn(
        r"summary TEXT,([^\n]*)\n\s*timing TEXT[^\n]*", r"summary TEXT \1", tables.SCHEMA
    )
    assert count == 1
    conn = sqlite3.connect(db)
    conn.executescript(old_schema)
    conn.execute(
        "INSERT INTO trials (id, created, scenario_name, scenario, overrides, token, "
        "observer_token, n, state, summary) VALUES ('old', 1.0, 'x', '{}', '{}', 't', 'o', 6, "
        "'finished', '{}')"
    )
    conn.commit()
    assert "timing" not in {r[1] for r in conn.execute("PRAGMA table_info(trials)")}
    conn.close()
    rec = Recorder(db)
    try:
        old = rec.trial("old")
        assert old is not None and old.timing is None and old.state == "finished"
        rec.create_trial(
            TrialRecord("new", 2.0, "x", {}, {}, None, None, None, False, "a", "b", 6, "created")
        )
        rec.update_trial("new", state="finished", timing={"ticks": 3, "overruns": 0})
        rec.flush()
        new = rec.trial("new")
        assert new is not None and new.timing == {"ticks": 3, "overruns": 0}
    finally:
        rec.close()
    conn = sqlite3.connect(db)
    try:
        (stored,) = conn.execute("SELECT timing FROM trials WHERE id = 'new'").fetchone()
        assert json.loads(stored) == {"ticks": 3, "overruns": 0}
    finally:
        conn.close()
