"""The trials of one server: the live ones in memory, every one in the recorder.

:class:`Trials` creates trials (``created``, live once their record is stored), revives a
``created`` trial that is not in memory (an earlier server process made it, or it was
evicted) when it is asked for (:meth:`Trials.live`), forgets a trial shortly after it ends
(once its end is stored), interrupts every running trial when the database cannot be
written (reason ``storage: ...``), and on shutdown zeroes every trial's robots first, then
interrupts every runner.

A trial that was created and has not started stays in memory (its simulation, its
broadcaster) only while it is wanted: once it has had no client for ``HRN_IDLE_EVICT``
seconds (default ``IDLE_EVICT``) it is evicted, and stays in the database as ``created``;
the next request for it (``GET /api/trials/{id}``, ``start``, a websocket) revives it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import secrets
import threading
import time
import uuid
from collections.abc import Mapping
from typing import Any

from server.capacity import Capacity, count
from server.errors import Unavailable
from server.operator import with_operator
from server.recorder import Recorder, TrialRecord
from server.rows import RowLayout
from server.scenario import Scenario
from server.trial import LiveTrial
from server.workers import WorkerPool
from server.writer import RETRY_SECONDS

log = logging.getLogger(__name__)

#: Seconds a created, never started trial with no client stays in memory (HRN_IDLE_EVICT).
IDLE_EVICT = 600.0


def idle_evict_from_env() -> float:
    """``HRN_IDLE_EVICT`` (seconds, a number >= 0), else ``IDLE_EVICT``."""
    raw = os.environ.get("HRN_IDLE_EVICT")
    if not raw:
        return IDLE_EVICT
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"HRN_IDLE_EVICT={raw!r}: expected a number of seconds >= 0")
    return value


class Trials:
    """The trials of one server: live ones in memory, all of them in the recorder.

    Parameters
    ----------
    recorder : Recorder
    idle_evict : float, optional
        Seconds without a client after which a created trial leaves memory (default:
        ``HRN_IDLE_EVICT``, else ``IDLE_EVICT``).
    capacity : Capacity, optional
        How many trials may hold a place at once (``server.capacity``); None: no limit.
    pool : WorkerPool, optional
        The worker processes that step the simulated trials (None: this process steps
        them); started at the first trial created.
    """

    def __init__(
        self,
        recorder: Recorder,
        idle_evict: float | None = None,
        capacity: Capacity | None = None,
        pool: WorkerPool | None = None,
    ) -> None:
        self.recorder = recorder
        self.capacity = capacity
        self.pool = pool
        self.idle_evict = idle_evict_from_env() if idle_evict is None else idle_evict
        self._live: dict[str, LiveTrial] = {}
        self._tasks: set[asyncio.Task[None]] = set()
        self._idle_watch: set[asyncio.Task[None]] = set()
        try:
            self._loop: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            self._loop = None
        recorder.on_failure(self._storage_changed)

    async def create(
        self,
        scenario: Scenario,
        scenario_name: str,
        overrides: Mapping[str, Any],
        participant: str | None,
        condition: str | None,
        operator: str | None,
        autostart: bool,
    ) -> LiveTrial:
        """A new trial, ``created``, live once its record is stored. StorageFull (507) or
        Unavailable (503) when the database cannot store it, and nothing is left behind: no
        live trial, no fan-out, no record (the write is dropped, not kept for later)."""
        if operator:
            with_operator(scenario, operator)  # refuse a bad model spec now, not at start
        self.recorder.require_writable("create a trial")
        record = TrialRecord(
            id=uuid.uuid4().hex[:12],
            created=time.time(),
            scenario_name=scenario_name,
            scenario=scenario.resolved().model_dump(mode="json"),
            overrides=dict(overrides),
            participant=participant,
            condition=condition,
            operator=operator,
            autostart=autostart,
            token=secrets.token_urlsafe(24),
            observer_token=secrets.token_urlsafe(24),
            n=scenario.robots.count,
            state="created",
            # Live trials carry D and zshown: any link can be switched on while they run.
            columns=tuple(RowLayout.for_scenario(scenario, live=True).columns()),
        )
        # Built first, so that a scenario that cannot run stores nothing.
        live = LiveTrial(record, scenario, self.recorder, self.all_live, self.admit, self.pool)
        if self.pool is not None and scenario.driver is None:
            self.pool.warm()  # ready when the trial starts
        stored = threading.Event()
        self.recorder.create_trial(
            record,
            created={
                "scenario": scenario_name,
                "participant": participant,
                "condition": condition,
                "overrides": dict(overrides),
                "operator": operator,
            },
            after=stored.set,
            retry=False,
        )
        try:
            await asyncio.to_thread(self.recorder.flush)
        except RuntimeError:  # another write's failure, reported to whoever flushes next
            log.exception("creating trial %s: an earlier write failed", record.id)
        if not stored.is_set():
            await live.broadcaster.aclose()  # nothing live stays behind
            self.recorder.require_writable("create a trial")
            raise Unavailable(
                f"cannot create a trial: its record was not stored in {self.recorder.path}"
            )
        self._keep(live)
        return live

    def _keep(self, live: LiveTrial) -> None:
        """Hold a live trial in memory until it ends, or is evicted while idle."""
        self._live[live.id] = live
        loop = asyncio.get_running_loop()
        live.finished_task = loop.create_task(self._forget(live), name=f"forget-{live.id}")
        task = loop.create_task(self._evict_when_idle(live), name=f"evict-{live.id}")
        self._idle_watch.add(task)
        task.add_done_callback(self._idle_watch.discard)

    async def _forget(self, live: LiveTrial) -> None:
        await live.finished.wait()
        # Let the last status and the closes go out before the fan-out stops.
        await asyncio.sleep(0.5)
        await live.broadcaster.aclose()
        # While the database cannot be written, the trial's end is not stored yet: the API
        # shows it from memory until it is.
        while self.recorder.failure is not None:
            await asyncio.sleep(RETRY_SECONDS)
        self._live.pop(live.id, None)

    def _storage_changed(self, failure: str | None) -> None:
        # Writer thread: the database cannot be written (failure) or can again (None).
        if failure is None or self._loop is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop is gone already
            self._loop.call_soon_threadsafe(self._interrupt_all, failure)

    def _interrupt_all(self, failure: str) -> None:
        """End every running or paused trial as ``interrupted`` with the storage's failure
        as the reason: a trial whose samples cannot be stored must not run on unrecorded
        (event loop)."""
        for live in list(self._live.values()):
            if live.state in ("running", "paused"):  # its end logs the reason
                task = asyncio.get_running_loop().create_task(
                    asyncio.to_thread(live.interrupt, failure)
                )
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)

    async def _evict_when_idle(self, live: LiveTrial) -> None:
        """Evict ``live`` once it has been ``created`` with no client for ``idle_evict`` s."""
        period = max(0.02, min(self.idle_evict / 4, 5.0))
        idle_since = time.monotonic()
        while live.state == "created" and self._live.get(live.id) is live:
            if live.broadcaster.clients or live.connecting or live.participant is not None:
                idle_since = time.monotonic()
            elif time.monotonic() - idle_since >= self.idle_evict:
                await self._evict(live)
                return
            await asyncio.sleep(period)

    async def _evict(self, live: LiveTrial) -> None:
        self._live.pop(live.id, None)
        if live.finished_task is not None:
            live.finished_task.cancel()
        await live.broadcaster.aclose()
        live.sim.plant.close()
        log.info("trial %s: evicted from memory after %g s unused", live.id, self.idle_evict)

    def live(self, trial: str) -> LiveTrial | None:
        """The live trial, reviving a ``created`` one that is not in memory (a previous
        server process made it, or it was evicted)."""
        found = self._live.get(trial)
        if found is not None:
            return found
        rec = self.recorder.trial(trial)
        if rec is None or rec.state != "created":
            return None
        scenario = Scenario.parse(rec.scenario, source=f"trial {trial}")
        live = LiveTrial(rec, scenario, self.recorder, self.all_live, self.admit, self.pool)
        self._keep(live)
        return live

    def all_live(self) -> list[LiveTrial]:
        return list(self._live.values())

    def places(self, but: LiveTrial | None = None) -> dict[str, int]:
        """The live trials that hold a place (``capacity.count``), ``but`` one left out."""
        return count((t.state, t.connecting) for t in self._live.values() if t is not but)

    def admit(self, live: LiveTrial) -> None:
        """Refuse (``AtCapacity``, 503) to start ``live`` while the others hold every place
        (event loop: the count and the start that follows are one step)."""
        if self.capacity is not None:
            self.capacity.admit(live.id, sum(self.places(but=live).values()))

    def load(self) -> dict[str, Any]:
        """The server's load (``GET /api/load``): the places held, the limit, its source."""
        if self.capacity is None:
            raise RuntimeError("these trials have no capacity: Trials(capacity=...)")
        counts = self.places()
        clients = sum(len(t.broadcaster.clients) for t in self._live.values())
        return self.capacity.view(sum(counts.values()), counts, clients)

    def halt_robots(self, reason: str = "the server is shutting down") -> None:
        """Pause every running trial on real robots (zero sent) and keep every trial that
        a driver paused from resuming: the first thing a shutdown does (event loop)."""
        for live in list(self._live.values()):
            if live.scenario.driver is None:
                continue
            live.closing = True
            if live.state == "running":
                live.pause(reason, by="server")
                log.warning("trial %s: robots zeroed, trial paused: %s", live.id, reason)

    def halt_robots_threadsafe(self, reason: str = "the server is shutting down") -> None:
        """:meth:`halt_robots` from any thread or a signal handler: scheduled on the loop."""
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is gone already
                self._loop.call_soon_threadsafe(self.halt_robots, reason)

    async def shutdown(self) -> None:
        """Stop every runner (running trials become ``interrupted``; real robots get zero
        first) and commit."""
        self.halt_robots()
        for live in list(self._live.values()):
            await asyncio.to_thread(live.interrupt)
            live.broadcaster.close_all(1001, "server shutting down")
        await asyncio.sleep(0.05)
        for live in list(self._live.values()):
            await live.broadcaster.aclose()
