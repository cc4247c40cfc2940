"""The main of a worker process: the trials placed on it, each a :class:`server.runner.Runner`
as in the API process, all stepped by the worker's one :class:`server.tickgroup.TickGroup`
thread (real-time, SCHED_FIFO where allowed) on a shared tick grid: one wake-up per grid point
for all of them, not one per trial (``grouped=False``: a thread per trial, as in the API
process; docs/speed.md compares the two).

What it reads and writes (``server.workers`` is the other end):

- its pipe, control messages, pickled (rare): create (the scenario, the operator spec, the
  live changes made before the start, replayed here in order), start, pause, resume, stop,
  estop, halt, relink, retune, take_over, ticks (the group's ``TickGroup.timing``), close.
  Each is ``(kind, request id, handle, *args)``; a request id > 0 gets a
  ``("reply", id, value)`` or ``("failed", id, text)``;
- each trial's shared slot (``server.slots``): the participant's command and the control,
  read before every tick; the newest tick, written after every tick;
- its pipe, the other way: every batch of sample rows as raw bytes (``BATCH``: a struct
  header then ``rows.tobytes()``), never pickled; the links' state at ``LINKS_RATE`` and the
  end of each trial (``server.ends.TrialEnd``), pickled; each message is one
  ``send_bytes`` whose first byte says which (``B`` or ``P``).

The process ignores SIGINT and SIGTERM: ``hrn serve`` ends the trials first, then closes the
pool (a worker left behind exits when its pipe closes, that is when the server is gone).
"""

from __future__ import annotations

import gc
import logging
import pickle
import signal
import struct
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from server.command import applied
from server.ends import TrialEnd, end_of
from server.linkwatch import LINKS_RATE
from server.operator import OperatorModel, with_operator
from server.runner import EndReason, FloatArray, Latest, Runner, Timing
from server.scenario import Scenario
from server.shown import shown_ring
from server.simulation import Simulation
from server.slots import Slot
from server.steering import Input, initial_model, retune, steer, takeover_model
from server.tickgroup import TickGroup

log = logging.getLogger(__name__)

#: A batch of rows: tag b"B", the runner's priority (an index of ``PRIORITIES``), the
#: trial's handle, k0, the number of rows, then the runner's timing so far (``Timing``:
#: ticks, overruns, resyncs, human ticks, stale ticks, lateness p50, p99, max); then the rows.
BATCH = struct.Struct("<cBxxxxxxqqqqqqqqddd")
#: ``Timing.priority``'s values, by their index in ``BATCH``.
PRIORITIES = ("normal", "nice", "fifo")
#: The first byte of a pickled message.
PICKLED = b"P"
#: The worker's GIL switch interval (s), as ``hrn serve``'s: the control thread must not
#: hold the GIL across several ticks of its runners.
SWITCH_INTERVAL = 0.0005
#: Seconds a closing worker waits for each runner to end.
STOP_TIMEOUT = 5.0

#: A change made between two ticks, as the worker replays it: ("halt",), ("relink",
#: scenario), ("retune", gain, vmax), ("take_over", scenario, gain, vmax).
Op = tuple[Any, ...]


@dataclass(frozen=True)
class Create:
    """What a worker needs to step a trial exactly as the API process would."""

    trial: str
    """The trial's id (for the log)."""
    scenario: Scenario
    """The trial's resolved scenario, as it was created (the simulation is built from it)."""
    operator: str | None
    """The operator model spec that drives it, if any (``TrialRecord.operator``)."""
    ticks: int
    """Ticks until it ends by itself."""
    deadman: float
    """The dead-man timeout of the participant's commands (s)."""
    slot: str
    """Its shared slot's name."""
    width: int
    """Floats per sample row (``Simulation.layout.width``)."""
    ops: tuple[Op, ...]
    """The live changes made before the start, in order (replayed before the first tick)."""
    realtime: bool = True


