"""server.collector: the garbage collector kept off the trials' objects while one runs."""

from __future__ import annotations

import asyncio
import gc
import time
import weakref
from collections.abc import Callable
from pathlib import Path

import pytest

from server.collector import Collector
from tests.servers import thread_server


class Recorded:
    """A stand-in for ``gc``: the calls, in order."""

    def __init__(self, found: int = 7) -> None:
        self.calls: list[str] = []
        self.found = found

    def freeze(self) -> None:
        self.calls.append("freeze")

    def unfreeze(self) -> None:
        self.calls.append("unfreeze")

    def collect(self) -> int:
        self.calls.append("collect")
        return self.found


def test_a_busy_server_freezes_at_every_look_and_collects_once_idle() -> None:
    rec = Recorded()
    c = Collector(rec)
    assert c.look(False) == "idle"  # never busy: nothing frozen, nothing to collect
    assert rec.calls == []
    assert [c.look(True), c.look(True)] == ["freeze", "freeze"]
    assert rec.calls == ["freeze", "freeze"]
    assert c.reclaimed == 0
    assert c.look(False) == "collect"
    assert rec.calls[2:] == ["unfreeze", "collect", "freeze"]  # refrozen after the walk
    assert c.reclaimed == 7
    assert c.look(False) == "idle"  # collected once per idle spell
    assert len(rec.calls) == 5
    assert c.look(True) == "freeze"
    assert c.look(False) == "collect"
    assert rec.calls[6:] == ["unfreeze", "collect", "freeze"]


class Cycle:
    def __init__(self) -> None:
        self.me = self


def test_a_trials_cycle_outlives_collections_while_busy_and_goes_at_idle() -> None:
    gc.collect()
    cycle = Cycle()
    alive = weakref.ref(cycle)
    c = Collector()
    try:
        c.look(True)
        del cycle
        gc.collect()  # a full collection: the frozen cycle is not walked
        assert alive() is not None
        assert c.look(False) == "collect"
        assert alive() is None
        assert c.reclaimed >= 1
        assert gc.get_freeze_count() > 0  # what lives stays out of the walk again
    finally:
        gc.unfreeze()


def test_run_looks_every_period_with_the_busy_answer_of_that_moment() -> None:
    rec = Recorded()
    answers = iter([True, True, False, False])
    looked: list[bool] = []

    def busy() -> bool:
        b = next(answers, False)
        looked.append(b)
        return b

    async def main() -> None:
        task = asyncio.create_task(Collector(rec).run(busy, every=0.001))
        while len(looked) < 5:
            await asyncio.sleep(0.001)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(main())
    assert rec.calls == ["freeze", "freeze", "unfreeze", "collect", "freeze"]


def _until(ok: Callable[[], bool], what: str, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not ok():
        assert time.monotonic() < end, what
        time.sleep(0.02)


def test_the_server_with_its_collector_keeps_a_running_trials_cycles_until_it_is_idle(
    tmp_path: Path,
) -> None:
    """The app's lifespan runs the rule when ``Settings.collector`` (``hrn serve``) is set;
    here in this process, so the test sees what the collector froze."""
    gc.unfreeze()
    try:
        with thread_server(tmp_path, collector=True, workers=0) as server:
            trial = server.create(overrides={"sim.duration": 60.0})
            server.act(trial["id"], "start")
            cycle = Cycle()
            alive = weakref.ref(cycle)
            keep = [cycle]  # alive until a look has frozen it
            frozen = gc.get_freeze_count()
            _until(lambda: gc.get_freeze_count() > frozen, "no look froze anything")
            del keep, cycle
            gc.collect()
            assert alive() is not None  # frozen: a full collection does not walk it
            server.act(trial["id"], "stop")
            server.wait_state(trial["id"], "finished")
            _until(lambda: alive() is None, "the idle server kept the ended trial's cycle")
    finally:
        gc.unfreeze()
