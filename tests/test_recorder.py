"""The trial database: batches in, the same floats out; crash recovery; a bad job alone fails."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest

from server.recorder import Recorder, TrialRecord


def record(tid: str = "t1", state: str = "created", n: int = 2) -> TrialRecord:
    return TrialRecord(
        id=tid,
        created=time.time(),
        scenario_name="fast",
        scenario={"sim": {"dt": 0.01}},
        overrides={"channel.delay": 1.0},
        participant="p01",
        condition="delay",
        operator=None,
        autostart=False,
        token=f"tok-{tid}",
        observer_token=f"obs-{tid}",
        n=n,
        state=state,
    )


def test_samples_events_commands_round_trip(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "db" / "hrn.db")
    try:
        rec.create_trial(record())
        rng = np.random.default_rng(1)
        rows = rng.normal(size=(25, 16))
        seen: list[int] = []
        rec.samples("t1", 0, rows[:10], then=lambda r: seen.append(len(r)))
        rec.samples("t1", 10, rows[10:])
        rec.event("t1", 0.1, "param", {"field": "channel.delay", "value": 1.0})
        rec.command("t1", time.time(), 0.2, 7, (0.5, 0.0), (0.2, 0.0), "clamped")
        rec.update_trial("t1", state="running", started=1.0)
        rec.flush()
        got = np.concatenate(list(rec.sample_chunks("t1", 2)))
        assert np.array_equal(got, rows)  # bit for bit: blobs of float64
        assert seen == [10]
        assert rec.sample_count("t1") == 25
        [ev] = rec.events("t1")
        assert ev["kind"] == "param" and ev["t"] == 0.1 and ev["value"] == 1.0
        [cmd] = rec.commands("t1")
        assert (cmd["seq"], cmd["vx"], cmd["ux"], cmd["status"]) == (7, 0.5, 0.2, "clamped")
        t = rec.trial("t1")
        assert t is not None and t.state == "running" and t.ticks == 25
        assert rec.trial_by_token("tok-t1") == t and rec.trial_by_token("nope") is None
        with sqlite3.connect(rec.path) as c:
            assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        rec.close()


def test_filters(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "hrn.db")
    try:
        for tid, p, c in (("a", "p01", "delay"), ("b", "p01", "none"), ("c", "p02", "delay")):
            r = record(tid)
            rec.create_trial(TrialRecord(**{**r.__dict__, "participant": p, "condition": c}))
        rec.update_trial("c", state="finished")
        rec.flush()
        assert [t.id for t in rec.trials(participant="p01")] == ["a", "b"]
        assert [t.id for t in rec.trials(condition="delay")] == ["a", "c"]
        assert [t.id for t in rec.trials(state="finished")] == ["c"]
        assert [t.id for t in rec.trials(participant="p01", condition="none")] == ["b"]
    finally:
        rec.close()


def test_reopen_marks_running_and_paused_trials_interrupted(tmp_path: Path) -> None:
    path = tmp_path / "hrn.db"
    rec = Recorder(path)
    for tid, state in (
        ("run", "running"),
        ("pau", "paused"),
        ("fin", "finished"),
        ("new", "created"),
    ):
        rec.create_trial(record(tid, state))
    rec.samples("run", 0, np.ones((30, 16)))
    rec.flush()
    rec.close()  # as good as a kill: nothing marks the trials on the way out
    again = Recorder(path)
    try:
        assert sorted(again.interrupted) == ["pau", "run"]
        states = {t.id: t.state for t in again.trials()}
        assert states == {
            "run": "interrupted",
            "pau": "interrupted",
            "fin": "finished",
            "new": "created",
        }
        run = again.trial("run")
        assert run is not None and run.ticks == 30
        [ev] = again.events("run")
        assert ev["kind"] == "interrupted" and ev["t"] == pytest.approx(0.3)
    finally:
        again.close()


def test_a_failing_job_does_not_take_the_batch_down(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "hrn.db")
    try:
        rec.create_trial(record())
        rec.create_trial(record())  # the same id again: a constraint violation
        rec.event("t1", 0.0, "start")
        with pytest.raises(RuntimeError, match="UNIQUE"):
            rec.flush()
        rec.flush()  # the error was reported once
        assert [e["kind"] for e in rec.events("t1")] == ["start"]
        with pytest.raises(ValueError, match="allowed"):
            rec.update_trial("t1", token="x")
    finally:
        rec.close()
