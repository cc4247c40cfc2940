"""Live trials: a Simulation, its real-time runner, its clients and its recording.

A :class:`LiveTrial` exists while a trial can still run (``created``, ``running``,
``paused``); :class:`Trials` holds them and creates them. What flows where:

- the participant's websocket handler calls :meth:`LiveTrial.command` (event loop): the
  command is checked, clamped, rate-limited, recorded, and put in a slot the runner thread
  reads before each tick (a tuple swap: no lock on the tick's path);
- the runner thread steps the simulation, asks :meth:`_input` for u_h (the participant's
  command unless older than the dead-man timeout, an operator model's, or zero), and hands
  batches of sample rows to the recorder, whose writer thread also updates the live metrics;
- the broadcaster (event loop) reads the runner's newest tick at the display rate.

Lifecycle: created -> running <-> paused -> finished; a server that stops (or dies) while a
trial runs leaves it ``interrupted``, and so does an unhandled error in its tick. Every
change is recorded as an event at its trial time.

Real robots (a scenario with a ``[driver]`` table, docs/robots.md): :meth:`LiveTrial.begin`
connects when the trial starts, not when it is created (a created trial holds no robots), in
a worker thread and for at most ``READY_TIMEOUT`` s, and refuses while another live trial
holds the same robots. In ``closed`` mode the simulation is then rebuilt from the measured
poses (recorded in the trial's stored scenario). While it runs, the runner checks after each
tick whether the tick's command reached the robots (a plain read) and pauses itself at once
if not; a watcher task on the event loop moves the driver's events into the trial's events,
the log and ``status`` messages, and resumes a trial that the driver paused once the driver
has been healthy for ``RESUME_SETTLE`` s. Pause, stop, emergency stop, the end of the trial,
server shutdown and an error in the tick all zero the robots.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import secrets
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from server import headless
from server.broadcast import Broadcaster, Client, Frames
from server.drivers.session import DriverUnavailable, RobotSession, describe, resources
from server.errors import Conflict
from server.metrics import Metrics
from server.operator import OperatorModel, Proportional, make_operator, saturate, with_operator
from server.protocol import Command, State
from server.recorder import FloatArray, Recorder, TrialRecord
from server.runner import EndReason, Runner
from server.scenario import Problem, Scenario, ScenarioError
from server.simulation import Simulation

Control = Literal["human", "model", "zero"]
#: Who paused a trial (recorded with the pause event).
PausedBy = Literal["experimenter", "participant", "driver", "server"]

log = logging.getLogger(__name__)

#: Live parameters a trial accepts, and what each must be.
PARAMS = {
    "channel.delay": "a number >= 0 (s), or one per edge",
    "operator.gain": "a number > 0 (1/s)",
    "operator.vmax": "a number > 0 (m/s)",
}
#: Burst allowance of the command rate limit, in seconds of the steady rate.
BURST_SECONDS = 0.1
#: How often the watcher of a trial on real robots reads the driver's events and health (s).
WATCH_PERIOD = 0.02
#: A trial that the driver paused resumes once the driver has been healthy this long (s).
RESUME_SETTLE = 0.1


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
    """

    def __init__(
        self,
        record: TrialRecord,
        scenario: Scenario,
        recorder: Recorder,
        peers: Callable[[], Iterable[LiveTrial]] = tuple,
    ) -> None:
        self.id = record.id
        self.record = record
        self.scenario = scenario
        self.recorder = recorder
        self.loop = asyncio.get_running_loop()
        self._peers = peers
        self.sim = sim = Simulation(scenario)
        self.n = sim.n
        self.state: State = "created"
        self.started: float | None = None
        self.ended: float | None = None
        self.pause_reason: str | None = None
        self.display = scenario.display
        self.deadman = scenario.display.deadman
        self.gain = scenario.operator.gain
        self.vmax = scenario.operator.vmax
        self.model_spec = record.operator
        self.model: OperatorModel | None = None
        self.control: Control = "human"
        if record.operator:
            driven = with_operator(scenario, record.operator)
            self.model = make_operator(driven)
            self.gain, self.vmax = driven.operator.gain, driven.operator.vmax
            self.control = "model"
        # (ux, uy, seq, receive time on time.monotonic): swapped whole, read by the runner.
        self._cmd: tuple[float, float, int, float] = (0.0, 0.0, -1, -math.inf)
        self._bucket = max(2.0, scenario.display.command_rate * BURST_SECONDS)
        self._tokens = self._bucket
        self._refill = time.monotonic()
        self._rate_warned = -math.inf
        self.metrics = Metrics(self.n, sim.q_r, scenario.reference.tolerance, sim.dt)
        self.metrics_now: dict[str, Any] | None = None
        self._interrupting = False
        self.finished = asyncio.Event()
        # Real robots: the session once started; who paused; connecting; shutting down.
        self.robots: RobotSession | None = None
        self.paused_by: PausedBy | None = None
        self.connecting = False
        self.closing = False
        self._watch: asyncio.Task[None] | None = None
        self.runner = self._make_runner(sim)
        self.broadcaster = Broadcaster(
            Frames(scenario, sim.s0),
            latest=lambda: self.runner.latest,
            extras=lambda: (self.metrics_now, self.runner.overruns),
            rate=scenario.display.rate,
        )
        self.participant: Client | None = None
        self.has_joined = False
        self.finished_task: asyncio.Task[None] | None = None
        self.broadcaster.start()

    def _make_runner(self, sim: Simulation, robots: RobotSession | None = None) -> Runner:
        return Runner(
            sim,
            ticks=round(self.scenario.sim.duration / sim.dt),
            input=self._input,
            on_batch=self._on_batch,
            on_end=self._on_end,
            check=None if robots is None else robots.tick_check,
            on_check=None if robots is None else self._checked,
        )

    # -- what the runner calls (runner thread) -----------------------------------------------

    def _input(self, t: float, z: FloatArray) -> tuple[float, float, int]:
        control = self.control
        if control == "human":
            ux, uy, seq, received = self._cmd
            if time.monotonic() - received > self.deadman:
                return 0.0, 0.0, seq  # dead-man: no fresh command means zero
            return ux, uy, seq
        if control == "model" and self.model is not None:
            ux, uy = self.model.command(t, z)
            return ux, uy, -1
        return 0.0, 0.0, -1

    def _on_batch(self, k0: int, rows: FloatArray) -> None:
        self.recorder.samples(self.id, k0, rows, then=self._measure)

    def _measure(self, rows: FloatArray) -> None:
        # Writer thread: the metrics so far, for observers and GET /api/trials/{id}.
        self.metrics.update(rows)
        self.metrics_now = self.metrics.result()

    def handoff(self) -> None:
        """Event loop, before each websocket send: let a due tick have the GIL first."""
        self.runner.handoff()

    def _checked(self, reason: str, t: float) -> None:
        # The runner paused itself after a tick whose command did not reach the robots.
        with contextlib.suppress(RuntimeError):  # the loop is closing: shutdown zeroes them
            self.loop.call_soon_threadsafe(self._driver_pause, reason)

    def _on_end(self, reason: EndReason) -> None:
        sim = self.sim
        contacts = sim.contacts().as_dict()
        ticks, t, s0 = sim.k, sim.t, sim.s0
        try:
            sim.plant.close()  # real robots: zero, then release the link
        except Exception:
            log.exception("trial %s: closing the plant failed", self.id)
        now = time.time()
        error = self.runner.error if reason == "error" else None
        interrupted = self._interrupting or error is not None
        self.ended = now
        scenario, tid, n = self.scenario, self.id, self.n
        if interrupted:
            why = "the server shut down" if error is None else f"error in the tick: {error!r}"
            self.recorder.update_trial(tid, state="interrupted", ended=now, ticks=ticks)
            self.recorder.event(tid, t, "interrupted", {"reason": why})
            if error is not None:
                log.error("trial %s interrupted at t = %.3f s: %s", tid, t, why)
        else:

            def finish(conn: sqlite3.Connection) -> None:
                summary = _summary(conn, tid, n, scenario, contacts, s0, ticks)
                conn.execute(
                    "UPDATE trials SET state = 'finished', ended = ?, ticks = ?, summary = ? "
                    "WHERE id = ?",
                    (now, ticks, summary, tid),
                )

            self.recorder.submit(finish)
            self.recorder.event(tid, t, "finish", {"reason": reason})
        # Never on the event loop (stop() runs in a worker thread): the state turns final
        # only once it is on disk, so whoever sees "finished" finds every sample stored.
        try:
            self.recorder.flush()
        finally:
            self.state = "interrupted" if interrupted else "finished"
            shown = reason if error is None else f"error: {error!r}"
            self.loop.call_soon_threadsafe(self._ended_in_loop, shown)

    def _ended_in_loop(self, reason: str) -> None:
        self._drain_robot_events()
        if self._watch is not None:
            self._watch.cancel()
        self._status(reason)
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
        table = self.scenario.driver
        if table is None:
            self.start()
            return
        if self.connecting:
            raise Conflict(f"cannot start trial {self.id}: it is connecting to its robots")
        if self.closing:
            raise Conflict(f"cannot start trial {self.id}: the server is shutting down")
        self._claim()
        self.connecting = True
        what = describe(table)
        self._status(f"driver: connecting to the {what}")
        opening = asyncio.ensure_future(asyncio.to_thread(RobotSession.open, self.scenario))
        try:
            # Shielded: if this request is cancelled, the thread still finishes, and a
            # session it opened is closed rather than left sending to the robots.
            session = await asyncio.shield(opening)
        except asyncio.CancelledError:
            opening.add_done_callback(_close_when_opened)
            raise
        except (DriverUnavailable, ScenarioError) as exc:
            log.warning("trial %s: cannot start: %s", self.id, exc)
            self.recorder.event(
                self.id, 0.0, "driver", {"event": "unavailable", "message": str(exc)}
            )
            self._status(f"driver: {exc}")
            raise
        finally:
            self.connecting = False
        if self.state != "created" or self.closing:
            await asyncio.to_thread(session.close)
            why = "the server is shutting down" if self.closing else f"it is {self.state}"
            raise Conflict(f"cannot start trial {self.id}: {why}")
        self._attach(session)
        self.start()

    def _claim(self) -> None:
        """Refuse (Conflict) if another live trial holds any of this trial's robots."""
        assert self.scenario.driver is not None
        mine = resources(self.scenario.driver, self.n)
        for other in self._peers():
            if other is self or other.scenario.driver is None:
                continue
            holds = other.robots is not None and other.state in ("running", "paused")
            if not (holds or other.connecting):
                continue
            shared = mine & resources(other.scenario.driver, other.n)
            if shared:
                raise Conflict(
                    f"cannot start trial {self.id}: trial {other.id} ({other.state}) drives "
                    f"the same robots ({sorted(shared)[0]}); stop it first"
                )

    def _attach(self, robots: RobotSession) -> None:
        """Swap in the simulation that steps the robots (before the runner ever started)."""
        old = self.sim
        self.robots = robots
        self.scenario = robots.scenario
        self.sim = sim = robots.simulation()
        old.plant.close()
        self.runner = self._make_runner(sim, robots)
        self.broadcaster.reset(Frames(robots.scenario, sim.s0))
        data: dict[str, Any] = {
            "event": "ready",
            "message": f"{robots.description}: ready ({robots.mode} mode)",
            "mode": robots.mode,
            "startup": list(robots.startup),
        }
        if robots.mode == "closed":
            resolved = robots.scenario.resolved().model_dump(mode="json")
            self.record = dataclasses.replace(self.record, scenario=resolved)
            self.recorder.update_trial(self.id, scenario=resolved)
            data["initial"] = resolved["robots"]["initial"]
        self.recorder.event(self.id, 0.0, "driver", data)
        log.info("trial %s: %s", self.id, data["message"])

    def start(self) -> None:
        """Start a trial now (created -> running). A trial on real robots starts through
        :meth:`begin`, which connects first."""
        self._require("start", "created")
        if self.scenario.driver is not None and self.robots is None:
            raise Conflict(f"trial {self.id} runs on real robots: it starts through begin()")
        self.state = "running"
        self.started = time.time()
        self.runner.start()
        self.recorder.update_trial(self.id, state="running", started=self.started)
        self.recorder.event(self.id, 0.0, "start", {"control": self.control})
        self._status("start")
        if self.robots is not None and self._watch is None:
            self._watch = self.loop.create_task(self._watch_robots(), name=f"robots-{self.id}")

    def pause(self, reason: str = "pause", by: PausedBy = "experimenter") -> None:
        """running -> paused: no more ticks (real robots get zero at once)."""
        self._require("pause", "running")
        t = self.runner.pause()
        self._halt_robots()
        self.state = "paused"
        self.pause_reason = reason
        self.paused_by = by
        self.recorder.update_trial(self.id, state="paused")
        self.recorder.event(self.id, t, "pause", {"reason": reason, "by": by})
        self._status(reason)

    def resume(self, reason: str = "resume") -> None:
        """paused -> running. On robots whose driver is still unhealthy, the first tick
        pauses the trial again (by the driver), and it resumes once the driver is well."""
        self._require("resume", "paused")
        t = self.runner.resume()
        self.state = "running"
        self.pause_reason = None
        self.paused_by = None
        self.recorder.update_trial(self.id, state="running")
        self.recorder.event(self.id, t, "resume", {"reason": reason})
        self._status(reason)

    def stop(self) -> None:
        """End the trial now; it is ``finished`` with the samples so far."""
        self._require("stop", "created", "running", "paused")
        self.recorder.event(self.id, self.runner.t, "stop", {})
        if self.runner.started:
            self.runner.stop()  # joins: on_end has run when this returns
        else:
            self._on_end("stop")

    def interrupt(self) -> None:
        """The server is shutting down: end a started trial as ``interrupted``."""
        self.closing = True
        if self.runner.alive:
            self._interrupting = True
            self.runner.stop()

    def estop(self) -> float:
        """Emergency stop: no more ticks, every body's velocity zeroed at once, input zeroed;
        the trial is paused (reason ``estop``) and can be resumed or stopped."""
        self._require("emergency-stop", "running", "paused")
        was_running = self.state == "running"
        t = self.runner.pause()

        def halt(sim: Simulation) -> None:
            sim.plant.halt()

        self.runner.apply(halt)
        self._cmd = (0.0, 0.0, self._cmd[2], -math.inf)
        self.state = "paused"
        self.pause_reason = "estop"
        self.paused_by = "experimenter"
        self.recorder.update_trial(self.id, state="paused")
        self.recorder.event(self.id, t, "estop", {"was": "running" if was_running else "paused"})
        self._status("estop")
        return t

    # -- real robots (event loop) -------------------------------------------------------------

    def _halt_robots(self) -> None:
        """Zero the robots now, between two ticks (the tick's thread owns the filter)."""
        if self.robots is None:
            return

        def halt(sim: Simulation) -> None:
            sim.plant.halt()

        self.runner.apply(halt)

    def _driver_pause(self, reason: str) -> None:
        """The driver cannot move the robots: pause (unless already paused: an
        experimenter's pause stays the experimenter's)."""
        if self.state == "running":
            log.warning("trial %s paused at t = %.2f s: %s", self.id, self.runner.t, reason)
            self.pause(f"driver: {reason}", by="driver")

    async def _watch_robots(self) -> None:
        """Events to the record, the log and the console; pause on bad health between
        ticks; resume a trial the driver paused once it has been healthy a while."""
        robots = self.robots
        assert robots is not None
        healthy_since: float | None = None
        while not self.finished.is_set():
            try:
                # Health while paused too: its changes tell the console whether the robots
                # could go on (as events), whoever paused.
                health = robots.health()
                self._drain_robot_events()
                if self.state == "running":
                    healthy_since = None
                    if not health.ok:
                        self._driver_pause(health.reason)
                elif self.state == "paused" and self.paused_by == "driver" and not self.closing:
                    now = time.monotonic()
                    if not health.ok:
                        healthy_since = None
                    elif healthy_since is None:
                        healthy_since = now
                    elif now - healthy_since >= RESUME_SETTLE:
                        healthy_since = None
                        self.resume("driver: healthy again")
            except Exception:  # keep watching: the tick's own check still pauses the trial
                log.exception("trial %s: watching the robots failed", self.id)
            await asyncio.sleep(WATCH_PERIOD)

    def _drain_robot_events(self) -> None:
        """The driver's events since the last call: recorded (kind ``driver``, with the
        wall time ``at`` it happened), logged, and sent to every client as a ``status``."""
        if self.robots is None:
            return
        events = self.robots.events()
        if not events:
            return
        mono, wall, t = time.monotonic(), time.time(), self.runner.t
        for e in events:
            at = wall - (mono - e.t)
            self.recorder.event(
                self.id, t, "driver", {"event": e.kind, "message": e.message, "at": at}
            )
            well = e.kind in ("link-restored", "healthy")
            log.log(logging.INFO if well else logging.WARNING, "trial %s: %s", self.id, e.message)
            self._status(f"driver: {e.message}")

    def robots_view(self) -> dict[str, Any] | None:
        """The trial's robots for the API: kind, mode, address, health (None before start),
        or None for a simulated trial."""
        table = self.scenario.driver
        if table is None:
            return None
        if self.robots is not None and self.state in ("running", "paused"):
            return self.robots.view()
        return {"kind": table.kind, "mode": table.mode, "address": describe(table), "health": None}

    # -- live parameters ---------------------------------------------------------------------

    def set_params(self, changes: Mapping[str, Any]) -> list[dict[str, Any]]:
        """Change live parameters now; each change is recorded as an event. Raises
        ScenarioError naming every bad field (nothing is changed then)."""
        self._require("change parameters of", "created", "running", "paused")
        problems: list[Problem] = []
        plan: list[tuple[str, Any]] = []
        e = self.sim.network.n_edges
        for key, value in changes.items():
            if key not in PARAMS:
                problems.append(
                    Problem(key, value, f"not a live parameter; allowed: {', '.join(PARAMS)}")
                )
                continue
            if key == "channel.delay":
                delays = _delays(value, e)
                if delays is None:
                    problems.append(Problem(key, value, f"must be {PARAMS[key]} ({e} edges)"))
                elif self.scenario.channel.kind == "direct" and bool((delays > 0).any()):
                    problems.append(
                        Problem(key, value, "kind 'direct' has no delay: only 0 is allowed")
                    )
                else:
                    plan.append((key, delays))
            elif not _positive(value):
                problems.append(Problem(key, value, f"must be {PARAMS[key]}"))
            else:
                plan.append((key, float(value)))
        if problems:
            raise ScenarioError("params", problems)
        applied = []
        for key, v in plan:
            if key == "channel.delay":
                old = self.sim.channel.edge_ticks * self.sim.dt

                def retime(sim: Simulation, d: FloatArray = v) -> None:
                    sim.channel.retime(d)

                _, t = self.runner.apply(retime)
                previous: Any = _plain(old)
                shown: Any = changes[key]
            elif key == "operator.gain":
                previous, self.gain = self.gain, v
                t = self.runner.t
                if isinstance(self.model, Proportional):
                    self.model.gain = v
                shown = v
            else:
                previous, self.vmax = self.vmax, v
                t = self.runner.t
                if isinstance(self.model, Proportional):
                    self.model.vmax = v
                shown = v
            item = {"field": key, "value": shown, "previous": previous, "t": t}
            self.recorder.event(
                self.id, t, "param", {"field": key, "value": shown, "previous": previous}
            )
            applied.append(item)
        return applied

    # -- the participant (event loop) ----------------------------------------------------------

    def command(self, cmd: Command) -> tuple[str, tuple[float, float]]:
        """Take a participant command; return its status (``ok``, ``clamped``,
        ``rate-limited``, ``ignored``) and the velocity accepted (m/s)."""
        now = time.monotonic()
        rate = self.display.command_rate
        self._tokens = min(self._bucket, self._tokens + (now - self._refill) * rate)
        self._refill = now
        t = self.runner.t
        if self._tokens < 1.0:
            status, accepted = "rate-limited", (0.0, 0.0)
        elif self.control != "human":
            status, accepted = "ignored", (0.0, 0.0)
        else:
            self._tokens -= 1.0
            accepted = saturate(cmd.vx, cmd.vy, self.vmax)
            status = "ok" if accepted == (cmd.vx, cmd.vy) else "clamped"
            self._cmd = (accepted[0], accepted[1], cmd.seq, now)
        self.recorder.command(self.id, time.time(), t, cmd.seq, (cmd.vx, cmd.vy), accepted, status)
        return status, accepted

    def rate_warning_due(self) -> bool:
        """Whether to tell the participant about dropped commands (once a second at most)."""
        now = time.monotonic()
        if now - self._rate_warned >= 1.0:
            self._rate_warned = now
            return True
        return False

    def join(self, client: Client) -> None:
        """A participant connected (the caller checked there was none)."""
        self.participant = client
        rejoin, self.has_joined = self.has_joined, True
        t = self.runner.t
        self.recorder.event(self.id, t, "rejoin" if rejoin else "connect", {})
        self._cmd = (0.0, 0.0, -1, -math.inf)
        if self.control == "model" and not self.model_spec:
            self.control = "human"
            self.recorder.event(self.id, t, "human_takeover", {})
        self._status("connect")
        if self.state == "paused" and self.pause_reason == "disconnect":
            self.resume("rejoin")
        elif self.state == "created" and self.record.autostart:
            if self.scenario.driver is None:
                self.start()
            else:
                self.loop.create_task(self._autostart(), name=f"autostart-{self.id}")

    async def _autostart(self) -> None:
        try:
            await self.begin()
        except (Conflict, DriverUnavailable, ScenarioError) as exc:
            log.warning("trial %s: autostart failed: %s", self.id, exc)

    def leave(self, client: Client) -> None:
        """The participant's connection dropped: follow ``display.on_disconnect``."""
        if self.participant is not client:
            return
        self.participant = None
        self._cmd = (0.0, 0.0, -1, -math.inf)
        if self.state in ("finished", "interrupted"):
            return
        policy = self.display.on_disconnect
        t = self.runner.t
        self.recorder.event(self.id, t, "disconnect", {"policy": policy})
        if policy == "pause" and self.state == "running":
            self.pause("disconnect", by="participant")
        elif policy == "pause" and self.state == "paused" and self.paused_by == "driver":
            # The driver's pause would resume by itself: it is the participant's now.
            self.pause_reason, self.paused_by = "disconnect", "participant"
            self.recorder.event(self.id, t, "pause", {"reason": "disconnect", "by": "participant"})
            self._status("disconnect")
        elif policy == "model":
            self.model = make_operator(self.scenario)
            if isinstance(self.model, Proportional):
                self.model.gain, self.model.vmax = self.gain, self.vmax
            self.control = "model"
            self.recorder.event(
                self.id,
                t,
                "model_takeover",
                {"model": self.scenario.operator.model, "gain": self.gain, "vmax": self.vmax},
            )
            self._status("disconnect")
        else:
            self._status("disconnect")

    # -- views -------------------------------------------------------------------------------

    def _status(self, reason: str) -> None:
        base = {
            "type": "status",
            "v": 1,
            "state": self.state,
            "t": self.runner.t,
            "control": self.control,
            "reason": reason,
        }
        connected = self.participant is not None
        self.broadcaster.send_all(
            lambda sees_all: {**base, "participant_connected": connected} if sees_all else base
        )

    def hello(self, role: str) -> dict[str, Any]:
        s, d = self.scenario, self.display
        sees_all = role != "participant"
        show = {
            k: (True if sees_all else bool(getattr(d, k)))
            for k in ("z", "reference", "obstacles", "trail", "robots", "graph", "condition")
        }
        msg: dict[str, Any] = {
            "type": "hello",
            "v": 1,
            "role": role,
            "trial": self.id,
            "state": self.state,
            "t": self.runner.t,
            "dt": s.sim.dt,
            "rate": d.rate,
            "field": {"width": s.field.width, "height": s.field.height},
            "display": show,
            "vmax": self.vmax,
            "deadman": d.deadman,
            "command_rate": d.command_rate,
            "drag_gain": d.drag_gain,
            "control": self.control,
        }
        if show["reference"]:
            msg["reference"] = list(s.reference.position)
            msg["tolerance"] = s.reference.tolerance
        if show["obstacles"]:
            msg["obstacles"] = [o.model_dump(mode="json") for o in s.obstacles]
        if show["trail"]:
            msg["trail"] = list(self.broadcaster.trail.points)
        if show["robots"]:
            msg["robots"] = {
                "count": s.robots.count,
                "radius": s.robots.radius,
                "accessible": list(s.robots.accessible),
                "offsets": [list(p) for p in s.offset_list()],
            }
        if show["graph"]:
            msg["graph"] = [list(e) for e in s.edge_list()]
        if show["condition"]:
            msg["condition"] = self.record.condition
        if sees_all:
            msg["participant"] = self.record.participant
            msg["scenario"] = self.record.scenario_name
        return msg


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