class Out:
    """The worker's end of the pipe, shared by its threads (one message at a time)."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self._lock = threading.Lock()

    def batch(self, handle: int, k0: int, rows: FloatArray, timing: Timing) -> None:
        head = BATCH.pack(
            b"B",
            PRIORITIES.index(timing.priority),
            handle,
            k0,
            len(rows),
            timing.ticks,
            timing.overruns,
            timing.resyncs,
            timing.human_ticks,
            round(timing.stale_share * timing.human_ticks),
            timing.lateness_p50,
            timing.lateness_p99,
            timing.lateness_max,
        )
        self._send(head + rows.tobytes())

    def message(self, msg: tuple[Any, ...]) -> None:
        self._send(PICKLED + pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))

    def _send(self, data: bytes) -> None:
        try:
            with self._lock:
                self.conn.send_bytes(data)
        except OSError:
            pass  # the server is gone: this process ends when it reads the closed pipe


class SlotRunner(Runner):
    """A :class:`Runner` whose newest tick also goes to the trial's shared slot (with the
    row of the tick the participant is shown, from the shown ring)."""

    def __init__(self, slot: Slot, *args: Any, **kwargs: Any) -> None:
        self.slot = slot
        super().__init__(*args, **kwargs)

    @property
    def latest(self) -> Latest:
        return self._newest

    @latest.setter
    def latest(self, latest: Latest) -> None:
        self._newest = latest
        shown, ring = latest.shown, self.shown
        row = None if shown is None or shown == latest.k or ring is None else ring.get(shown)
        self.slot.put_tick(
            self.sim.k, latest, row, getattr(self, "overruns", 0), getattr(self, "resyncs", 0)
        )


class WorkerTrial:
    """One trial on this worker."""

    def __init__(self, handle: int, spec: Create, out: Out, group: TickGroup | None = None) -> None:
        self.handle = handle
        self.trial = spec.trial
        self.out = out
        self.deadman = spec.deadman
        self.slot = slot = Slot.attach(spec.slot, spec.width)
        try:
            s = spec.scenario
            self.sim = sim = Simulation(s, live=True)
            self.model: OperatorModel | None = initial_model(s, spec.operator)
            current = with_operator(s, spec.operator) if spec.operator else s
            self.runner = SlotRunner(
                slot,
                sim,
                ticks=spec.ticks,
                input=self._input,
                on_batch=self._on_batch,
                on_end=self._on_end,
                realtime=spec.realtime,
                shown=shown_ring(current, sim.layout.width, sim.dt),
                group=group,
            )
            for op in spec.ops:
                self.apply(op)
        except BaseException:
            slot.close()
            raise

    def apply(self, op: Op) -> Any:
        """A named change, between two ticks; its result (the trial time, ...)."""
        kind, runner = op[0], self.runner
        if kind == "halt":
            return runner.halt()
        if kind == "relink":
            return runner.relink(op[1]), runner.edge_delays()
        with runner.lock:  # the model is the tick's: changed between two ticks
            if kind == "retune":
                retune(self.model, op[1], op[2])
            elif kind == "take_over":
                self.model = takeover_model(op[1], op[2], op[3])
            else:
                raise ValueError(f"unknown change {kind!r}")
            return runner.t

    def _input(self, t: float, z: FloatArray) -> Input:
        cmd, control = self.slot.command()
        deadman = self.deadman
        return steer(
            control,
            self.model,
            lambda: applied(cmd, time.monotonic(), deadman),
            t,
            z,
            self.sim.qr_view,
        )

    def _on_batch(self, k0: int, rows: FloatArray) -> None:
        # The timing goes with the rows: the API process never asks for it, and a worker
        # that dies leaves its trials the timing of their last batch.
        self.out.batch(self.handle, k0, rows, self.runner.timing())

    def _on_end(self, reason: EndReason) -> None:
        runner = self.runner
        end = end_of(
            self.trial, self.sim, reason, runner.error, runner.timing() if runner.started else None
        )
        self.out.message(("end", self.handle, end))
        self.slot.close()


class Worker:
    """The trials of this process and its control loop; ``grouped``: one ``TickGroup`` steps
    them all, on ``phases`` phases of its grid (False: a thread per trial)."""

    def __init__(self, conn: Connection, index: int, grouped: bool = True, phases: int = 1) -> None:
        self.conn = conn
        self.index = index
        self.group = TickGroup(f"hrn-ticks-{index}", phases) if grouped else None
        self.out = Out(conn)
        self.trials: dict[int, WorkerTrial] = {}
        self._closing = threading.Event()

    def serve(self) -> None:
        links = threading.Thread(target=self._links, name="hrn-links", daemon=True)
        links.start()
        try:
            while True:
                try:
                    msg = self.conn.recv()
                except (EOFError, OSError):
                    break
                if msg[0] == "close":
                    break
                self._handle(msg)
        finally:
            self._closing.set()
            for trial in list(self.trials.values()):
                trial.runner.stop(STOP_TIMEOUT)
            if self.group is not None:
                self.group.close(STOP_TIMEOUT)
            links.join(1.0)

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind, rid, handle = msg[0], msg[1], msg[2]
        try:
            value = self._do(kind, handle, msg[3:])
        except Exception as exc:
            log.exception("worker %d: %s of trial %d failed", self.index, kind, handle)
            if kind == "create":
                why = f"worker {self.index} could not build the trial: {exc}"
                failed = TrialEnd("error", 0, 0.0, None, None, why, None)
                self.out.message(("end", handle, failed))
            elif rid:
                self.out.message(("failed", rid, f"{kind} failed in worker {self.index}: {exc!r}"))
            return
        if rid:
            self.out.message(("reply", rid, value))

    def _do(self, kind: str, handle: int, args: tuple[Any, ...]) -> Any:
        if kind == "create":
            self.trials[handle] = WorkerTrial(handle, args[0], self.out, self.group)
            return None
        if kind == "ticks":
            return None if self.group is None else self.group.timing()
        trial = self.trials.get(handle)
        if trial is None:
            return None  # it ended meanwhile: the API process has its end
        runner = trial.runner
        if kind == "start":
            runner.start()
            return None
        if kind == "pause":
            return runner.pause()
        if kind == "resume":
            return runner.resume()
        if kind == "stop":
            self.trials.pop(handle, None)
            runner.stop(STOP_TIMEOUT)
            return None
        if kind == "estop":
            return runner.estop()
        return trial.apply((kind, *args))

    def _links(self) -> None:
        """Every running trial's links, at ``LINKS_RATE`` (the console's links block and
        the passivity events are the API process's)."""
        period = 1.0 / LINKS_RATE
        while not self._closing.wait(period):
            for trial in list(self.trials.values()):
                runner = trial.runner
                if not runner.alive:
                    if runner.started:  # ended: its end went out
                        self.trials.pop(trial.handle, None)
                    continue
                snap, t = runner.link_state()
                self.out.message(("links", trial.handle, snap, t))


def main(conn: Connection, index: int, grouped: bool = True, phases: int = 1) -> None:
    """The worker process's entry point (``WorkerPool`` starts it)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sys.setswitchinterval(SWITCH_INTERVAL)
    # What the forkserver imported lives as long as the process: frozen, a full collection
    # (which stops every runner thread of this worker) no longer walks it.
    gc.freeze()
    logging.basicConfig(
        level=logging.WARNING, format=f"worker {index} %(levelname)s %(name)s: %(message)s"
    )
    Worker(conn, index, grouped, phases).serve()
