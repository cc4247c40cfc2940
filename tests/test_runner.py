"""The real-time loop: deadlines, batches, pause, stop, changes between ticks."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

import server.runner as runner_module
from server.runner import BATCH_SECONDS, EndReason, Runner
from server.scenario import Scenario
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

    def inp(t: float, z: FloatArray) -> tuple[float, float, int]:
        assert abs(t - calls["n"] * dt) < 1e-12 and z.shape == (2,)
        if stall is not None and calls["n"] == stall[0]:
            time.sleep(stall[1])
        calls["n"] += 1
        return 0.1, 0.0, calls["n"]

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
    value, t2 = runner.apply(lambda sim: sim.k)
    assert value == k and t2 == t
    runner.resume()
    time.sleep(0.1)
    assert runner.sim.k > k
    runner.stop()
    assert done.wait(5) and ends == ["stop"]
    rows = np.concatenate([r for _, r in batches])
    assert len(rows) == runner.sim.k  # the partial batch was handed over too
    assert np.allclose(np.diff(rows[:, 0]), 0.005)  # contiguous in trial time across the pause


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
        lambda t, z: (0.0, 0.0, -1),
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

    def inp(t: float, z: FloatArray) -> tuple[float, float, int]:
        if sim.k == 7:
            raise RuntimeError("operator model broke")
        return 0.1, 0.0, -1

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
