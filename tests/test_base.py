"""The driver base (server.drivers.base), in process: a driver whose link is a method call
and whose clock is a fake one (tests/peers/clocked.py), so that pose ages, the dead-man and
the health events are exact and nothing waits. tests/test_drivers.py runs the base with a
real I/O thread (MemoryDriver) and with each protocol's peer."""

from __future__ import annotations

import functools
import logging
import math
import threading
from typing import Any

import numpy as np
import pytest

from server.drivers.base import Backoff, Driver, DriverError
from tests.peers.clocked import ClockRobots, FakeTime

ETA = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
V = np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0]])


def robots(**kw: Any) -> tuple[ClockRobots, FakeTime]:
    clock = FakeTime(100.0)
    kw.setdefault("max_accel", 1e6)
    return ClockRobots(ETA, clock, **kw), clock


class Bare(Driver):
    kind = "bare"

    def _release(self) -> None:
        pass


class Silent(Driver):
    """Two robots that need no poses, on a link that takes every command at once unless
    ``take`` is False (then nothing it queues leaves)."""

    kind = "silent"

    def __init__(self, **kw: Any) -> None:
        self.take = True
        super().__init__(2, require_poses=False, **kw)
        self.released = 0

    def _wake(self) -> None:
        if self.take:
            self._mark_sent(self._cmd_seq)

    def _release(self) -> None:
        self.released += 1


# -- Backoff -----------------------------------------------------------------------------------


def test_backoff_doubles_up_to_its_top_and_starts_again_after_a_reset() -> None:
    b = Backoff()
    assert [b.next() for _ in range(8)] == [0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 2.0, 2.0]
    b.reset()
    assert b.next() == 0.05
    custom = Backoff(1.0, 3.0, 5.0)
    assert [custom.next() for _ in range(3)] == [1.0, 3.0, 5.0]


