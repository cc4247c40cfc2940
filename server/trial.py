"""A live trial: a Simulation, its real-time runner, its clients and its recording.

A :class:`LiveTrial` exists while a trial can still run (``created``, ``running``,
``paused``); :class:`server.registry.Trials` holds them and creates them. What flows where:

- the participant's websocket handler (``server.api.stream``) parses a message
  (``server.protocol``: strict, finite numbers) and calls :meth:`LiveTrial.command` (event
  loop), which is the trial's :class:`server.participant.Seat`'s (the seat also takes the
  participant's joins and leaves, and follows the disconnect policy): the trial's
  :class:`server.command.CommandGate` rate-limits and clamps the command and puts it in a
  slot the runner thread reads before each tick (a tuple swap: no lock on the tick's path);
  accepted commands are recorded one row each, dropped ones as counts;
- the runner thread steps the simulation, asks :meth:`_input` for u_h (the participant's
  command unless older than the dead-man timeout, an operator model's, or zero), and hands
  batches of sample rows to the recorder, whose writer thread also updates the live metrics;
- the broadcaster (event loop) reads the runner's newest tick at the display rate.

Where the ticks run: with a worker pool (``hrn serve --workers N``, the default) a simulated
trial's runner is a :class:`server.remote.ProcessRunner`, and the trial steps in a worker
process (``server.workerproc``); with ``--workers 0``, and always for a trial on real robots
(its driver's connection and watch stay in this process), it is a :class:`server.runner.Runner`
in this process. Both have the same interface and the same named changes between two ticks
(``halt``, ``relink``, ``link_state``); who drives (the control, the operator model) follows
``server.steering`` in either, and the end of the stepping is one ``server.ends.TrialEnd``.

The controls (pause, resume, estop, live parameters, a model taking over) are
``server.controls``'s: checked and changed now, on the event loop, recorded once they have
landed where the ticks run (a worker's reply awaited, never blocked on).

Lifecycle: created -> running <-> paused -> finished; a server that stops (or dies) while a
trial runs leaves it ``interrupted``, and so does an unhandled error in its tick. Every
change is recorded as an event at its trial time.

Real robots (a scenario with a ``[driver]`` table, docs/robots.md): :meth:`LiveTrial.begin`
connects when the trial starts, not when it is created (a created trial holds no robots), in
a worker thread and for at most ``READY_TIMEOUT`` s, and refuses while another live trial
holds the same robots. In ``closed`` mode the simulation is then rebuilt from the measured
poses (recorded in the trial's stored scenario). While it runs, a
:class:`server.drivers.watch.RobotWatch` pauses and resumes it as the driver's health goes.
Pause, stop, emergency stop, the end of the trial, server shutdown and an error in the tick
all zero the robots.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, Any

from server import degraded, protocol
from server.broadcast import Broadcaster, Client, Frames
from server.controls import Controls
from server.drivers.session import RobotSession
from server.drivers.watch import PausedBy, RobotWatch, connect, ready_event, robots_view
from server.ends import TrialEnd, end_of
from server.endstore import SHUTDOWN, interrupted_by, status_reason, store_end
from server.errors import Conflict
from server.hello import hello
from server.linkwatch import LinkWatch
from server.metrics import Metrics
from server.operator import OperatorModel, with_operator
from server.params import Plan, plan
from server.participant import Seat
from server.protocol import State
from server.recorder import FloatArray, Recorder, TrialRecord
from server.remote import ProcessRunner
from server.runner import EndReason, Runner, Timing
from server.scenario import Driver as DriverTable
from server.scenario import Scenario
from server.shown import shown_ring as _ring
from server.simulation import Simulation
from server.steering import Control, initial_model, steer

if TYPE_CHECKING:
    from server.workers import WorkerPool

log = logging.getLogger(__name__)

__all__ = ["SHUTDOWN", "LiveTrial"]


class LiveTrial:
    """One trial that can still run.

    Parameters
    ----------
    record : TrialRecord
    scenario : Scenario
        The resolved scenario (overrides applied).
    recorder : Recorder
    peers : callable () -> iterable of LiveTrial
        The server's other live trials, so that two trials never drive the same robots.
    admit : callable (LiveTrial) -> None, optional
        Raises (``AtCapacity``) when the server has no place for this trial to start
        (``Trials.admit``); called by every start before anything changes.
    pool : WorkerPool, optional
        Where a simulated trial steps (None: in this process).
    """

    def __init__(
        self,
        record: TrialRecord,
        scenario: Scenario,
        recorder: Recorder,
        peers: Callable[[], Iterable[LiveTrial]] = tuple,
        admit: Callable[[LiveTrial], None] | None = None,
        pool: WorkerPool | None = None,
    ) -> None:
        self.id = record.id
        self._admit = admit
        self.pool = pool
        self.record = record
        self.scenario = scenario
        self.recorder = recorder
        self.loop = asyncio.get_running_loop()
        self._peers = peers
        self.sim = sim = Simulation(scenario, live=True)
        self.n = sim.n
        self.state: State = "created"
        self.started: float | None = None
        self.ended: float | None = None
        self.pause_reason: str | None = None
        #: What the trial runs now: the scenario with its operator model and the live
        #: parameter changes so far (the base of the next change; ``scenario`` stays the
        #: one it was created with).
        self.current = self._with_model(scenario)
        self.display = scenario.display
        self.gain = scenario.operator.gain
        self.vmax = scenario.operator.vmax
        self.model_spec = record.operator
        self.model: OperatorModel | None = initial_model(scenario, record.operator)
        self._control: Control = "human"
        if record.operator:
            driven = with_operator(scenario, record.operator)
            self.gain, self.vmax = driven.operator.gain, driven.operator.vmax
            self._control = "model"
        #: The participant: its connection and commands (the runner reads their slot).
        self.seat = seat = Seat(self)
        self.controls = Controls(self)
        self.join, self.leave = seat.join, seat.leave
        self.command, self.rate_warning_due = seat.command, seat.rate_warning_due
        self.metrics = Metrics(
            sim.layout, sim.q_r, scenario.reference.tolerance, sim.dt, sim.motion.rest
        )
        self.metrics_now: dict[str, Any] | None = None
        self._interrupting = False
        self._interrupt_reason = SHUTDOWN
        self.finished = asyncio.Event()
        # Real robots: the session once started; who paused; connecting; shutting down.
        self.robots: RobotSession | None = None
        self.paused_by: PausedBy | None = None
        self.connecting = False
        self.closing = False
        self.watch: RobotWatch | None = None
        self.watch_links = LinkWatch(scenario.edge_list())
        self._links_failed = False
        self.runner = self._make_runner(sim)
        self.broadcaster = Broadcaster(
            self._frames(scenario, sim),
            latest=lambda: self.runner.latest,
            extras=lambda: (self.metrics_now, self.runner.overruns),
            rate=scenario.display.rate,
            links=self._links,
        )
        self.finished_task: asyncio.Task[None] | None = None
        self.broadcaster.start()

    def _with_model(self, scenario: Scenario) -> Scenario:
        return with_operator(scenario, self.record.operator) if self.record.operator else scenario

    def _make_runner(
        self, sim: Simulation, robots: RobotSession | None = None
    ) -> Runner | ProcessRunner:
        ticks = round(self.scenario.sim.duration / sim.dt)
        shown = _ring(self.current, sim.layout.width, sim.dt)
        if self.pool is not None and self.scenario.driver is None:
            return ProcessRunner(
                self.pool,
                self.id,
                sim,
                ticks,
                self.scenario,
                self.record.operator,
                self.seat.gate.deadman,
                on_batch=self._on_batch,
                on_end=self._on_end,
                shown=shown,
            )
        return Runner(
            sim,
            ticks=ticks,
            input=self._input,
            on_batch=self._on_batch,
            on_end=self._ended_here,
            check=None if robots is None else robots.tick_check,
            on_check=None if self.watch is None else self.watch.checked,
            shown=shown,
        )

    @property
    def remote(self) -> ProcessRunner | None:
        """The proxy of the worker that steps this trial (None: it steps in this process)."""
        runner = self.runner
        return runner if isinstance(runner, ProcessRunner) else None

    @property
    def control(self) -> Control:
        """Who drives: ``human``, ``model`` or ``zero`` (``server.steering``)."""
        return self._control

    @control.setter
    def control(self, control: Control) -> None:
        self._control = control
        remote = self.remote
        if remote is not None:
            remote.command(control=control)

    def take_over(self) -> asyncio.Future[None]:
        """The scenario's operator model drives from now (the participant left), with the
        trial's gain and vmax (``Controls.take_over``)."""
        return self.controls.take_over()

    @property
    def ticks(self) -> int:
        """Ticks stepped so far."""
        return self.runner.stepped

    def _frames(self, scenario: Scenario, sim: Simulation) -> Frames:
        # The ring is looked up at each frame: a live display change swaps it.
        return Frames(scenario, sim.s0, sim.layout, shown=lambda k: self._shown_row(k))

    def _shown_row(self, k: int) -> FloatArray | None:
        return self.runner.shown_row(k)

    @property
    def t(self) -> float:
        """The trial time of the newest tick (s)."""
        return self.runner.t

    @property
    def participant(self) -> Client | None:
        """The participant's connection, if one is open."""
        return self.seat.client

    @property
    def driver(self) -> DriverTable | None:
        """The scenario's ``[driver]`` table (None: a simulated trial)."""
        return self.scenario.driver

    # -- what the runner calls (runner thread) -----------------------------------------------

    def _input(self, t: float, z: FloatArray) -> tuple[float, float, int, bool | None]:
        # The participant's command is zero (and stale) once older than the dead-man.
        return steer(self._control, self.model, self.seat.input, t, z, self.sim.qr_view)

    def _on_batch(self, k0: int, rows: FloatArray) -> None:
        self.recorder.samples(self.id, k0, rows, then=self._measure)

    def _measure(self, rows: FloatArray) -> None:
        # Writer thread: the metrics so far, for observers and GET /api/trials/{id}.
        self.metrics.update(rows)
        self.metrics_now = self.metrics.result()

    def timing(self) -> dict[str, Any]:
        """How the trial kept time so far: the runner's ``Timing.as_dict``, the fan-out's
        frame numbers (``Broadcaster.stats``) and ``degraded``, the reasons the trial is
        degraded (``server.degraded``; empty: it is not). Any thread."""
        return self._timed(self.runner.timing())

    def _timed(self, timing: Timing) -> dict[str, Any]:
        out: dict[str, Any] = {**timing.as_dict(), **self.broadcaster.stats()}
        out["degraded"] = degraded.reasons(out)
        return out

    def handoff(self) -> None:
        """Event loop, before each websocket send: let a due tick have the GIL first."""
        self.runner.handoff()

    def _ended_here(self, reason: EndReason) -> None:
        # The runner thread of a trial stepped in this process.
        runner = self.runner
        timing = runner.timing() if runner.started else None
        self._on_end(end_of(self.id, self.sim, reason, runner.error, timing))

    def _on_end(self, end: TrialEnd) -> None:
        """Record the end of the stepping (the thread that ended it; ``server.endstore``)."""
        now = time.time()
        why = interrupted_by(end, self._interrupt_reason if self._interrupting else None)
        timing = None if end.timing is None else self._timed(end.timing)
        with self.controls.lock:  # a control landing now records no state after this end's
            self.ended = now
        # As hrn run --operator writes it: the scenario with the model that drove the trial.
        why = store_end(
            self.recorder,
            self.id,
            end,
            why,
            scenario=self._with_model(self.scenario),
            layout=self.sim.layout,
            s0=self.sim.s0,
            timing=timing,
            now=now,
        )
        self.state = "finished" if why is None else "interrupted"
        with contextlib.suppress(RuntimeError):  # the loop is closing
            self.loop.call_soon_threadsafe(self._ended_in_loop, status_reason(end, why))

    def _ended_in_loop(self, reason: str) -> None:
        if self.watch is not None:
            self.watch.stop()
        self.status(reason)
        self.broadcaster.close_all(1000, f"trial {self.state}")
        self.finished.set()

    # -- lifecycle (event loop) --------------------------------------------------------------

    def _require(self, action: str, *allowed: State) -> None:
        if self.state not in allowed:
            raise Conflict(
                f"cannot {action} trial {self.id}: it is {self.state}; "
                f"{action} is allowed when it is {' or '.join(allowed)}"
            )

    async def begin(self) -> None:
        """Start the trial. On real robots, first connect (in a worker thread, at most
        ``READY_TIMEOUT`` s) and rebuild the simulation from the measured poses in
        ``closed`` mode. Raises Conflict (another trial holds the same robots, or the trial
        changed meanwhile), DriverUnavailable (naming the driver, its address and why),
        ScenarioError (measured poses that are no valid start); the trial stays
        ``created`` then, and a later start may succeed."""
        self._require("start", "created")
        self.recorder.require_writable(f"start trial {self.id}")
        if self._admit is not None:
            self._admit(self)  # before robots connect: a trial connecting holds a place
        table = self.scenario.driver
        if table is None:
            if self.pool is not None and not self.pool.ready:
                await asyncio.to_thread(self.pool.start)  # not on the event loop
            self.start()
            return
        self._attach(await connect(self, table, self._peers()))
        self.start()

    def _attach(self, robots: RobotSession) -> None:
        """Swap in the simulation that steps the robots (before the runner ever started)."""
        old = self.sim
        self.robots = robots
        self.watch = RobotWatch(self, robots)
        self.scenario = robots.scenario
        self.current = self._with_model(robots.scenario)
        self.sim = sim = robots.simulation(live=True)
        old.plant.close()
        self.runner = self._make_runner(sim, robots)
        self.broadcaster.reset(self._frames(robots.scenario, sim))
        data = ready_event(robots)
        if robots.mode == "closed":
            resolved = robots.scenario.resolved().model_dump(mode="json")
            self.record = dataclasses.replace(self.record, scenario=resolved)
            self.recorder.update_trial(self.id, scenario=resolved)
            data["initial"] = resolved["robots"]["initial"]
        self.recorder.event(self.id, 0.0, "driver", data)
        log.info("trial %s: %s", self.id, data["message"])

    @property
    def ready(self) -> bool:
        """Whether :meth:`start` can start the trial without waiting (for robots to connect,
        or for the worker pool to start)."""
        if self.scenario.driver is not None:
            return self.robots is not None
        return self.pool is None or self.pool.ready

    def start(self) -> None:
        """Start a trial now (created -> running). A trial on real robots starts through
        :meth:`begin`, which connects first (and :meth:`begin` waits for the worker pool
        to start without holding the event loop)."""
        self._require("start", "created")
        if self.scenario.driver is not None and self.robots is None:
            raise Conflict(f"trial {self.id} runs on real robots: it starts through begin()")
        if self._admit is not None:
            self._admit(self)
        self.state = "running"
        self.started = time.time()
        remote = self.remote
        if remote is not None:
            # The participant's command reaches the worker through the trial's slot.
            remote.command(self.seat.gate.command, self._control)
            self.seat.gate.listener = lambda cmd: remote.command(cmd)
        self.runner.start()
        self.recorder.update_trial(self.id, state="running", started=self.started)
        self.recorder.event(self.id, 0.0, "start", {"control": self.control})
        self.status("start")
        if self.watch is not None:
            self.watch.start()

    # The controls (``server.controls``): checked and changed now, recorded once landed.

    def pause(self, reason: str = "pause", by: PausedBy = "experimenter") -> asyncio.Future[float]:
        """running -> paused: no more ticks (real robots get zero at once)."""
        return self.controls.pause(reason, by)

    def resume(self, reason: str = "resume") -> asyncio.Future[float]:
        """paused -> running (``Controls.resume``)."""
        return self.controls.resume(reason)

    def estop(self) -> asyncio.Future[float]:
        """Emergency stop: no more ticks, every body's velocity zeroed at once, input zeroed;
        the trial is paused (reason ``estop``) and can be resumed or stopped."""
        return self.controls.estop()

    def stop(self) -> None:
        """End the trial now; it is ``finished`` with the samples so far."""
        self._require("stop", "created", "running", "paused")
        self.recorder.event(self.id, self.runner.t, "stop", {})
        if self.runner.started:
            self.runner.stop()  # joins: on_end has run when this returns
        else:
            self._on_end(end_of(self.id, self.sim, "stop", None, None))

    def interrupt(self, reason: str = SHUTDOWN) -> None:
        """End a started trial as ``interrupted`` with ``reason`` (the server is shutting
        down, or the database cannot be written: ``storage: ...``)."""
        self.closing = True
        if self.runner.alive:
            self._interrupt_reason = reason
            self._interrupting = True
            self.runner.stop()

    # -- real robots (event loop) -------------------------------------------------------------

    def _halt_robots(self) -> None:
        """Zero the robots now, between two ticks (the tick's thread owns the filter)."""
        if self.robots is None:
            return
        self.runner.halt()

    def robots_view(self) -> dict[str, Any] | None:
        """The trial's robots for the API: kind, mode, address, health (None before start),
        or None for a simulated trial."""
        return robots_view(self.scenario.driver, self.robots, self.state)

    # -- live parameters ---------------------------------------------------------------------

    def plan_params(self, changes: Mapping[str, Any]) -> Plan:
        """The plan of a live parameter change (any thread: it only reads). Raises
        ScenarioError naming every bad field, Conflict once the trial has ended."""
        self._require("change parameters of", "created", "running", "paused")
        return plan(self.current, changes)

    def set_params(self, planned: Plan) -> asyncio.Future[list[dict[str, Any]]]:
        """Apply a planned change (event loop; ``Controls.set_params``): each change is
        recorded as an event at the trial time it landed at."""
        return self.controls.set_params(planned)

    # -- links (event loop) ------------------------------------------------------------------

    def _links(self) -> dict[str, Any] | None:
        """The links block of the observers' frames (``protocol.Links``), and the passivity
        events since the last look (stored at once); at ``LINKS_RATE`` by the broadcaster."""
        if self.runner.error is not None or self._links_failed:
            return None
        try:
            block, events = self.watch_links.look(*self.runner.link_state())
        except Exception:
            # The frames go on without the block (the broadcaster must not die of it).
            self._links_failed = True
            log.exception("trial %s: reading the links failed; the console gets none", self.id)
            return None
        for e in events:
            self.recorder.event(self.id, e.t, e.kind, e.data())
        return block

    # -- views -------------------------------------------------------------------------------

    def status(self, reason: str) -> None:
        state, t, control = self.state, self.runner.t, self.control
        base = protocol.status(state, self.shown_t(), control, reason)
        full = protocol.status(state, t, control, reason, self.participant is not None)
        self.broadcaster.send_all(lambda sees_all: full if sees_all else base)

    def shown_t(self) -> float:
        """The trial time the participant is shown (s): under a display link the shown
        tick's, so that nothing the participant gets says how late its frames are."""
        latest = self.runner.latest
        if latest.shown is None or latest.shown == latest.k:
            return self.runner.t
        return latest.shown * self.sim.dt

    def edge_delays(self) -> list[float]:
        """Each edge's constant delay now (s, on the tick grid), from whoever steps it."""
        return self.runner.edge_delays()

    def hello(self, role: str) -> dict[str, Any]:
        """The ``hello`` a client of ``role`` gets when it joins (``server.hello``)."""
        return hello(self, role)
