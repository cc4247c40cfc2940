"""The trial database: batches in, the same floats out; crash recovery; a bad job alone fails;
a full disk (a real tmpfs) keeps the writes, counts nothing twice, and recovers."""

from __future__ import annotations

import dataclasses
import io
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest

from server.errors import StorageFull, Unavailable
from server.recorder import Recorder, TrialRecord
from tests.disks import small_disk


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


def test_a_batch_that_is_redone_counts_its_samples_once(tmp_path: Path) -> None:
    # A bad job in the same transaction makes the writer redo the batch one by one: the
    # samples' callback (the live metrics) must still see them once, not twice.
    rec = Recorder(tmp_path / "hrn.db")
    try:
        rec.create_trial(record())
        rec.flush()
        seen: list[int] = []
        rec.samples("t1", 0, np.ones((10, 16)), then=lambda r: seen.append(len(r)))
        rec.create_trial(record())  # the same id again: fails, alone
        with pytest.raises(RuntimeError, match="UNIQUE"):
            rec.flush()
        print(f"callbacks for 1 stored batch: {len(seen)}")
        assert seen == [10] and rec.sample_count("t1") == 10
    finally:
        rec.close()


def test_a_full_disk_keeps_the_writes_and_stores_them_once_there_is_space(
    tmp_path: Path,
) -> None:
    with small_disk(tmp_path) as disk:
        rec = Recorder(disk.path / "hrn.db")
        told: list[str | None] = []
        rec.on_failure(told.append)
        try:
            rec.create_trial(record(state="running"))
            rng = np.random.default_rng(2)
            rows = rng.normal(size=(4, 4000, 16))  # 0.5 MiB a batch: more than the WAL holds
            seen: list[int] = []
            rec.samples("t1", 0, rows[0], then=lambda r: seen.append(len(r)))
            rec.flush()
            assert rec.failure is None and seen == [4000]
            disk.fill()
            for i in range(1, 4):
                rec.samples("t1", 4000 * i, rows[i], then=lambda r: seen.append(len(r)))
            rec.event("t1", 1.0, "param", {"field": "channel.delay"})
            rec.flush()  # does not raise: the writes are kept
            failure = rec.failure
            assert failure is not None
            assert "database or disk is full" in failure and str(disk.path) in failure
            assert told == [failure]
            # What was stored stays readable; nothing not stored was counted.
            assert rec.sample_count("t1") == 4000 and seen == [4000]
            # The event is not stored yet, but the trial's events show it (from memory).
            assert [e["kind"] for e in rec.events("t1")] == ["param"]
            with sqlite3.connect(rec.path) as c:
                assert c.execute("SELECT count(*) FROM events").fetchone()[0] == 0
            with pytest.raises(StorageFull, match="cannot create a trial: storage: ") as err:
                rec.require_writable("create a trial")
            assert err.value.status == 507
            lost = 3 * 4000
            print(f"full disk: {lost} rows kept in memory, {rec.sample_count('t1')} stored")
            disk.free()
            rec.flush()  # tries again at once
            assert rec.failure is None and told == [failure, None]
            got = np.concatenate(list(rec.sample_chunks("t1", 2)))
            assert np.array_equal(got, rows.reshape(-1, 16))  # nothing lost, in order
            assert seen == [4000] * 4  # each batch counted once
            assert [e["kind"] for e in rec.events("t1")] == ["param"]
            rec.require_writable("create a trial")
        finally:
            rec.close()


