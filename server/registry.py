"""The trials of one server: the live ones in memory, every one in the recorder.

:class:`Trials` creates trials (recorded at once, ``created``), revives a ``created`` trial
that an earlier server process made (:meth:`Trials.live`), forgets a trial shortly after it
ends, and on shutdown zeroes every trial's robots first, then interrupts every runner.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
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


class Trials:
    """The trials of one server: live ones in memory, all of them in the recorder.

    Parameters
    ----------
    recorder : Recorder
    """

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder
        self._live: dict[str, LiveTrial] = {}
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
        self._live[record.id] = live
        live.finished_task = asyncio.get_running_loop().create_task(self._forget(live))
        return live

    async def _forget(self, live: LiveTrial) -> None:
        await live.finished.wait()
        # Let the last status and the closes go out before the fan-out stops.
        await asyncio.sleep(0.5)
        await live.broadcaster.aclose()
        self._live.pop(live.id, None)

    def live(self, trial: str) -> LiveTrial | None:
        """The live trial, reviving a ``created`` one that a previous server process made."""
        found = self._live.get(trial)
        if found is not None:
            return found
        rec = self.recorder.trial(trial)
        if rec is None or rec.state != "created":
            return None
        scenario = Scenario.parse(rec.scenario, source=f"trial {trial}")
        live = LiveTrial(rec, scenario, self.recorder, self.all_live)
        self._live[trial] = live
        live.finished_task = asyncio.get_running_loop().create_task(self._forget(live))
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
