"""The trial registry (server/registry.py): created trials that nobody uses leave memory and
stay in the database (issue 8, item 11), against a real ``hrn serve``."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from server import registry
from server.broadcast import Client
from server.errors import Unavailable
from server.overrides import apply_overrides
from server.recorder import Recorder
from server.registry import IDLE_EVICT, Trials, idle_evict_from_env
from server.scenario import Scenario, ScenarioError
from server.trial import LiveTrial
from server.writer import RETRY_SECONDS
from tests.servers import FAST, Live, Process, process_server, recv


async def nothing(*_: object) -> None:
    return None


#: The server's eviction time in these tests (s).
EVICT = 1.5


def test_the_eviction_time_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HRN_IDLE_EVICT", raising=False)
    assert idle_evict_from_env() == IDLE_EVICT == 600.0
    monkeypatch.setenv("HRN_IDLE_EVICT", "2.5")
    assert idle_evict_from_env() == 2.5
    for fine in ("0", "0.5"):  # zero: evict at once
        monkeypatch.setenv("HRN_IDLE_EVICT", fine)
        assert idle_evict_from_env() == float(fine)
    for bad in ("soon", "-1", "inf", "nan"):
        monkeypatch.setenv("HRN_IDLE_EVICT", bad)
        with pytest.raises(ValueError, match=r"HRN_IDLE_EVICT=.*expected a number of seconds"):
            idle_evict_from_env()


@pytest.fixture
def served(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[Live, Process]]:
    monkeypatch.setenv("HRN_IDLE_EVICT", str(EVICT))
    with process_server(tmp_path) as both:
        yield both


def in_memory(live: Live) -> dict[str, bool]:
    """Which trials the server holds in memory: the list shows a live trial's parameters
    (and never revives one), a stored one's as null."""
    listed: list[dict[str, Any]] = live.http.get("/api/trials").json()
    return {t["id"]: t["params"] is not None for t in listed}


def wait_until(what: Any, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not what():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.05)


def test_created_trials_nobody_uses_are_evicted_and_revived_on_demand(
    served: tuple[Live, Process],
) -> None:
    live, proc = served
    watched = live.create(participant="watched")
    started = live.create(operator="proportional:gain=1.0")
    live.act(started["id"], "start")
    idle = [live.create(participant=f"p{i}")["id"] for i in range(10)]
    assert in_memory(live)[idle[-1]]
    t0 = time.monotonic()
    with live.ws(watched, role="observer") as ws:
        recv(ws, "hello")
        wait_until(lambda: not any(in_memory(live)[i] for i in idle))
        evicted_after = time.monotonic() - t0
        held = in_memory(live)
        # A trial with a client, and a started one, stay.
        assert held[watched["id"]] and held[started["id"]], held
    print(f"{len(idle)} idle trials evicted {evicted_after:.2f} s after creation")
    # Evicted, not lost: still created in the database, and revived by a read ...
    view = live.trial(idle[0])
    assert view["state"] == "created" and view["params"] is not None
    assert in_memory(live)[idle[0]]
    # ... or by a start, and then it runs to its end like any trial.
    wait_until(lambda: not in_memory(live)[idle[1]])
    live.act(idle[1], "start")
    with live.ws({"id": idle[1]}, role="observer") as ws:
        recv(ws, "hello")
        recv(ws, "frame")
    done = live.wait_state(idle[1], "finished")
    assert done["ticks"] == round(done["duration"] / done["dt"])
    kinds = [e["kind"] for e in live.events(idle[1])]
    assert kinds[:2] == ["created", "start"] and kinds[-1] == "finish", kinds
    # The trial the observer left is evicted in its turn; the started one is not.
    wait_until(lambda: not in_memory(live)[watched["id"]])
    assert live.trial(started["id"])["state"] in ("running", "finished")
    assert "Traceback" not in proc.output()


# -- in process: Trials on an event loop of the test's own ------------------------------------


class Clock:
    """registry's ``time`` (its monotonic clock set by the test) and ``asyncio`` (every
    sleep returns at once, recorded), so that eviction times are exact and instant."""

    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.now

    def time(self) -> float:
        return time.time()

    async def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        await asyncio.sleep(0)

    def __getattr__(self, name: str) -> Any:
        return getattr(asyncio, name)


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    c = Clock()
    monkeypatch.setattr(registry, "time", c)
    monkeypatch.setattr(registry, "asyncio", c)
    return c


async def spin(times: int = 30) -> None:
    for _ in range(times):
        await asyncio.sleep(0)


