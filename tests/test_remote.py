"""A live trial stepped in a worker process (server/remote.py's ProcessRunner): the same
samples as in this process, to the bit; pause, resume, stop, estop, live parameters, the
participant's command, a model taking over, the display link's shown rows and the links'
state, all through the worker."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.errors import Conflict
from server.overrides import apply_overrides
from server.protocol import Command
from server.recorder import Recorder, TrialRecord
from server.remote import ProcessRunner
from server.rows import RowLayout
from server.runner import Runner
from server.scenario import Scenario
from server.simulation import Simulation
from server.trial import LiveTrial
from server.workers import WorkerPool
from tests.servers import FAST
from tests.test_trial import Watcher, record

SPEC = "proportional:gain=1.0"
#: Trial seconds every trial here runs at most (FAST's dt = 10 ms).
SHORT = {"sim.duration": 1.0}

Body = Callable[[LiveTrial], Awaitable[None]]


@pytest.fixture(scope="module")
def pool() -> Iterator[WorkerPool]:
    workers = WorkerPool(2)
    try:
        yield workers
    finally:
        workers.close()


async def until(check: Callable[[], bool], what: str, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < end, f"not within {timeout} s: {what}"
        await asyncio.sleep(0.01)


async def to_the_end(live: LiveTrial) -> None:
    await asyncio.wait_for(live.finished.wait(), 30)


def run(
    tmp: Path,
    pool: WorkerPool | None,
    over: dict[str, Any],
    operator: str | None = SPEC,
    changes: dict[str, Any] | None = None,
    body: Body = to_the_end,
) -> tuple[LiveTrial, np.ndarray, list[dict[str, Any]], TrialRecord]:
    """A trial of FAST with ``over``, in a worker of ``pool`` (None: in this process), with
    ``changes`` made before the start; ``body`` runs once it started. The trial, its stored
    rows, events and record."""
    box: list[LiveTrial] = []
    db = tmp / ("pool.db" if pool is not None else "here.db")

    async def go() -> None:
        recorder = Recorder(db)
        s = Scenario.parse(apply_overrides(FAST, over))
        rec = dataclasses.replace(
            record(s, operator), columns=tuple(RowLayout.for_scenario(s, live=True).columns())
        )
        live = LiveTrial(rec, s, recorder, pool=pool)
        box.append(live)
        recorder.create_trial(live.record)
        try:
            if changes:
                await live.set_params(live.plan_params(changes))
            await live.begin()
            await body(live)
            if live.runner.alive:
                try:
                    await asyncio.to_thread(live.stop)
                except Conflict:  # it reached its end between the look and the stop
                    assert live.state == "finished"
            await to_the_end(live)
        finally:
            await live.broadcaster.aclose()
            recorder.close()

    asyncio.run(go())
    stored = Recorder(db)
    try:
        rec = stored.trial("t1")
        assert rec is not None
        rows = np.concatenate(list(stored.sample_chunks("t1", rec.layout)))
        events = stored.events("t1")
    finally:
        stored.close()
    return box[0], rows, events, rec


@pytest.mark.parametrize("plant", ["kinematic", "pymunk"])
def test_a_trial_in_a_worker_gives_the_samples_of_this_process_to_the_bit(
    tmp_path: Path, pool: WorkerPool, plant: str
) -> None:
    # Changes before the start are replayed in the worker: the same start, the same ticks.
    changes = {"channel.delay": 0.2, "operator.gain": 2.0, "display.delay": 0.1}
    over = {**SHORT, "sim.plant": plant}
    here, rows_here, _, rec_here = run(tmp_path, None, over, changes=changes)
    there, rows_there, _, rec_there = run(tmp_path, pool, over, changes=changes)
    assert isinstance(here.runner, Runner) and isinstance(there.runner, ProcessRunner)
    assert rows_there.shape == rows_here.shape == (100, len(rec_here.layout.columns()))
    assert rows_there.tobytes() == rows_here.tobytes()
    assert rec_there.state == rec_here.state == "finished" and rec_there.ticks == 100
    assert rec_here.summary is not None and rec_there.summary is not None
    a, b = json.loads(rec_here.summary), json.loads(rec_there.summary)
    assert b.pop("timing")["ticks"] == a.pop("timing")["ticks"] == 100
    assert a == b and there.runner.worker in (0, 1)
    assert rec_there.timing is not None and rec_there.timing["ticks"] == 100


def test_pause_resume_params_estop_and_stop_go_through_the_worker(
    tmp_path: Path, pool: WorkerPool
) -> None:
    seen: dict[str, Any] = {}

    async def body(live: LiveTrial) -> None:
        await until(lambda: live.runner.timing().ticks > 0, "a batch from the worker")
        # The timing came with a batch (25 ticks at dt = 10 ms), not from a request.
        timing = live.runner.timing()
        seen["pushed"] = (timing.ticks % 25, timing.priority, timing.human_ticks)
        paused_at = await live.pause()
        await asyncio.sleep(0.1)
        seen["paused"] = (paused_at, live.runner.t, live.state)
        await live.resume()
        await until(lambda: live.runner.t > paused_at + 0.05, "ticks after the resume")
        seen["applied"] = await live.set_params(live.plan_params({"channel.delay": 0.3}))
        seen["delays"] = live.edge_delays()
        seen["estop"] = await live.estop()
        seen["estopped"] = (live.state, live.pause_reason)
        await asyncio.to_thread(live.stop)
        seen["stopped"] = (live.state, live.ticks)

    live, rows, events, rec = run(tmp_path, pool, {"sim.duration": 20.0}, body=body)
    paused_at, later, state = seen["paused"]
    assert later == paused_at and state == "paused"
    assert seen["applied"][0]["field"] == "channel.delay"
    assert seen["delays"] == [0.3] * 6 and live.edge_delays() == [0.3] * 6
    assert seen["estopped"] == ("paused", "estop")
    assert seen["pushed"][0] == 0 and seen["pushed"][1] in ("fifo", "nice", "normal")
    assert seen["pushed"][2] == 0  # no participant ever sent a command: no human tick
    state, ticks = seen["stopped"]
    assert state == "finished" and rec.state == "finished" and ticks == len(rows) == rec.ticks
    kinds = [e["kind"] for e in events]
    for kind in ("start", "pause", "resume", "param", "estop", "stop", "finish"):
        assert kind in kinds, kinds
    param = next(e for e in events if e["kind"] == "param")
    # The change landed between two ticks in the worker, at the trial time it said.
    assert 0 < param["t"] <= seen["estop"]
    assert np.allclose(rows[:, 0], np.arange(len(rows)) * 0.01)


def test_the_participants_command_reaches_the_worker_and_its_seq_comes_back(
    tmp_path: Path, pool: WorkerPool
) -> None:
    seen: dict[str, Any] = {}

    async def body(live: LiveTrial) -> None:
        await until(lambda: live.runner.t > 0.05, "ticks")
        cmd = Command(type="command", v=1, seq=7, vx=0.125, vy=-0.25)
        seen["verdict"] = live.command(cmd, time.monotonic()).status
        await until(lambda: live.runner.latest.seq == 7, "the command applied")
        latest = live.runner.latest
        seen["u"] = latest.row[live.sim.layout.u_h].tolist()
        await live.estop()  # the input zeroed in the slot the worker reads, the seq kept
        slot = live.runner._slot  # type: ignore[union-attr]
        seen["zeroed"] = slot.command()[0][:3]

    run(tmp_path, pool, {"sim.duration": 20.0}, operator=None, body=body)
    assert seen["verdict"] == "ok" and seen["u"] == [0.125, -0.25]
    assert seen["zeroed"] == (0.0, 0.0, 7)


def test_a_model_takes_over_in_the_worker_when_the_participant_leaves(
    tmp_path: Path, pool: WorkerPool
) -> None:
    seen: dict[str, Any] = {}

    async def body(live: LiveTrial) -> None:
        seat = Watcher("participant")
        live.join(seat)
        await until(lambda: live.runner.t > 0.05, "ticks")
        live.leave(seat)
        seen["control"] = live.control
        k = live.runner.stepped
        await until(lambda: live.runner.stepped > k + 20, "ticks of the model")
        seen["from"] = k

    over = {"sim.duration": 20.0, "display.on_disconnect": "model"}
    _, rows, events, _ = run(tmp_path, pool, over, operator=None, body=body)
    assert seen["control"] == "model"
    assert "model_takeover" in [e["kind"] for e in events]
    u = rows[seen["from"] + 10 :, 3:5]  # u_h: zero before, the model's after
    assert np.all(np.hypot(u[:, 0], u[:, 1]) > 0)
    assert not rows[: seen["from"] - 1, 3:5].any()


def test_the_shown_rows_and_the_links_come_from_the_worker(
    tmp_path: Path, pool: WorkerPool
) -> None:
    seen: dict[str, Any] = {}

    async def body(live: LiveTrial) -> None:
        await until(lambda: live.runner.t > 0.5, "ticks past the display delay")
        latest = live.runner.latest
        seen["k"], seen["shown"] = latest.k, latest.shown
        seen["row"] = live._shown_row(latest.shown) if latest.shown is not None else None
        await until(lambda: live.runner.link_state()[1] > 0, "the links' state")
        snap, t = live.runner.link_state()
        seen["links"] = (snap.active, t, live._links())

    over = {"sim.duration": 20.0, "display.delay": 0.2, "channel.loss": 0.2}
    _, rows, _, _ = run(tmp_path, pool, over, body=body)
    k, shown = seen["k"], seen["shown"]
    assert shown == k - 20
    assert seen["row"] is not None and seen["row"].tobytes() == rows[shown].tobytes()
    active, t, block = seen["links"]
    assert active and t > 0 and block is not None and block["active"] is True


def test_a_trial_stopped_before_it_starts_never_reaches_a_worker(
    tmp_path: Path, pool: WorkerPool
) -> None:
    async def go() -> None:
        recorder = Recorder(tmp_path / "hrn.db")
        s = Scenario.parse(FAST)
        live = LiveTrial(record(s, SPEC), s, recorder, pool=pool)
        recorder.create_trial(live.record)
        try:
            assert isinstance(live.runner, ProcessRunner) and live.runner.worker is None
            live.stop()
            assert live.state == "finished" and not live.runner.started
            assert live.runner.timing().ticks == 0
        finally:
            await live.broadcaster.aclose()
            recorder.close()

    asyncio.run(go())


def test_the_timing_is_read_without_asking_the_worker(tmp_path: Path, pool: WorkerPool) -> None:
    # The timing comes with each batch: reading it never waits for the worker, which may
    # hold the trial no more (it ended there, its end on its way: GET /api/trials/{id}
    # once answered 500 in that moment) or be busy.
    from server.runner import Timing

    seen: list[Any] = []

    async def body(live: LiveTrial) -> None:
        runner = live.runner
        assert isinstance(runner, ProcessRunner)
        await until(lambda: runner.timing().ticks > 0, "a batch")
        worker = runner._worker
        assert worker is not None
        real = worker.request

        def refuse(kind: str, handle: int, *args: Any) -> Any:
            if kind == "timing":
                raise AssertionError("the timing was asked of the worker")
            return real(kind, handle, *args)

        worker.request = refuse  # type: ignore[method-assign]
        try:
            seen.append(runner.timing())
            seen.append(live.timing())
        finally:
            del worker.request
        await to_the_end(live)

    run(tmp_path, pool, SHORT, body=body)
    assert isinstance(seen[0], Timing) and seen[0].ticks > 0
    assert isinstance(seen[1], dict) and "lateness_p99" in seen[1]


# -- ProcessRunner against a worker of the test's own (no process) -------------------------


class FakeWorker:
    """What a ProcessRunner asks of its worker, recorded; ``answer`` replies to requests
    (an exception instance: raised)."""

    index, pid = 1, 4242

    def __init__(self) -> None:
        self.sent: list[tuple[Any, ...]] = []
        self.answer: Any = None

    def send(self, kind: str, handle: int, *args: Any) -> None:
        self.sent.append((kind, handle, *args))

    def request(self, kind: str, handle: int, *args: Any) -> Any:
        self.sent.append((kind, handle, *args))
        if isinstance(self.answer, BaseException):
            raise self.answer
        return self.answer


class FakePool:
    def __init__(self) -> None:
        self.worker = FakeWorker()

    def place(self, runner: ProcessRunner) -> tuple[FakeWorker, int]:
        return self.worker, 6


def fake_runner(
    ends: list[Any], done: threading.Event
) -> tuple[ProcessRunner, FakeWorker, Scenario]:
    s = Scenario.parse(FAST)
    pool = FakePool()

    def on_end(end: Any) -> None:
        ends.append(end)
        done.set()

    runner = ProcessRunner(
        pool,  # type: ignore[arg-type]
        "t1",
        Simulation(s, live=True),
        500,
        s,
        None,
        0.5,
        on_batch=lambda k0, rows: None,
        on_end=on_end,
    )
    return runner, pool.worker, s


def test_a_halt_before_the_start_is_replayed_and_after_it_is_asked_of_the_worker() -> None:
    from server.workers import WorkerLost

    ends: list[Any] = []
    runner, worker, _ = fake_runner(ends, threading.Event())
    assert runner.halt() == 0.0  # the local simulation's time
    runner.start()
    try:
        (create, start) = worker.sent
        assert create[0] == "create" and create[1] == 6 and create[2].ops == (("halt",),)
        assert start == ("start", 6)
        worker.answer = 2.5  # the worker's trial time, not the slot's (still 0)
        assert runner.halt() == 2.5 and worker.sent[-1] == ("halt", 6)
        worker.answer = WorkerLost("worker 1 died")  # its death ends the trial
        assert runner.halt() == runner.t == 0.0
    finally:
        runner._slot.close()  # type: ignore[union-attr]


def test_a_lost_worker_ends_the_trial_at_its_last_batch_with_its_timing() -> None:
    from server.runner import Timing

    ends: list[Any] = []
    done = threading.Event()
    runner, _, s = fake_runner(ends, done)
    runner.start()
    timing = Timing(30, 1, 0, 0.0, 0.001, 0.002, "normal")
    runner.batch(0, np.zeros((30, 3)), timing)
    runner.lost("worker 1 died (exit code -9)")
    assert done.wait(10)
    (end,) = ends
    assert (end.reason, end.ticks, end.lost, end.timing) == (
        "error",
        30,
        "worker 1 died (exit code -9)",
        timing,
    )
    assert end.t == 30 * s.sim.dt and end.contacts is None and end.error is None


def test_the_api_process_never_steps_a_trial_placed_on_a_worker() -> None:
    from server.remote import _never

    with pytest.raises(AssertionError) as info:
        _never(0.0, np.zeros(2))
    assert str(info.value) == "the API process never steps a trial placed on a worker"


# -- controls in flight: the loop runs on, the state machine and the record stay in order ----


def _stopped(live: LiveTrial) -> int:
    """Stop (SIGSTOP) the worker of ``live``: it answers nothing until continued."""
    import os
    import signal

    pid = live.runner.worker_pid  # type: ignore[union-attr]
    assert isinstance(pid, int)
    os.kill(pid, signal.SIGSTOP)
    return pid


def _continue(pid: int) -> None:
    import os
    import signal

    os.kill(pid, signal.SIGCONT)


def test_an_estop_during_a_pause_in_flight_finds_the_trial_paused(
    tmp_path: Path, pool: WorkerPool
) -> None:
    seen: dict[str, Any] = {}

    async def body(live: LiveTrial) -> None:
        await until(lambda: live.runner.timing().ticks > 0, "a batch")
        pid = _stopped(live)
        try:
            pause = live.pause()
            seen["after pause"] = (live.state, live.pause_reason)  # at once, not landed
            estop = live.estop()  # the pause in flight: the trial is paused already
            seen["after estop"] = (live.state, live.pause_reason)
            turns = 0
            while turns < 5:  # the loop runs while both wait for the worker
                await asyncio.sleep(0)
                assert not pause.done() and not estop.done()
                turns += 1
        finally:
            _continue(pid)
        seen["t"] = (await pause, await estop)
        await live.controls.settled()
        stop = asyncio.create_task(asyncio.to_thread(live.stop))
        await stop

    _, rows, events, rec = run(tmp_path, pool, {"sim.duration": 20.0}, body=body)
    assert seen["after pause"] == ("paused", "pause")
    assert seen["after estop"] == ("paused", "estop")
    t_pause, t_estop = seen["t"]
    assert t_estop == t_pause  # the worker was paused when the estop landed
    kinds = [e["kind"] for e in events]
    assert kinds[kinds.index("pause") :] == ["pause", "estop", "stop", "finish"], kinds
    estop = next(e for e in events if e["kind"] == "estop")
    assert estop["was"] == "paused" and estop["t"] == t_estop
    assert rec.state == "finished" and rec.ticks == len(rows)


def test_a_stop_after_an_estop_in_flight_is_recorded_after_it(
    tmp_path: Path, pool: WorkerPool
) -> None:
    async def body(live: LiveTrial) -> None:
        await until(lambda: live.runner.timing().ticks > 0, "a batch")
        pid = _stopped(live)
        try:
            estop = live.estop()
            settled = asyncio.ensure_future(live.controls.settled())
            await asyncio.sleep(0)
            assert not settled.done()  # the stop waits for the estop to land
        finally:
            _continue(pid)
        await settled
        assert estop.done()
        await asyncio.to_thread(live.stop)

    _, rows, events, rec = run(tmp_path, pool, {"sim.duration": 20.0}, body=body)
    kinds = [e["kind"] for e in events]
    assert kinds[-3:] == ["estop", "stop", "finish"], kinds
    assert rec.state == "finished" and rec.ticks == len(rows)


def test_a_worker_killed_during_an_estop_interrupts_the_trial_and_says_so(
    tmp_path: Path, pool: WorkerPool
) -> None:
    import os
    import signal

    from server.errors import Unavailable

    seen: dict[str, Any] = {}

    async def body(live: LiveTrial) -> None:
        await until(lambda: live.runner.timing().ticks >= 50, "two batches")
        pid = _stopped(live)
        estop = live.estop()
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(Unavailable) as info:
            await estop
        seen["error"] = str(info.value)
        seen["state"] = live.state
        seen["worker"] = live.runner.worker

    _, rows, events, rec = run(tmp_path, pool, {"sim.duration": 20.0}, body=body)
    index = seen["worker"]
    why = f"worker {index} died (exit code -9)"
    assert seen["error"] == f"cannot emergency-stop trial t1: {why}; it is interrupted"
    assert seen["state"] == rec.state == "interrupted"
    kinds = [e["kind"] for e in events]
    assert "estop" not in kinds and kinds[-1] == "interrupted", kinds  # it never landed
    assert events[-1]["reason"] == why
    assert rec.ticks == len(rows) >= 50  # every batch that came is kept


def test_asking_before_the_start_is_local_and_after_it_the_workers() -> None:
    from server.workers import WorkerLost

    ends: list[Any] = []
    runner, worker, s = fake_runner(ends, threading.Event())
    replies: list[Any] = []

    async def ask(kind: str, handle: int, *args: Any) -> Any:
        worker.sent.append((kind, handle, *args))
        reply = replies.pop(0)
        if isinstance(reply, BaseException):
            raise reply
        return reply

    worker.ask = ask  # type: ignore[attr-defined]

    async def go() -> list[Any]:
        out = [await runner.ask("halt"), await runner.ask("retune", 2.0, 0.5)]
        runner.start()
        replies.extend([1.5, (2.0, [0.3, 0.3]), 7.0, None, WorkerLost("worker 1 died")])
        out.append(await runner.ask("estop"))
        out.append(await runner.ask("relink", s))
        out.append(await runner.ask("take_over", s, 1.0, 1.0))
        out.append(await runner.ask("pause"))  # the worker no longer has it
        with pytest.raises(WorkerLost, match="worker 1 died"):
            await runner.ask("resume")
        return out

    try:
        out = asyncio.run(go())
    finally:
        runner._slot.close()  # type: ignore[union-attr]
    assert out == [0.0, None, 1.5, 2.0, None, runner.t]
    create = worker.sent[0]
    assert create[0] == "create" and create[2].ops == (("halt",), ("retune", 2.0, 0.5))
    assert [m[0] for m in worker.sent[2:]] == ["estop", "relink", "take_over", "pause", "resume"]
    assert runner.edge_delays() == [0.3, 0.3]
