"""The participant's seat of a live trial (server/participant.py) without a server: joins,
leaves, the ``model`` disconnect policy and the rate warning's period."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest

from server.broadcast import Client
from server.drivers.session import DriverUnavailable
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


# -- commands, joins and leaves, each as the events and statuses record them -----------------


class Watcher(Client):
    """An observer that keeps the status messages it is sent."""

    def __init__(self) -> None:
        super().__init__("observer", _nothing, _nothing)
        self.statuses: list[dict[str, Any]] = []

    def send(self, text: str) -> None:
        msg = orjson.loads(text)
        if msg["type"] == "status":
            self.statuses.append(msg)


def seated(
    tmp_path: Path,
    body: Callable[[LiveTrial, Watcher], None],
    operator: str | None = None,
    **over: Any,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Run ``body(live, watcher)`` on a trial of FAST (with ``over``); its stored events
    (without ``created``) and commands after."""

    async def run() -> str:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse(apply_overrides(FAST, over))
        live = LiveTrial(record(s, operator), s, recorder)
        recorder.create_trial(live.record)
        watcher = Watcher()
        live.broadcaster.clients.add(watcher)
        try:
            body(live, watcher)
            if live.state in ("created", "running", "paused"):
                await asyncio.to_thread(live.stop)
        finally:
            await live.broadcaster.aclose()
            recorder.close()
        return live.id

    tid = asyncio.run(run())
    stored = Recorder(tmp_path / "hrn.db")
    try:
        return stored.events(tid), stored.commands(tid)
    finally:
        stored.close()


def cmd(seq: int, vx: float = 0.1, vy: float = 0.0) -> Command:
    return Command(type="command", seq=seq, vx=vx, vy=vy)


def test_accepted_commands_are_stored_one_by_one_and_drops_counted_once_a_second(
    tmp_path: Path,
) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        live.join(_client())
        # command_rate 100/s, a burst of 10: at one instant the 11th and later are dropped.
        verdicts = [live.command(cmd(seq), 5.0).status for seq in range(15)]
        assert verdicts == ["ok"] * 10 + ["rate-limited"] * 5
        live.command(cmd(20), 5.5)  # dropped ones are reported a second after the first
        live.command(cmd(21, vx=3.0, vy=4.0), 6.0)
        live.command(cmd(22), 6.5)

    events, commands = seated(tmp_path, body)
    assert [(c["seq"], c["status"]) for c in commands] == [(s, "ok") for s in range(10)] + [
        (20, "ok"),
        (21, "clamped"),
        (22, "ok"),
    ]
    clamped = commands[11]
    assert (clamped["vx"], clamped["vy"]) == (3.0, 4.0)
    assert (clamped["ux"], clamped["uy"]) == pytest.approx((0.6, 0.8))  # vmax 1 m/s
    assert abs(clamped["wall"] - time.time()) < 60 and clamped["t"] == 0.0
    drops = [e for e in events if e["kind"] == "rate-limited"]
    assert [(e["dropped"], e["command_rate"]) for e in drops] == [(5, 100.0)]
    assert [e["kind"] for e in events] == ["connect", "rate-limited", "stop", "finish"]


