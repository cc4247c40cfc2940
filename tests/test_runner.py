"""The real-time loop: deadlines, batches, pause, stop, changes between ticks."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

import server.runner as runner_module
from server.runner import BATCH_SECONDS, EndReason, Runner
from server.scenario import Scenario
from server.shown import ShownRing
from server.simulation import Simulation, columns
from tests.servers import FAST

FloatArray = np.ndarray


def make(
    ticks: int, dt: float = 0.01, stall: tuple[int, float] | None = None
) -> tuple[Runner, list[tuple[int, FloatArray]], list[EndReason], threading.Event]:
    """A runner of ``ticks`` ticks with u_h = (0.1, 0); ``stall`` = (k, s): the input of
    tick k takes s seconds more."""
    scen = Scenario.parse({**FAST, "sim": {**FAST["sim"], "dt": dt}})
    sim = Simulation(scen)
    batches: list[tuple[int, FloatArray]] = []
    ends: list[EndReason] = []
    done = threading.Event()
    calls = {"n": 0}

    def inp(t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
        assert abs(t - calls["n"] * dt) < 1e-12 and z.shape == (2,)
        if stall is not None and calls["n"] == stall[0]:
            time.sleep(stall[1])
        calls["n"] += 1
        return 0.1, 0.0, calls["n"], None

    def end(reason: EndReason) -> None:
        ends.append(reason)
        done.set()

    runner = Runner(sim, ticks, inp, lambda k0, rows: batches.append((k0, rows.copy())), end)
    return runner, batches, ends, done


def test_runs_in_real_time_to_the_end_in_batches() -> None:
    runner, batches, ends, done = make(ticks=60, dt=0.01, stall=(10, 0.03))
    t0 = time.monotonic()
    runner.start()
    assert done.wait(10)
    elapsed = time.monotonic() - t0
    assert ends == ["duration"]
    assert elapsed >= 0.55  # 60 ticks of 10 ms: not faster than real time (generous margin)
    rows = np.concatenate([r for _, r in batches])
    assert rows.shape == (60, len(columns(6)))
    assert np.allclose(rows[:, 0], np.arange(60) * 0.01)
    assert [k0 for k0, _ in batches] == [0, 25, 50]  # every BATCH_SECONDS, then the rest
    assert round(BATCH_SECONDS / 0.01) == 25
    assert np.all(rows[:, 3] == 0.1)
    assert runner.latest.k == 59 and runner.latest.seq == 60
    timing = runner.timing()
    assert timing.ticks == 60
    # Tick 10 took 30 ms more than its 10 ms: tick 11 started at least 20 ms late, however
    # fast the machine (lower bounds only), and that is an overrun (late by more than dt).
    assert timing.overruns >= 1
    assert timing.lateness_max >= 0.02
    # p99 of 60 ticks is the latest tick's bin, at its upper edge (the histogram ends at
    # LATENESS_BINS bins, the last one open)
    top = runner_module.LATENESS_BIN * runner_module.LATENESS_BINS
    assert min(timing.lateness_max, top) <= timing.lateness_p99
    assert timing.lateness_p99 <= min(timing.lateness_max + runner_module.LATENESS_BIN, top)


def test_pause_holds_the_trial_time_and_resume_goes_on() -> None:
    runner, batches, ends, done = make(ticks=10_000, dt=0.005)
    runner.start()
    time.sleep(0.1)
    t = runner.pause()
    k = runner.sim.k
    assert abs(t - k * 0.005) < 1e-12
    time.sleep(0.15)
    assert runner.sim.k == k  # no tick while paused
    assert runner.stepped == k and runner.t == t  # the trial time held, too
    runner.resume()
    until = time.monotonic() + 5.0  # a loaded machine may take a while to tick again
    while runner.sim.k == k and time.monotonic() < until:
        time.sleep(0.01)
    assert runner.sim.k > k
    runner.stop()
    assert done.wait(5) and ends == ["stop"]
    rows = np.concatenate([r for _, r in batches])
    assert len(rows) == runner.sim.k  # the partial batch was handed over too
    assert np.allclose(np.diff(rows[:, 0]), 0.005)  # contiguous in trial time across the pause


def test_an_estop_pauses_and_halts_in_one_step_between_two_ticks() -> None:
    runner, _, ends, done = make(ticks=10_000, dt=0.005)
    seen: list[tuple[int, bool]] = []
    plant = runner.sim.plant
    plant.halt = lambda: seen.append((runner.sim.k, runner.paused))  # type: ignore[method-assign]
    runner.start()
    time.sleep(0.1)
    t = runner.estop()
    k = runner.sim.k
    # Halted once, already paused, at the tick it returned: no tick between the two.
    assert seen == [(k, True)] and abs(t - k * 0.005) < 1e-12 and runner.paused
    time.sleep(0.05)
    assert runner.sim.k == k
    runner.stop()
    assert done.wait(5) and ends == ["stop"]


def test_stop_before_the_first_deadline_of_a_slow_tick() -> None:
    runner, _, ends, done = make(ticks=100, dt=1.0)
    runner.start()
    time.sleep(0.05)
    t0 = time.monotonic()
    runner.stop()  # wakes the 1 s wait at once
    assert done.wait(5) and time.monotonic() - t0 < 0.9
    assert ends == ["stop"]


def test_a_check_that_gives_a_reason_pauses_after_that_tick() -> None:
    scen = Scenario.parse(FAST)
    sim = Simulation(scen)
    paused: list[tuple[str, float, int]] = []
    seen = threading.Event()
    bad_from = {"k": 20}

    def check() -> str | None:
        return "link lost: cable pulled" if sim.k == bad_from["k"] else None

    def on_check(reason: str, t: float) -> None:
        paused.append((reason, t, sim.k))
        seen.set()

    ends: list[EndReason] = []
    runner = Runner(
        sim,
        1000,
        lambda t, z: (0.0, 0.0, -1, None),
        lambda k0, rows: None,
        ends.append,
        check=check,
        on_check=on_check,
    )
    runner.start()
    assert seen.wait(5)
    time.sleep(0.05)
    assert paused == [("link lost: cable pulled", 0.2, 20)]
    assert runner.paused and sim.k == 20  # no tick after the one the check refused
    bad_from["k"] = -1
    runner.resume()
    time.sleep(0.05)
    assert sim.k > 20
    runner.stop()
    assert ends == ["stop"]


def test_an_error_in_the_loop_ends_the_trial_with_the_rows_so_far() -> None:
    scen = Scenario.parse(FAST)
    sim = Simulation(scen)
    batches: list[FloatArray] = []
    ends: list[EndReason] = []
    done = threading.Event()

    def inp(t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
        if sim.k == 7:
            raise RuntimeError("operator model broke")
        return 0.1, 0.0, -1, None

    def end(reason: EndReason) -> None:
        ends.append(reason)
        done.set()

    runner = Runner(sim, 1000, inp, lambda k0, rows: batches.append(rows.copy()), end)
    runner.start()
    assert done.wait(5)
    assert ends == ["error"] and isinstance(runner.error, RuntimeError)
    assert "operator model broke" in str(runner.error)
    assert sum(len(b) for b in batches) == 7 and not runner.alive


def test_handoff_waits_only_for_a_due_tick_that_has_not_started(monkeypatch: Any) -> None:
    runner, _, _, _ = make(ticks=10)
    sleeps: list[float] = []
    started_after: dict[str, int] = {"sleeps": 1}

    def sleep(s: float) -> None:
        sleeps.append(s)
        if len(sleeps) >= started_after["sleeps"]:
            runner._due += runner.dt  # the runner took the tick

    monkeypatch.setattr(runner_module.time, "sleep", sleep)
    runner.handoff()  # not started: nothing is due
    assert sleeps == []
    runner._due = time.monotonic() + 60.0  # due later
    runner.handoff()
    assert sleeps == []
    runner._due = time.monotonic() - 5 * runner.dt  # far behind: a handoff would not help
    runner.handoff()
    assert sleeps == []
    started_after["sleeps"] = 3
    runner._due = time.monotonic()  # due now: sleep until it has started
    runner.handoff()
    assert len(sleeps) == 3


def test_handoff_from_another_thread_while_the_runner_runs() -> None:
    runner, batches, ends, done = make(ticks=30)
    runner.start()
    while not done.is_set():
        runner.handoff()  # returns: the tick starts, or it was not due
    assert ends == ["duration"] and sum(len(r) for _, r in batches) == 30
    runner.handoff()  # ended: nothing is due


# -- on a clock of our own: the deadlines, the lateness and the counts, exactly ---------------


class Clock:
    """``time.monotonic`` and ``time.sleep`` for the runner: time passes only when the
    runner waits (``Wake.wait``), sleeps, or a tick is made to take long (``cost``)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s