def _close_when_opened(opening: asyncio.Future[RobotSession]) -> None:
    """Done-callback of an abandoned connection attempt: close what it opened (in a thread
    of its own: closing waits for the final zero to leave)."""
    if opening.cancelled() or opening.exception() is not None:
        return
    session = opening.result()
    threading.Thread(target=session.close, name="hrn-close-robots", daemon=True).start()


def _summary(
    conn: sqlite3.Connection,
    trial: str,
    n: int,
    scenario: Scenario,
    contacts: dict[str, object] | None,
    s0: float,
    ticks: int,
) -> str:
    """summary.json of a trial from its stored rows, measured in the same chunks as
    ``hrn run`` so that every float sums in the same order and the files are equal."""
    from server import export

    metrics = Metrics(
        n, np.array(scenario.reference.position), scenario.reference.tolerance, scenario.sim.dt
    )
    pending: list[FloatArray] = []
    have = 0
    for count, data in conn.execute(
        "SELECT rows, data FROM samples WHERE trial = ? ORDER BY k0", (trial,)
    ):
        pending.append(np.frombuffer(data, dtype="<f8").reshape(count, 8 + 4 * n))
        have += count
        while have >= headless.CHUNK:
            block = np.concatenate(pending)
            metrics.update(block[: headless.CHUNK])
            rest = block[headless.CHUNK :]
            pending, have = [rest], len(rest)
    if have:
        metrics.update(np.concatenate(pending))
    return export.summary_json(headless.summarize(scenario, metrics, contacts, s0, ticks))


