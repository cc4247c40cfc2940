"""A recorded trial keeps its real-time quality (issue 8, repro 10): the trial's timing is
stored with it and written into summary.json, and GET /api/trials/{id} shows it after the
end, also from a later server process."""

from __future__ import annotations

import dataclasses
import json
import re
import sqlite3
import time
from pathlib import Path

import pytest

from server import degraded, export, headless, summary, tables
from server.recorder import Recorder, TrialRecord
from server.scenario import Scenario, ScenarioError
from tests.servers import FAST, process_server

TIMING_KEYS = {"ticks", "overruns", "resyncs", "lateness_p50", "lateness_p99", "lateness_max"}
#: What issue 14 added: the stale share, the frame numbers, the reasons of the degraded rule.
FRAME_KEYS = {
    "stale_share",
    "human_ticks",
    "frame_latency_p50",
    "frame_latency_p99",
    "frames_sent",
    "frames_dropped",
    "observer_frame_share",
    "degraded",
}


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
        assert timing is not None and set(timing) >= TIMING_KEYS | FRAME_KEYS, view
        # The model drove: no human tick, none stale; the reasons are the rule's.
        assert (timing["human_ticks"], timing["stale_share"]) == (0, 0.0)
        assert timing["degraded"] == degraded.reasons(timing)
        listed = {t["id"]: t for t in live.http.get("/api/trials").json()}
        assert listed[tid]["degraded"] == view["degraded"] == timing["degraded"]
        assert timing["ticks"] == view["ticks"] == 100
        assert 0 <= timing["lateness_p50"] <= timing["lateness_p99"] <= timing["lateness_max"]
        summary = live.http.get(f"/api/trials/{tid}/summary.json").json()
        assert summary["timing"] == timing
        print(
            f"stored timing: p50 {timing['lateness_p50'] * 1e3:.2f} ms, p99 "
            f"{timing['lateness_p99'] * 1e3:.2f} ms, max {timing['lateness_max'] * 1e3:.2f} ms, "
            f"overruns {timing['overruns']}, resyncs {timing['resyncs']}, degraded "
            f"{timing['degraded']}"
        )
    with process_server(tmp_path) as (again, _):
        assert again.trial(tid)["timing"] == timing
        listed = {t["id"]: t for t in again.http.get("/api/trials").json()}
        assert listed[tid]["degraded"] == timing["degraded"]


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


# -- in process: the stored rows measured as hrn run measures them ---------------------------


SLOW = {**FAST, "operator": {"gain": 0.05, "vmax": 1.0}}


def _stored(tmp_path: Path, sizes: list[int]) -> tuple[Recorder, TrialRecord, headless.RunResult]:
    """A trial of FAST (gain 3 toward q_r) recorded in blocks of ``sizes`` rows, as the
    runner hands them over, and hrn run's result for the same ticks. A slow operator (gain
    0.05 /s): z still moves at the end, so that every chunk adds to the path lengths."""
    s = Scenario.parse(SLOW)
    ticks = sum(sizes)
    result = headless.run(s, duration=ticks * s.sim.dt)
    rec = TrialRecord(
        "t1",
        0.0,
        s.name,
        s.resolved().model_dump(mode="json"),
        {},
        None,
        None,
        None,
        False,
        "p",
        "o",
        s.robots.count,
        "created",
    )
    recorder = Recorder(tmp_path / "hrn.db")
    recorder.create_trial(rec)
    k0 = 0
    for size in sizes:
        recorder.samples("t1", k0, result.rows[k0 : k0 + size])
        k0 += size
    recorder.flush()
    return recorder, rec, result


def test_a_running_trial_is_measured_as_hrn_run_measures_it(tmp_path: Path) -> None:
    # Blocks that do not line up with headless.CHUNK (4096): the measure regroups them.
    sizes = [1000, 3000, 97, 4096, 1, 4095, 711]
    recorder, rec, result = _stored(tmp_path, sizes)
    try:
        timing = {"ticks": sum(sizes), "overruns": 0}
        measured = summary.summary_of(recorder, dataclasses.replace(rec, timing=timing))
    finally:
        recorder.close()
    # A trial still running has no contact counts yet; the rest is hrn run's, to the bit.
    expected = {**result.summary, "metrics": {**result.summary["metrics"], "contacts": None}}
    assert measured == export.summary_json({**expected, "timing": timing})
    assert json.loads(measured)["ticks"] == sum(sizes) == len(result.rows)


def test_a_measure_with_its_contacts_equals_hrn_runs_file(tmp_path: Path) -> None:
    sizes = [4096, 4096, 5]
    recorder, rec, result = _stored(tmp_path, sizes)
    s = Scenario.parse(SLOW)
    contacts = result.summary["metrics"]["contacts"]
    conn = recorder.reader()
    try:
        measured = summary.measure(
            conn, "t1", rec.n, s, contacts, result.summary["metrics"]["s0"], 8197, None
        )
    finally:
        conn.close()
        recorder.close()
    assert measured == export.summary_json({**result.summary, "timing": None})


def test_a_finished_trial_keeps_the_summary_it_was_stored_with(tmp_path: Path) -> None:
    recorder, rec, _ = _stored(tmp_path, [10])
    try:
        assert summary.summary_of(recorder, dataclasses.replace(rec, summary="{}")) == "{}"
    finally:
        recorder.close()


def test_a_trial_without_samples_is_measured_empty(tmp_path: Path) -> None:
    recorder, rec, _ = _stored(tmp_path, [])
    try:
        measured = json.loads(summary.summary_of(recorder, rec))
    finally:
        recorder.close()
    assert measured["ticks"] == 0 and measured["timing"] is None
    assert measured["metrics"]["samples"] == 0


def test_a_stored_scenario_that_no_longer_parses_names_its_trial(tmp_path: Path) -> None:
    recorder, rec, _ = _stored(tmp_path, [10])
    broken = {**rec.scenario, "sim": {**rec.scenario["sim"], "dt": -1.0}}
    try:
        with pytest.raises(ScenarioError, match="trial t1"):
            summary.summary_of(recorder, dataclasses.replace(rec, scenario=broken))
    finally:
        recorder.close()


def test_a_running_trial_driven_by_a_model_names_that_model(tmp_path: Path) -> None:
    # As hrn run --operator writes it, and as the trial's summary will say when it finishes:
    # the model that drives the trial, not the [operator] table it was created with.
    recorder, rec, _ = _stored(tmp_path, [10])
    try:
        driven = dataclasses.replace(rec, operator="proportional:gain=1.5,vmax=0.3")
        measured = json.loads(summary.summary_of(recorder, driven))
        plain = json.loads(summary.summary_of(recorder, rec))
    finally:
        recorder.close()
    assert (measured["operator"]["gain"], measured["operator"]["vmax"]) == (1.5, 0.3)
    assert measured["scenario"]["operator"]["gain"] == 1.5
    assert plain["operator"]["gain"] != 1.5
