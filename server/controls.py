"""The controls of a live trial: pause, resume, emergency stop, a live parameter change, a
model taking over; from the event loop to where the trial's ticks run, and to the record.

Each control is two parts:

- **now**, on the event loop, before anything is awaited: the trial's state is checked
  (``Conflict``), changed (its ``state``, pause reason, who drives) and the change is sent;
- **when it has landed**, between two ticks where the trial steps: its event is recorded at
  the trial time it landed at (a worker's own ``t``), with the trial's stored state. The
  status to its clients goes when the control is made, so that what they are told keeps
  the order of the controls and of the frames (a rejoin's resume before the next frame).

Where the ticks run decides how a change lands, in one place (:meth:`Controls._land`): a
trial stepped in a worker process is *asked* (``ProcessRunner.ask``: the reply is awaited,
the event loop runs every other trial's frames meanwhile); a trial stepped in this process
(``--workers 0``, real robots), or not started yet, changes at once and is recorded before
the control returns. Either way a control returns an ``asyncio.Future`` of its result (done
at once for the latter); a caller that does not await it (the participant's seat) gets the
failure in the log.

So a second control arriving while the first is in flight finds the state the first left:
an estop during a pause in flight finds the trial paused and records ``was: paused``, as the
worker finds it (one pipe, answered in order, the landings recorded in that order on the
loop). A stop (:meth:`Controls.settled`) waits for the controls in flight to be recorded
first, so its event follows theirs; a control landing while the trial's end is being stored
records its event but not the trial's state (:attr:`Controls.lock`), and none begins then.
Live parameter changes of a trial in a worker go one at a time (each is planned on the one
before: ``_params``).

A worker that dies with a control in flight ends its trials ``interrupted`` (its death is
their event); the control records nothing, waits (at most ``END_WAIT`` s) for the trial's
end to be stored and raises ``Unavailable`` naming the worker and its exit code; one that
does not answer within ``REPLY_TIMEOUT`` raises ``Unavailable`` naming the limit.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Awaitable, Callable, Coroutine
from typing import TYPE_CHECKING, Any, TypeVar

from server.errors import Conflict, Unavailable
from server.params import Plan, plan
from server.remote import Change
from server.steering import retune, takeover_model
from server.workers import WorkerLost

if TYPE_CHECKING:
    from server.drivers.watch import PausedBy
    from server.trial import LiveTrial

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Seconds a control whose worker died waits for the trial's end (``interrupted``) to be
#: stored before it answers.
END_WAIT = 5.0


class Controls:
    """The controls of one :class:`server.trial.LiveTrial` (event loop; see the module)."""

    def __init__(self, trial: LiveTrial) -> None:
        self.trial = trial
        #: Held to begin a control or record its state, and by the trial's end while it marks
        #: the trial as ending: a state recorded after the end's would undo it.
        self.lock = threading.Lock()
        self._inflight: set[asyncio.Future[Any]] = set()
        self._params = asyncio.Lock()

    # -- the rule: where the ticks run decides how a change lands ----------------------------

    def _land(
        self,
        action: str,
        here: Callable[[], T],
        kind: Change,
        args: tuple[Any, ...],
        record: Callable[[T], Any],
    ) -> asyncio.Future[Any]:
        """Make a change: ``here()`` at once (a trial stepped in this process, or not started:
        then ``record`` its result now), or ask the worker and ``record`` its reply once it
        has landed. The future of what ``record`` returns."""
        trial = self.trial
        remote = trial.remote
        if remote is None or not remote.started:
            done: asyncio.Future[Any] = trial.loop.create_future()
            done.set_result(record(here()))
            return done
        return self._task(action, self._landed(action, remote.ask(kind, *args), record))

    async def _landed(self, action: str, reply: Awaitable[Any], record: Callable[[Any], T]) -> T:
        try:
            value = await reply
        except WorkerLost as exc:
            raise await self._lost(action, exc) from None
        return record(value)

    async def _lost(self, action: str, exc: WorkerLost) -> Unavailable:
        """The error of a control whose worker is gone (once the trial's end is stored) or
        silent."""
        trial = self.trial
        remote = trial.remote
        if remote is not None and remote.gone is not None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(trial.finished.wait(), END_WAIT)
            return Unavailable(f"cannot {action} trial {trial.id}: {exc}; it is {trial.state}")
        return Unavailable(f"cannot {action} trial {trial.id}: {exc}")

    def _task(self, action: str, work: Coroutine[Any, Any, T]) -> asyncio.Future[T]:
        task = self.trial.loop.create_task(work, name=f"{action}-{self.trial.id}")
        self._inflight.add(task)
        task.add_done_callback(self._finished)
        return task

    def _finished(self, task: asyncio.Future[Any]) -> None:
        self._inflight.discard(task)
        if not task.cancelled() and task.exception() is not None:
            # Whoever awaits it gets it too; one that does not (the seat) has this line.
            log.error("trial %s: %s", self.trial.id, task.exception())

    async def settled(self) -> None:
        """Return once every control in flight has landed (or failed) and been recorded."""
        while self._inflight:
            await asyncio.gather(*list(self._inflight), return_exceptions=True)

    def _begin(self, action: str, *allowed: Any) -> None:
        """Refuse a control the trial's state does not allow, or one of a trial whose end is
        being stored (call with ``lock`` held)."""
        trial = self.trial
        if trial.ended is not None and trial.state not in ("finished", "interrupted"):
            raise Conflict(
                f"cannot {action} trial {trial.id}: its end is being recorded; "
                f"{action} is allowed when it is {' or '.join(allowed)}"
            )
        trial._require(action, *allowed)

    def _stored(self, state: str, t: float, kind: str, data: dict[str, Any]) -> None:
        """A landed control's event, and the trial's state unless its end came first."""
        trial = self.trial
        with self.lock:
            if trial.ended is None:
                trial.recorder.update_trial(trial.id, state=state)
            trial.recorder.event(trial.id, t, kind, data)

    # -- the controls -------------------------------------------------------------------------

    def pause(self, reason: str = "pause", by: PausedBy = "experimenter") -> asyncio.Future[float]:
        """running -> paused: no more ticks (real robots get zero at once)."""
        trial = self.trial
        with self.lock:
            self._begin("pause", "running")
            trial.state = "paused"
            trial.pause_reason = reason
            trial.paused_by = by

        def paused(t: float) -> float:
            trial._halt_robots()  # real robots (never in a worker): zeroed at once
            self._stored("paused", t, "pause", {"reason": reason, "by": by})
            return t

        landing = self._land("pause", trial.runner.pause, "pause", (), paused)
        trial.status(reason)  # now: the clients' messages keep the order of the controls
        return landing

    def resume(self, reason: str = "resume") -> asyncio.Future[float]:
        """paused -> running. On robots whose driver is still unhealthy, the first tick
        pauses the trial again (by the driver), and it resumes once the driver is well."""
        trial = self.trial
        with self.lock:
            self._begin("resume", "paused")
            trial.state = "running"
            trial.pause_reason = None
            trial.paused_by = None

        def resumed(t: float) -> float:
            self._stored("running", t, "resume", {"reason": reason})
            return t

        landing = self._land("resume", trial.runner.resume, "resume", (), resumed)
        trial.status(reason)
        return landing

    def estop(self) -> asyncio.Future[float]:
        """Emergency stop: no more ticks, every body's velocity zeroed at once, input zeroed;
        the trial is paused (reason ``estop``) and can be resumed or stopped. The trial time
        it stopped at is the future's."""
        trial = self.trial
        with self.lock:
            self._begin("emergency-stop", "running", "paused")
            was = "running" if trial.state == "running" else "paused"
            trial.state = "paused"
            trial.pause_reason = "estop"
            trial.paused_by = "experimenter"
        gate = trial.seat.gate
        gate.zero()
        remote = trial.remote
        if remote is not None:  # a worker reads the command from the trial's slot
            remote.command(gate.command)

        def stopped(t: float) -> float:
            self._stored("paused", t, "estop", {"was": was})
            return t

        # One step here, one request to a worker (pause and halt between two ticks).
        landing = self._land("emergency-stop", trial.runner.estop, "estop", (), stopped)
        trial.status("estop")
        return landing

    def take_over(self) -> asyncio.Future[None]:
        """The scenario's operator model drives from now (the participant left), with the
        trial's gain and vmax. In a worker the control flips once its model is there (the
        tick would otherwise find ``model`` without one), to whoever drives by then."""
        trial = self.trial
        trial.model = takeover_model(trial.scenario, trial.gain, trial.vmax)
        trial._control = "model"
        remote = trial.remote
        if remote is None:
            return self._land("take over", lambda: None, "take_over", (), lambda _: None)
        args = (trial.scenario, trial.gain, trial.vmax)

        def there(_: None) -> None:
            remote.command(control=trial.control)

        return self._land("take over", lambda: remote.take_over(*args), "take_over", args, there)

    def set_params(self, planned: Plan) -> asyncio.Future[list[dict[str, Any]]]:
        """Apply a planned change (``LiveTrial.plan_params``); each change is recorded as a
        ``param`` event at the trial time it landed at. A plan made on parameters that
        changed since is made again first. The future of the changes applied."""
        trial = self.trial
        trial._require("change parameters of", "created", "running", "paused")
        remote = trial.remote
        if remote is None or not remote.started:
            done: asyncio.Future[list[dict[str, Any]]] = trial.loop.create_future()
            done.set_result(self._params_here(planned))
            return done
        return self._task("change parameters of", self._params_there(planned))

    def _fresh(self, planned: Plan) -> Plan:
        current = self.trial.current
        return planned if planned.base is current else plan(current, planned.values())

    def _params_here(self, planned: Plan) -> list[dict[str, Any]]:
        trial = self.trial
        planned = self._fresh(planned)
        t = trial.runner.t
        if planned.links:
            t = trial.runner.relink(planned.scenario)  # all or nothing
        applied = self._applied(planned, t)
        remote = trial.remote
        if remote is not None:  # not started: kept for the worker to replay
            remote.retune(trial.gain, trial.vmax)
        return applied

    async def _params_there(self, planned: Plan) -> list[dict[str, Any]]:
        trial = self.trial
        action = "change parameters of"
        async with self._params:  # each planned on the one before
            trial._require(action, "created", "running", "paused")
            remote = trial.remote
            assert remote is not None
            planned = self._fresh(planned)
            t = trial.runner.t
            try:
                if planned.links:
                    t = await remote.ask("relink", planned.scenario)  # all or nothing
                applied = self._applied(planned, t)
                await remote.ask("retune", trial.gain, trial.vmax)
            except WorkerLost as exc:
                raise await self._lost(action, exc) from None
            return applied

    def _applied(self, planned: Plan, t: float) -> list[dict[str, Any]]:
        """The plan is the trial's now: its parameters, its model, its ``param`` events."""
        trial = self.trial
        trial.current = s = planned.scenario
        trial.gain, trial.vmax = s.operator.gain, s.operator.vmax
        retune(trial.model, trial.gain, trial.vmax)
        applied = []
        for c in planned.changes:
            data = {"field": c.field, "value": c.value, "previous": c.previous}
            trial.recorder.event(trial.id, t, "param", data)
            applied.append({**data, "t": t})
        return applied
