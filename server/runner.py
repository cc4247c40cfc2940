"""The real-time loop: one ``Simulation`` stepped at ``sim.dt`` on a thread of its own, or
with other trials on a ``server.tickgroup.TickGroup``'s thread (a worker's trials).

Why a thread and not the event loop: asyncio's selector sleeps in whole milliseconds, so at
dt = 1 ms an event-loop tick is late by up to a period every time and the websocket fan-out
(50 observers at 60 Hz) sits in the same queue as the ticks. A dedicated thread waiting on
``Event.wait(timeout)`` (a futex with a nanosecond timeout, no busy waiting) wakes within
a small fraction of a tick on Linux (docs/speed.md), and the event loop only ever
reads the newest tick (``latest``) when a display frame is due.

Deadlines are absolute, on ``time.monotonic()``: tick k is due at start + k dt (shifted by
pauses). A tick that starts more than one period late is an *overrun*; the loop then catches
up by stepping without waiting, so the trial time keeps up with the wall clock. If it falls
more than ``RESYNC`` behind (the machine stalled), it gives up catching up and restarts its
deadlines from now, counting a *resync*: a trial then runs longer in wall time than in trial
time, and says so. In a ``TickGroup`` "now" is the group's next grid point (at most one dt
later), so that the group's trials of one dt share their deadlines; the tick itself
(:meth:`Runner._tick`) is the same code either way.

Everything that changes the simulation from outside (a live parameter change, an emergency
stop, pause) takes ``lock``, which the thread holds while it steps: changes land between two
ticks, at a known trial time. They are named operations (:meth:`Runner.halt`,
:meth:`Runner.relink`, :meth:`Runner.link_state`), the same that a trial stepped in a worker
process gets through ``server.remote.ProcessRunner``.

On real robots a ``check`` runs after every tick (a plain read of what the driver judged the
tick's command by): when it gives a reason, the runner pauses itself before the next tick and
reports the reason with ``on_check``. An exception inside the loop (a tick, the input) ends
the trial: the runner hands over the rows it has and calls ``on_end("error")``, and
``error`` holds the exception; whoever owns the plant closes it there, which zeroes robots.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

from server.shown import ShownRing, shown_ring
from server.simulation import Simulation

# What a runner tells of its ticks lives in server.ticks; imported from here as before.
from server.ticks import (
    LATENESS_BIN,
    LATENESS_BINS,
    FloatArray,
    Latest,
    LinkSnapshot,
    Timing,
    raise_priority,
)
from server.ticks import lateness_quantile as _percentile

if TYPE_CHECKING:
    from server.scenario import Scenario
    from server.tickgroup import TickGroup

__all__ = [
    "BATCH_SECONDS",
    "HANDOFF_SLEEP",
    "LATENESS_BIN",
    "LATENESS_BINS",
    "RESYNC",
    "Check",
    "EndReason",
    "FloatArray",
    "Input",
    "Latest",
    "LinkSnapshot",
    "Runner",
    "Timing",
    "_percentile",
    "raise_priority",
]

log = logging.getLogger(__name__)

#: Seconds of samples the runner gathers before it hands them to the recorder.
BATCH_SECONDS = 0.25
#: Behind by more than this (s), the runner stops catching up and restarts its deadlines.
RESYNC = 0.25
#: handoff(): how long the calling thread sleeps at a time (s).
HANDOFF_SLEEP = 50e-6

#: What the input function returns: u_h (m/s), the seq the frames echo (that of the
#: participant command applied, -1 for none) and whether the participant's command was stale
#: (``server.command.applied``: the dead-man rule zeroed it); None when no human drives the
#: tick (a model, zero control), which the stale share does not count.
Input = Callable[[float, FloatArray], tuple[float, float, int, "bool | None"]]
EndReason = Literal["duration", "stop", "error"]
#: After each tick: None to go on, or why to pause (a sentence for the console).
Check = Callable[[], "str | None"]


class Runner:
    """Steps a simulation in real time on its own thread.

    Parameters
    ----------
    sim : Simulation
        Stepped only by this runner's thread once started.
    ticks : int
        Ticks until the trial ends by itself.
    input : callable (t, z) -> (uh_x, uh_y, seq, stale)
        Called in the runner's thread before each tick with the tick's time (s) and z (m,
        shape (2,), a view valid during the call); ``stale`` (bool, or None when no human
        drives) is counted for :attr:`Timing.stale_share`.
    on_batch : callable (k0, rows)
        Receives every ``BATCH_SECONDS`` the sample rows (k, sim.layout.width) of ticks k0..,
        in the runner's thread; it must not block (hand them to a queue).
    on_end : callable (reason)
        Called once in the runner's thread after the last tick, after the last batch, with
        ``"duration"``, ``"stop"`` or ``"error"`` (then :attr:`error` is the exception).
    realtime : bool
        Ask the OS for a real-time priority for the runner's thread (``raise_priority``).
    check : callable () -> str or None, optional
        Called in the runner's thread after every tick, under ``lock``; it must be cheap.
        A reason (str) pauses the runner before the next tick.
    on_check : callable (reason, t), optional
        Called in the runner's thread, outside ``lock``, when ``check`` paused the runner,
        with the reason and the trial time it paused at (s); it must not block.
    shown : ShownRing, optional
        Where every tick's row goes too, for the participant's frame under a display link
        (``server.shown``); swapped only under ``lock``.
    group : TickGroup, optional
        Step on the group's thread with its other trials (``server.tickgroup``), on its
        tick grid, instead of on a thread of its own.
    """

    def __init__(
        self,
        sim: Simulation,
        ticks: int,
        input: Input,
        on_batch: Callable[[int, FloatArray], None],
        on_end: Callable[[EndReason], None],
        realtime: bool = True,
        check: Check | None = None,
        on_check: Callable[[str, float], None] | None = None,
        shown: ShownRing | None = None,
        group: TickGroup | None = None,
    ) -> None:
        self.sim = sim
        self.group = group
        self.shown = shown
        self.ticks = ticks
        self.dt = sim.dt
        self._input = input
        self._on_batch = on_batch
        self._on_end = on_end
        self._check = check
        self._on_check = on_check
        self.error: BaseException | None = None
        self.lock = threading.Lock()
        # A group's runners share its event: any change to one wakes the group's thread.
        self._wake = threading.Event() if group is None else group.wake
        self._paused = True
        self._was_paused = False
        self._started = False
        self._over = threading.Event()  # set once on_end has run
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._layout = sim.layout
        self._batch = max(1, round(BATCH_SECONDS / self.dt))
        # The batch being filled: rows of ticks k0.., i of them so far.
        self._buf = self._layout.empty(self._batch)
        self._k0, self._i = sim.k, 0
        # The next tick not yet started is due at origin + j dt (time.monotonic()).
        self._origin, self._j = 0.0, 0
        self.latest = Latest(sim.k, sim.sample().row.copy(), -1)
        self.overruns = 0
        self.resyncs = 0
        self._hist = [0] * LATENESS_BINS
        self._late_max = 0.0
        self._counted = 0
        self.human_ticks = 0
        self.stale_ticks = 0
        # time.monotonic() at which the next tick not yet started is due; inf while not
        # running. Read by handoff() in other threads (a float: swapped whole).
        self._due = math.inf
        self.realtime = realtime
        self.priority = "normal"

    # -- control (any thread) ----------------------------------------------------------------

    @property
    def started(self) -> bool:
        return self._started

    @property
    def alive(self) -> bool:
        if self._thread is not None:
            return self._thread.is_alive()
        return self._started and not self._over.is_set()

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def t(self) -> float:
        """Trial time of the next tick (s)."""
        return self.sim.k * self.dt

    def start(self) -> None:
        """Start stepping now."""
        if self._started:
            raise RuntimeError("a runner starts once")
        self._paused = False
        self._started = True
        if self.group is not None:
            try:
                self.group.add(self)
            except BaseException:
                self._started, self._paused = False, True  # the group is closed: not started
                raise
            return
        self._thread = threading.Thread(target=self._loop, name="hrn-runner", daemon=True)
        self._thread.start()

    def pause(self) -> float:
        """Stop stepping after the current tick; return the trial time it paused at."""
        with self.lock:
            self._paused = True
            t = self.t
        self._wake.set()
        return t

    def resume(self) -> float:
        """Step again, deadlines restarting from now; return the trial time."""
        with self.lock:
            self._paused = False
            t = self.t
        self._wake.set()
        return t

    def stop(self, timeout: float = 5.0) -> None:
        """End the trial after the current tick and wait for ``on_end`` to have run."""
        with self.lock:
            self._stopping = True
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        elif self.group is not None and self._started and not self.group.stepping():
            self._over.wait(timeout)

    # -- the named changes between two ticks (a worker's trial gets the same) -----------------

    #: The worker process that steps this runner (None: this process).
    worker: int | None = None

    @property
    def stepped(self) -> int:
        """Ticks stepped so far (the index of the next tick)."""
        return self.sim.k

    def estop(self) -> float:
        """An emergency stop in one step: no more ticks after the current one, and every
        body's velocity zeroed (``plant.halt``) before the next could start; return the
        trial time it stopped at."""
        with self.lock:
            self._paused = True
            self.sim.plant.halt()
            t = self.t
        self._wake.set()
        return t

    def halt(self) -> float:
        """Zero every body's velocity now (``plant.halt``: an emergency stop, robots zeroed),
        between two ticks; return the trial time."""
        with self.lock:
            self.sim.plant.halt()
            return self.t

    def relink(self, changed: Scenario) -> float:
        """Apply a live link change (``Simulation.apply_links``: all or nothing) between two
        ticks, the shown ring following the new display link; return the trial time."""
        with self.lock:
            sim = self.sim
            sim.apply_links(changed)
            self.shown = shown_ring(changed, sim.layout.width, sim.dt, self.shown)
            return self.t

    def link_state(self) -> tuple[LinkSnapshot, float]:
        """The channel's links now, between two ticks, and the trial time."""
        with self.lock:
            return LinkSnapshot.of(self.sim), self.t

    def edge_delays(self) -> list[float]:
        """Each edge's constant delay now (s, on the tick grid)."""
        with self.lock:
            delays: list[float] = (self.sim.channel.edge_ticks * self.dt).tolist()
            return delays

    def shown_row(self, k: int) -> FloatArray | None:
        """Tick k's row from the shown ring (None: no display link, or no longer held)."""
        ring = self.shown
        return None if ring is None else ring.get(k)

    def timing(self) -> Timing:
        hist, total = list(self._hist), self._counted
        human, stale = self.human_ticks, self.stale_ticks
        return Timing(
            ticks=total,
            overruns=self.overruns,
            resyncs=self.resyncs,
            lateness_p50=_percentile(hist, total, 0.50),
            lateness_p99=_percentile(hist, total, 0.99),
            lateness_max=self._late_max,
            priority=self.priority,
            stale_share=stale / human if human else 0.0,
            human_ticks=human,
        )

    def handoff(self) -> None:
        """Sleep until a tick that is due has started, if one is (for at most a period).

        For the event loop, before each websocket send. A frame goes to 50 sockets in a
        row, and each write releases the GIL for the syscall and takes it straight back.
        CPython's GIL passes to a waiting thread only once the holder kept it a whole
        switch interval, and every release restarts that interval, so the runner woken
        at its deadline waited for the end of the whole fan-out (most of the overruns:
        docs/speed.md). A sleep releases the GIL long enough for the runner to take it.
        A runner more than a period behind (overloaded) gets no handoff: it would not
        catch up by it, and every send would wait.
        """
        due = self._due
        now = time.monotonic()
        while due <= now < due + self.dt and self._due == due:
            time.sleep(HANDOFF_SLEEP)
            now = time.monotonic()

    # -- the loop (runner thread) ------------------------------------------------------------

    def _loop(self) -> None:
        if self.realtime:
            self.priority = raise_priority()
        monotonic, wake = time.monotonic, self._wake
        self._restart(monotonic())
        reason: EndReason = "stop"
        try:
            while True:
                wake.clear()
                due = self._next_due(monotonic())
                if due is None:
                    break
                delay = due - monotonic()
                if delay > 0:
                    # Untimed while paused; either returns early on pause, resume or stop.
                    wake.wait(None if due == math.inf else delay)
                    continue
                if self._tick():
                    reason = "duration"
                    break
        except Exception as exc:
            reason = self._failed(exc)
        self._finish(reason)

    # -- one tick, the same for a thread of its own and a TickGroup (stepping thread) --------

    def _restart(self, now: float) -> None:
        """Deadlines from ``now`` on: at once on a thread of its own, at the next point of the
        trial's grid (``TickGroup.grid``) in a group."""
        group = self.group
        if group is None:
            self._origin, self._j = now, 0
        else:
            self._origin, self._j = group.grid(self, now)

    def _next_due(self, now: float) -> float | None:
        """When the next tick is due (``time.monotonic()``; inf while paused), a resume's
        deadlines restarted from ``now``; None once stopping."""
        if self._stopping:
            return None
        if self._paused:
            self._was_paused = True
            self._due = math.inf
            return math.inf
        if self._was_paused:
            # Deadlines restart from the resume: the pause is not time to catch up on.
            self._restart(now)
            self._was_paused = False
        due = self._due = self._origin + self._j * self.dt
        return due

    def _tick(self) -> bool:
        """Step the tick that is due (none if paused or stopped meanwhile); True once the
        trial reached its duration."""
        sim, dt = self.sim, self.dt
        deadline = self._origin + self._j * dt
        why: str | None = None
        paused_at = 0.0
        with self.lock:
            if self._paused or self._stopping:
                return False
            now = time.monotonic()
            late = now - deadline
            self._due = self._origin + (self._j + 1) * dt  # this one has started (handoff)
            self._hist[min(int(late / LATENESS_BIN), LATENESS_BINS - 1)] += 1
            self._counted += 1
            if late > self._late_max:
                self._late_max = late
            if late > dt:
                self.overruns += 1
            row = self._buf[self._i]
            uh_x, uh_y, seq, stale = self._input(sim.k * dt, sim.z_view)
            if stale is not None:
                self.human_ticks += 1
                if stale:
                    self.stale_ticks += 1
            shown = self.shown
            if shown is None:
                sim.step((uh_x, uh_y), row)  # the command as sent (the command link is in it)
                self.latest = Latest(sim.k - 1, row, seq)
            else:
                # The tick shown at this row's tick (as its zshown), read before the step.
                seen = sim.shown_tick
                sim.step((uh_x, uh_y), row)
                shown.put(sim.k - 1, row)
                self.latest = Latest(sim.k - 1, row, seq, seen)
            self._i += 1
            done = sim.k >= self.ticks
            if self._check is not None and not done:
                why = self._check()
                if why is not None:
                    self._paused = True
                    paused_at = self.t
        if self._i == len(self._buf) or done:
            self._on_batch(self._k0, self._buf[: self._i])
            self._buf = self._layout.empty(self._batch)
            self._k0, self._i = sim.k, 0
        if done:
            return True
        if why is not None and self._on_check is not None:
            self._on_check(why, paused_at)
        self._j += 1
        if now - (self._origin + self._j * dt) > RESYNC:
            self.resyncs += 1
            self._restart(now)
        return False

    def _failed(self, exc: Exception) -> EndReason:
        # Whatever it was, the trial cannot go on: end it, so that its owner closes the
        # plant (zeroing real robots) and records why.
        self.error = exc
        log.exception("runner: tick %d failed", self.sim.k)
        return "error"

    def _finish(self, reason: EndReason) -> None:
        """The rows not yet handed over, then ``on_end``; once."""
        self._due = math.inf
        if self._i:
            self._on_batch(self._k0, self._buf[: self._i])
            self._i = 0
        try:
            self._on_end(reason)
        finally:
            self._over.set()
