"""The end of a trial's stepping (server/ends.py): what the summary needs, read at the end
from the simulation whose plant then closes, or what is known of a trial whose worker died."""

from __future__ import annotations

import pickle

import pytest

from server.ends import TrialEnd, end_of, lost
from server.runner import Timing
from server.scenario import Scenario
from server.simulation import Simulation
from tests.servers import FAST


def stepped(ticks: int) -> Simulation:
    sim = Simulation(Scenario.parse(FAST), live=True)
    row = sim.layout.empty(1)[0]
    for _ in range(ticks):
        sim.step((0.1, 0.0), row)
    return sim


def test_the_end_reads_the_simulation_and_closes_its_plant() -> None:
    sim = stepped(5)
    closed: list[bool] = []
    sim.plant.close = lambda: closed.append(True)  # type: ignore[method-assign]
    timing = Timing(5, 0, 0, 1e-5, 2e-5, 3e-5, "normal")
    end = end_of("t1", sim, "duration", ValueError("unused"), timing)
    assert closed == [True]
    assert (end.reason, end.ticks, end.t, end.timing) == (
        "duration",
        5,
        pytest.approx(0.05),
        timing,
    )
    assert end.contacts == sim.contacts().as_dict() and end.link_summary is None
    assert end.error is None and end.lost is None  # an error counts only for "error"
    failed = end_of("t1", stepped(2), "error", ValueError("bad tick"), None)
    assert failed.error == "ValueError('bad tick')" and failed.ticks == 2
    assert pickle.loads(pickle.dumps(failed)) == failed  # a worker sends it


def test_a_plant_that_fails_to_close_is_logged_and_the_end_goes_on(
    caplog: pytest.LogCaptureFixture,
) -> None:
    sim = stepped(1)

    def broken() -> None:
        raise OSError("port gone")

    sim.plant.close = broken  # type: ignore[method-assign]
    end = end_of("t9", sim, "stop", None, None)
    assert end.reason == "stop" and end.ticks == 1
    assert "trial t9: closing the plant failed" in caplog.text


def test_a_lost_trial_ends_where_its_rows_end() -> None:
    end = lost(50, 0.01, "worker 1 died (exit code -9)", None)
    assert end == TrialEnd("error", 50, 0.5, None, None, None, None, "worker 1 died (exit code -9)")