def test_a_full_disk_at_open_serves_reads_and_writes_once_there_is_space(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with small_disk(tmp_path) as disk:
        path = disk.path / "hrn.db"
        first = Recorder(path)
        first.create_trial(record("run", state="running"))
        first.create_trial(record("fin", state="finished"))
        first.samples("run", 0, np.ones((30, 16)))
        first.flush()
        first.close()  # as good as a kill: the trial stays running in the file
        disk.fill()
        rec = Recorder(path)
        try:
            assert rec.read_only is not None and rec.failure == rec.read_only
            assert str(path) in rec.read_only
            # Reads: the trial left running shows as interrupted, the others as they are.
            states = {t.id: t.state for t in rec.trials()}
            assert states == {"run": "interrupted", "fin": "finished"}
            assert rec.sample_count("run") == 30 and rec.interrupted == ["run"]
            with pytest.raises(Unavailable, match="read-only") as err:
                rec.require_writable("create a trial")
            assert err.value.status == 503
            disk.free()
            rec.flush()
            assert rec.read_only is None and rec.failure is None
            assert (
                f"{path}: 1 trial(s) a previous process left running are marked interrupted now"
                in caplog.text
            )
            with sqlite3.connect(path) as c:
                (state,) = c.execute("SELECT state FROM trials WHERE id = 'run'").fetchone()
            assert state == "interrupted"
            assert [e["kind"] for e in rec.events("run")] == ["interrupted"]
        finally:
            rec.close()


def test_a_record_reads_back_as_it_was_created_and_updated(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "a" / "b" / "hrn.db")  # its folders are made
    try:
        made: list[str] = []
        original = record()
        rec.create_trial(original, created={"by": "test"}, after=lambda: made.append("t1"))
        rec.flush()
        assert made == ["t1"] and rec.trial("t1") == original
        assert rec.trial("nope") is None
        rec.update_trial("t1", scenario={"sim": {"dt": 0.02}}, timing={"ticks": 3}, ticks=3)
        rec.flush()
        got = rec.trial("t1")
        assert got is not None
        assert (got.scenario, got.timing, got.ticks) == ({"sim": {"dt": 0.02}}, {"ticks": 3}, 3)
        [ev] = rec.events("t1")
        assert set(ev) == {"wall", "t", "kind", "by"}
        assert (ev["t"], ev["kind"], ev["by"]) == (0.0, "created", "test")
        assert abs(ev["wall"] - time.time()) < 60
        rec.create_trial(record("t2"))  # no created event
        rec.event("t2", 0.5, "start", {"who": "p"})
        rec.flush()
        assert [(e["kind"], e["t"]) for e in rec.events("t2")] == [("start", 0.5)]
    finally:
        rec.close()


def test_samples_without_a_callback_are_stored_quietly(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rec = Recorder(tmp_path / "hrn.db")
    try:
        rec.create_trial(record())
        rec.samples("t1", 0, np.ones((3, 16)))
        rec.flush()
        assert rec.sample_count("t1") == 3 and "failed" not in caplog.text
    finally:
        rec.close()


def test_a_trial_left_running_without_a_dt_is_interrupted_at_t_zero(tmp_path: Path) -> None:
    path = tmp_path / "hrn.db"
    rec = Recorder(path)
    odd = TrialRecord(**{**record("odd", state="running").__dict__, "scenario": {}})
    rec.create_trial(odd)
    rec.samples("odd", 0, np.ones((5, 16)))
    rec.close()
    again = Recorder(path)
    try:
        [ev] = again.events("odd")
        assert (ev["kind"], ev["t"]) == ("interrupted", 0.0)
        assert ev["reason"] == "the server stopped without ending the trial"
        interrupted = again.trial("odd")
        assert interrupted is not None and interrupted.ended is not None
        assert interrupted.ticks == 5
    finally:
        again.close()


def test_what_a_full_disk_holds_back_shows_as_it_will_be_stored(tmp_path: Path) -> None:
    with small_disk(tmp_path) as disk:
        rec = Recorder(disk.path / "hrn.db")
        try:
            rec.create_trial(record())
            rec.flush()
            disk.fill()
            rec.samples("t1", 0, np.ones((20000, 16)))  # more than the WAL can take
            rec.create_trial(record("t2"), created={"by": "full"})
            rec.event("t1", 0.25, "param", {"field": "operator.gain"})
            rec.flush()
            assert rec.failure is not None
            [shown] = rec.events("t1")
            assert set(shown) == {"wall", "t", "kind", "field"}
            assert (shown["t"], shown["kind"], shown["field"]) == (0.25, "param", "operator.gain")
            disk.free()
            rec.flush()
            assert rec.failure is None
            assert rec.events("t1") == [shown]  # stored now: once, the same
            assert rec.trial("t2") is not None  # the create was kept, not dropped
            assert [e["kind"] for e in rec.events("t2")] == ["created"]
        finally:
            rec.close()


def _crash_image(disk_path: Path, checkpointed: bool) -> Path:
    """``hrn.db`` as a process killed mid-trial leaves it: a trial running, its last
    transaction still in the write-ahead log (unless ``checkpointed``), no -shm index."""
    from server import tables

    live = disk_path / "live.db"
    conn = sqlite3.connect(live, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA wal_autocheckpoint=0")
    tables.create(conn)
    if checkpointed:
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    r = record("run", state="running")
    conn.execute(
        "INSERT INTO trials (id, created, scenario_name, scenario, overrides, token, "
        "observer_token, n, state) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (r.id, r.created, r.scenario_name, "{}", "{}", r.token, r.observer_token, r.n, r.state),
    )
    if checkpointed:
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    path = disk_path / "hrn.db"
    path.write_bytes(live.read_bytes())
    wal = Path(f"{live}-wal")
    if wal.exists() and wal.stat().st_size:
        Path(f"{path}-wal").write_bytes(wal.read_bytes())
    conn.close()
    for leftover in disk_path.glob("live.db*"):
        leftover.unlink()
    return path


def test_a_full_disk_with_a_write_ahead_log_to_read_refuses_reads_saying_why(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with small_disk(tmp_path) as disk:
        path = _crash_image(disk.path, checkpointed=False)
        disk.fill()
        rec = Recorder(path)
        try:
            assert rec.read_only is not None and rec.interrupted == []
            logged = [r.getMessage() for r in caplog.records if r.name == "server.recorder"]
            assert any(
                m.startswith(f"{path}: cannot read which trials were left running: cannot read ")
                for m in logged
            ), logged
            with pytest.raises(Unavailable) as err:
                rec.trial("run")
            text = str(err.value)
            assert text.startswith(f"cannot read the trial database: {path}: ")
            assert text.endswith(f", and its write-ahead log {path}-wal is not empty")
            disk.free()
            rec.flush()
            got = rec.trial("run")
            assert rec.read_only is None and got is not None and got.state == "interrupted"
        finally:
            rec.close()


def test_a_full_disk_without_a_log_to_read_is_read_as_it_is(tmp_path: Path) -> None:
    with small_disk(tmp_path) as disk:
        path = _crash_image(disk.path, checkpointed=True)
        disk.fill()
        rec = Recorder(path)
        try:
            assert rec.read_only is not None and rec.interrupted == ["run"]
            got = rec.trial("run")
            assert got is not None and got.state == "interrupted"  # shown so, not yet marked
            assert [t.id for t in rec.trials()] == ["run"]
        finally:
            rec.close()


def test_a_trial_with_extra_columns_reads_back_by_its_stored_layout(tmp_path: Path) -> None:
    from server import export
    from server.rows import RowLayout

    live = RowLayout(2, ("D", "zshown"))
    rec = Recorder(tmp_path / "hrn.db")
    try:
        rec.create_trial(dataclasses.replace(record(), columns=tuple(live.columns())))
        rows = np.random.default_rng(4).normal(size=(7, live.width))
        rec.samples("t1", 0, rows)
        rec.flush()
        t = rec.trial("t1")
        assert t is not None and t.layout == live and t.columns == tuple(live.columns())
        got = np.concatenate(list(rec.sample_chunks("t1", t.layout)))
        assert np.array_equal(got, rows)
        out = io.StringIO()
        export.write_samples(out, [got], t.layout)
        out.seek(0)
        header = out.readline().strip().split(",")
        assert header == live.columns() and RowLayout.of_columns(header) == live
        back = np.loadtxt(out, delimiter=",", ndmin=2)
        np.testing.assert_allclose(back, rows, rtol=1e-11)
    finally:
        rec.close()


def test_an_old_database_opens_migrated_and_its_trials_read_as_before(tmp_path: Path) -> None:
    """A file written before the rows' columns were stored: no ``columns`` column, rows of
    8 + 4n floats. It gains the column on open; its trials read as RowLayout(n)."""
    from server import tables
    from server.rows import RowLayout

    path = tmp_path / "old.db"
    old_schema = tables.SCHEMA.replace(
        "    timing TEXT,                     -- the real-time loop's timing (JSON), once ended\n"
        "    columns TEXT                     -- the sample rows' column names (JSON list); NULL:\n"
        "                                     -- a trial from before them, rows of RowLayout(n)\n",
        "    timing TEXT\n",
    )
    assert old_schema != tables.SCHEMA
    rows = np.random.default_rng(5).normal(size=(4, 16))
    with sqlite3.connect(path) as c:
        c.executescript(old_schema)
        c.execute(
            "INSERT INTO trials (id, created, scenario_name, scenario, overrides, token, "
            "observer_token, n, state) VALUES ('old', 1.0, 'fast', '{}', '{}', 'a', 'b', 2, "
            "'finished')"
        )
        c.execute(
            "INSERT INTO samples (trial, k0, rows, data) VALUES ('old', 0, 4, ?)",
            (rows.astype("<f8").tobytes(),),
        )
    c.close()
    rec = Recorder(path)
    try:
        t = rec.trial("old")
        assert t is not None and t.columns is None and t.layout == RowLayout(2)
        assert np.array_equal(np.concatenate(list(rec.sample_chunks("old", t.layout))), rows)
        # the new column is there for new trials, next to the old one
        rec.create_trial(record("new"))
        rec.flush()
        with sqlite3.connect(path) as c:
            have = {r[1] for r in c.execute("PRAGMA table_info(trials)")}
        c.close()
        assert "columns" in have
    finally:
        rec.close()
