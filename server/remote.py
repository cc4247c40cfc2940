"""A live trial stepped in a worker process, seen from the API process: :class:`ProcessRunner`
has :class:`server.runner.Runner`'s interface (start, pause, resume, stop, ``latest``, ``t``,
``timing()``, ``overruns``, the named changes ``halt``, ``relink``, ``link_state``), so that
``LiveTrial`` does not care where its ticks run.

Until it starts, the trial's simulation is the API process's own, never stepped (a local
``Runner`` that is never started answers for it): a change made before the start lands
there and is kept, and the worker replays every one of them in order on the simulation it
builds from the same scenario, so the worker starts from exactly the state the API process
would have started from. From the start on:

- the newest tick comes from the trial's shared slot (``server.slots``), read when a frame
  is due, never pickled; so do the overruns;
- the participant's command and the control go into the slot whenever they change
  (:meth:`ProcessRunner.command`); the worker applies the dead-man rule to it each tick;
- pause, resume, estop, halt, relink, retune and take_over are requests to the worker (a
  pipe round trip, landing between two ticks there): :meth:`ProcessRunner.ask` from the
  event loop, which awaits the reply and runs on meanwhile, :meth:`ProcessRunner.call`
  (and the ``Runner`` methods of the same names) from a thread that may block; stop waits
  until the trial's end is recorded, as ``Runner.stop`` does;
- the rows arrive every ``BATCH_SECONDS`` as raw bytes, with the runner's timing so far in
  the same message, and go to the recorder at once; the links' state arrives at
  ``LINKS_RATE``; the end arrives once, after the last rows.

A worker that dies ends the trial as ``interrupted`` (:meth:`ProcessRunner.lost`) at its
last batch received: the rows stored are all the trial has, its ticks say so, and its
timing is the one that came with that batch.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any, Literal

from server.command import Accepted
from server.ends import TrialEnd, lost
from server.runner import FloatArray, Latest, LinkSnapshot, Runner, Timing
from server.scenario import Scenario
from server.shown import ShownRing
from server.simulation import Simulation
from server.slots import Slot, Tick
from server.steering import Control
from server.workerproc import Create, Op
from server.workers import Worker, WorkerLost

if TYPE_CHECKING:
    from server.workers import WorkerPool

log = logging.getLogger(__name__)

_NO_COMMAND: Accepted = (0.0, 0.0, -1, float("-inf"))

#: The named changes a worker's trial gets (``server.workerproc``: pause, resume, estop,
#: halt, relink, retune, take_over).
Change = Literal["pause", "resume", "estop", "halt", "relink", "retune", "take_over"]


async def _now(value: Any) -> Any:
    """A result already there, as an awaitable (a change made before the start)."""
    return value


def _never(t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
    raise AssertionError("the API process never steps a trial placed on a worker")


class ProcessRunner:
    """The API process's side of one trial stepped in a worker (see the module docstring).

    Parameters
    ----------
    pool : WorkerPool
    trial : str
        The trial's id (for the pool's view and the log).
    sim : Simulation
        The trial's simulation in this process: stepped by nobody; the base of the changes
        made before the start.
    ticks : int
        Ticks until the trial ends by itself.
    scenario : Scenario
        The scenario ``sim`` was built from.
    operator : str or None
        The operator model spec that drives the trial.
    deadman : float
        The dead-man timeout of the participant's commands (s).
    on_batch : callable (k0, rows)
        Every batch of rows (reader thread of the worker).
    on_end : callable (TrialEnd)
        Once, after the last batch (a thread of its own).
    shown : ShownRing, optional
        The shown ring, until the start (the worker keeps its own after).
    realtime : bool
        Whether the worker's runner thread asks for a real-time priority.
    """

    def __init__(
        self,
        pool: WorkerPool,
        trial: str,
        sim: Simulation,
        ticks: int,
        scenario: Scenario,
        operator: str | None,
        deadman: float,
        on_batch: Callable[[int, FloatArray], None],
        on_end: Callable[[TrialEnd], None],
        shown: ShownRing | None = None,
        realtime: bool = True,
    ) -> None:
        self.pool = pool
        self.trial = trial
        self.ticks = ticks
        self.dt = sim.dt
        self._scenario = scenario
        self._operator = operator
        self._deadman = deadman
        self._on_batch = on_batch
        self._on_end = on_end
        self._realtime = realtime
        # Answers for the trial until it starts (never started itself).
        self._local = Runner(sim, ticks, _never, on_batch, lambda reason: None, False, shown=shown)
        self._ops: list[Op] = []
        self._worker: Worker | None = None
        self._handle = 0
        self._slot: Slot | None = None
        self._cmd: Accepted = _NO_COMMAND
        self._control: Control = "human"
        self._links: tuple[LinkSnapshot, float] | None = None
        self._edges: list[float] | None = None
        self._timing: Timing | None = None
        self._pushed: Timing | None = None  # with the newest batch
        self._final: Tick | None = None
        self._shown: tuple[int, FloatArray] | None = None
        self._batched = sim.k  # ticks whose rows arrived
        self._ended = False
        self._ending = False
        self._end_lock = threading.Lock()
        self._done = threading.Event()
        self.error: BaseException | None = None

    # -- state ---------------------------------------------------------------------------------

    @property
    def started(self) -> bool:
        return self._worker is not None

    @property
    def alive(self) -> bool:
        return self._worker is not None and not self._ended

    @property
    def worker(self) -> int | None:
        """The index of the worker that steps the trial (None before the start)."""
        return None if self._worker is None else self._worker.index

    @property
    def gone(self) -> str | None:
        """Why the worker that steps the trial is gone (None: it is not, or none yet)."""
        return None if self._worker is None else self._worker.dead

    @property
    def worker_pid(self) -> int | None:
        return None if self._worker is None else self._worker.pid

    @property
    def shown(self) -> ShownRing | None:
        """The shown ring before the start (after it, the worker's is not here)."""
        return self._local.shown

    def _tick(self) -> Tick | None:
        if self._final is not None:
            return self._final
        slot = self._slot
        return None if slot is None else slot.tick()

    @property
    def latest(self) -> Latest:
        tick = self._tick()
        if tick is None:
            return self._local.latest
        if tick.shown_at is not None and tick.shown_row is not None:
            self._shown = (tick.shown_at, tick.shown_row)
        return tick.latest

    def shown_row(self, k: int) -> FloatArray | None:
        """Tick k's row from the shown ring: the one read with the newest tick, if it is
        k's (None: not held; the frame falls back to the newest row's zshown)."""
        if self._slot is None and self._final is None:
            return self._local.shown_row(k)
        shown = self._shown
        return shown[1] if shown is not None and shown[0] == k else None

    @property
    def stepped(self) -> int:
        tick = self._tick()
        return self._local.stepped if tick is None else tick.stepped

    @property
    def t(self) -> float:
        """Trial time of the next tick (s)."""
        return self.stepped * self.dt

    @property
    def overruns(self) -> int:
        tick = self._tick()
        return 0 if tick is None else tick.overruns

    def timing(self) -> Timing:
        """The timing the worker sent with its newest batch of rows (at most
        ``BATCH_SECONDS`` old; no request, so a view of the trial never waits for the
        worker), the end's once ended; before the first batch, the local runner's."""
        if self._ended and self._timing is not None:
            return self._timing
        pushed = self._pushed
        return self._local.timing() if pushed is None else pushed

    # -- control -------------------------------------------------------------------------------

    def start(self) -> None:
        """Place the trial on a worker and start stepping there now."""
        if self._worker is not None:
            raise RuntimeError("a runner starts once")
        sim = self._local.sim
        try:
            worker, handle = self.pool.place(self)
        except WorkerLost as exc:  # the pool closed: the server is shutting down
            self.lost(str(exc))
            return
        slot = Slot.create(sim.layout.width)
        slot.put_tick(sim.k, self._local.latest, None, 0, 0)
        slot.put_command(self._cmd, self._control)
        self._slot, self._worker, self._handle = slot, worker, handle
        spec = Create(
            trial=self.trial,
            scenario=self._scenario,
            operator=self._operator,
            ticks=self.ticks,
            deadman=self._deadman,
            slot=slot.name,
            width=sim.layout.width,
            ops=tuple(self._ops),
            realtime=self._realtime,
        )
        try:
            worker.send("create", handle, spec)
            worker.send("start", handle)
        except WorkerLost as exc:
            self.lost(str(exc))

    def stop(self, timeout: float = 5.0) -> None:
        """End the trial after the current tick and wait (at most ``timeout`` s) for its end
        to have been recorded."""
        worker = self._worker
        if worker is None or self._ended:
            return
        try:
            worker.send("stop", self._handle)
        except WorkerLost:
            return  # its death ends the trial
        self._done.wait(timeout)

    def handoff(self) -> None:
        """Nothing to hand off: the tick does not share this process's GIL."""

    # -- the named changes ---------------------------------------------------------------------

    def call(self, kind: Change, *args: Any) -> Any:
        """A named change, from a thread that may block (not the event loop's: :meth:`ask`):
        before the start applied to the local simulation and kept for the worker to replay;
        after it, a request that waits for the worker's reply. Its result (the trial time
        it landed at...; a worker gone answers with the last time known, its death ends
        the trial)."""
        if self._worker is None:
            return self._before_start(kind, args)
        try:
            reply = self._worker.request(kind, self._handle, *args)
        except WorkerLost:
            reply = None
        return self._landed(kind, reply)

    def ask(self, kind: Change, *args: Any) -> Awaitable[Any]:
        """:meth:`call` from the event loop: sent now (so changes reach the worker in the
        order they were made), its result awaited while the loop runs on. A worker gone (or
        silent past ``REPLY_TIMEOUT``) raises WorkerLost, naming it, from the await."""
        if self._worker is None:
            return _now(self._before_start(kind, args))
        return self._reply(kind, self._worker.ask(kind, self._handle, *args))

    async def _reply(self, kind: Change, reply: Awaitable[Any]) -> Any:
        return self._landed(kind, await reply)

    def _before_start(self, kind: Change, args: tuple[Any, ...]) -> Any:
        local = self._local
        if kind == "pause":
            return local.pause()
        if kind == "resume":
            return local.resume()
        if kind == "estop":
            return local.estop()
        result: Any = None  # retune, take_over: the model is the worker's
        if kind == "halt":
            result = local.halt()
        elif kind == "relink":
            result = local.relink(args[0])  # all or nothing: not kept when it raises
        self._ops.append((kind, *args))
        return result

    def _landed(self, kind: Change, reply: Any) -> Any:
        """The worker's reply as the change's result (None: the worker no longer has the
        trial, or is gone; the last trial time known stands in)."""
        if kind in ("retune", "take_over"):
            return None
        if reply is None:
            return self.t
        if kind == "relink":
            t, self._edges = reply
            return float(t)
        return float(reply)

    def pause(self) -> float:
        t: float = self.call("pause")
        return t

    def resume(self) -> float:
        t: float = self.call("resume")
        return t

    def estop(self) -> float:
        """Pause and halt in one request (the worker does both between two ticks)."""
        t: float = self.call("estop")
        return t

    def halt(self) -> float:
        t: float = self.call("halt")
        return t

    def relink(self, changed: Scenario) -> float:
        t: float = self.call("relink", changed)
        return t

    def link_state(self) -> tuple[LinkSnapshot, float]:
        links = self._links
        return self._local.link_state() if links is None else links

    def edge_delays(self) -> list[float]:
        return self._local.edge_delays() if self._edges is None else list(self._edges)

    def retune(self, gain: float, vmax: float) -> None:
        """A live ``operator.gain``/``operator.vmax`` for the worker's model."""
        self.call("retune", gain, vmax)

    def take_over(self, scenario: Scenario, gain: float, vmax: float) -> None:
        """The worker's model becomes a fresh ``takeover_model`` (the control follows)."""
        self.call("take_over", scenario, gain, vmax)

    def command(self, cmd: Accepted | None = None, control: Control | None = None) -> None:
        """The participant's accepted command (raw) or the control changed (event loop)."""
        if cmd is not None:
            self._cmd = cmd
        if control is not None:
            self._control = control
        slot = self._slot
        if slot is not None:
            slot.put_command(self._cmd, self._control)

    # -- from the worker (its reader thread) ---------------------------------------------------

    def batch(self, k0: int, rows: FloatArray, timing: Timing) -> None:
        self._batched = k0 + len(rows)
        self._pushed = timing
        self._on_batch(k0, rows)

    def links(self, snap: LinkSnapshot, t: float) -> None:
        self._links = (snap, t)

    def ended(self, end: TrialEnd) -> None:
        """The trial's end: recorded in a thread of its own (the reader goes on); once."""
        with self._end_lock:
            if self._ending:
                return
            self._ending = True
        threading.Thread(target=self._finish, args=(end,), name="hrn-trial-end").start()

    def lost(self, why: str) -> None:
        """The worker died: the trial ends ``interrupted`` with ``why``, as far as its last
        batch of rows (what is stored; the ticks after it died with the worker)."""
        self.ended(lost(self._batched, self.dt, why, self._pushed))

    def _finish(self, end: TrialEnd) -> None:
        slot = self._slot
        if slot is not None:
            final = slot.tick()
            if final is not None:
                final.stepped = end.ticks
            self._final = final
            slot.close()
        if end.error is not None:
            self.error = RuntimeError(end.error)
        self._timing = end.timing
        self._ended = True
        try:
            self._on_end(end)
        except Exception:
            log.exception("trial %s: recording its end failed", self.trial)
        finally:
            self._done.set()
