"""The worker pool (server/workers.py, server/workerproc.py): started lazily, trials placed
on the least loaded worker, a worker killed with SIGKILL takes only its own trials down
(``interrupted``, naming the worker and its exit code, samples up to the last batch kept)
and is replaced; against a real ``hrn serve`` too."""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from server.ends import TrialEnd
from server.workers import PHASES, WorkerLost, WorkerPool
from tests.servers import Live, process_server


class Fake:
    """What the pool's reader calls on a trial (a ProcessRunner's side), recorded."""

    def __init__(self, trial: str) -> None:
        self.trial = trial
        self.ends: list[TrialEnd] = []
        self.why: list[str] = []
        self.done = threading.Event()

    def batch(self, k0: int, rows: Any) -> None:
        raise AssertionError("no rows expected")

    def links(self, snap: Any, t: float) -> None:
        raise AssertionError("no links expected")

    def ended(self, end: TrialEnd) -> None:
        self.ends.append(end)
        self.done.set()

    def lost(self, why: str) -> None:
        self.why.append(why)
        self.done.set()


def test_a_pool_starts_lazily_and_places_on_the_least_loaded_worker() -> None:
    with pytest.raises(ValueError, match="size >= 1 process, got 0"):
        WorkerPool(0)
    with pytest.raises(ValueError, match="phases >= 1, got 0"):
        WorkerPool(1, phases=0)
    pool = WorkerPool(2)
    assert pool.grouped and pool.phases == PHASES == 4
    try:
        assert not pool.ready and pool.describe() == []
        a, b, c = Fake("a"), Fake("b"), Fake("c")
        (wa, ha), (wb, hb) = pool.place(a), pool.place(b)  # type: ignore[arg-type]
        assert pool.ready and {wa.index, wb.index} == {0, 1} and ha != hb
        del wb.trials[hb]
        wc, _ = pool.place(c)  # type: ignore[arg-type]
        assert wc is wb  # the one with fewer trials
        pids = [w["pid"] for w in pool.describe()]
        assert len(set(pids)) == 2 and os.getpid() not in pids
        assert pool.describe()[wa.index]["trials"] == ["a"]
        ticks = wa.tick_timing()  # the worker's tick group: nothing stepped yet
        assert ticks is not None and (ticks["steps"], ticks["rounds"]) == (0, 0)
    finally:
        pool.close()
    assert all(not w.process.is_alive() for w in pool.workers)
    with pytest.raises(WorkerLost, match="closed"):
        pool.place(Fake("d"))  # type: ignore[arg-type]


def test_a_create_that_fails_in_the_worker_ends_the_trial_with_the_error() -> None:
    from server.scenario import Scenario
    from server.workerproc import Create
    from tests.servers import FAST

    pool = WorkerPool(1)
    try:
        fake = Fake("x")
        worker, handle = pool.place(fake)  # type: ignore[arg-type]
        spec = Create("x", Scenario.parse(FAST), None, 10, 1.0, "no-such-slot", 37, ())
        worker.send("create", handle, spec)
        assert fake.done.wait(20)
        (end,) = fake.ends
        assert end.reason == "error" and end.error is not None and "no-such-slot" in end.error
        # A request about a trial the worker does not have is answered, with nothing.
        assert worker.request("pause", handle) is None
    finally:
        pool.close()


def test_a_killed_worker_ends_only_its_trials_and_is_replaced() -> None:
    pool = WorkerPool(2)
    try:
        mine, other = Fake("mine"), Fake("other")
        worker, _ = pool.place(mine)  # type: ignore[arg-type]
        spared, _ = pool.place(other)  # type: ignore[arg-type]
        assert worker is not spared
        pid = worker.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        assert mine.done.wait(20)
        assert mine.why == [f"worker {worker.index} died (exit code -9)"]
        assert not other.done.is_set() and spared.dead is None
        end = time.monotonic() + 20
        while pool.workers[worker.index] is worker:
            assert time.monotonic() < end, "no replacement"
            time.sleep(0.01)
        fresh = pool.workers[worker.index]
        assert fresh.pid != pid and fresh.process.is_alive() and pool.restarts == 1
        with pytest.raises(WorkerLost, match="died"):
            worker.request("pause", 1)
        assert fresh.request("pause", 12345) is None  # the new one answers
    finally:
        pool.close()


# -- against a real server --------------------------------------------------------------------


def _worker_pid(live: Live, trial: str) -> int:
    view = live.trial(trial)
    pid = view["timing"]["worker_pid"]
    assert isinstance(pid, int) and view["timing"]["worker"] in (0, 1), view["timing"]
    return pid


