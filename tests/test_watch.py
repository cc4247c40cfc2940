"""The watch over a live trial's robots (server.drivers.watch), in process: a trial and a
robot session that only record what is asked of them, a fake clock for the resume's settle
time, and the watch loop run on an event loop of its own (no server, no real wait).
tests/test_robot_trials.py runs the same watch through real servers and peers."""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, cast

import pytest

from server.drivers import watch
from server.drivers.health import DriverEvent, Health
from server.drivers.session import DriverUnavailable, RobotSession, describe
from server.drivers.watch import (
    RobotWatch,
    claim,
    close_when_opened,
    connect,
    ready_event,
    robots_view,
)
from server.errors import Conflict
from server.scenario import Driver as DriverTable
from server.scenario import ScenarioError

OK = Health(ok=True, pose_age=(0.01,))
STALE = Health(ok=False, reason="pose from robot 1 is 0.41 s old (limit 0.2 s)")


class Recorder:
    def __init__(self) -> None:
        self.events: list[tuple[str, float, str, dict[str, Any]]] = []

    def event(self, trial: str, t: float, kind: str, data: dict[str, Any]) -> None:
        self.events.append((trial, t, kind, data))


@dataclass
class Trial:
    """What the watch sees of a live trial; pause and resume change its state."""

    id: str = "t1"
    state: str = "running"
    paused_by: str | None = None
    closing: bool = False
    t: float = 2.5
    n: int = 3
    driver: DriverTable | None = None
    robots: Any = None
    connecting: bool = False
    scenario: Any = None
    recorder: Recorder = field(default_factory=Recorder)
    finished: asyncio.Event = field(default_factory=asyncio.Event)
    loop: Any = None
    log: list[str] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)

    def pause(self, reason: str = "pause", by: str = "experimenter") -> None:
        self.log.append(f"pause {by}: {reason}")
        self.state, self.paused_by = "paused", by

    def resume(self, reason: str = "resume") -> None:
        self.log.append(f"resume: {reason}")
        self.state, self.paused_by = "running", None

    def status(self, reason: str) -> None:
        self.statuses.append(reason)


class Robots:
    """A robot session whose health follows a script, one entry per watch round; when the
    script ends the trial finishes."""

    description = "udp driver (commands to 127.0.0.1:9870, poses on 127.0.0.1:9871)"
    mode = "closed"
    startup = ("udp link up: bound",)

    def __init__(self, trial: Trial, script: list[Any], clock: list[float]) -> None:
        self.trial, self.script, self.clock = trial, list(script), clock
        self.pending: list[DriverEvent] = []
        self.closed = 0

    def health(self) -> Health:
        if not self.script:
            self.trial.finished.set()
            return OK
        self.clock[0] += 0.0625  # each round is 62.5 ms on the fake clock (exact in binary)
        entry = self.script.pop(0)
        return entry() if callable(entry) else entry

    def events(self) -> list[DriverEvent]:
        out, self.pending = self.pending, []
        return out

    def view(self) -> dict[str, Any]:
        return {"kind": "udp", "health": self.health().as_dict()}

    def close(self) -> None:
        self.closed += 1


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    now = [500.0]

    class FakeTime:
        @staticmethod
        def monotonic() -> float:
            return now[0]

        @staticmethod
        def time() -> float:
            return 1.7e9 + now[0]

    monkeypatch.setattr(watch, "time", FakeTime)
    monkeypatch.setattr(watch, "WATCH_PERIOD", 0.0)
    return now


def _watch(trial: Trial, script: list[Any], clock: list[float]) -> Robots:
    robots = Robots(trial, script, clock)
    w = RobotWatch(cast(watch.Watched, trial), cast(RobotSession, robots))

    async def run() -> None:
        trial.loop = asyncio.get_running_loop()
        await asyncio.wait_for(w._watch(), 5.0)

    asyncio.run(run())
    return robots


# -- the watch loop ---------------------------------------------------------------------------


def test_a_running_trial_pauses_when_its_robots_turn_unhealthy(clock: list[float]) -> None:
    trial = Trial()
    _watch(trial, [OK, STALE, STALE], clock)
    # Paused once, by the driver, with the reason; a paused trial is not paused again.
    assert trial.log == [f"pause driver: driver: {STALE.reason}"]
    assert trial.state == "paused" and trial.paused_by == "driver"


