"""A live trial (server/trial.py) without a server: live parameter plans applied whole."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from server.recorder import Recorder, TrialRecord
from server.scenario import Scenario, ScenarioError
from server.trial import LiveTrial
from tests.servers import FAST


def record(scenario: Scenario, operator: str | None) -> TrialRecord:
    return TrialRecord(
        id="t1",
        created=0.0,
        scenario_name=scenario.name,
        scenario=scenario.resolved().model_dump(mode="json"),
        overrides={},
        participant=None,
        condition=None,
        operator=operator,
        autostart=False,
        token="p",
        observer_token="o",
        n=scenario.robots.count,
        state="created",
    )


def test_a_plan_applies_whole_and_a_refused_one_changes_nothing(tmp_path: Path) -> None:
    async def run() -> None:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse(FAST)
        live = LiveTrial(record(s, "proportional:gain=1.0"), s, recorder)
        recorder.create_trial(live.record)
        try:
            before = live.current
            lines = live.sim.channel.edge_ticks.copy()
            with pytest.raises(ScenarioError):
                live.plan_params({"operator.gain": 2.0, "channel.delay": [0.1, -1]})
            assert live.current is before and live.gain == 1.0
            np.testing.assert_array_equal(live.sim.channel.edge_ticks, lines)

            planned = live.plan_params({"channel.delay": 0.3, "operator.vmax": 0.5})
            applied = live.set_params(planned)
            assert [(a["field"], a["value"], a["previous"]) for a in applied] == [
                ("channel.delay", 0.3, 0.1),
                ("operator.vmax", 0.5, 1.0),
            ]
            assert live.vmax == 0.5 and live.current.channel.delay == 0.3
            assert set(live.sim.channel.edge_ticks.tolist()) == {30}

            # A plan made before another change applied is made again on the new base.
            stale = live.plan_params({"operator.gain": 4.0})
            live.set_params(live.plan_params({"operator.vmax": 0.25}))
            (change,) = live.set_params(stale)
            assert change["previous"] == 1.0 and live.gain == 4.0 and live.vmax == 0.25
            live.stop()
        finally:
            await live.broadcaster.aclose()
            recorder.close()
        stored = Recorder(tmp_path / "hrn.db")
        try:
            kinds = [e["kind"] for e in stored.events(live.id)]
        finally:
            stored.close()
        assert kinds.count("param") == 4, kinds

    asyncio.run(run())
