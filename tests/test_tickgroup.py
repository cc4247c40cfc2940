"""One stepping thread for many trials (server/tickgroup.py): the grid the trials share, the
order of a round, each trial's own lateness, pause, errors and stops of one trial that leave
the others alone, and a thread that sleeps when nothing is due."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import server.runner as runner_module
import server.tickgroup as tickgroup_module
from server.runner import EndReason, Runner
from server.scenario import Scenario
from server.simulation import Simulation
from server.tickgroup import TickGroup
from tests.servers import FAST

FloatArray = np.ndarray


class Clock:
    """``time.monotonic`` for the group and its runners: time passes only when the group
    waits for a deadline (``Wake.wait``) or a tick is made to take long."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s


class Wake:
    """The group's ``wake`` on that clock: a timed wait passes its time at once (unless set);
    an untimed one (nothing due) waits for ``set`` in real time. Counts the waits."""

    def __init__(self, clock: Clock | None) -> None:
        self.clock, self.event = clock, threading.Event()
        self.waits = 0
        self.untimed = 0
        #: While set, the group's thread waits at the top of its loop (``clear``) for it.
        self.gate: threading.Event | None = None

    def set(self) -> None:
        self.event.set()

    def clear(self) -> None:
        gate = self.gate
        if gate is not None:
            assert gate.wait(10)
        self.event.clear()

    def wait(self, timeout: float | None = None) -> bool:
        self.waits += 1
        if timeout is None:
            self.untimed += 1
            return self.event.wait(10)
        if self.clock is None:
            return self.event.wait(timeout)
        if self.event.is_set():
            return True
        self.clock.now += max(0.0, timeout)
        return False


