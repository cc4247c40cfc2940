"""The participant's seat of a live trial (server/participant.py) without a server: joins,
leaves, the ``model`` disconnect policy and the rate warning's period."""

from __future__ import annotations

import asyncio
from pathlib import Path

from server.broadcast import Client
from server.operator import Proportional
from server.overrides import apply_overrides
from server.participant import RATE_WARNING_PERIOD
from server.protocol import Command
from server.recorder import Recorder
from server.scenario import Scenario
from server.trial import LiveTrial
from tests.servers import FAST
from tests.test_trial import record


async def _nothing(*_: object) -> None:
    return None


def _client() -> Client:
    return Client("participant", _nothing, _nothing)


def test_the_model_policy_takes_over_and_a_rejoin_hands_the_control_back(tmp_path: Path) -> None:
    async def run() -> None:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse(apply_overrides(FAST, {"display.on_disconnect": "model"}))
        live = LiveTrial(record(s, None), s, recorder)
        recorder.create_trial(live.record)
        try:
            first, stranger = _client(), _client()
            live.join(first)
            assert live.participant is first and live.control == "human"
            assert live.command(Command(type="command", seq=1, vx=2.0, vy=0.0), 0.0).status == (
                "clamped"
            )
            live.leave(stranger)  # not the seated client: nothing happens
            assert live.participant is first
            live.leave(first, "heartbeat: silent")
            assert live.participant is None and live.control == "model"
            assert isinstance(live.model, Proportional) and live.model.gain == 3.0
            verdict = live.command(Command(type="command", seq=2, vx=0.1, vy=0.0), 0.1)
            assert verdict.status == "ignored" and verdict.u_h == (0.0, 0.0)
            second = _client()
            live.join(second)
            assert live.participant is second and live.control == "human"
            live.stop()
        finally:
            await live.broadcaster.aclose()
            recorder.close()
        stored = Recorder(tmp_path / "hrn.db")
        try:
            events = stored.events(live.id)
            commands = stored.commands(live.id)
        finally:
            stored.close()
        kinds = [e["kind"] for e in events]
        assert kinds[:5] == ["connect", "disconnect", "model_takeover", "rejoin", "human_takeover"]
        disconnect = events[1]
        assert disconnect["policy"] == "model" and disconnect["reason"] == "heartbeat: silent"
        assert [(c["seq"], c["status"]) for c in commands] == [(1, "clamped"), (2, "ignored")]

    asyncio.run(run())


def test_the_rate_warning_comes_at_most_once_a_period(tmp_path: Path) -> None:
    async def run() -> None:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse(FAST)
        live = LiveTrial(record(s, None), s, recorder)
        try:
            due = [live.rate_warning_due(t * RATE_WARNING_PERIOD) for t in (0.0, 0.5, 0.99, 1.0)]
            assert due == [True, False, False, True]
        finally:
            await live.broadcaster.aclose()
            recorder.close()

    asyncio.run(run())