# -- construction ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("count", "kw", "message"),
    [
        (0, {}, "count must be >= 1 robot, got 0"),
        (1, {"pose_timeout": 0.0}, "pose_timeout must be > 0 (s), got 0.0"),
        (1, {"command_timeout": -1.0}, "command_timeout must be > 0 (s), got -1.0"),
        (1, {"command_timeout": 0.0}, "command_timeout must be > 0 (s), got 0.0"),
        (1, {"pose_timeout": math.nan}, "pose_timeout must be > 0 (s), got nan"),
    ],
)
def test_bad_settings_are_refused_naming_them(count: int, kw: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as err:
        Bare(count, **kw)
    assert str(err.value) == message


def test_settings_are_kept_as_given() -> None:
    d, _ = robots(pose_timeout=0.3, command_timeout=0.7, max_speed=0.4, require_poses=False)
    assert (d.count, d.pose_timeout, d.command_timeout, d.require_poses) == (3, 0.3, 0.7, False)
    assert d.filter.max_speed == 0.4 and d.keepalive == 0.1
    c = ClockRobots(ETA, FakeTime(), n_obstacles=2).contacts()
    assert c.robot_events.shape == (3,) and c.obstacle_events.shape == (2,)
    assert not c.robot_events.any()


def test_a_driver_senses_no_obstacle_unless_told_how_many_there_are() -> None:
    with Silent() as d:
        assert d.contacts().obstacle_events.shape == (0,)
        h = d.health()
        assert h.link is False and h.as_dict()["link"] is False


def test_poses_start_at_zero_or_at_the_initial_positions() -> None:
    with Silent() as d:
        assert d.poses().tolist() == [[0.0, 0.0], [0.0, 0.0]]
        assert d.headings().tolist() == [0.0, 0.0]
    with Silent(initial=np.array([1, 2, 3, 4])) as d:  # whole numbers, flat: (n, 2) floats
        assert d.poses().tolist() == [[1.0, 2.0], [3.0, 4.0]]
        assert d.poses().dtype == np.float64


# -- poses and health --------------------------------------------------------------------------


def test_stored_poses_are_what_poses_and_step_return() -> None:
    d, _ = robots()
    d._store_pose(1, 2.5, 1.5, 0.25)
    assert d.poses()[1].tolist() == [2.5, 1.5] and d.headings()[1] == 0.25
    # A pose without a heading, or with a non-finite one, keeps the last heading.
    d._store_pose(1, 2.0, 1.0, None)
    d._store_pose(1, 2.0, 1.0, math.nan)
    assert d.headings()[1] == 0.25 and d.poses()[1].tolist() == [2.0, 1.0]
    out = d.step(np.zeros((3, 2)), 0.01)
    assert out.tolist() == [[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]]
    assert d.step(np.zeros((3, 2)), 0.01) is out  # reused by the next call


@pytest.mark.parametrize(
    ("index", "x", "y"), [(-1, 0.0, 0.0), (3, 0.0, 0.0), (0, math.nan, 0.0), (0, 0.0, math.inf)]
)
def test_a_pose_for_no_robot_or_not_finite_is_ignored(index: int, x: float, y: float) -> None:
    d, clock = robots()
    before = d.poses()
    clock.now += 0.5  # every pose is now stale
    d._store_pose(index, x, y, 0.0)
    assert d.poses().tolist() == before.tolist()
    assert not d.health().ok


def test_pose_ages_name_the_stalest_robot() -> None:
    d, clock = robots(pose_timeout=0.25)
    clock.now = 100.125
    d._store_pose(0, 1.0, 1.0, 0.0)
    d._store_pose(2, 3.0, 1.0, 0.0)
    clock.now = 100.25  # robot 2's pose is exactly 0.25 s old: still fresh
    h = d.health()
    assert h.ok and h.reason == "" and h.link
    assert h.pose_age == (0.125, 0.25, 0.125)
    clock.now = 100.375
    h = d.health()
    assert not h.ok and h.reason == "pose from robot 2 is 0.38 s old (limit 0.25 s)"


def test_a_driver_that_needs_no_poses_is_healthy_without_them() -> None:
    with Silent() as d:
        d._link_up("x")
        h = d.health()
        assert h.ok and h.pose_age == (math.inf, math.inf)
        assert h.as_dict()["pose_age"] == [None, None]


def test_without_a_link_the_reason_is_the_link_whatever_the_poses() -> None:
    d, _ = robots()
    d._link_down("cable pulled")
    h = d.health()
    assert (h.ok, h.link, h.reason) == (False, False, "link lost: cable pulled")


# -- events ------------------------------------------------------------------------------------


def test_health_changes_are_events_once_each(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeTime(100.0)
    with caplog.at_level(logging.INFO, logger="server.drivers.base"):
        d = ClockRobots(ETA, clock, publish=False)
        assert [e.kind for e in d.events()] == ["link-restored"]
        d.health()
        d.health()  # the same reason again: no second event
        for i in range(3):
            d._store_pose(i, 1.0, 1.0, 0.0)
        d.health()
        clock.now += 0.5
        d.health()
        clock.now += 0.25  # the same robot, older: the same reason, no new event
        d.health()
        d._store_pose(0, 1.0, 1.0, 0.0)
        d._store_pose(1, 1.0, 1.0, 0.0)
        d.health()  # now robot 3 is the stalest: a new reason
        for i in range(3):
            d._store_pose(i, 1.0, 1.0, 0.0)
        d.health()
    events = [(e.kind, e.message) for e in d.events()]
    assert events == [
        ("unhealthy", "robots stopped: no pose yet from robot 1"),
        ("healthy", "clocked driver healthy"),
        ("unhealthy", "robots stopped: pose from robot 1 is 0.50 s old (limit 0.2 s)"),
        ("unhealthy", "robots stopped: pose from robot 3 is 0.75 s old (limit 0.2 s)"),
        ("healthy", "clocked driver healthy again"),
    ]
    assert d.events() == []  # each event is read once
    levels = [(r.levelname, r.getMessage()) for r in caplog.records if "stopped" in r.getMessage()]
    assert levels[0] == ("INFO", "clocked driver: robots stopped: no pose yet from robot 1")
    assert levels[1][0] == "WARNING"  # after it was healthy: an alarm


def test_a_driver_healthy_from_the_start_reports_no_health_change() -> None:
    d, _ = robots()
    assert d.health().ok
    assert [e.kind for e in d.events()] == ["link-restored"]


def test_the_event_log_keeps_the_newest_thousand_events() -> None:
    d, _ = robots()
    d.events()
    for k in range(1200):
        d._event("error", f"event {k}")
    events = d.events()
    assert len(events) == 1000
    assert (events[0].message, events[-1].message) == ("event 200", "event 1199")


def test_events_carry_the_clock_time() -> None:
    d, clock = robots()
    d.events()
    clock.now = 123.5
    d._link_down("gone")
    (e,) = d.events()
    assert (e.t, e.kind, e.message) == (123.5, "link-lost", "clocked link lost: gone")


def test_a_link_lost_is_one_event_and_a_link_restored_another(
    caplog: pytest.LogCaptureFixture,
) -> None:
    d, _ = robots()
    d.events()
    with caplog.at_level(logging.DEBUG, logger="server.drivers.base"):
        d._link_down("timed out")
        d._link_down("connection refused")  # still down: logged, not an event
        d._link_down("connection refused")  # the same again: not even logged
        d._link_down("connection reset")
        d._link_up("again")
        d._link_up("again")  # already up: nothing
    assert [(e.kind, e.message) for e in d.events()] == [
        ("link-lost", "clocked link lost: timed out"),
        ("link-restored", "clocked link up: again"),
    ]
    logged = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert logged == [
        ("WARNING", "clocked driver: link lost: timed out"),
        ("DEBUG", "clocked driver: still down: connection refused"),
        ("DEBUG", "clocked driver: still down: connection reset"),
        ("INFO", "clocked driver: link up: again"),
    ]


# -- commands ----------------------------------------------------------------------------------


def test_a_step_sends_the_limited_command() -> None:
    d, _ = robots(max_speed=0.05)
    d.step(V, 0.01)
    np.testing.assert_allclose(d.received[-1], V / 2)
    assert d.tick_health.ok


def test_before_any_command_the_tick_health_says_so() -> None:
    d, _ = robots()
    h = d.tick_health
    assert (h.ok, h.reason, h.link) == (False, "no command sent yet", False)


def test_an_unhealthy_driver_sends_zero_and_starts_again_from_rest() -> None:
    d, clock = robots(max_accel=1.0)  # 0.01 m/s per 10 ms tick
    for _ in range(20):
        d.step(V, 0.01)
    np.testing.assert_allclose(d.received[-1], V)
    clock.now += 0.5
    sent = d.send(d.limit(V, 0.01))
    assert not sent.any() and not d.received[-1].any()
    assert d.tick_health.reason.startswith("pose from robot 1 is 0.50 s old")
    d._publish()
    d.step(V, 0.01)  # from rest again: one tick of acceleration
    np.testing.assert_allclose(np.abs(d.received[-1]).max(), 0.01)


def test_a_bad_command_zeroes_the_robots_and_raises() -> None:
    d, _ = robots()
    d.step(V, 0.01)
    with pytest.raises(ValueError, match="finite"):
        d.step(np.full((3, 2), math.nan), 0.01)
    assert not d.received[-1].any()
    with pytest.raises(ValueError, match=r"shape \(3, 2\)"):
        d.send(np.zeros((2, 2)))


def test_the_dead_man_zeroes_a_command_that_is_not_renewed(
    caplog: pytest.LogCaptureFixture,
) -> None:
    d, clock = robots(command_timeout=0.5, max_accel=1.0)
    for _ in range(20):
        d.step(V, 0.01)
    d.events()
    clock.now += 0.5  # exactly the timeout: not yet
    d._publish()
    seq, cmd = d._take_command()
    np.testing.assert_allclose(cmd, V)
    clock.now += 0.25
    d._publish()
    with caplog.at_level(logging.WARNING, logger="server.drivers.base"):
        seq2, cmd = d._take_command()
    assert seq2 == seq and not cmd.any()
    assert [(e.kind, e.message) for e in d.events()] == [
        ("dead-man", "no command for 0.75 s: robots zeroed (dead-man)")
    ]
    assert caplog.records[-1].getMessage() == (
        "clocked driver: no command for 0.75 s: robots zeroed (dead-man)"
    )
    # Zeroed for good: the next read says zero without a second event.
    assert not d._take_command()[1].any() and d.events() == []
    # The next command starts from rest (the filter was reset).
    d.step(V, 0.01)
    np.testing.assert_allclose(np.abs(d.received[-1]).max(), 0.01)


def test_a_repeated_command_turns_to_zero_when_the_poses_go_stale() -> None:
    d, clock = robots()
    d.step(V, 0.01)
    clock.now += 0.3
    assert not d._take_command()[1].any()  # no new tick: the I/O side zeroes it itself
    d._publish()
    np.testing.assert_allclose(d._take_command()[1], V)


def test_a_lost_link_zeroes_the_slot_so_a_reconnection_starts_from_rest() -> None:
    d, _ = robots(max_accel=1.0)
    for _ in range(20):
        d.step(V, 0.01)
    d._link_down("gone")
    assert not d._take_command()[1].any()
    d._link_up("back")
    _, cmd = d._take_command()  # before the next tick: zero, not what was sent before
    assert cmd.tolist() == [[0.0, 0.0]] * 3
    d.step(V, 0.01)
    np.testing.assert_allclose(np.abs(d.received[-1]).max(), 0.01)


def test_halt_queues_zero_and_forgets_the_filter() -> None:
    d, _ = robots()
    d.step(V, 0.01)
    d.halt()
    assert not d.received[-1].any() and not d.filter.last.any()


# -- flush, wait_ready, close ------------------------------------------------------------------


def test_flush_says_whether_the_command_left() -> None:
    d, _ = robots()
    d.step(V, 0.01)
    assert d.flush(0.0)
    with Silent() as s:
        s._link_up("up")
        s.take = False
        s.send(np.zeros((2, 2)))
        assert not s.flush(0.02)  # nothing takes it: False after the timeout
        s._link_down("gone")
        # The link is down: False at once, though the command is marked sent a moment later.
        late = threading.Timer(0.3, s._mark_sent, args=(s._cmd_seq,))
        late.start()
        assert not s.flush(1.0)
        late.join()
        s.take = True


def test_wait_ready_waits_for_the_robots_to_turn_healthy() -> None:
    with Silent() as s:
        later = threading.Timer(0.05, s._link_up, args=("late",))
        later.start()
        h = s.wait_ready(1.0)
        later.join()
        assert h.ok


def test_wait_ready_returns_the_health_healthy_or_not() -> None:
    d, _ = robots()
    assert d.wait_ready(0.0).ok
    with Silent() as s:
        h = s.wait_ready(0.02)
        assert not h.ok and h.reason == "link lost: not connected yet"


def test_close_zeroes_releases_once_and_refuses_more() -> None:
    d, _ = robots()
    d.step(V, 0.01)
    with d:
        pass
    d.close()
    assert not d.received[-1].any() and d.released == 1
    with pytest.raises(DriverError, match=r"^clocked driver is closed: it sends nothing more$"):
        d.send(np.zeros((3, 2)))
    with pytest.raises(DriverError):
        d.step(V, 0.01)


def test_close_stops_and_joins_the_io_threads() -> None:
    ended = threading.Event()
    with Silent() as s:
        s._link_up("up")

        def loop() -> None:
            while not s._sleep(0.005):
                pass
            ended.set()

        s._start(loop)
        assert s._threads[0].name == "silent-driver-loop" and s._threads[0].daemon
    assert ended.is_set() and not s._threads[0].is_alive() and s.released == 1


def test_a_thread_that_will_not_stop_is_logged_and_left(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from server.drivers import base

    monkeypatch.setattr(base, "JOIN_TIMEOUT", 0.05)
    release = threading.Event()
    s = Silent()
    s._start(functools.partial(release.wait, 1.0))  # ignores the stop: no __name__ either
    assert s._threads[0].name == "silent-driver-io"
    with caplog.at_level(logging.ERROR, logger="server.drivers.base"):
        s.close()
    release.set()
    s._threads[0].join(2.0)
    assert [r.getMessage() for r in caplog.records] == [
        "silent driver: I/O thread silent-driver-io did not stop"
    ]
    assert s.released == 1


def test_sleep_says_whether_the_driver_is_stopping() -> None:
    with Silent() as s:
        assert s._sleep(0.001) is False
    assert s._sleep(5.0) is True  # closed: at once


def test_an_io_thread_that_fails_takes_the_link_down_and_says_why(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with Silent() as s:
        s._link_up("up")
        s.events()

        def broken() -> None:
            raise RuntimeError("boom")

        with caplog.at_level(logging.ERROR, logger="server.drivers.base"):
            s._start(broken)
            s._threads[0].join(2.0)
        assert [(e.kind, e.message) for e in s.events()] == [
            ("link-lost", "silent link lost: I/O thread failed: RuntimeError('boom')"),
            ("error", "silent driver I/O thread failed: RuntimeError('boom')"),
        ]
        h = s.health()
        assert not h.ok and h.reason == "link lost: I/O thread failed: RuntimeError('boom')"
        assert [r.getMessage() for r in caplog.records] == ["silent driver: I/O thread failed"]


def test_wait_command_returns_at_once_when_a_newer_command_is_there() -> None:
    with Silent() as s:
        s._link_up("up")
        s.take = False
        s.send(np.ones((2, 2)) * 0.01)
        seq, cmd = s._wait_command(5.0, -1)
        assert seq == 1 and cmd.tolist() == [[0.01, 0.01], [0.01, 0.01]]
        seq, _ = s._wait_command(0.01, seq)  # nothing newer: after the timeout, the same
        assert seq == 1
        s._mark_sent(seq)
        s._mark_sent(0)  # an older one changes nothing
        assert s.flush(0.0)
        s.take = True