def test_the_runner_applies_the_last_command_until_the_dead_man(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        live.join(_client())
        now = time.monotonic()
        live.command(cmd(3, 0.25, -0.5), now)
        assert live.seat.input() == (0.25, -0.5, 3, False)
        assert live._input(0.0, np.zeros(2)) == (0.25, -0.5, 3, False)
        live.command(cmd(4, 0.5, 0.5), now - 10.0)  # received long ago: the dead-man's zero
        assert live.seat.input() == (0.0, 0.0, 4, True)

    seated(tmp_path, body)


def test_a_disconnect_pauses_a_running_trial_and_a_rejoin_resumes_it(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        first = _client()
        live.join(first)
        live.start()
        for seq in range(12):
            live.command(cmd(seq), 1.0)  # 2 dropped, not yet reported
        live.leave(first, "heartbeat: silent for 1.2 s")
        assert (live.state, live.pause_reason, live.paused_by) == (
            "paused",
            "disconnect",
            "participant",
        )
        assert live.participant is None and live.seat.input()[:2] == (0.0, 0.0)
        live.join(_client())
        assert live.state == "running" and live.pause_reason is None

    events, _ = seated(tmp_path, body)
    kinds = [e["kind"] for e in events]
    assert kinds[:8] == [
        "connect",
        "start",
        "rate-limited",
        "disconnect",
        "pause",
        "rejoin",
        "resume",
        "stop",
    ], kinds
    by = {e["kind"]: e for e in events}
    assert by["rate-limited"]["dropped"] == 2
    assert by["disconnect"]["policy"] == "pause"
    assert by["disconnect"]["reason"] == "heartbeat: silent for 1.2 s"
    assert (by["pause"]["reason"], by["pause"]["by"]) == ("disconnect", "participant")
    assert by["resume"]["reason"] == "rejoin"


def test_the_statuses_tell_observers_who_is_connected(tmp_path: Path) -> None:
    seen: list[tuple[str, str, bool]] = []

    def body(live: LiveTrial, watcher: Watcher) -> None:
        live.status("before")  # nobody has joined yet
        client = _client()
        live.join(client)
        live.leave(client)
        seen.extend((m["reason"], m["state"], m["participant_connected"]) for m in watcher.statuses)

    events, _ = seated(tmp_path, body)
    assert seen == [
        ("before", "created", False),
        ("connect", "created", True),
        ("disconnect", "created", False),
    ]
    disconnect = next(e for e in events if e["kind"] == "disconnect")
    assert disconnect["policy"] == "pause" and "reason" not in disconnect


def test_the_continue_policy_lets_the_trial_run_on(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        client = _client()
        live.join(client)
        live.start()
        live.leave(client)
        assert live.state == "running" and live.control == "human"
        assert watcher.statuses[-1]["reason"] == "disconnect"

    events, _ = seated(tmp_path, body, **{"display.on_disconnect": "continue"})
    assert [e["kind"] for e in events][:3] == ["connect", "start", "disconnect"]
    assert events[2]["policy"] == "continue"


def test_a_leave_after_an_interruption_records_nothing(tmp_path: Path) -> None:
    async def run() -> str:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse(apply_overrides(FAST, {"sim.duration": 60.0}))
        live = LiveTrial(record(s, None), s, recorder)
        recorder.create_trial(live.record)
        try:
            client = _client()
            live.join(client)
            live.start()
            await asyncio.to_thread(live.interrupt)
            await asyncio.wait_for(live.finished.wait(), 10)
            assert live.state == "interrupted"
            live.leave(client)
        finally:
            await live.broadcaster.aclose()
            recorder.close()
        return live.id

    tid = asyncio.run(run())
    stored = Recorder(tmp_path / "hrn.db")
    try:
        kinds = [e["kind"] for e in stored.events(tid)]
    finally:
        stored.close()
    assert "disconnect" not in kinds and kinds[-1] == "interrupted"


def test_a_leave_after_the_end_records_nothing(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        client = _client()
        live.join(client)
        live.stop()
        live.leave(client)
        assert live.participant is None

    events, _ = seated(tmp_path, body)
    assert "disconnect" not in [e["kind"] for e in events]


def test_a_disconnect_takes_over_a_pause_that_the_driver_made(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        client = _client()
        live.join(client)
        live.start()
        live.pause("driver: link lost", by="driver")
        live.leave(client)
        assert (live.state, live.pause_reason, live.paused_by) == (
            "paused",
            "disconnect",
            "participant",
        )
        assert watcher.statuses[-1]["reason"] == "disconnect"
        live.join(_client())  # the participant's pause: a rejoin resumes it
        assert live.state == "running"

    events, _ = seated(tmp_path, body)
    pauses = [(e["reason"], e["by"]) for e in events if e["kind"] == "pause"]
    assert pauses == [("driver: link lost", "driver"), ("disconnect", "participant")]


def test_an_experimenters_pause_is_not_resumed_by_a_rejoin(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        client = _client()
        live.join(client)
        live.start()
        live.pause()
        live.leave(client)
        assert (live.pause_reason, live.paused_by) == ("pause", "experimenter")
        live.join(_client())
        assert live.state == "paused"

    events, _ = seated(tmp_path, body)
    assert [e["kind"] for e in events].count("pause") == 1


def test_the_model_that_takes_over_drives_with_the_live_gain_and_vmax(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        client = _client()
        live.join(client)
        live.set_params(live.plan_params({"operator.gain": 2.0, "operator.vmax": 0.5}))
        live.leave(client)
        assert isinstance(live.model, Proportional)
        assert (live.model.gain, live.model.vmax) == (2.0, 0.5)
        assert live._input(0.0, np.zeros(2))[2] == -1
        assert watcher.statuses[-1]["control"] == "model"
        assert watcher.statuses[-1]["reason"] == "disconnect"

    events, _ = seated(tmp_path, body, **{"display.on_disconnect": "model"})
    takeover = next(e for e in events if e["kind"] == "model_takeover")
    assert {k: takeover[k] for k in ("model", "gain", "vmax")} == {
        "model": "proportional",
        "gain": 2.0,
        "vmax": 0.5,
    }


def test_a_trial_driven_by_its_model_stays_so_when_a_participant_joins(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        live.join(_client())
        assert live.control == "model"
        assert live.command(cmd(1), 0.0).status == "ignored"

    events, commands = seated(tmp_path, body, operator="proportional:gain=1.0")
    assert "human_takeover" not in [e["kind"] for e in events]
    assert [(c["seq"], c["status"], c["ux"]) for c in commands] == [(1, "ignored", 0.0)]


def test_a_join_starts_an_autostart_trial(tmp_path: Path) -> None:
    def body(live: LiveTrial, watcher: Watcher) -> None:
        live.record = dataclasses.replace(live.record, autostart=True)
        client = _client()
        live.join(client)
        assert live.state == "running"
        live.leave(client)
        live.join(_client())  # a rejoin of a paused trial: resumed, not started again
        assert live.state == "running"

    events, _ = seated(tmp_path, body)
    assert [e["kind"] for e in events].count("start") == 1


def test_an_autostart_on_robots_that_fails_leaves_the_trial_created(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    table = {"kind": "rosbridge", "mode": "closed", "url": "ws://127.0.0.1:9"}
    calls: list[str] = []

    async def run() -> None:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse({**FAST, "driver": table})
        live = LiveTrial(dataclasses.replace(record(s, None), autostart=True), s, recorder)
        recorder.create_trial(live.record)

        async def begin() -> None:
            calls.append("begin")
            raise DriverUnavailable("rosbridge driver at ws://127.0.0.1:9: not ready")

        live.begin = begin  # type: ignore[method-assign]
        try:
            live.join(_client())
            for _ in range(10):
                await asyncio.sleep(0)
            assert live.state == "created"
        finally:
            await live.broadcaster.aclose()
            recorder.close()

    with caplog.at_level(logging.WARNING, logger="server.participant"):
        asyncio.run(run())
    assert calls == ["begin"]
    assert caplog.messages == [
        "trial t1: autostart failed: rosbridge driver at ws://127.0.0.1:9: not ready"
    ]