def test_sigkill_of_a_worker_interrupts_its_trial_and_spares_the_other(tmp_path: Path) -> None:
    with process_server(tmp_path, args=["--workers", "2"]) as (live, proc):
        doomed = live.create("fast", overrides={"sim.duration": 60.0})["id"]
        spared = live.create("fast", overrides={"sim.duration": 3.0})["id"]
        live.act(doomed, "start")
        live.act(spared, "start")
        pid = _worker_pid(live, doomed)
        assert _worker_pid(live, spared) != pid
        workers = live.http.get("/api/workers").json()
        assert workers["size"] == 2 and pid in [w["pid"] for w in workers["workers"]]
        end = time.monotonic() + 30
        while live.trial(doomed)["t"] < 0.6:  # more than two batches stored
            assert time.monotonic() < end, "the trial did not run"
            time.sleep(0.05)
        os.kill(pid, signal.SIGKILL)
        view = live.wait_state(doomed, "interrupted", timeout=30)
        index = view["timing"]["worker"]
        why = [e for e in live.events(doomed) if e["kind"] == "interrupted"]
        assert why and why[0]["reason"] == f"worker {index} died (exit code -9)"
        samples = live.http.get(f"/api/trials/{doomed}/samples.csv").text.splitlines()
        # Up to the last batch (at least two of 25 rows), and the trial says as much.
        assert len(samples) - 1 >= 50 and len(samples) - 1 == view["ticks"]
        assert live.trial(doomed)["ticks"] == view["ticks"]
        # Its timing is the one that came with its last batch: kept, not lost with it.
        assert view["timing"]["ticks"] == view["ticks"]
        assert isinstance(view["timing"]["degraded"], list)
        assert live.wait_state(spared, "finished", timeout=30)["ticks"] == 300
        after = live.http.get("/api/workers").json()
        assert after["restarts"] == 1 and pid not in [w["pid"] for w in after["workers"]]
        assert all(w["alive"] for w in after["workers"])
        # The replacement steps the next trial.
        again = live.create("fast", overrides={"sim.duration": 0.5})["id"]
        live.act(again, "start")
        assert live.wait_state(again, "finished", timeout=30)["ticks"] == 50
    log = proc.output()
    # Nothing leaked, nothing unlinked twice: the resource tracker had nothing to say.
    assert "resource_tracker" not in log and "leaked" not in log, log


# -- requests the event loop awaits (Worker.ask) ---------------------------------------------


def _pending(worker: Any) -> int:
    return len(worker._replies)


def test_the_loop_runs_on_while_a_request_waits_for_its_worker() -> None:
    # The worker is stopped (SIGSTOP): it answers only once a loop callback continues it.
    # A request that blocked the loop would never let that callback run (and would end
    # as WorkerLost after REPLY_TIMEOUT).
    pool = WorkerPool(1)
    try:
        (worker,) = pool._started()
        pid = worker.pid
        assert pid is not None
        seen: list[str] = []

        async def go() -> list[Any]:
            os.kill(pid, signal.SIGSTOP)
            try:
                first = worker.ask("pause", 12345)
                second = worker.ask("ticks", 0)
                seen.append("sent")
                assert _pending(worker) == 2  # both on the pipe, neither answered
                answers = asyncio.ensure_future(asyncio.gather(first, second))
                for _ in range(5):
                    await asyncio.sleep(0)
                    assert not answers.done()
                    seen.append("turn")
            finally:
                os.kill(pid, signal.SIGCONT)
            seen.append("continued")
            out = await answers
            seen.append("answered")
            return out

        pause, ticks = asyncio.run(go())
        assert seen == ["sent", *["turn"] * 5, "continued", "answered"]
        assert pause is None and ticks is not None and ticks["steps"] == 0  # in order
        assert _pending(worker) == 0
    finally:
        pool.close()


def test_a_blocking_request_is_refused_on_the_event_loop() -> None:
    pool = WorkerPool(1)
    try:
        (worker,) = pool._started()

        async def go() -> None:
            with pytest.raises(RuntimeError, match=r"block the event loop until worker 0.*ask"):
                worker.request("pause", 1)

        asyncio.run(go())
        assert _pending(worker) == 0
        assert worker.request("pause", 1) is None  # from a thread without a loop
    finally:
        pool.close()


def test_a_worker_killed_mid_request_fails_the_await_naming_its_death() -> None:
    pool = WorkerPool(1)
    try:
        (worker,) = pool._started()
        pid = worker.pid
        assert pid is not None

        async def go() -> str:
            os.kill(pid, signal.SIGSTOP)
            pending = worker.ask("pause", 1)
            os.kill(pid, signal.SIGKILL)
            with pytest.raises(WorkerLost) as info:
                await pending
            return str(info.value)

        assert asyncio.run(go()) == "worker 0 died (exit code -9)"
        assert _pending(worker) == 0

        async def after() -> None:
            with pytest.raises(WorkerLost, match="died"):
                await worker.ask("pause", 1)  # to a dead worker: at once

        asyncio.run(after())
    finally:
        pool.close()


def test_an_unanswered_request_gives_up_after_reply_timeout(monkeypatch: Any) -> None:
    import server.workers as workers_module

    monkeypatch.setattr(workers_module, "REPLY_TIMEOUT", 0.2)
    pool = WorkerPool(1)
    try:
        (worker,) = pool._started()
        pid = worker.pid
        assert pid is not None

        async def go() -> str:
            os.kill(pid, signal.SIGSTOP)
            try:
                with pytest.raises(WorkerLost) as info:
                    await worker.ask("estop", 1)
            finally:
                os.kill(pid, signal.SIGCONT)
            # The late answer finds nobody waiting; the next request is answered.
            assert await worker.ask("pause", 1) is None
            return str(info.value)

        assert asyncio.run(go()) == "worker 0 did not answer estop within REPLY_TIMEOUT = 0.2 s"
        with pytest.raises(WorkerLost, match=r"did not answer pause within REPLY_TIMEOUT = 0\.2 s"):
            os.kill(pid, signal.SIGSTOP)
            try:
                worker.request("pause", 1)
            finally:
                os.kill(pid, signal.SIGCONT)
        assert _pending(worker) == 0
    finally:
        pool.close()
