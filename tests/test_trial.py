"""A live trial (server/trial.py) without a server: live parameter plans applied whole."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest

from server import degraded, export, headless, protocol
from server.broadcast import Client
from server.drivers.health import Health
from server.drivers.session import RobotSession, describe
from server.errors import Conflict, Unavailable
from server.operator import with_operator
from server.overrides import apply_overrides
from server.plant import KinematicPlant
from server.recorder import Recorder, TrialRecord
from server.runner import Latest
from server.scenario import Driver as DriverTable
from server.scenario import Scenario, ScenarioError
from server.trial import SHUTDOWN, LiveTrial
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
            applied = await live.set_params(planned)
            assert [(a["field"], a["value"], a["previous"]) for a in applied] == [
                ("channel.delay", 0.3, 0.1),
                ("operator.vmax", 0.5, 1.0),
            ]
            assert live.vmax == 0.5 and live.current.channel.delay == 0.3
            assert set(live.sim.channel.edge_ticks.tolist()) == {30}

            # A plan made before another change applied is made again on the new base.
            stale = live.plan_params({"operator.gain": 4.0})
            await live.set_params(live.plan_params({"operator.vmax": 0.25}))
            (change,) = await live.set_params(stale)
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


# -- the lifecycle, as the events, the statuses and the stored summary show it ----------------


class Watcher(Client):
    """An observer (or, with ``role``, a participant) that keeps what it is sent."""

    def __init__(self, role: Any = "observer") -> None:
        super().__init__(role, _nothing, _nothing)
        self.statuses: list[dict[str, Any]] = []
        self.closed: list[tuple[int, str]] = []

    def send(self, text: str) -> None:
        msg = orjson.loads(text)
        if msg["type"] == "status":
            self.statuses.append(msg)

    def close(self, code: int, reason: str) -> None:
        self.closed.append((code, reason))


async def _nothing(*_: object) -> None:
    return None


Body = Callable[[LiveTrial, Watcher], Awaitable[None]]


def lived(
    tmp_path: Path, body: Body, operator: str | None = None, **over: Any
) -> tuple[LiveTrial, list[dict[str, Any]], TrialRecord | None]:
    """Run ``body(live, watcher)`` on a trial of FAST (with ``over``) on a loop of its own;
    the trial, its stored events and its stored record after."""
    box: list[LiveTrial] = []

    async def run() -> None:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse(apply_overrides(FAST, over))
        live = LiveTrial(record(s, operator), s, recorder)
        box.append(live)
        recorder.create_trial(live.record)
        watcher = Watcher()
        live.broadcaster.clients.add(watcher)
        try:
            await body(live, watcher)
        finally:
            if live.runner.alive:
                await asyncio.to_thread(live.interrupt)
            await live.broadcaster.aclose()
            recorder.close()

    asyncio.run(run())
    stored = Recorder(tmp_path / "hrn.db")
    try:
        return box[0], stored.events("t1"), stored.trial("t1")
    finally:
        stored.close()


async def ended(live: LiveTrial) -> None:
    await asyncio.wait_for(live.finished.wait(), 20)


SPEC = "proportional:gain=1.0"


def test_a_trial_runs_to_its_end_and_stores_hrn_runs_summary(tmp_path: Path) -> None:
    seen: dict[str, Any] = {}

    async def body(live: LiveTrial, watcher: Watcher) -> None:
        assert live.control == "model" and live.gain == 1.0 and live.vmax == 1.0
        live.start()
        assert live.state == "running" and live.started is not None
        await ended(live)
        seen.update(statuses=watcher.statuses, closed=watcher.closed, metrics=live.metrics_now)

    live, events, rec = lived(tmp_path, body, SPEC, **{"sim.duration": 0.2})
    assert live.state == "finished" and live.ended is not None
    assert [(e["kind"], e["t"]) for e in events] == [("start", 0.0), ("finish", 0.2)]
    assert events[0]["control"] == "model" and events[1]["reason"] == "duration"
    assert [(m["reason"], m["state"]) for m in seen["statuses"]] == [
        ("start", "running"),
        ("duration", "finished"),
    ]
    assert seen["closed"] == [(1000, "trial finished")]
    assert seen["metrics"] is not None and seen["metrics"]["samples"] == 20
    assert rec is not None and rec.state == "finished" and rec.ticks == 20
    assert rec.timing is not None and rec.timing["ticks"] == 20
    s = Scenario.parse(apply_overrides(FAST, {"sim.duration": 0.2}))
    # The model drives; the summary is hrn run --operator's: the scenario with that model.
    result = headless.run(with_operator(s, SPEC))
    assert rec.summary == export.summary_json({**result.summary, "timing": rec.timing})


def stale_run(tmp_path: Path, received_ago: float, **over: Any) -> dict[str, Any]:
    """The stored timing of a trial whose participant sent one command ``received_ago`` s
    before the start, and none after."""

    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.join(Client("participant", _nothing, _nothing))
        sent = protocol.Command(type="command", seq=1, vx=0.1, vy=0.0)
        assert live.command(sent, time.monotonic() - received_ago).status == "ok"
        live.start()
        await ended(live)

    _, _, rec = lived(tmp_path, body, **{"sim.duration": 0.3, **over})
    assert rec is not None and rec.timing is not None and rec.summary is not None
    assert json.loads(rec.summary)["timing"] == rec.timing  # summary.json has it too
    return rec.timing


def test_a_participant_that_stopped_sending_makes_every_tick_stale(tmp_path: Path) -> None:
    timing = stale_run(tmp_path, 10.0)  # older than the dead-man (0.25 s) from the start
    assert (timing["human_ticks"], timing["stale_share"]) == (30, 1.0)
    assert (
        "a stale command on 100.000% of 30 human ticks is over DEGRADED_STALE_SHARE = 1%"
        in (timing["degraded"])
    )


def test_a_command_within_the_dead_man_is_not_stale(tmp_path: Path) -> None:
    timing = stale_run(tmp_path, 0.0, **{"display.deadman": 10.0})
    assert (timing["human_ticks"], timing["stale_share"]) == (30, 0.0)
    assert not any("STALE" in r for r in timing["degraded"])


def test_a_trial_the_model_drives_counts_no_stale_tick(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.broadcaster.clients.discard(watcher)  # no observer that never reads
        live.start()
        await ended(live)
        now = live.timing()
        assert now == {**now, "stale_share": 0.0, "human_ticks": 0, "frames_sent": 0}
        assert now["degraded"] == degraded.reasons(now)

    _, _, rec = lived(tmp_path, body, SPEC, **{"sim.duration": 0.2})
    assert rec is not None and rec.timing is not None
    keys = {"ticks", "overruns", "resyncs", "lateness_p50", "lateness_p99", "lateness_max"}
    assert keys | {"stale_share", "human_ticks", "degraded", "frame_latency_p99"} <= set(rec.timing)
    assert (rec.timing["stale_share"], rec.timing["human_ticks"]) == (0.0, 0)
    assert rec.timing["observer_frame_share"] == 1.0  # no observer
    assert rec.timing["degraded"] == degraded.reasons(rec.timing)


def test_an_observer_that_never_reads_makes_the_trial_degraded(tmp_path: Path) -> None:
    # The Watcher takes no frame: each one replaces the last, unsent.
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        watcher.offer_frame("a frame")
        watcher.offer_frame("the next")  # at least one dropped, however few are published
        live.start()
        await ended(live)

    _, _, rec = lived(tmp_path, body, SPEC, **{"sim.duration": 0.2})
    assert rec is not None and rec.timing is not None
    assert rec.timing["observer_frame_share"] == 0.0
    assert any("DEGRADED_OBSERVER_SHARE" in r for r in rec.timing["degraded"])


def test_a_trial_stopped_before_its_start_is_finished_with_no_ticks(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.stop()
        assert live.state == "finished"
        await ended(live)

    _, events, rec = lived(tmp_path, body)
    assert [e["kind"] for e in events] == ["stop", "finish"] and events[1]["reason"] == "stop"
    assert rec is not None and rec.state == "finished" and rec.ticks == 0 and rec.timing is None
    assert rec.summary is not None and json.loads(rec.summary)["timing"] is None


def test_each_action_is_allowed_only_in_its_states(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        with pytest.raises(Conflict) as info:
            live.pause()
        assert str(info.value) == (
            "cannot pause trial t1: it is created; pause is allowed when it is running"
        )
        with pytest.raises(Conflict, match="resume is allowed when it is paused"):
            live.resume()
        with pytest.raises(
            Conflict, match="emergency-stop is allowed when it is running or paused"
        ):
            live.estop()
        live.start()
        with pytest.raises(Conflict, match="start is allowed when it is created"):
            live.start()
        with pytest.raises(Conflict, match="it is running; start is allowed"):
            await live.begin()
        await asyncio.to_thread(live.stop)
        with pytest.raises(Conflict) as info:
            live.stop()
        assert str(info.value) == (
            "cannot stop trial t1: it is finished; stop is allowed when it is created or "
            "running or paused"
        )
        with pytest.raises(Conflict, match="change parameters of is allowed"):
            live.plan_params({"operator.gain": 2.0})

    lived(tmp_path, body, SPEC)


def test_pause_resume_and_an_emergency_stop_are_recorded_at_their_times(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.start()
        await asyncio.sleep(0.05)
        live.pause()
        t = live.t
        assert (live.state, live.pause_reason, live.paused_by) == (
            "paused",
            "pause",
            "experimenter",
        )
        assert await live.estop() == t  # paused already: the same time
        assert (live.state, live.pause_reason) == ("paused", "estop")
        live.resume()
        assert live.state == "running" and live.pause_reason is None and live.paused_by is None
        await asyncio.sleep(0.05)
        live.estop()
        assert live.state == "paused" and live.seat.input()[:2] == (0.0, 0.0)
        reasons = [m["reason"] for m in watcher.statuses]
        assert reasons == ["start", "pause", "estop", "resume", "estop"]
        await asyncio.to_thread(live.stop)

    _, events, rec = lived(tmp_path, body, SPEC, **{"sim.duration": 60.0})
    kinds = [e["kind"] for e in events]
    assert kinds == ["start", "pause", "estop", "resume", "estop", "stop", "finish"]
    by = [e for e in events if e["kind"] == "estop"]
    assert [e["was"] for e in by] == ["paused", "running"]
    assert events[1]["reason"] == "pause" and events[1]["by"] == "experimenter"
    assert events[3]["reason"] == "resume" and events[1]["t"] == events[2]["t"] == events[3]["t"]
    assert events[1]["t"] > 0
    assert rec is not None and rec.state == "finished"


def test_a_server_shutdown_leaves_a_running_trial_interrupted(tmp_path: Path) -> None:
    seen: list[dict[str, Any]] = []

    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.interrupt()  # not started: nothing to interrupt
        assert live.state == "created" and live.closing
        live.start()
        await asyncio.sleep(0.05)
        await asyncio.to_thread(live.interrupt)
        await ended(live)
        seen.extend(watcher.statuses)

    live, events, rec = lived(tmp_path, body, SPEC, **{"sim.duration": 60.0})
    assert live.state == "interrupted"
    assert events[-1]["kind"] == "interrupted" and events[-1]["reason"] == SHUTDOWN
    assert (seen[-1]["state"], seen[-1]["reason"]) == ("interrupted", "stop")
    assert rec is not None and rec.state == "interrupted" and rec.ticks == live.sim.k > 0
    assert rec.timing is not None and rec.timing["ticks"] == rec.ticks and rec.summary is None


def test_a_storage_failure_interrupts_with_its_reason(tmp_path: Path) -> None:
    seen: list[dict[str, Any]] = []

    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.start()
        await asyncio.sleep(0.05)
        await asyncio.to_thread(live.interrupt, "storage: the disk is on fire")
        await ended(live)
        seen.extend(watcher.statuses)

    live, events, _ = lived(tmp_path, body, SPEC, **{"sim.duration": 60.0})
    assert live.state == "interrupted"
    assert events[-1]["reason"] == "storage: the disk is on fire"
    assert seen[-1]["reason"] == "storage: the disk is on fire"


def test_an_end_the_database_cannot_store_is_an_interruption(tmp_path: Path) -> None:
    seen: list[dict[str, Any]] = []

    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.recorder.submit(lambda c: c.execute("PRAGMA query_only = ON"))
        live.recorder.flush()
        await asyncio.to_thread(live.stop)
        await ended(live)
        seen.extend(watcher.statuses)
        assert live.state == "interrupted"
        assert seen[-1]["reason"].startswith("storage: ") and "readonly" in seen[-1]["reason"]
        live.recorder.submit(lambda c: c.execute("PRAGMA query_only = OFF"))
        live.recorder.flush()

    _, events, rec = lived(tmp_path, body)
    assert rec is not None and rec.state == "interrupted" and rec.summary is None
    assert events[-1]["kind"] == "interrupted" and "readonly" in events[-1]["reason"]


def test_an_error_in_the_tick_interrupts_the_trial_and_says_what(tmp_path: Path) -> None:
    seen: list[dict[str, Any]] = []

    class Broken:
        def command(self, t: float, z: Any, q_r: Any) -> tuple[float, float]:
            if t > 0.05:
                raise ValueError("the model broke")
            return 0.0, 0.0

    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.model = Broken()  # type: ignore[assignment]
        live.start()
        await ended(live)
        seen.extend(watcher.statuses)

    live, events, rec = lived(tmp_path, body, SPEC, **{"sim.duration": 60.0})
    assert live.state == "interrupted"
    assert events[-1]["reason"] == "error in the tick: ValueError('the model broke')"
    assert seen[-1]["reason"] == "error: ValueError('the model broke')"
    assert rec is not None and rec.state == "interrupted" and rec.ticks == 6


def test_only_observers_hear_whether_the_participant_is_connected(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        seated = Watcher("participant")
        live.broadcaster.clients.add(seated)
        live.seat.client = seated
        live.status("x")
        assert watcher.statuses[-1]["participant_connected"] is True
        assert "participant_connected" not in seated.statuses[-1]
        assert seated.statuses[-1] == {
            "type": "status",
            "v": 1,
            "state": "created",
            "t": 0.0,
            "control": "human",
            "reason": "x",
        }

    lived(tmp_path, body)


def test_a_plant_that_fails_to_close_does_not_stop_the_end(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        def broken() -> None:
            raise OSError("port gone")

        live.sim.plant.close = broken  # type: ignore[method-assign]
        await asyncio.to_thread(live.stop)
        await ended(live)
        assert live.state == "finished"

    lived(tmp_path, body)
    assert "trial t1: closing the plant failed" in caplog.text


def test_no_model_and_zero_control_give_zero_input(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        z = np.array([1.0, 2.0])
        model = live._input(0.0, z)
        assert model[2] == -1 and model[:2] != (0.0, 0.0) and model[3] is None  # not counted
        live.control = "zero"
        assert live._input(0.0, z) == (0.0, 0.0, -1, None)
        live.control, live.model = "model", None
        assert live._input(0.0, z) == (0.0, 0.0, -1, None)
        assert live.robots_view() is None and live.driver is None

    lived(tmp_path, body, SPEC)


def test_a_simulated_trial_begins_at_once_and_a_robot_one_only_through_begin(
    tmp_path: Path,
) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        await live.begin()
        assert live.state == "running"
        await asyncio.to_thread(live.stop)

    lived(tmp_path, body, SPEC)

    async def robots(live: LiveTrial, watcher: Watcher) -> None:
        with pytest.raises(Conflict) as info:
            live.start()
        assert str(info.value) == "trial t1 runs on real robots: it starts through begin()"
        assert live.robots_view() == {
            "kind": "rosbridge",
            "mode": "closed",
            "address": describe(TABLE),
            "health": None,
        }

    lived(tmp_path / "robots", robots, driver=TABLE.model_dump(mode="json"))


def test_a_read_only_database_refuses_a_start(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.recorder.submit(lambda c: c.execute("PRAGMA query_only = ON"))
        # A write that fails (and is dropped, not kept for later): the storage fails.
        live.recorder.create_trial(dataclasses.replace(live.record, id="t2"), retry=False)
        live.recorder.flush()
        with pytest.raises(Unavailable, match="cannot start trial t1: storage"):
            await live.begin()
        assert live.state == "created"
        live.recorder.submit(lambda c: c.execute("PRAGMA query_only = OFF"))
        live.recorder.flush()

    lived(tmp_path, body)


def test_a_hello_shows_each_role_what_it_may_see(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        s = live.scenario
        part = live.hello("participant")
        assert part["display"] == {
            "z": True,
            "reference": True,
            "obstacles": True,
            "trail": True,
            "robots": False,
            "graph": False,
            "condition": False,
        }
        assert {k: part[k] for k in ("role", "trial", "state", "t", "dt", "rate")} == {
            "role": "participant",
            "trial": "t1",
            "state": "created",
            "t": 0.0,
            "dt": 0.01,
            "rate": 60.0,
        }
        assert part["field"] == {"width": s.field.width, "height": s.field.height}
        assert (part["vmax"], part["deadman"], part["command_rate"]) == (1.0, 0.25, 100.0)
        assert (part["heartbeat"], part["drag_gain"], part["control"]) == (1.0, 1.0, "human")
        assert part["reference"] == [2.3, 1.4] and part["tolerance"] == 0.05
        assert part["obstacles"] == [o.model_dump(mode="json") for o in s.obstacles]
        assert part["trail"] == []
        for hidden in ("robots", "graph", "condition", "participant", "scenario", "columns"):
            assert hidden not in part, hidden
        full = live.hello("observer")
        assert all(full["display"].values()) and full["role"] == "observer"
        assert full["robots"] == {
            "count": 6,
            "radius": s.robots.radius,
            "accessible": list(s.robots.accessible),
            "offsets": [list(p) for p in s.offset_list()],
        }
        assert full["graph"] == [list(e) for e in s.edge_list()] and len(full["graph"]) > 0
        assert full["condition"] is None and full["participant"] is None
        assert full["scenario"] == "fast" and full["columns"] == live.sim.layout.columns()
        assert protocol.parse_server(protocol.encode(full)).type == "hello"
        shown = Scenario.parse(
            apply_overrides(FAST, {"display.z": False, "display.reference": False})
        )
        hidden_live = LiveTrial(
            dataclasses.replace(live.record, condition="B", participant="ann"), shown, live.recorder
        )
        try:
            p2 = hidden_live.hello("participant")
            assert "reference" not in p2 and "tolerance" not in p2 and not p2["display"]["z"]
            o2 = hidden_live.hello("experimenter")
            assert o2["condition"] == "B" and o2["participant"] == "ann"
        finally:
            await hidden_live.broadcaster.aclose()

    lived(tmp_path, body)


def test_live_changes_are_events_at_the_trial_time_they_land(tmp_path: Path) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        live.start()
        await asyncio.sleep(0.05)
        live.pause()
        t = live.t
        applied = await live.set_params(
            live.plan_params({"channel.delay": 0.2, "operator.gain": 2.0})
        )
        assert [a["t"] for a in applied] == [t, t]
        assert live.model is not None and live.model.gain == 2.0  # type: ignore[attr-defined]
        assert set(live.sim.channel.edge_ticks.tolist()) == {20}
        await asyncio.to_thread(live.stop)

    _, events, _ = lived(tmp_path, body, SPEC, **{"sim.duration": 60.0})
    params = [e for e in events if e["kind"] == "param"]
    assert [(e["field"], e["value"], e["previous"]) for e in params] == [
        ("channel.delay", 0.2, 0.1),
        ("operator.gain", 2.0, 1.0),
    ]
    pause = next(e for e in events if e["kind"] == "pause")
    assert params[0]["t"] == pause["t"] > 0


# -- on robots: a session of our own (the kinematic plant as the robots) ---------------------

TABLE = DriverTable.model_validate(
    {"kind": "rosbridge", "mode": "closed", "url": "ws://127.0.0.1:9"}
)


class Hardware(KinematicPlant):
    def __init__(self, initial: Any, log: list[str]) -> None:
        super().__init__(np.asarray(initial, dtype=np.float64))
        self.log = log

    def halt(self) -> None:
        self.log.append("halt")

    def close(self) -> None:
        self.log.append("close")


class Driver:
    def __init__(self) -> None:
        self.tick_health = Health(True)

    def health(self) -> Health:
        return Health(True)

    def events(self) -> list[Any]:
        return []


def robot_trial(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mode: str, body: Body
) -> tuple[LiveTrial, list[dict[str, Any]], TrialRecord | None, list[str]]:
    log: list[str] = []
    table = {**TABLE.model_dump(mode="json"), "mode": mode}

    def open_(scenario: Scenario, timeout: float | None = None) -> RobotSession:
        # The robots stand 5 cm right of where the file puts them.
        data = scenario.resolved().model_dump(mode="json")
        data["robots"]["initial"] = [2.65, 1.6]
        measured = Scenario.parse(data) if mode == "closed" else scenario
        eta = np.array(measured.robots.initial) + np.array(measured.offset_list())
        return RobotSession(measured, Hardware(eta, log), Driver(), "test robots", ("link up",))  # type: ignore[arg-type]

    monkeypatch.setattr(RobotSession, "open", open_)
    live, events, rec = lived(tmp_path, body, SPEC, driver=table, **{"sim.duration": 60.0})
    return live, events, rec, log


def test_a_closed_trial_starts_from_the_measured_poses_and_zeroes_the_robots(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        first = live.sim
        closed: list[str] = []
        first.plant.close = lambda: closed.append("simulated")  # type: ignore[method-assign]
        await live.begin()
        assert live.state == "running" and live.robots is not None and live.sim is not first
        assert closed == ["simulated"]  # the simulated plant is let go for the robots'
        assert live.broadcaster.frames.s0 == live.sim.s0 and live.broadcaster.trail.points == []
        assert live.scenario.robots.initial == (2.65, 1.6)
        assert live.current.robots.initial == (2.65, 1.6)
        assert live.record.scenario["robots"]["initial"] == [2.65, 1.6]
        view = live.robots_view()
        assert view is not None and view["health"]["ok"] and view["address"] == "test robots"
        await asyncio.sleep(0.05)
        live.pause()
        assert live.robots.plant.log == ["halt"]  # type: ignore[attr-defined]
        live.resume()
        live.estop()
        live.resume()
        # A tick whose command did not reach the robots: the trial pauses, by the driver.
        live.robots.driver.tick_health = Health(False, "link lost: test")  # type: ignore[attr-defined]
        for _ in range(500):
            if live.state == "paused":
                break
            await asyncio.sleep(0.01)
        assert (live.state, live.pause_reason, live.paused_by) == (
            "paused",
            "driver: link lost: test",
            "driver",
        )
        await asyncio.to_thread(live.stop)

    live, events, rec, log = robot_trial(tmp_path, monkeypatch, "closed", body)
    assert log[:2] == ["halt", "halt"] and log[-1] == "close"
    driver = events[0]
    assert driver["kind"] == "driver" and driver["event"] == "ready"
    assert driver["message"] == "test robots: ready (closed mode)"
    assert driver["startup"] == ["link up"] and driver["initial"] == [2.65, 1.6]
    assert rec is not None and rec.scenario["robots"]["initial"] == [2.65, 1.6]
    assert live.hello("observer")["robots"]["count"] == 6


def test_a_mirror_trial_keeps_its_scenario(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    async def body(live: LiveTrial, watcher: Watcher) -> None:
        await live.begin()
        assert live.scenario.robots.initial == (2.6, 1.6)
        await asyncio.to_thread(live.stop)

    _, events, rec, log = robot_trial(tmp_path, monkeypatch, "mirror", body)
    assert log == ["close"]
    assert events[0]["event"] == "ready" and "initial" not in events[0]
    assert rec is not None and rec.scenario["robots"]["initial"] == [2.6, 1.6]


def test_live_links_on_a_created_trial_and_what_the_participant_is_told(tmp_path: Path) -> None:
    """A link change on a trial lands through Simulation.apply_links (the channel's link
    layer, the display link and the shown ring); the links block reports the layer; the
    participant's hello and status carry the shown tick's time, observers the newest."""

    async def run() -> None:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse(FAST)
        live = LiveTrial(record(s, "proportional:gain=1.0"), s, recorder)
        recorder.create_trial(live.record)
        try:
            assert live.runner.shown is None  # no display link: the tick keeps no ring
            block = live._links()
            assert block is not None and block["active"] is False
            assert block["broken"] == [False] * 6 and block["dissipated"] == 0.0
            change = {"channel.loss": 0.1, "channel.policy": "hold", "display.delay": 2.0}
            applied = await live.set_params(live.plan_params(change))
            assert [a["field"] for a in applied] == list(change)
            assert live.sim.channel.links_active and live.sim.human is not None
            assert live.sim.scenario is live.current and live.current.display.delay == 2.0
            ring = live.runner.shown
            assert ring is not None and ring.depth == 200 + 100 + 1  # 2 s, the 1 s margin
            await live.set_params(live.plan_params({"display.delay": 0.5}))
            assert live.runner.shown is not None and live.runner.shown.depth == 50 + 100 + 1
            await live.set_params(live.plan_params({"display.delay": 2.0}))
            block = live._links()
            assert block is not None and block["active"] is True
            assert np.asarray(block["observer"]).shape == (6, 2)
            # What the participant is told of the time: the shown tick's.
            row = live.runner.latest.row
            live.runner.latest = Latest(300, row, -1, 100)
            assert live.hello("participant")["t"] == pytest.approx(1.0)
            assert live.hello("observer")["t"] == live.runner.t
            assert live.shown_t() == pytest.approx(1.0)
            live.runner.latest = Latest(300, row, -1, None)
            assert live.shown_t() == live.runner.t
            # The display link off: no ring, the frames the newest tick's again.
            await live.set_params(live.plan_params({"display.delay": 0.0}))
            assert live.runner.shown is None
            live.stop()
        finally:
            await live.broadcaster.aclose()
            recorder.close()
        stored = Recorder(tmp_path / "hrn.db")
        try:
            params = [e for e in stored.events(live.id) if e["kind"] == "param"]
        finally:
            stored.close()
        assert [(e["field"], e["previous"]) for e in params] == [
            ("channel.loss", 0.0),
            ("channel.policy", "zero"),
            ("display.delay", 0.0),
            ("display.delay", 2.0),
            ("display.delay", 0.5),
            ("display.delay", 2.0),
        ]

    asyncio.run(run())
