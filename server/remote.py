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
- pause, resume, halt, relink, retune, take_over and timing are requests to the worker (a
  pipe round trip, landing between two ticks there); stop waits until the trial's end is
  recorded, as ``Runner.stop`` does;
- the rows arrive every ``BATCH_SECONDS`` as raw bytes and go to the recorder at once; the
  links' state arrives at ``LINKS_RATE``; the end arrives once, after the last rows.

A worker that dies ends the trial as ``interrupted`` (:meth:`ProcessRunner.lost`) at its
last batch received: the rows stored are all the trial has, and its ticks say so.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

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
        if self._ended:  # the end's (a worker that died left none: what this process has)
            return self._timing or self._local.timing()
        worker = self._worker
        if worker is None:
            return self._local.timing()
        try:
            timing: Timing | None = worker.request("timing", self._handle)
        except WorkerLost:
            return self._local.timing()
        if timing is None:  # the worker holds it no more: it ended there, its end is on its way
            return self._timing or self._local.timing()
        return timing

    # -- control -------------------------------------------------------------------------------

    def start(self) -> None:
        """Place the trial on a worker and start stepping there now."""
        if self._worker is not None:
            raise RuntimeError("a runner starts once")
        sim = self._local.sim
        slot = Slot.create(sim.layout.width)
        latest = self._local.latest
        slot.put_tick(sim.k, latest, None, 0, 0)
        slot.put_command(self._cmd, self._control)
        worker, handle = self.pool.place(self)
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

    def _request(self, kind: str, *args: Any) -> Any:
        """A request to the worker; None when the worker is gone (its death ends the
        trial)."""
        assert self._worker is not None
        try:
            return self._worker.request(kind, self._handle, *args)
        except WorkerLost:
            return None

    def pause(self) -> float:
        if self._worker is None:
            return self._local.pause()
        t = self._request("pause")
        return self.t if t is None else float(t)

    def resume(self) -> float:
        if self._worker is None:
            return self._local.resume()
        t = self._request("resume")
        return self.t if t is None else float(t)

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

    def halt(self) -> float:
        if self._worker is None:
            self._ops.append(("halt",))
            return self._local.halt()
        t = self._request("halt")
        return self.t if t is None else float(t)

    def relink(self, changed: Scenario) -> float:
        if self._worker is None:
            t = self._local.relink(changed)
            self._ops.append(("relink", changed))
            return t
        reply = self._request("relink", changed)
        if reply is None:
            return self.t
        t, self._edges = reply
        return float(t)

    def link_state(self) -> tuple[LinkSnapshot, float]:
        links = self._links
        return self._local.link_state() if links is None else links

    def edge_delays(self) -> list[float]:
        return self._local.edge_delays() if self._edges is None else list(self._edges)

    def retune(self, gain: float, vmax: float) -> None:
        """A live ``operator.gain``/``operator.vmax`` for the worker's model."""
        self._change(("retune", gain, vmax))

    def take_over(self, scenario: Scenario, gain: float, vmax: float) -> None:
        """The worker's model becomes a fresh ``takeover_model`` (the control follows)."""
        self._change(("take_over", scenario, gain, vmax))

    def _change(self, op: Op) -> None:
        if self._worker is None:
            self._ops.append(op)
        else:
            self._request(op[0], *op[1:])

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

    def batch(self, k0: int, rows: FloatArray) -> None:
        self._batched = k0 + len(rows)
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
        self.ended(lost(self._batched, self.dt, why, None))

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