@pytest.fixture
def settle(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(watch, "RESUME_SETTLE", 0.125)  # two rounds of the fake clock


def test_a_trial_the_driver_paused_resumes_after_the_settle_time(
    clock: list[float], settle: None
) -> None:
    trial = Trial(state="paused", paused_by="driver")
    # Healthy for one round (62.5 ms), stale again, then healthy for three rounds: resumed
    # when it has been healthy for RESUME_SETTLE, not before.
    when: list[float] = []

    def seen() -> Health:
        when.append(clock[0])
        return OK

    _watch(trial, [OK, OK, STALE, OK, OK, OK, seen], clock)
    assert trial.log == ["resume: driver: healthy again"]
    assert trial.state == "running"


def test_the_settle_time_is_counted_from_when_the_robots_turned_healthy(
    clock: list[float], settle: None
) -> None:
    trial = Trial(state="paused", paused_by="driver")
    _watch(trial, [OK, OK], clock)  # healthy for one round only
    assert trial.log == [] and trial.state == "paused"
    trial2 = Trial(state="paused", paused_by="driver")
    _watch(trial2, [OK, OK, OK], clock)  # RESUME_SETTLE exactly: resumed
    assert trial2.log == ["resume: driver: healthy again"]


def test_a_trial_paused_again_after_its_resume_resumes_again(
    clock: list[float], settle: None
) -> None:
    trial = Trial(state="paused", paused_by="driver")

    def paused_by_the_tick() -> Health:  # the runner's own check, between two rounds
        trial.pause("driver: pose from robot 1 is old", by="driver")
        return OK

    _watch(trial, [OK, OK, OK, paused_by_the_tick, OK, OK, OK], clock)
    assert [line.split(":")[0] for line in trial.log] == ["resume", "pause driver", "resume"]


def test_a_trial_that_ran_meanwhile_starts_its_settle_afresh(
    clock: list[float], settle: None
) -> None:
    trial = Trial(state="paused", paused_by="driver")

    def resumed_by_hand() -> Health:
        trial.state, trial.paused_by = "running", None
        return OK

    def paused_by_the_tick() -> Health:
        trial.state, trial.paused_by = "paused", "driver"
        return OK

    _watch(trial, [OK, resumed_by_hand, paused_by_the_tick, OK, OK], clock)
    assert trial.log == ["resume: driver: healthy again"]


@pytest.mark.parametrize(
    ("paused_by", "closing"), [("experimenter", False), ("participant", False), ("driver", True)]
)
def test_a_pause_that_is_not_the_drivers_stays(
    clock: list[float], paused_by: str, closing: bool
) -> None:
    trial = Trial(state="paused", paused_by=paused_by, closing=closing)
    _watch(trial, [OK] * 6, clock)
    assert trial.log == [] and trial.state == "paused"


def test_a_running_trial_forgets_an_earlier_healthy_spell(clock: list[float]) -> None:
    trial = Trial(state="paused", paused_by="driver")
    robots = Robots(trial, [OK, OK], clock)
    w = RobotWatch(cast(watch.Watched, trial), cast(RobotSession, robots))

    async def run() -> None:
        trial.loop = asyncio.get_running_loop()
        task = asyncio.ensure_future(w._watch())
        while robots.script:
            await asyncio.sleep(0)
        # Healthy for 50 ms while paused; the experimenter resumes, then the driver pauses it.
        trial.state, trial.paused_by = "running", None
        robots.script = [OK]
        while robots.script:
            await asyncio.sleep(0)
        trial.state, trial.paused_by = "paused", "driver"
        robots.script = [OK, OK]  # 50, 100 ms since it paused: the settle starts afresh
        await asyncio.wait_for(task, 5.0)

    asyncio.run(run())
    assert trial.log == []


def test_an_error_while_watching_is_logged_and_the_watch_goes_on(
    clock: list[float], caplog: pytest.LogCaptureFixture
) -> None:
    trial = Trial()

    class Failing(Robots):
        def events(self) -> list[DriverEvent]:
            if len(self.script) == 2:
                raise OSError("link vanished")
            return []

    robots = Failing(trial, [OK, OK, STALE], clock)
    w = RobotWatch(cast(watch.Watched, trial), cast(RobotSession, robots))

    async def run() -> None:
        trial.loop = asyncio.get_running_loop()
        await asyncio.wait_for(w._watch(), 5.0)

    with caplog.at_level(logging.ERROR, logger="server.drivers.watch"):
        asyncio.run(run())
    assert [r.getMessage() for r in caplog.records] == ["trial t1: watching the robots failed"]
    assert trial.log == [f"pause driver: driver: {STALE.reason}"]


# -- events, checked pauses, start and stop ------------------------------------------------


def test_drain_records_logs_and_tells_the_console_each_event(
    clock: list[float], caplog: pytest.LogCaptureFixture
) -> None:
    trial = Trial()
    robots = Robots(trial, [], clock)
    robots.pending = [
        DriverEvent(499.5, "link-lost", "udp link lost: timed out"),
        DriverEvent(499.75, "link-restored", "udp link up: again"),
    ]
    later = [
        DriverEvent(499.875, "unhealthy", "robots stopped: no pose"),
        DriverEvent(500.0, "healthy", "udp driver healthy again"),
    ]
    w = RobotWatch(cast(watch.Watched, trial), cast(RobotSession, robots))
    with caplog.at_level(logging.INFO, logger="server.drivers.watch"):
        w.drain()
        w.drain()  # nothing new: nothing recorded
        n = len(trial.recorder.events)
        robots.pending = later
        w.drain()
    assert len(trial.recorder.events) == n + 2
    del trial.recorder.events[n:]
    assert trial.recorder.events == [
        (
            "t1",
            2.5,
            "driver",
            {
                "event": "link-lost",
                "message": "udp link lost: timed out",
                "at": pytest.approx(1.7e9 + 499.5, abs=1e-6),
            },
        ),
        (
            "t1",
            2.5,
            "driver",
            {
                "event": "link-restored",
                "message": "udp link up: again",
                "at": pytest.approx(1.7e9 + 499.75, abs=1e-6),
            },
        ),
    ]
    assert trial.statuses[:2] == ["driver: udp link lost: timed out", "driver: udp link up: again"]
    levels = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert levels == [
        ("WARNING", "trial t1: udp link lost: timed out"),
        ("INFO", "trial t1: udp link up: again"),
        ("WARNING", "trial t1: robots stopped: no pose"),
        ("INFO", "trial t1: udp driver healthy again"),
    ]


def test_driver_pause_pauses_only_a_running_trial(caplog: pytest.LogCaptureFixture) -> None:
    trial = Trial()
    w = RobotWatch(cast(watch.Watched, trial), cast(RobotSession, None))
    with caplog.at_level(logging.WARNING, logger="server.drivers.watch"):
        w.driver_pause("link lost: cable pulled")
    assert trial.log == ["pause driver: driver: link lost: cable pulled"]
    assert caplog.records[0].getMessage() == (
        "trial t1 paused at t = 2.50 s: link lost: cable pulled"
    )
    w.driver_pause("again")
    assert len(trial.log) == 1


def test_checked_pauses_the_trial_on_its_event_loop(clock: list[float]) -> None:
    trial = Trial()
    w = RobotWatch(cast(watch.Watched, trial), cast(RobotSession, Robots(trial, [], clock)))

    async def run() -> None:
        trial.loop = asyncio.get_running_loop()
        worker = threading.Thread(target=w.checked, args=("pose from robot 2 is old", 1.0))
        worker.start()
        worker.join()
        assert trial.log == []  # not from the runner's thread: on the loop, soon
        for _ in range(3):
            await asyncio.sleep(0)

    asyncio.run(run())
    assert trial.log == ["pause driver: driver: pose from robot 2 is old"]
    # With the loop closed, a late check does nothing (shutdown zeroes the robots).
    w.checked("late", 2.0)


def test_start_watches_once_and_stop_drains_and_cancels(clock: list[float]) -> None:
    trial = Trial()
    robots = Robots(trial, [OK] * 1000, clock)
    w = RobotWatch(cast(watch.Watched, trial), cast(RobotSession, robots))

    async def run() -> None:
        trial.loop = asyncio.get_running_loop()
        w.start()
        task = w._task
        w.start()
        assert w._task is task and task is not None
        assert task.get_name() == "robots-t1"
        await asyncio.sleep(0.001)
        robots.pending = [DriverEvent(500.0, "healthy", "udp driver healthy")]
        w.stop()
        assert trial.statuses == ["driver: udp driver healthy"]
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(run())
    assert 0 < len(robots.script) < 1000  # it ran, then stopped


# -- claim and connect ------------------------------------------------------------------------


UDP = DriverTable(kind="udp", send_port=7000, listen_port=0)


def test_claim_refuses_robots_a_live_trial_holds_naming_both() -> None:
    mine = Trial(id="new", state="created", driver=UDP)
    other = Trial(id="old", state="running", driver=UDP, robots=object())
    with pytest.raises(Conflict) as err:
        claim(mine, [mine, other])
    assert str(err.value) == (
        "cannot start trial new: trial old (running) drives the same robots "
        "(udp commands to 127.0.0.1:7000); stop it first"
    )
    connecting = Trial(id="old", state="created", driver=UDP, connecting=True)
    with pytest.raises(Conflict, match="trial old \\(created\\)"):
        claim(mine, [connecting])


@pytest.mark.parametrize(
    "other",
    [
        Trial(
            id="o",
            state="running",
            driver=DriverTable(kind="udp", send_port=7001, listen_port=0),
            robots=object(),
        ),
        Trial(id="o", state="running", driver=None, robots=object()),
        Trial(id="o", state="finished", driver=UDP, robots=object()),
        Trial(id="o", state="paused", driver=UDP, robots=None),
        Trial(id="o", state="created", driver=UDP),
    ],
    ids=["other-robots", "simulated", "finished", "not-connected", "created"],
)
def test_claim_lets_a_trial_start_beside_one_that_does_not_hold_its_robots(other: Trial) -> None:
    claim(Trial(id="new", state="created", driver=UDP), [other])


def test_claim_looks_past_trials_that_hold_nothing() -> None:
    idle = Trial(id="idle", state="created", driver=UDP)
    holder = Trial(id="old", state="running", driver=UDP, robots=object())
    with pytest.raises(Conflict, match="trial old"):
        claim(Trial(id="new", state="created", driver=UDP), [idle, holder])


def test_claim_compares_rosbridge_robots_topic_by_topic() -> None:
    bridge = DriverTable(kind="rosbridge", url="ws://10.0.0.2:9090")
    three = Trial(id="old", state="running", driver=bridge, robots=object(), n=3)
    with pytest.raises(Conflict, match=r"ws://10\.0\.0\.2:9090 /robot1/cmd_vel"):
        claim(Trial(id="new", state="created", driver=bridge, n=2), [three])
    other = DriverTable(kind="rosbridge", url="ws://10.0.0.2:9090", cmd_topic="/b{i}/cmd")
    claim(Trial(id="new", state="created", driver=other, n=2), [three])


def test_claim_counts_a_paused_trial_as_holding() -> None:
    paused = Trial(id="o", state="paused", driver=UDP, robots=object())
    with pytest.raises(Conflict):
        claim(Trial(id="new", state="created", driver=UDP), [paused])


class Opener:
    """Stands in for RobotSession.open: returns ``result`` or raises it."""

    def __init__(self, result: Any, gate: threading.Event | None = None) -> None:
        self.result, self.gate = result, gate
        self.calls: list[Any] = []

    def open(self, scenario: Any) -> Any:
        self.calls.append(scenario)
        if self.gate is not None:
            self.gate.wait(5.0)
        if isinstance(self.result, BaseException):
            raise self.result
        return self.result


@pytest.fixture
def opener(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[Opener]]:
    slot: list[Opener] = []

    class FakeSession:
        @staticmethod
        def open(scenario: Any) -> Any:
            return slot[0].open(scenario)

    monkeypatch.setattr(watch, "RobotSession", FakeSession)
    yield slot


def _starting(**kw: Any) -> Trial:
    return Trial(id="new", state="created", driver=UDP, scenario="the scenario", **kw)


def test_connect_opens_the_session_and_says_so(opener: list[Opener]) -> None:
    session = Robots(Trial(), [], [0.0])
    opener.append(Opener(session))
    trial = _starting()
    assert asyncio.run(connect(trial, UDP, [])) is session
    assert opener[0].calls == ["the scenario"]
    assert trial.statuses == [f"driver: connecting to the {describe(UDP)}"]
    assert trial.connecting is False


def test_connect_refuses_while_connecting_or_closing(opener: list[Opener]) -> None:
    with pytest.raises(Conflict, match=r"^cannot start trial new: it is connecting to its robots$"):
        asyncio.run(connect(_starting(connecting=True), UDP, []))
    with pytest.raises(Conflict, match=r"^cannot start trial new: the server is shutting down$"):
        asyncio.run(connect(_starting(closing=True), UDP, []))
    other = Trial(id="old", state="running", driver=UDP, robots=object())
    with pytest.raises(Conflict, match="drives the same robots"):
        asyncio.run(connect(_starting(), UDP, [other]))


@pytest.mark.parametrize(
    "error",
    [
        DriverUnavailable("udp driver (...): not ready after 5 s: no pose yet from robot 1"),
        ScenarioError("the robots' measured poses", []),
    ],
    ids=["unavailable", "bad-start"],
)
def test_a_failed_connection_is_recorded_and_told(
    opener: list[Opener], error: Exception, caplog: pytest.LogCaptureFixture
) -> None:
    opener.append(Opener(error))
    trial = _starting()
    with (
        caplog.at_level(logging.WARNING, logger="server.drivers.watch"),
        pytest.raises(type(error)),
    ):
        asyncio.run(connect(trial, UDP, []))
    assert [r.getMessage() for r in caplog.records] == [f"trial new: cannot start: {error}"]
    assert trial.recorder.events == [
        ("new", 0.0, "driver", {"event": "unavailable", "message": str(error)})
    ]
    assert trial.statuses[-1] == f"driver: {error}"
    assert trial.connecting is False


def test_a_trial_that_changed_while_connecting_closes_the_session(opener: list[Opener]) -> None:
    session = Robots(Trial(), [], [0.0])
    gate = threading.Event()
    opener.append(Opener(session, gate))
    trial = _starting()

    async def run() -> None:
        job = asyncio.ensure_future(connect(trial, UDP, []))
        await asyncio.sleep(0.01)
        assert trial.connecting
        trial.state = "stopped"
        gate.set()
        with pytest.raises(Conflict, match=r"^cannot start trial new: it is stopped$"):
            await job

    asyncio.run(run())
    assert session.closed == 1
    trial2 = _starting()
    opener[0] = Opener(session)

    async def closing() -> None:
        job = asyncio.ensure_future(connect(trial2, UDP, []))
        await asyncio.sleep(0)
        trial2.closing = True
        with pytest.raises(
            Conflict, match=r"^cannot start trial new: the server is shutting down$"
        ):
            await job

    asyncio.run(closing())
    assert session.closed == 2


def test_a_cancelled_connection_closes_what_it_opens_later(opener: list[Opener]) -> None:
    session = Robots(Trial(), [], [0.0])
    gate = threading.Event()
    opener.append(Opener(session, gate))
    trial = _starting()

    async def run() -> None:
        job = asyncio.ensure_future(connect(trial, UDP, []))
        await asyncio.sleep(0.01)
        job.cancel()
        with pytest.raises(asyncio.CancelledError):
            await job
        assert trial.connecting is False
        gate.set()
        for _ in range(200):
            if session.closed:
                break
            await asyncio.sleep(0.005)

    asyncio.run(run())
    assert session.closed == 1


def test_close_when_opened_leaves_a_failed_or_cancelled_attempt_alone() -> None:
    async def run() -> None:
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[Any] = loop.create_future()
        failed.set_exception(OSError("no"))
        close_when_opened(failed)
        cancelled: asyncio.Future[Any] = loop.create_future()
        cancelled.cancel()
        close_when_opened(cancelled)
        failed.exception()

    asyncio.run(run())


# -- what the API and the record show ---------------------------------------------------------


def test_ready_event_names_the_robots_and_their_start() -> None:
    robots = Robots(Trial(), [], [0.0])
    assert ready_event(cast(RobotSession, robots)) == {
        "event": "ready",
        "message": f"{Robots.description}: ready (closed mode)",
        "mode": "closed",
        "startup": ["udp link up: bound"],
    }


def test_robots_view_shows_health_only_while_the_trial_holds_the_robots() -> None:
    assert robots_view(None, None, "running") is None
    table = DriverTable(kind="udp", mode="closed")
    before = {"kind": "udp", "mode": "closed", "address": describe(table), "health": None}
    assert robots_view(table, None, "created") == before
    robots = Robots(Trial(), [OK], [0.0])
    for state in ("running", "paused"):
        robots.script = [OK]
        assert robots_view(table, cast(RobotSession, robots), state) == {
            "kind": "udp",
            "health": OK.as_dict(),
        }
    assert robots_view(table, cast(RobotSession, robots), "finished") == before