def in_loop(tmp_path: Path, body: Callable[[Trials, Recorder], Awaitable[None]]) -> Recorder:
    """Run ``body(trials, recorder)`` on a loop of its own; the recorder, reopened after."""

    async def run() -> None:
        recorder = Recorder(tmp_path / "hrn.db")
        trials = Trials(recorder, idle_evict=10.0)
        try:
            await body(trials, recorder)
        finally:
            await trials.shutdown()
            recorder.close()

    asyncio.run(run())
    return Recorder(tmp_path / "hrn.db")


async def create(trials: Trials, operator: str | None = None, **over: Any) -> LiveTrial:
    s = Scenario.parse(apply_overrides(FAST, over))
    return await trials.create(s, "fast", {"sim.duration": 4.0}, "ann", "A", operator, False)


def test_a_created_trial_is_stored_and_live(tmp_path: Path) -> None:
    ids: list[str] = []

    async def body(trials: Trials, recorder: Recorder) -> None:
        live = await create(trials, "proportional:gain=1.0")
        ids.append(live.id)
        assert trials.all_live() == [live] and trials.live(live.id) is live
        assert live.state == "created" and live.control == "model"
        assert len(live.id) == 12 and int(live.id, 16) >= 0
        rec = live.record
        assert len(rec.token) == len(rec.observer_token) == 32  # 24 random bytes each
        assert rec.token != rec.observer_token
        other = await create(trials)
        assert other.id != live.id and other.record.token != rec.token
        assert trials.live("nosuchtrial") is None

    stored = in_loop(tmp_path, body)
    try:
        rec = stored.trial(ids[0])
        assert rec is not None and rec.state == "created" and rec.n == 6
        assert (rec.scenario_name, rec.participant, rec.condition) == ("fast", "ann", "A")
        assert rec.operator == "proportional:gain=1.0" and rec.overrides == {"sim.duration": 4.0}
        assert rec.scenario == Scenario.parse(FAST).resolved().model_dump(mode="json")
        assert not rec.autostart
        (created,) = stored.events(ids[0])
        assert created["kind"] == "created" and created["t"] == 0.0
        assert {k: created[k] for k in ("scenario", "participant", "condition", "operator")} == {
            "scenario": "fast",
            "participant": "ann",
            "condition": "A",
            "operator": "proportional:gain=1.0",
        }
        assert created["overrides"] == {"sim.duration": 4.0}
    finally:
        stored.close()


def test_a_bad_operator_is_refused_before_anything_is_stored(tmp_path: Path) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        with pytest.raises(ScenarioError, match="gain"):
            await create(trials, "proportional:gain=-1")
        assert trials.all_live() == []

    stored = in_loop(tmp_path, body)
    try:
        assert stored.trials() == []
    finally:
        stored.close()


def test_a_trial_the_database_cannot_store_leaves_nothing_behind(tmp_path: Path) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        recorder.submit(lambda c: c.execute("PRAGMA query_only = ON"))  # writes now fail
        recorder.flush()
        with pytest.raises(Unavailable, match=r"cannot create a trial: storage: .*readonly"):
            await create(trials)
        assert trials.all_live() == []
        with pytest.raises(Unavailable) as info:  # failing already: refused before building
            await create(trials)
        assert str(info.value).startswith("cannot create a trial: storage: ")
        await spin()
        assert [t for t in asyncio.all_tasks() if t.get_name() == "broadcast"] == []
        recorder.submit(lambda c: c.execute("PRAGMA query_only = OFF"))
        recorder.flush()
        assert recorder.failure is None
        assert (await create(trials)).state == "created"

    stored = in_loop(tmp_path, body)
    try:
        assert len(stored.trials()) == 1
    finally:
        stored.close()