class Trial:
    """A runner of FAST in ``group``, its inputs, batches and end."""

    def __init__(
        self,
        name: str,
        group: TickGroup,
        ticks: int,
        log: list[tuple[str, int, float]],
        dt: float = 0.01,
        clock: Clock | None = None,
        cost: float = 0.0,
        fail_at: int | None = None,
        check: Callable[[], str | None] | None = None,
        on_check: Callable[[str, float], None] | None = None,
        realtime: bool = False,
        dues: list[tuple[int, float, str]] | None = None,
    ) -> None:
        self.name, self.log, self.clock, self.cost, self.fail_at = name, log, clock, cost, fail_at
        self.sim = Simulation(Scenario.parse({**FAST, "sim": {**FAST["sim"], "dt": dt}}))
        self.batches: list[tuple[int, FloatArray]] = []
        self.ends: list[EndReason] = []
        self.done = threading.Event()
        self.hold: threading.Event | None = None
        self.dues = dues
        self.runner = Runner(
            self.sim,
            ticks,
            self._input,
            lambda k0, rows: self.batches.append((k0, rows.copy())),
            self._end,
            realtime=realtime,
            check=check,
            on_check=on_check,
            group=group,
        )

    def _input(self, t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
        k = self.sim.k
        if self.hold is not None:
            assert self.hold.wait(10)
            self.hold = None
        self.log.append((self.name, k, self.clock.now if self.clock else time.monotonic()))
        if self.dues is not None:
            runner, group = self.runner, self.runner.group
            assert group is not None
            self.dues.append((group.rounds, runner._origin + runner._j * runner.dt, self.name))
        if k == self.fail_at:
            raise RuntimeError(f"{self.name} failed at tick {k}")
        if self.clock is not None:
            self.clock.now += self.cost
        return 0.1, 0.0, k, None

    def _end(self, reason: EndReason) -> None:
        self.ends.append(reason)
        self.done.set()

    def rows(self) -> FloatArray:
        return np.concatenate([r for _, r in self.batches])


def clocked(monkeypatch: Any) -> tuple[TickGroup, Clock, Wake]:
    clock = Clock()
    monkeypatch.setattr(runner_module, "time", clock)
    monkeypatch.setattr(tickgroup_module, "time", clock)
    group = TickGroup("test-ticks")
    wake = Wake(clock)
    group.wake = wake  # type: ignore[assignment]
    return group, clock, wake


def start_together(trials: list[Trial]) -> None:
    """Start them all before the group's thread first looks at them (on a ``Wake``), or at
    least before the first one's first tick ends (it waits for the others)."""
    group = trials[0].runner.group
    assert group is not None
    wake = group.wake
    gate = threading.Event()
    if isinstance(wake, Wake):
        wake.gate = gate
    else:
        trials[0].hold = gate
    for t in trials:
        t.runner.start()
    if isinstance(wake, Wake):
        wake.gate = None
    gate.set()


def rounds(log: list[tuple[str, int, float]]) -> list[list[str]]:
    """The names stepped at each instant, in order (no tick costs time here)."""
    out: dict[float, list[str]] = {}
    for name, _, at in log:
        out.setdefault(at, []).append(name)
    return list(out.values())


def test_a_round_steps_every_due_trial_in_an_order_that_rotates(monkeypatch: Any) -> None:
    group, clock, _ = clocked(monkeypatch)
    log: list[tuple[str, int, float]] = []
    trials = [Trial(n, group, 20, log, clock=clock) for n in "ABC"]
    start_together(trials)
    for t in trials:
        assert t.done.wait(10) and t.ends == ["duration"]
    group.close()
    steps = rounds(log)
    # Every instant steps all three, in the order they were added, rotated by one each
    # round.
    assert steps[0] == ["A", "B", "C"]
    full = steps[1:20]
    assert all(sorted(r) == ["A", "B", "C"] for r in full), full
    firsts = [r[0] for r in full]
    for r in full:
        i = "ABC".index(r[0])
        assert r == ["ABC"[(i + j) % 3] for j in range(3)], r
    assert [firsts[j + 1] for j in range(len(firsts) - 1)] == [
        "ABC"[("ABC".index(f) + 1) % 3] for f in firsts[:-1]
    ]
    assert {r[-1] for r in full} == {"A", "B", "C"}  # none always last
    assert [at for at in {a: 0 for _, _, a in log}] == pytest.approx(np.arange(20) * 0.01)
    assert group.rounds >= 20 and group.steps == 60 and group.members == 0


def test_the_trial_furthest_behind_steps_first(monkeypatch: Any) -> None:
    # A (dt 10 ms) and B (dt 20 ms) share the grid points of 20 ms. A stalls 25 ms at its
    # tick k: the next round has A's next tick, due a period or more ago, and B's, due later,
    # and steps A's first, whatever the rotation gives (stalls at 4 and 6 meet both turns).
    for stall_at in (4, 6):
        group, clock, _ = clocked(monkeypatch)
        log: list[tuple[str, int, float]] = []
        dues: list[tuple[int, float, str]] = []  # in step order: the round, the deadline
        a = Trial("A", group, 12, log, clock=clock, dues=dues)
        b = Trial("B", group, 6, log, dt=0.02, clock=clock, dues=dues)
        real_input = a._input

        def slow(
            t: float,
            z: FloatArray,
            k: int = stall_at,
            a: Trial = a,
            clock: Clock = clock,
            real_input: Any = real_input,
        ) -> Any:
            if a.sim.k == k:
                clock.now += 0.025
            return real_input(t, z)

        a.runner._input = slow
        start_together([b, a])  # B first in the group's order
        assert a.done.wait(10) and b.done.wait(10)
        group.close()
        by_round: dict[int, list[tuple[float, str]]] = {}
        for r, due, name in dues:
            by_round.setdefault(r, []).append((round(due, 9), name))
        mixed = [v for v in by_round.values() if len({d for d, _ in v}) > 1]
        assert mixed, by_round  # a round with two deadlines: the one after the stall
        for steps in mixed:
            assert steps == sorted(steps) and steps[0][1] == "A", (stall_at, steps)
        assert a.runner.timing().overruns == 1  # its tick after the stall, 15 ms late


def test_a_start_waits_for_the_next_grid_point_of_its_dt(monkeypatch: Any) -> None:
    group, clock, _ = clocked(monkeypatch)
    log: list[tuple[str, int, float]] = []
    clock.now = 0.0123
    a = Trial("A", group, 5, log, clock=clock)
    b = Trial("B", group, 5, log, dt=0.02, clock=clock)
    c = Trial("C", group, 3, log, clock=clock)
    a.hold = threading.Event()
    a.runner.start()
    b.runner.start()
    clock.now = 0.0177
    c.runner.start()
    a.hold.set()
    for t in (a, b, c):
        assert t.done.wait(10)
    group.close()
    at = {n: [round(x, 9) for m, _, x in log if m == n] for n in "ABC"}
    assert at["A"] == [0.02, 0.03, 0.04, 0.05, 0.06]  # 0.0123 rounded up to 0.02
    assert at["B"] == [0.02, 0.04, 0.06, 0.08, 0.1]
    assert at["C"] == [0.02, 0.03, 0.04]  # started later, on the same deadlines as A
    for t in (a, b, c):
        assert t.runner.timing().lateness_max == 0.0  # each on its own deadline
    # Exactly on a grid point: no wait; before the origin: the origin.
    assert group.origin == 0.0 and group.point(0.03, 0.01) == 3 and group.point(0.0, 0.02) == 0
    assert group.point(0.0300001, 0.01) == 4 and group.point(-0.5, 0.01) == 0


def test_each_trial_is_late_by_the_work_before_it_in_its_round(monkeypatch: Any) -> None:
    group, clock, _ = clocked(monkeypatch)
    log: list[tuple[str, int, float]] = []
    a = Trial("A", group, 30, log, clock=clock, cost=0.004)  # every tick of A takes 4 ms
    b = Trial("B", group, 30, log, clock=clock)
    start_together([a, b])
    assert a.done.wait(10) and b.done.wait(10)
    group.close()
    ta, tb = a.runner.timing(), b.runner.timing()
    assert ta.lateness_max == 0.0 and ta.overruns == 0  # A's own ticks start on time
    # B is 4 ms late when A stepped before it, on time when it went first: half the rounds.
    assert tb.lateness_max == pytest.approx(0.004) and tb.overruns == 0
    assert tb.lateness_p99 == pytest.approx(0.004 + runner_module.LATENESS_BIN)
    assert tb.lateness_p50 == runner_module.LATENESS_BIN  # the other half: on time
    # 30 rounds of both: B last (4 ms late) at turns 0, 2, ... 28, A (on time) at the rest.
    bin_ = runner_module.LATENESS_BIN
    assert group.timing() == {
        "rounds": 30,
        "steps": 60,
        "priority": "normal",
        "first_p50": bin_,
        "first_p99": bin_,  # the first of a round is never late here
        "last_p50": bin_,  # 15 of 30 on time
        "last_p99": pytest.approx(0.004 + bin_, abs=bin_),
        "last_max": pytest.approx(0.004),
    }


def test_an_error_in_one_trials_tick_ends_only_that_trial(monkeypatch: Any) -> None:
    group, clock, _ = clocked(monkeypatch)
    log: list[tuple[str, int, float]] = []
    trials = [Trial(n, group, 40, log, clock=clock, fail_at=5 if n == "B" else None) for n in "ABC"]
    start_together(trials)
    a, b, c = trials
    for t in trials:
        assert t.done.wait(10)
    group.close()
    assert b.ends == ["error"] and isinstance(b.runner.error, RuntimeError)
    assert len(b.rows()) == 5 and b.runner.stepped == 5  # the rows of the ticks before it
    assert a.ends == c.ends == ["duration"] and a.runner.stepped == c.runner.stepped == 40
    assert a.runner.error is None and not b.runner.alive and b.runner.started


def test_an_end_that_raises_leaves_the_others_going(
    monkeypatch: Any, caplog: pytest.LogCaptureFixture
) -> None:
    group, clock, _ = clocked(monkeypatch)
    log: list[tuple[str, int, float]] = []
    a, b = Trial("A", group, 3, log, clock=clock), Trial("B", group, 30, log, clock=clock)

    def bad_end(reason: EndReason) -> None:
        a.done.set()
        raise OSError("the recorder is gone")

    a.runner._on_end = bad_end
    with caplog.at_level(logging.ERROR, logger="server.tickgroup"):
        start_together([a, b])
        assert a.done.wait(10) and b.done.wait(10)
        group.close()
    assert b.ends == ["duration"] and not a.runner.alive
    assert "tick group test-ticks: the end of a trial failed" in caplog.messages


def test_a_paused_trial_does_not_stall_the_others(monkeypatch: Any) -> None:
    group, clock, wake = clocked(monkeypatch)
    log: list[tuple[str, int, float]] = []
    told: list[tuple[str, float]] = []
    b_ref: list[Trial] = []

    def check() -> str | None:
        return "robot 2 lost" if b_ref[0].sim.k == 4 else None

    a = Trial("A", group, 30, log, clock=clock)
    b = Trial(
        "B", group, 30, log, clock=clock, check=check, on_check=lambda w, t: told.append((w, t))
    )
    b_ref.append(b)
    start_together([a, b])
    assert a.done.wait(10) and a.ends == ["duration"]
    assert a.runner.timing().lateness_max == 0.0  # never waited for B
    while wake.untimed == 0:  # A is done, B paused: nothing is due
        time.sleep(0.001)
    assert b.runner.paused and b.runner.alive and b.runner.stepped == 4 and not b.ends
    assert told == [("robot 2 lost", pytest.approx(0.04))]
    clock.now = 1.2345
    b.runner.resume()  # deadlines restart at the next grid point
    assert b.done.wait(10) and b.ends == ["duration"] and b.runner.stepped == 30
    resumed = [at for n, k, at in log if n == "B" and k == 4]
    assert resumed == [pytest.approx(1.24)]
    assert b.runner.timing().lateness_max == 0.0 and b.runner.timing().overruns == 0
    group.close()


def test_a_stall_past_resync_restarts_on_the_grid(monkeypatch: Any) -> None:
    group, clock, _ = clocked(monkeypatch)
    log: list[tuple[str, int, float]] = []
    a = Trial("A", group, 10, log, clock=clock)
    real_input = a._input

    def stall(t: float, z: FloatArray) -> Any:
        if a.sim.k == 3:
            clock.now += runner_module.RESYNC + 0.0333
        return real_input(t, z)

    a.runner._input = stall
    a.runner.start()
    assert a.done.wait(10)
    group.close()
    # Tick 4 starts at 0.03 + 0.2833 s, 0.2733 s late: past RESYNC once it has run, so
    # tick 5 waits for the next grid point, 0.32 s, instead of catching up.
    assert a.runner.resyncs == 1 and a.runner.overruns == 1
    at = {k: x for _, k, x in log}
    assert at[4] == pytest.approx(0.3133) and at[5] == pytest.approx(0.32)
    assert at[9] == pytest.approx(0.36)
    # That tick was the last of its round (alone), 0.2733 s late: in the open-ended last bin.
    timing = group.timing()
    assert timing["last_max"] == pytest.approx(0.2733)
    assert timing["last_p99"] == runner_module.LATENESS_BINS * runner_module.LATENESS_BIN


def test_stop_ends_one_trial_and_close_joins_the_thread() -> None:
    group = TickGroup("test-stop")
    log: list[tuple[str, int, float]] = []
    a, b = Trial("A", group, 100_000, log), Trial("B", group, 100_000, log)
    a.runner.start()
    b.runner.start()
    while len(log) < 6:
        time.sleep(0.005)
    a.runner.stop()  # returns once A's end ran
    assert a.ends == ["stop"] and not a.runner.alive and b.runner.alive
    n = b.sim.k
    while b.sim.k < n + 3:  # B goes on
        time.sleep(0.005)
    thread = group._thread
    assert thread is not None and thread.is_alive() and thread.name == "test-stop"
    assert thread.daemon  # a worker exits without waiting for it
    group.close()
    assert not thread.is_alive() and b.ends == ["stop"]  # what was left ended with the group
    with pytest.raises(RuntimeError, match="test-stop is closed"):
        Trial("C", group, 5, log).runner.start()


def test_a_stop_from_the_groups_own_thread_does_not_wait_for_itself() -> None:
    group = TickGroup("test-self")
    log: list[tuple[str, int, float]] = []
    box: list[Trial] = []

    def check() -> str | None:
        return "stop here" if box[0].sim.k == 3 else None

    def on_check(why: str, t: float) -> None:
        assert group.stepping()
        box[0].runner.stop()  # from the group's thread: must not wait for its own end

    a = Trial("A", group, 1000, log, check=check, on_check=on_check)
    box.append(a)
    a.runner.start()
    assert a.done.wait(10) and a.ends == ["stop"] and a.sim.k == 3
    assert not group.stepping()
    group.close()


def test_nothing_due_means_no_wake_ups() -> None:
    group = TickGroup("test-idle")
    wake = Wake(None)
    group.wake = wake  # type: ignore[assignment]
    log: list[tuple[str, int, float]] = []
    a = Trial("A", group, 3, log)
    a.runner.start()
    assert a.done.wait(10)
    while wake.untimed == 0:
        time.sleep(0.001)
    waits = wake.waits
    time.sleep(0.1)
    assert wake.waits == waits and group.members == 0  # asleep until something changes
    group.close()
    assert group._thread is not None and not group._thread.is_alive()


def test_a_runner_joins_only_its_own_group() -> None:
    mine, other = TickGroup("mine"), TickGroup("other")
    t = Trial("A", mine, 5, [])
    with pytest.raises(ValueError) as refused:
        other.add(t.runner)
    assert str(refused.value) == ("a runner joins the group it was made with (Runner(group=...))")
    mine.close()
    other.close()


def test_the_group_raises_its_priority_once_a_realtime_trial_joins(monkeypatch: Any) -> None:
    asked: list[int] = []

    def fifo() -> str:
        asked.append(1)
        return "fifo"

    monkeypatch.setattr(tickgroup_module, "raise_priority", fifo)
    group = TickGroup("test-prio")
    log: list[tuple[str, int, float]] = []
    plain = Trial("A", group, 5, log)
    plain.runner.start()
    assert plain.done.wait(10) and plain.runner.timing().priority == "normal" and not asked
    # B asks for it, C (joining after, before the thread looked) does not: still asked.
    hold = Trial("H", group, 5, log)
    b, c = Trial("B", group, 5, log, realtime=True), Trial("C", group, 5, log)
    start_together([hold, b, c])
    for t in (hold, b, c):
        assert t.done.wait(10) and t.runner.timing().priority == "fifo"
    d = Trial("D", group, 5, log, realtime=True)
    d.runner.start()
    assert d.done.wait(10) and d.runner.timing().priority == "fifo"
    assert asked == [1] and group.priority == "fifo"  # once for the group's thread
    group.close()


def test_a_group_gives_the_rows_of_a_thread_of_its_own_to_the_bit() -> None:
    own = Trial("own", TickGroup("unused"), 60, [])
    own.runner = Runner(
        own.sim, 60, own._input, lambda k0, rows: own.batches.append((k0, rows.copy())), own._end,
        realtime=False,
    )  # fmt: skip
    group = TickGroup("test-bits")
    log: list[tuple[str, int, float]] = []
    grouped = [Trial(n, group, 60, log) for n in "AB"]
    own.runner.start()
    for t in grouped:
        t.runner.start()
    for t in (own, *grouped):
        assert t.done.wait(10) and t.ends == ["duration"]
    group.close()
    for t in grouped:
        np.testing.assert_array_equal(t.rows(), own.rows())
        assert [k0 for k0, _ in t.batches] == [k0 for k0, _ in own.batches] == [0, 25, 50]


def test_phases_spread_the_trials_over_shifted_grids(monkeypatch: Any) -> None:
    group, clock, _ = clocked(monkeypatch)
    group = TickGroup("test-phases", phases=2)
    group.wake = Wake(clock)  # type: ignore[assignment]
    log: list[tuple[str, int, float]] = []
    a = Trial("A", group, 10, log, clock=clock, cost=0.004)  # every tick of A takes 4 ms
    b = Trial("B", group, 10, log, clock=clock)
    c = Trial("C", group, 4, log, clock=clock)
    a.hold = threading.Event()
    for t in (a, b, c):
        t.runner.start()
    # B on phase 1: its grid is shifted by dt / 2, and a start at 12.3 ms waits for 15 ms.
    assert group.grid(b.runner, 0.0123) == (pytest.approx(0.005), 1)
    assert group.grid(c.runner, 0.0123) == (0.0, 2)
    a.hold.set()
    for t in (a, b, c):
        assert t.done.wait(10) and t.ends == ["duration"]
    at = {n: [round(x, 9) for m, _, x in log if m == n] for n in "ABC"}
    assert at["A"] == [round(0.01 * k, 9) for k in range(10)]  # phase 0
    assert at["B"] == [round(0.005 + 0.01 * k, 9) for k in range(10)]  # phase 1: 5 ms later
    # C joined with a trial on each phase: phase 0, after A's 4 ms in the rounds A went first.
    assert at["C"][0] in (0.0, 0.004) and group.timing()["steps"] == 24
    assert b.runner.timing().lateness_max == 0.0  # A's work is never in B's rounds
    # Ended trials free their phases: the next one joins an empty group, on phase 0.
    assert group._phase == {} and group.members == 0
    d = Trial("D", group, 2, log, clock=clock)
    d.runner.start()
    assert d.done.wait(10)
    first = next(x for m, _, x in log if m == "D")
    assert first == pytest.approx(0.01 * round(first / 0.01))  # on phase 0's grid
    group.close()
    # With three phases, each joins the one with the fewest: 0, 1, 2, 0, 1.
    three = TickGroup("three", phases=3)
    three.wake = Wake(clock)  # type: ignore[assignment]
    five = [Trial(n, three, 1000, log, clock=clock) for n in "PQRST"]
    for t in five:
        t.runner._paused = True  # joined, never due: the phases are what is looked at
    for t in five:
        three.add(t.runner)
    assert [three._phase[t.runner] for t in five] == [0, 1, 2, 0, 1]
    outsider = Trial("U", three, 5, log, clock=clock).runner  # not a member: phase 0
    assert three.grid(outsider, three.origin + 0.0123) == (three.origin, 2)
    three.close()
    assert TickGroup().name == "hrn-ticks"
    with pytest.raises(ValueError, match=r"phases >= 1 .* got 0"):
        TickGroup("none", phases=0)
    with pytest.raises(ValueError, match=r"got 1\.5"):
        TickGroup("half", phases=1.5)  # type: ignore[arg-type]


def test_trials_of_two_dts_take_turns_at_being_last(monkeypatch: Any) -> None:
    # A (10 ms) alone at every other grid point, with B (20 ms) at the others: the order of
    # the shared rounds turns although single rounds come between them.
    group, clock, _ = clocked(monkeypatch)
    log: list[tuple[str, int, float]] = []
    dues: list[tuple[int, float, str]] = []
    a = Trial("A", group, 20, log, clock=clock, dues=dues)
    b = Trial("B", group, 10, log, dt=0.02, clock=clock, dues=dues)
    start_together([a, b])
    assert a.done.wait(10) and b.done.wait(10)
    group.close()
    by_round: dict[int, list[str]] = {}
    for r, _, name in dues:
        by_round.setdefault(r, []).append(name)
    shared = [v for v in by_round.values() if len(v) == 2]
    assert len(shared) == 10  # 0, 20, ... 180 ms
    assert {v[-1] for v in shared} == {"A", "B"}, shared  # none always last


def test_a_trials_end_finds_its_last_tick_counted_in_the_groups_timing() -> None:
    """A worker answers a ``ticks`` request right after a trial's end: the round that ended
    it is counted by then (it was counted after the end once, and a test read 89 of 90)."""
    group = TickGroup("test-end-counted")
    log: list[tuple[str, int, float]] = []
    seen: list[tuple[int, int]] = []
    a = Trial("A", group, 5, log)
    b = Trial("B", group, 3, log)
    for t in (a, b):

        def end(reason: EndReason, own: Callable[[EndReason], None] = t._end) -> None:
            timing = group.timing()
            seen.append((int(timing["steps"]), int(timing["rounds"])))
            own(reason)

        t.runner._on_end = end
    start_together([a, b])
    assert a.done.wait(10) and b.done.wait(10)
    group.close()
    steps = sorted(s for s, _ in seen)
    assert steps[0] >= 6 and steps[1] == 8, seen  # B's 3 with A's first 3 at least; all 8
    assert all(rounds >= 3 for _, rounds in seen), seen


class LateWake(Wake):
    """A ``Wake`` whose timed waits pass ``late`` s more than asked: the group's thread wakes
    after each deadline (a loaded machine)."""

    def __init__(self, clock: Clock, late: float) -> None:
        super().__init__(clock)
        self.late = late

    def wait(self, timeout: float | None = None) -> bool:
        woke = super().wait(timeout)
        if timeout is not None and not woke:
            self.clock.now += self.late  # type: ignore[union-attr]
        return woke


def test_a_group_that_wakes_late_counts_the_first_tick_of_each_round_late(
    monkeypatch: Any,
) -> None:
    # One trial of 4 ticks: the first at its start (on time), the other 3 each 3.205 ms
    # after its deadline; each is the first (and the last) of its round.
    group, clock, _ = clocked(monkeypatch)
    late = 0.003205
    group.wake = LateWake(clock, late)  # type: ignore[assignment]
    a = Trial("A", group, 4, [], clock=clock)
    a.runner.start()
    assert a.done.wait(10)
    group.close()
    bin_ = runner_module.LATENESS_BIN
    edge = (int(late / bin_) + 1) * bin_  # the upper edge of 3.205 ms's bin
    assert group.timing() == {
        "rounds": 4,
        "steps": 4,
        "priority": "normal",
        "first_p50": pytest.approx(edge),  # 3 of 4 late: the median is late
        "first_p99": pytest.approx(edge),
        "last_p50": pytest.approx(edge),
        "last_p99": pytest.approx(edge),
        "last_max": pytest.approx(late),
    }


def test_a_realtime_trial_raises_the_priority_though_a_plain_one_joins_right_after(
    monkeypatch: Any,
) -> None:
    # Both join before the group's thread first looks (its Wake holds it): the realtime
    # one's wish is kept, not replaced by the plain one's.
    group, clock, _ = clocked(monkeypatch)
    monkeypatch.setattr(tickgroup_module, "raise_priority", lambda: "fifo")
    log: list[tuple[str, int, float]] = []
    b = Trial("B", group, 3, log, clock=clock, realtime=True)
    c = Trial("C", group, 3, log, clock=clock)
    start_together([b, c])
    assert b.done.wait(10) and c.done.wait(10)
    group.close()
    assert group.priority == "fifo"
    assert b.runner.timing().priority == c.runner.timing().priority == "fifo"
