"""The trials of one server: the live ones in memory, every one in the recorder.

:class:`Trials` creates trials (recorded at once, ``created``), revives a ``created`` trial
that is not in memory (an earlier server process made it, or it was evicted) when it is
asked for (:meth:`Trials.live`), forgets a trial shortly after it ends, and on shutdown
zeroes every trial's robots first, then interrupts every runner.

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
import time
import uuid
from collections.abc import Mapping
from typing import Any

from server.operator import with_operator
from server.recorder import Recorder, TrialRecord
from server.scenario import Scenario
from server.trial import LiveTrial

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
    """

    def __init__(self, recorder: Recorder, idle_evict: float | None = None) -> None:
        self.recorder = recorder
        self.idle_evict = idle_evict_from_env() if idle_evict is None else idle_evict
        self._live: dict[str, LiveTrial] = {}
        self._idle_watch: set[asyncio.Task[None]] = set()
        try:
            self._loop: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            self._loop = None

    def create(
        self,
        scenario: Scenario,
        scenario_name: str,
        overrides: Mapping[str, Any],
        participant: str | None,
        condition: str | None,
        operator: str | None,
        autostart: bool,
    ) -> LiveTrial:
        if operator:
            with_operator(scenario, operator)  # refuse a bad model spec now, not at start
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
        )
        live = LiveTrial(record, scenario, self.recorder, self.all_live)
        self.recorder.create_trial(record)
        self.recorder.event(
            record.id,
            0.0,
            "created",
            {
                "scenario": scenario_name,
                "participant": participant,
                "condition": condition,
                "overrides": dict(overrides),
                "operator": operator,
            },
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
        self._live.pop(live.id, None)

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
        live = LiveTrial(rec, scenario, self.recorder, self.all_live)
        self._keep(live)
        return live

    def all_live(self) -> list[LiveTrial]:
        return list(self._live.values())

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
