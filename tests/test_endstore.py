"""A live trial's end, stored (server/endstore.py): finished with its summary, or
interrupted with why, and the reason its last status gives."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

from server.ends import TrialEnd
from server.endstore import (
    NOT_STORED,
    SHUTDOWN,
    interrupted_by,
    status_reason,
    store_end,
)
from server.metrics import Metrics
from server.recorder import Recorder, TrialRecord
from server.scenario import Scenario
from server.simulation import Simulation
from tests.servers import FAST
from tests.test_trial import record as trial_record


def end(
    reason: Any = "duration", error: str | None = None, lost: str | None = None, ticks: int = 0
) -> TrialEnd:
    return TrialEnd(
        reason=reason,
        ticks=ticks,
        t=ticks * 0.01,
        contacts={"robot_robot": 0},
        link_summary=None,
        error=error,
        timing=None,
        lost=lost,
    )


def test_a_lost_stepping_comes_before_an_error_and_an_error_before_the_trials_reason() -> None:
    assert interrupted_by(end(), None) is None
    assert interrupted_by(end(reason="stop"), None) is None
    assert interrupted_by(end(), SHUTDOWN) == SHUTDOWN
    assert interrupted_by(end("error", error="ValueError('x')"), SHUTDOWN) == (
        "error in the tick: ValueError('x')"
    )
    assert interrupted_by(end("error", error="E", lost="worker 1 died"), SHUTDOWN) == (
        "worker 1 died"
    )


def test_the_status_gives_the_error_or_why_but_not_a_shutdown() -> None:
    assert status_reason(end(), None) == "duration"
    assert status_reason(end(reason="stop"), SHUTDOWN) == "stop"  # the end's own
    assert status_reason(end(), "storage: disk full") == "storage: disk full"
    errored = end("error", error="ValueError('x')")
    assert status_reason(errored, "error in the tick: ValueError('x')") == "error: ValueError('x')"
    lost = end("error", error="E", lost="worker 1 died")
    assert status_reason(lost, "worker 1 died") == "worker 1 died"  # not the error's
    assert status_reason(end("error", lost="worker 1 died"), "worker 1 died") == "worker 1 died"


def record(s: Scenario) -> TrialRecord:
    """A running trial's record (test_trial's, in another state)."""
    return dataclasses.replace(trial_record(s, None), state="running")


def stored(tmp_path: Path, e: TrialEnd, why: str | None) -> tuple[str | None, Recorder]:
    s = Scenario.parse(FAST)
    sim = Simulation(s)
    recorder = Recorder(tmp_path / "hrn.db")
    recorder.create_trial(record(s))
    timing = {"ticks": e.ticks}
    out = store_end(
        recorder, "t1", e, why, scenario=s, layout=sim.layout, s0=sim.s0, timing=timing, now=5.0
    )
    return out, recorder


def test_a_finished_end_is_stored_with_its_summary_and_a_finish_event(tmp_path: Path) -> None:
    why, recorder = stored(tmp_path, end(reason="stop", ticks=7), None)
    try:
        assert why is None
        rec = recorder.trial("t1")
        assert rec is not None and rec.state == "finished" and rec.ended == 5.0
        assert rec.ticks == 7 and rec.timing == {"ticks": 7}
        assert rec.summary is not None and json.loads(rec.summary)["timing"] == {"ticks": 7}
        (event,) = recorder.events("t1")
        assert (event["kind"], event["t"], event["wall"], event["reason"]) == (
            "finish",
            0.07,
            5.0,
            "stop",
        )
    finally:
        recorder.close()


@pytest.mark.parametrize(
    ("e", "why", "logged"),
    [
        (end(), SHUTDOWN, False),
        (end("error", error="E", ticks=3), "error in the tick: E", True),
        (end("error", lost="worker 1 died", ticks=3), "worker 1 died", True),
    ],
)
def test_an_interrupted_end_is_stored_with_why(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, e: TrialEnd, why: str, logged: bool
) -> None:
    with caplog.at_level(logging.ERROR, logger="server.endstore"):
        out, recorder = stored(tmp_path, e, why)
    try:
        assert out == why
        rec = recorder.trial("t1")
        assert rec is not None and rec.state == "interrupted" and rec.ended == 5.0
        assert rec.ticks == e.ticks and rec.timing == {"ticks": e.ticks} and rec.summary is None
        (event,) = recorder.events("t1")
        assert (event["kind"], event["t"], event["reason"]) == ("interrupted", e.t, why)
        expected = [f"trial t1 interrupted at t = {e.t:.3f} s: {why}"] if logged else []
        assert caplog.messages == expected
    finally:
        recorder.close()


class Unwritten:
    """A recorder whose writer never stores what it is given (the storage failing), and
    whose flush fails: what ``store_end`` does with it is all that is kept."""

    def __init__(self, failure: str | None) -> None:
        self.failure = failure
        self.calls: list[tuple[Any, ...]] = []

    def submit(self, job: Any, after: Any = None, retry: bool = True) -> None:
        self.calls.append(("submit", retry))

    def flush(self) -> None:
        self.calls.append(("flush",))
        raise OSError("disk gone")

    def update_trial(self, trial: str, **fields: Any) -> None:
        self.calls.append(("update", trial, fields))

    def event(self, trial: str, t: float, kind: str, data: Any = None) -> None:
        self.calls.append(("event", trial, t, kind, data))


@pytest.mark.parametrize(
    ("failure", "expected"), [("storage: disk full", "storage: disk full"), (None, NOT_STORED)]
)
def test_a_finished_end_that_was_not_stored_is_interrupted_by_the_storage(
    caplog: pytest.LogCaptureFixture, failure: str | None, expected: str
) -> None:
    rec = Unwritten(failure)
    s = Scenario.parse(FAST)
    sim = Simulation(s)
    e = end(ticks=4)
    with caplog.at_level(logging.ERROR, logger="server.endstore"):
        out = store_end(
            cast(Recorder, rec),
            "t1",
            e,
            None,
            scenario=s,
            layout=sim.layout,
            s0=sim.s0,
            timing=None,
            now=2.0,
        )
    assert out == expected and NOT_STORED.startswith("storage:")
    assert rec.calls == [
        ("submit", False),  # not kept for later: interrupted below instead
        ("flush",),
        ("update", "t1", {"state": "interrupted", "ended": 2.0, "ticks": 4, "timing": None}),
        ("event", "t1", 0.04, "interrupted", {"reason": expected}),
        ("flush",),
    ]
    assert caplog.messages == [
        "trial t1: writing its end failed",
        f"trial t1 interrupted at t = 0.040 s: {expected}",
        "trial t1: writing its end failed",
    ]


def test_a_finished_summary_is_measured_from_the_trials_rows_with_the_ends_counts(
    tmp_path: Path,
) -> None:
    s = Scenario.parse(FAST)
    sim = Simulation(s)
    rows = np.zeros((40, sim.layout.width))
    for k in range(40):
        sim.step((0.2, -0.1), out=rows[k])
    recorder = Recorder(tmp_path / "hrn.db")
    recorder.create_trial(record(s))
    recorder.samples("t1", 0, rows)
    e = dataclasses.replace(
        end(ticks=40), contacts={"robot_robot": 2}, link_summary={"lost": [1, 0]}
    )
    try:
        why = store_end(
            recorder, "t1", e, None, scenario=s, layout=sim.layout, s0=1.25, timing=None, now=1.0
        )
        rec = recorder.trial("t1")
        assert why is None and rec is not None and rec.summary is not None
        summary = json.loads(rec.summary)
        conn = recorder.reader()
        try:
            (raw,) = conn.execute("SELECT timing FROM trials WHERE id = 't1'").fetchone()
        finally:
            conn.close()
    finally:
        recorder.close()
    assert raw is None  # no timing: NULL, not the JSON text null
    assert summary["ticks"] == 40 and summary["links"] == {"lost": [1, 0]}
    assert summary["timing"] is None
    metrics = Metrics(sim.layout, sim.q_r, s.reference.tolerance, sim.dt, sim.motion.rest)
    metrics.update(rows)  # every row stored for this trial, none other
    expected = json.loads(json.dumps(metrics.result()))
    assert summary["metrics"] == {**expected, "contacts": {"robot_robot": 2}, "s0": 1.25}