def test_an_earlier_bad_write_does_not_stop_a_creation(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        def bad(c: Any) -> None:
            raise ValueError("a bad job")

        recorder.submit(bad)
        with caplog.at_level(logging.ERROR, logger="server.registry"):
            live = await create(trials)
        assert trials.all_live() == [live]
        assert caplog.messages == [f"creating trial {live.id}: an earlier write failed"]

    stored = in_loop(tmp_path, body)
    try:
        assert len(stored.trials()) == 1
    finally:
        stored.close()


def test_an_idle_created_trial_is_evicted_after_exactly_its_time(
    tmp_path: Path, clock: Clock, caplog: pytest.LogCaptureFixture
) -> None:
    ids: list[str] = []

    async def body(trials: Trials, recorder: Recorder) -> None:
        live = await create(trials)
        closed: list[str] = []
        live.sim.plant.close = lambda: closed.append("plant")  # type: ignore[method-assign]
        await spin()  # the watch starts: idle since 0 s
        clock.now = 9.999
        await spin()
        assert trials.all_live() == [live]
        assert clock.sleeps and set(clock.sleeps) == {2.5}  # a quarter of HRN_IDLE_EVICT
        clock.now = 10.0
        with caplog.at_level(logging.INFO, logger="server.registry"):
            await spin()
        assert trials.all_live() == [] and closed == ["plant"]
        assert caplog.messages == [f"trial {live.id}: evicted from memory after 10 s unused"]
        assert live.broadcaster._task is None and live.finished_task is not None
        await spin()
        assert live.finished_task.cancelled()
        # Still created in the database: asked for, it is revived (a new live trial).
        again = trials.live(live.id)
        assert again is not None and again is not live and again.state == "created"
        assert trials.all_live() == [again] and trials.live(live.id) is again
        await asyncio.to_thread(again.stop)  # it records as any trial does
        ids.append(live.id)

    stored = in_loop(tmp_path, body)
    try:
        assert [e["kind"] for e in stored.events(ids[0])][-2:] == ["stop", "finish"]
    finally:
        stored.close()


@pytest.mark.parametrize("busy", ["client", "participant", "connecting"])
def test_a_created_trial_in_use_stays(tmp_path: Path, clock: Clock, busy: str) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        live = await create(trials)
        await spin()  # the watch starts: idle since 0 s
        client = Client("participant" if busy == "participant" else "observer", nothing, nothing)
        if busy == "client":
            live.broadcaster.add(client)
        elif busy == "participant":
            live.seat.client = client
        else:
            live.connecting = True
        clock.now = 50.0
        await spin()
        assert trials.all_live() == [live]
        # In use until 50 s: idle from then on, evicted 10 s later.
        live.broadcaster.discard(client)
        live.seat.client = None
        live.connecting = False
        clock.now = 59.9
        await spin()
        assert trials.all_live() == [live]
        clock.now = 60.0
        await spin()
        assert trials.all_live() == []

    in_loop(tmp_path, body).close()


def test_a_started_trial_is_never_evicted(tmp_path: Path, clock: Clock) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        live = await create(trials, "proportional:gain=1.0")
        live.start()
        await spin()
        watchers = len(trials._idle_watch)
        clock.now = 1000.0
        await spin()
        assert trials.all_live() == [live] and watchers == 0  # its watch ended at the start
        live.pause()

    in_loop(tmp_path, body).close()


@pytest.mark.parametrize(("evict", "period"), [(0.04, 0.02), (0.2, 0.05), (100.0, 5.0)])
def test_the_idle_watch_looks_four_times_per_eviction_time(
    tmp_path: Path, clock: Clock, evict: float, period: float
) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        trials.idle_evict = evict
        await create(trials)
        await spin(5)
        assert clock.sleeps and set(clock.sleeps) == {period}

    in_loop(tmp_path, body).close()


def test_an_ended_trial_leaves_memory_once_its_end_is_stored(tmp_path: Path, clock: Clock) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        live = await create(trials)
        await asyncio.to_thread(live.stop)
        await asyncio.wait_for(live.finished.wait(), 10)
        await spin()
        assert 0.5 in clock.sleeps  # the last messages go out first
        assert trials.all_live() == [] and live.broadcaster._task is None
        assert trials.live(live.id) is None  # finished: nothing to revive

    in_loop(tmp_path, body).close()


def test_an_ended_trial_stays_in_memory_while_the_storage_fails(
    tmp_path: Path, clock: Clock, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        failing = ["storage: test"]
        monkeypatch.setattr(Recorder, "failure", property(lambda self: failing[0]))
        live = await create(trials)
        live.finished.set()
        await spin()
        assert trials.all_live() == [live] and RETRY_SECONDS in clock.sleeps
        failing[0] = None  # type: ignore[call-overload]
        await spin()
        assert trials.all_live() == []

    in_loop(tmp_path, body).close()


def test_a_storage_failure_interrupts_every_trial_that_runs(tmp_path: Path) -> None:
    views: dict[str, str] = {}

    async def body(trials: Trials, recorder: Recorder) -> None:
        running = await create(trials, "proportional:gain=1.0", **{"sim.duration": 60.0})
        paused = await create(trials, "proportional:gain=1.0", **{"sim.duration": 60.0})
        idle = await create(trials)
        running.start()
        paused.start()
        paused.pause()
        views.update(running=running.id, paused=paused.id, idle=idle.id)
        # The writer thread's callbacks: a recovery, then a failure.
        await asyncio.to_thread(trials._storage_changed, None)
        await spin()
        assert running.state == "running"
        await asyncio.to_thread(trials._storage_changed, "storage: disk on fire")
        await asyncio.wait_for(running.finished.wait(), 10)
        await asyncio.wait_for(paused.finished.wait(), 10)
        assert (running.state, paused.state, idle.state) == (
            "interrupted",
            "interrupted",
            "created",
        )

    stored = in_loop(tmp_path, body)
    try:
        for which in ("running", "paused"):
            last = stored.events(views[which])[-1]
            assert last["kind"] == "interrupted" and last["reason"] == "storage: disk on fire"
            rec = stored.trial(views[which])
            assert rec is not None and rec.state == "interrupted"
    finally:
        stored.close()


def test_a_registry_made_outside_a_loop_ignores_storage_news(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "hrn.db")
    try:
        trials = Trials(recorder, idle_evict=1.0)
        trials._storage_changed("storage: x")  # no loop to tell: nothing happens
        trials.halt_robots_threadsafe()
        assert trials.idle_evict == 1.0
    finally:
        recorder.close()


def test_news_after_the_loop_has_closed_is_ignored(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "hrn.db")
    try:

        async def make() -> Trials:
            return Trials(recorder, idle_evict=1.0)

        trials = asyncio.run(make())  # its loop is closed when this returns
        trials._storage_changed("storage: x")
        trials.halt_robots_threadsafe()
    finally:
        recorder.close()


def test_the_idle_time_defaults_to_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HRN_IDLE_EVICT", "7.5")
    recorder = Recorder(tmp_path / "hrn.db")
    try:
        assert Trials(recorder).idle_evict == 7.5
        assert Trials(recorder, idle_evict=0.0).idle_evict == 0.0
    finally:
        recorder.close()


def test_a_stored_trial_whose_scenario_no_longer_parses_names_it(tmp_path: Path) -> None:
    async def body(trials: Trials, recorder: Recorder) -> None:
        live = await create(trials)
        bad = {**live.record.scenario, "sim": {**live.record.scenario["sim"], "dt": -1.0}}
        recorder.update_trial(live.id, scenario=bad)
        recorder.flush()
        trials._live.clear()
        with pytest.raises(ScenarioError, match=f"trial {live.id}"):
            trials.live(live.id)

    in_loop(tmp_path, body).close()


def test_a_shutdown_zeroes_robots_first_then_interrupts_and_closes(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    views: dict[str, str] = {}
    closes: dict[str, tuple[int, str]] = {}

    def closer(name: str) -> Callable[[int, str], Awaitable[None]]:
        async def close(code: int, reason: str) -> None:
            closes[name] = (code, reason)

        return close

    async def body(trials: Trials, recorder: Recorder) -> None:
        table = {"kind": "rosbridge", "mode": "closed", "url": "ws://127.0.0.1:9"}
        sim = await create(trials, "proportional:gain=1.0", **{"sim.duration": 60.0})
        robots = await create(trials, **{"driver": table})
        other = await create(trials, **{"driver": table})
        # On robots, as if started (the runner is not: nothing connects in this test).
        robots.state = "running"
        sim.start()
        idle = await create(trials)
        pumps = []
        for name, live in (("sim", sim), ("idle", idle)):
            client = Client("observer", nothing, closer(name))
            live.broadcaster.add(client)
            pumps.append(asyncio.create_task(client.pump()))
        views.update(robots=robots.id, sim=sim.id)
        with caplog.at_level(logging.WARNING, logger="server.registry"):
            trials.halt_robots_threadsafe("test: halt")
            await spin()
        assert robots.closing and not sim.closing
        assert (robots.state, robots.pause_reason, robots.paused_by) == (
            "paused",
            "test: halt",
            "server",
        )
        assert caplog.messages == [f"trial {robots.id}: robots zeroed, trial paused: test: halt"]
        trials.halt_robots()  # paused already: stays as it is
        assert robots.pause_reason == "test: halt"
        other.state = "running"
        trials.halt_robots_threadsafe()
        await spin()
        assert other.pause_reason == "the server is shutting down"
        other.state = "paused"
        other.pause_reason = None
        trials.halt_robots()
        assert other.pause_reason is None
        await trials.shutdown()
        await asyncio.wait_for(asyncio.gather(*pumps), 10)
        assert sim.state == "interrupted" and sim.broadcaster._task is None
        assert robots.broadcaster._task is None and idle.broadcaster._task is None
        # The interrupted trial's clients hear why it ended; every other client, the shutdown.
        assert closes == {
            "sim": (1000, "trial interrupted"),
            "idle": (1001, "server shutting down"),
        }

    stored = in_loop(tmp_path, body)
    try:
        last = stored.events(views["sim"])[-1]
        assert last["kind"] == "interrupted" and last["reason"] == "the server shut down"
        # Left paused (nothing ran): the reopened database marks it interrupted after.
        kinds = [(e["kind"], e.get("by")) for e in stored.events(views["robots"])]
        assert kinds[1:3] == [("pause", "server"), ("interrupted", None)], kinds
    finally:
        stored.close()