class Wake:
    """The runner's ``_wake`` on that clock: a timed wait passes its time at once (unless
    set); an untimed one (paused) waits for ``set`` in real time."""

    def __init__(self, clock: Clock, runner: Runner) -> None:
        self.clock, self.event, self.runner = clock, threading.Event(), runner
        self.dues: list[float] = []  # what handoff() saw as due, at each timed wait

    def set(self) -> None:
        self.event.set()

    def clear(self) -> None:
        self.event.clear()

    def wait(self, timeout: float | None = None) -> bool:
        if timeout is None:
            return self.event.wait(10)
        if self.event.is_set():
            return True
        self.dues.append(self.runner._due)
        self.clock.now += timeout
        return False


def clocked(
    monkeypatch: Any,
    ticks: int,
    dt: float = 0.01,
    cost: dict[int, float] | None = None,
    check: Any = None,
    on_check: Any = None,
    realtime: bool = False,
) -> tuple[Runner, Clock, list[tuple[int, FloatArray]], list[EndReason], threading.Event]:
    """A runner of FAST on a Clock; ``cost``: tick k takes that many seconds."""
    clock = Clock()
    monkeypatch.setattr(runner_module, "time", clock)
    sim = Simulation(Scenario.parse({**FAST, "sim": {**FAST["sim"], "dt": dt}}))
    batches: list[tuple[int, FloatArray]] = []
    ends: list[EndReason] = []
    done = threading.Event()
    costs = cost or {}
    seen: list[tuple[float, float, float, str, float]] = []

    def inp(t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
        # What the runner hands over: the tick's time and z now; and what a handoff from
        # another thread sees as due while the tick runs.
        seen.append((t, z[0], z[1], threading.current_thread().name, runner._due))
        clock.now += costs.get(sim.k, 0.0)
        return 0.1, -0.05, 100 + sim.k, None

    def end(reason: EndReason) -> None:
        ends.append(reason)
        done.set()

    runner = Runner(
        sim,
        ticks,
        inp,
        lambda k0, rows: batches.append((k0, rows.copy())),
        end,
        realtime=realtime,
        check=check,
        on_check=on_check,
    )
    runner._wake = Wake(clock, runner)  # type: ignore[assignment]
    runner.seen = seen  # type: ignore[attr-defined]
    return runner, clock, batches, ends, done


def test_ticks_on_time_are_never_late(monkeypatch: Any) -> None:
    runner, clock, batches, ends, done = clocked(monkeypatch, 60)
    assert runner.latest.k == 0 and runner.latest.seq == -1 and not runner.started
    first = runner.sim.sample().row
    np.testing.assert_array_equal(runner.latest.row, first)  # a frame before the start
    assert runner.paused is True and runner.error is None and not runner.alive
    t0 = clock.now
    runner.start()
    assert done.wait(10) and ends == ["duration"]
    assert clock.now - t0 == pytest.approx(59 * 0.01)  # tick k starts at start + k dt
    timing = runner.timing()
    assert timing.as_dict() == {
        "ticks": 60,
        "overruns": 0,
        "resyncs": 0,
        "lateness_p50": runner_module.LATENESS_BIN,  # the upper edge of the first bin
        "lateness_p99": runner_module.LATENESS_BIN,
        "lateness_max": 0.0,
        "priority": "normal",
        "stale_share": 0.0,  # no human drove: nothing counted
        "human_ticks": 0,
    }
    assert [k0 for k0, _ in batches] == [0, 25, 50] and [len(r) for _, r in batches] == [25, 25, 10]
    rows = np.concatenate([r for _, r in batches])
    np.testing.assert_allclose(rows[:, 0], np.arange(60) * 0.01, atol=1e-12)
    assert np.all(rows[:, 3:5] == (0.1, -0.05))
    assert runner.latest.k == 59 and runner.latest.seq == 159
    np.testing.assert_array_equal(runner.latest.row, rows[-1])
    assert runner.t == pytest.approx(0.6) and not runner.alive and runner.started
    seen = runner.seen  # type: ignore[attr-defined]
    assert [k for k in range(60) if seen[k][0] != pytest.approx(k * 0.01, abs=1e-12)] == []
    np.testing.assert_array_equal([s[1:3] for s in seen], rows[:, 1:3])  # z of each tick
    assert {s[3] for s in seen} == {"hrn-runner"}
    # While tick k runs, the next one is due; while it waits, the one it waits for.
    np.testing.assert_allclose([s[4] - t0 for s in seen], np.arange(1, 61) * 0.01, atol=1e-9)
    dues = runner._wake.dues  # type: ignore[attr-defined]
    np.testing.assert_allclose(np.array(dues) - t0, np.arange(1, 60) * 0.01, atol=1e-9)


def test_the_stale_share_counts_the_ticks_a_human_drove(monkeypatch: Any) -> None:
    # 100 ticks: 20 with no human (None), 80 a human drove, of which 8 stale.
    runner, _, _, ends, done = clocked(monkeypatch, 100)

    def inp(t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
        k = runner.sim.k
        if k < 20:
            return 0.0, 0.0, -1, None
        return (0.0, 0.0, k, True) if k % 10 == 0 else (0.1, 0.0, k, False)

    runner._input = inp
    runner.start()
    assert done.wait(10) and ends == ["duration"]
    timing = runner.timing()
    assert (runner.human_ticks, runner.stale_ticks) == (80, 8)
    assert (timing.human_ticks, timing.stale_share) == (80, 0.1)
    assert timing.as_dict()["stale_share"] == 0.1 and timing.as_dict()["human_ticks"] == 80


def test_a_slow_tick_makes_the_next_ones_late_and_they_catch_up(monkeypatch: Any) -> None:
    # Tick 10 takes 35.3 ms of a 10 ms period: ticks 11, 12, 13 start 25.3, 15.3 and 5.3 ms
    # late (no wait between them), tick 14 is on time again. Late by more than dt: overrun.
    runner, clock, batches, ends, done = clocked(monkeypatch, 100, cost={10: 0.0353})
    t0 = clock.now
    runner.start()
    assert done.wait(10) and ends == ["duration"]
    timing = runner.timing()
    assert (timing.ticks, timing.overruns, timing.resyncs) == (100, 2, 0)
    assert timing.lateness_max == pytest.approx(0.0253, abs=1e-9)
    bin_ = runner_module.LATENESS_BIN
    assert timing.lateness_p50 == bin_
    # 97 ticks on time, then the 5.3 ms one (98 of 100), then the 15.3 ms one (99 of 100).
    assert timing.lateness_p99 == pytest.approx(1531 * bin_)
    assert clock.now - t0 == pytest.approx(99 * 0.01)  # caught up: it ends on time
    assert sum(len(r) for _, r in batches) == 100


def test_a_stall_past_resync_restarts_the_deadlines(monkeypatch: Any) -> None:
    # Tick 10 takes 0.5 s: tick 11 starts 0.49 s late, and then the runner is still more than
    # RESYNC behind, so it restarts its deadlines from there instead of catching up.
    runner, clock, _, ends, done = clocked(monkeypatch, 50, cost={10: 0.5})
    t0 = clock.now
    runner.start()
    assert done.wait(10) and ends == ["duration"]
    timing = runner.timing()
    assert (timing.overruns, timing.resyncs) == (1, 1)
    assert timing.lateness_max == pytest.approx(0.49)
    # 48 of 50 on time: the 99th percentile is the late tick's, in the open last bin.
    top = runner_module.LATENESS_BIN * runner_module.LATENESS_BINS
    assert timing.lateness_p99 == pytest.approx(top) and timing.lateness_p50 == pytest.approx(
        runner_module.LATENESS_BIN
    )
    # Ticks 11 and 12 both start at the end of the stall, then one a period: 0.5 s is lost.
    assert clock.now - t0 == pytest.approx(10 * 0.01 + 0.5 + 37 * 0.01)


def test_each_stall_past_resync_is_counted(monkeypatch: Any) -> None:
    runner, _, _, _, done = clocked(monkeypatch, 60, cost={10: 0.5, 30: 0.6})
    runner.start()
    assert done.wait(10)
    assert (runner.timing().overruns, runner.timing().resyncs) == (2, 2)


def test_a_batch_holds_at_least_one_tick(monkeypatch: Any) -> None:
    runner, _, batches, _, done = clocked(monkeypatch, 4, dt=0.5)  # BATCH_SECONDS < dt
    runner.start()
    assert done.wait(10)
    assert [(k0, len(r)) for k0, r in batches] == [(0, 1), (1, 1), (2, 1), (3, 1)]


def test_a_stall_just_under_resync_is_caught_up(monkeypatch: Any) -> None:
    runner, clock, _, _, done = clocked(monkeypatch, 80, cost={10: 0.2053})
    t0 = clock.now
    runner.start()
    assert done.wait(10)
    timing = runner.timing()
    assert timing.resyncs == 0 and timing.overruns == 19  # 20 late ticks, the last by 5.3 ms
    assert clock.now - t0 == pytest.approx(79 * 0.01)


def test_a_pause_is_not_time_to_catch_up_on(monkeypatch: Any) -> None:
    paused = threading.Event()
    seen: list[tuple[str, float]] = []

    def check() -> str | None:
        return "driver: stop" if runner.sim.k == 20 else None

    def on_check(reason: str, t: float) -> None:
        seen.append((reason, t))
        paused.set()

    runner, clock, batches, ends, done = clocked(monkeypatch, 40, check=check, on_check=on_check)
    runner.start()
    assert paused.wait(10)
    assert seen == [("driver: stop", pytest.approx(0.2))] and runner.paused
    assert runner.sim.k == 20
    clock.now += 5.0  # five seconds paused
    resumed = clock.now
    assert runner.resume() == pytest.approx(0.2)
    assert done.wait(10) and ends == ["duration"]
    assert clock.now - resumed == pytest.approx(19 * 0.01)  # ticks 20..39, one a period
    timing = runner.timing()
    assert (timing.overruns, timing.resyncs, timing.lateness_max) == (0, 0, 0.0)
    rows = np.concatenate([r for _, r in batches])
    np.testing.assert_allclose(rows[:, 0], np.arange(40) * 0.01, atol=1e-12)
    assert [k0 for k0, _ in batches] == [0, 25]


def test_a_check_after_the_last_tick_does_not_pause(monkeypatch: Any) -> None:
    calls: list[int] = []

    def check() -> str | None:
        calls.append(runner.sim.k)
        return "driver: gone" if runner.sim.k == 5 else None

    on_check: list[str] = []
    runner, _, _, ends, done = clocked(
        monkeypatch, 5, check=check, on_check=lambda r, t: on_check.append(r)
    )
    runner.start()
    assert done.wait(10) and ends == ["duration"]
    assert calls == [1, 2, 3, 4] and on_check == []


def test_nothing_is_told_without_a_check(monkeypatch: Any) -> None:
    told: list[str] = []
    runner, _, _, ends, done = clocked(monkeypatch, 10, on_check=lambda r, t: told.append(r))
    runner.start()
    assert done.wait(10) and ends == ["duration"] and told == []


def test_a_check_pauses_without_anyone_to_tell(monkeypatch: Any) -> None:
    runner, _, _, ends, done = clocked(
        monkeypatch, 50, check=lambda: "driver: stop" if runner.sim.k == 3 else None
    )
    runner.start()
    deadline = time.monotonic() + 10
    while not (runner.paused and runner._due == np.inf):
        assert time.monotonic() < deadline
        time.sleep(0.001)
    assert runner.sim.k == 3
    runner.stop()
    assert done.wait(10) and ends == ["stop"]


def test_stop_hands_over_the_rows_so_far_and_joins(monkeypatch: Any) -> None:
    paused = threading.Event()
    runner, _, batches, ends, done = clocked(
        monkeypatch,
        1000,
        check=lambda: "x" if runner.sim.k == 30 else None,
        on_check=lambda r, t: paused.set(),
    )
    runner.start()
    assert paused.wait(10)
    runner.stop()
    assert done.is_set() and ends == ["stop"] and not runner.alive  # joined: on_end ran
    assert [(k0, len(r)) for k0, r in batches] == [(0, 25), (25, 5)]
    runner.stop()  # again: nothing more
    assert ends == ["stop"]


def test_a_runner_starts_once() -> None:
    runner, _, ends, done = make(ticks=3)  # the real clock: 30 ms
    assert runner.realtime is True  # a live trial asks for a real-time priority
    runner.stop()  # before the start: nothing to join
    runner._stopping = False
    runner.start()
    with pytest.raises(RuntimeError) as info:
        runner.start()
    assert str(info.value) == "a runner starts once"
    assert done.wait(10) and ends == ["duration"]
    assert runner._thread is not None and runner._thread.daemon


def test_a_change_lands_between_ticks_at_a_known_time(monkeypatch: Any) -> None:
    runner, _, _, _, done = clocked(monkeypatch, 10)
    halted: list[int] = []
    runner.sim.plant.halt = lambda: halted.append(runner.sim.k)  # type: ignore[method-assign]
    assert runner.halt() == 0.0 and halted == [0]
    assert runner.link_state()[1] == 0.0
    runner.start()
    assert done.wait(10)
    # after the last of the 10 ticks: each change answers the time of the next tick
    assert runner.stepped == 10
    assert runner.halt() == pytest.approx(0.1) and halted == [0, 10]
    assert runner.link_state()[1] == pytest.approx(0.1)
    assert runner.pause() == pytest.approx(0.1) and runner.paused


def test_an_error_ends_the_trial_on_the_clock(
    monkeypatch: Any, caplog: pytest.LogCaptureFixture
) -> None:
    runner, _, batches, ends, done = clocked(monkeypatch, 100)

    def broken(t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
        if runner.sim.k == 30:
            raise ValueError("bad input")
        return 0.0, 0.0, -1, None

    runner._input = broken
    runner.start()
    assert done.wait(10) and ends == ["error"] and isinstance(runner.error, ValueError)
    assert [(k0, len(r)) for k0, r in batches] == [(0, 25), (25, 5)]
    assert runner._due == np.inf  # nothing is due any more: a handoff returns at once
    assert "runner: tick 30 failed" in caplog.text and "bad input" in caplog.text


def test_a_handoff_sleeps_until_the_due_tick_would_have_started(monkeypatch: Any) -> None:
    runner, clock, _, _, _ = clocked(monkeypatch, 10)
    runner._due = due = clock.now  # due exactly now, and nothing takes it
    runner.handoff()
    # Sleeps of HANDOFF_SLEEP until a period has passed: it never waits longer.
    assert 0.01 <= clock.now - due < 0.01 + 2 * runner_module.HANDOFF_SLEEP


def test_realtime_asks_for_a_priority(monkeypatch: Any) -> None:
    monkeypatch.setattr(runner_module, "raise_priority", lambda: "fifo")
    runner, _, _, _, done = clocked(monkeypatch, 3, realtime=True)
    runner.start()
    assert done.wait(10) and runner.timing().priority == "fifo"


def test_raise_priority_takes_the_best_it_may(monkeypatch: Any) -> None:
    import os

    calls: list[tuple[Any, ...]] = []

    def fifo(pid: int, policy: int, param: Any) -> None:
        calls.append(("fifo", pid, policy, param.sched_priority))

    def refuse(*a: Any) -> None:
        raise PermissionError("not allowed")

    def nice(which: int, who: int, prio: int) -> None:
        calls.append(("nice", which, who, prio))

    monkeypatch.setattr(os, "sched_setscheduler", fifo)
    assert runner_module.raise_priority() == "fifo"
    assert calls == [("fifo", 0, os.SCHED_FIFO, 10)]
    calls.clear()
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "setpriority", nice)
    assert runner_module.raise_priority() == "nice"
    assert calls == [("nice", os.PRIO_PROCESS, threading.get_native_id(), -10)]
    monkeypatch.setattr(os, "setpriority", refuse)
    assert runner_module.raise_priority() == "normal"


def test_percentiles_of_a_histogram() -> None:
    bin_ = runner_module.LATENESS_BIN
    hist = [0] * runner_module.LATENESS_BINS
    assert runner_module._percentile(hist, 0, 0.5) == 0.0
    hist[0], hist[3], hist[7] = 5, 4, 1  # 10 ticks
    assert runner_module._percentile(hist, 10, 0.5) == 1 * bin_
    assert runner_module._percentile(hist, 10, 0.51) == 4 * bin_
    assert runner_module._percentile(hist, 10, 0.9) == 4 * bin_
    assert runner_module._percentile(hist, 10, 0.91) == 8 * bin_
    assert runner_module._percentile(hist, 10, 1.0) == 8 * bin_


def test_the_runner_sends_the_command_and_keeps_the_shown_rows(monkeypatch: Any) -> None:
    """Under the human links the runner hands each command as sent to ``Simulation.step``
    (the command link delays it: the rows' u_h is what the robots got, 20 ticks later), and
    every row goes into the shown ring, ``latest.shown`` naming the tick the participant is
    shown at the latest row's tick (the display link: 10 ticks back)."""
    clock = Clock()
    monkeypatch.setattr(runner_module, "time", clock)
    display = {"delay": 0.1, "command_delay": 0.2}  # dt = 0.01 s: 10 and 20 ticks
    sim = Simulation(Scenario.parse({**FAST, "display": display}), live=True)
    batches: list[FloatArray] = []
    done = threading.Event()
    ring = ShownRing(sim.layout.width, lag=10, dt=sim.dt)
    shown: list[int | None] = []

    def inp(t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
        shown.append(runner.latest.shown)
        return 0.1, -0.05, sim.k, None

    runner = Runner(
        sim, 60, inp, lambda k0, rows: batches.append(rows.copy()), lambda r: done.set(),
        realtime=False, shown=ring,
    )  # fmt: skip
    runner._wake = Wake(clock, runner)  # type: ignore[assignment]
    runner.start()
    assert done.wait(10)
    rows = np.concatenate(batches)
    rl = sim.layout
    uh = rows[:, rl.u_h]
    assert np.all(uh[:20] == 0.0) and np.all(uh[20:] == [0.1, -0.05]), uh[18:22]
    # The ring holds every row; latest.shown is 10 ticks back once the first frame arrived.
    for k in (0, 30, 59):
        got = ring.get(k)
        assert got is not None
        np.testing.assert_array_equal(got, rows[k])
    assert shown[1:12] == [0] * 11  # tick 0's state until the first frame arrives
    assert shown[40] == 39 - 10, shown[35:45]
    assert runner.latest.k == 59 and runner.latest.shown == 59 - 10
    assert rl.zshown is not None
    np.testing.assert_array_equal(rows[59, rl.zshown], rows[49, rl.z])


# -- a display link: the shown ring and the shown tick (round 17: mutants of _tick) ----------


def _displayed(delay: float) -> Scenario:
    from server.overrides import apply_overrides

    return Scenario.parse(apply_overrides(FAST, {"display.delay": delay}))


def test_under_a_display_link_every_row_goes_to_the_ring_and_latest_names_the_shown_tick(
    monkeypatch: Any,
) -> None:
    from server.shown import shown_ring

    clock = Clock()
    monkeypatch.setattr(runner_module, "time", clock)
    s = _displayed(0.05)  # 5 ticks at dt = 10 ms
    sim = Simulation(s, live=True)
    ring = shown_ring(s, sim.layout.width, sim.dt)
    assert ring is not None
    batches: list[tuple[int, Any]] = []
    ends: list[EndReason] = []
    done = threading.Event()
    here = Simulation(s, live=True)  # the same ticks, stepped by hand
    expected = here.layout.empty(40)
    for k in range(40):
        here.step((0.1, -0.05), expected[k])

    def end(reason: EndReason) -> None:
        ends.append(reason)
        done.set()

    runner = Runner(
        sim,
        40,
        lambda t, z: (0.1, -0.05, 7, None),
        lambda k0, rows: batches.append((k0, rows.copy())),
        end,
        realtime=False,
        shown=ring,
    )
    runner._wake = Wake(clock, runner)  # type: ignore[assignment]
    runner.start()
    assert done.wait(10) and ends == ["duration"]
    rows = np.concatenate([b[1] for b in batches])
    assert rows.tobytes() == expected.tobytes()
    latest = runner.latest
    assert (latest.k, latest.seq, latest.shown) == (39, 7, 34)
    assert latest.row.tobytes() == rows[39].tobytes()
    for k in (34, 38, 39):
        held = runner.shown_row(k)
        assert held is not None and held.tobytes() == rows[k].tobytes()


def test_a_relink_swaps_the_delays_and_the_shown_ring_between_two_ticks() -> None:
    s = _displayed(0.05)
    sim = Simulation(s, live=True)
    runner = Runner(sim, 10, lambda t, z: (0.0, 0.0, -1, None), lambda k0, r: None, print)
    assert runner.shown_row(0) is None  # no ring given
    from server.overrides import apply_overrides

    changed = Scenario.parse(apply_overrides(FAST, {"display.delay": 0.1, "channel.delay": 0.3}))
    assert runner.relink(changed) == 0.0
    ring = runner.shown
    edges = len(sim.channel.edge_ticks)
    assert ring is not None and runner.edge_delays() == pytest.approx([0.3] * edges)
    ring.put(0, np.arange(sim.layout.width, dtype=np.float64))
    held = runner.shown_row(0)
    assert held is not None and held.tolist() == list(range(sim.layout.width))
    assert runner.shown_row(1) is None
    # A change that keeps a display link keeps the rows that fit; none without one.
    runner.relink(_displayed(0.08))
    kept = runner.shown_row(0)
    assert runner.shown is not ring and kept is not None and kept.tobytes() == held.tobytes()
    runner.relink(Scenario.parse(FAST))
    assert runner.shown is None and runner.shown_row(0) is None