def summary_of(recorder: Recorder, rec: TrialRecord) -> str:
    """summary.json of a stored trial: the one written when it finished, else (running,
    paused, interrupted) one measured now from the samples stored so far, with unknown
    contacts."""
    if rec.summary is not None:
        return rec.summary
    scenario = Scenario.parse(rec.scenario, source=f"trial {rec.id}")
    s0 = Simulation(scenario).s0
    conn = sqlite3.connect(recorder.path, timeout=30.0)
    try:
        ticks = int(
            conn.execute(
                "SELECT COALESCE(SUM(rows), 0) FROM samples WHERE trial = ?", (rec.id,)
            ).fetchone()[0]
        )
        return _summary(conn, rec.id, rec.n, scenario, None, s0, ticks)
    finally:
        conn.close()


def _delays(value: Any, edges: int) -> FloatArray | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        arr = np.full(edges, float(value))
    elif (
        isinstance(value, list)
        and len(value) == edges
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        arr = np.array(value, dtype=np.float64)
    else:
        return None
    if not bool(np.isfinite(arr).all()) or bool((arr < 0).any()):
        return None
    return arr


def _positive(value: Any) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )


def _plain(arr: NDArray[np.floating[Any]]) -> float | list[float]:
    vals = [float(v) for v in arr]
    return vals[0] if vals and all(v == vals[0] for v in vals) else vals
