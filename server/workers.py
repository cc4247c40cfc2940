"""The worker processes that step the live trials (``hrn serve --workers N``).

A :class:`WorkerPool` of ``size`` processes (``Settings.worker_count()``: the core count by
default) is started lazily, at the first trial created (in a thread, so that the first start
does not wait for it), from a multiprocessing ``forkserver`` with ``server.workerproc``
preloaded: the fork server imports numpy, pymunk and the simulation once, and each worker is
a cheap fork of it, free of the API process's threads. A trial that starts is placed on the
worker with the fewest trials (``server.remote.ProcessRunner``).

Each :class:`Worker` has one duplex pipe. Requests (pause, relink, timing...) are pickled,
each waits for its reply: the event loop awaits it (:meth:`Worker.ask`, the loop runs on
meanwhile), any other thread blocks on it (:meth:`Worker.request`). A reader thread takes
everything the worker sends: rows (raw bytes, handed to the trial's recorder at once),
replies (answered in the order sent), link states and ends (``server.workerproc`` says the
format). A worker that dies (its pipe closes) ends every trial it had as
``interrupted``, with the reason ``worker N died (exit code C)``, and the pool starts a
replacement at the same index; the other workers' trials go on.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import multiprocessing
import pickle
import threading
from collections.abc import Awaitable
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

import numpy as np

from server import workerproc
from server.runner import Timing
from server.workerproc import BATCH, PICKLED, PRIORITIES

if TYPE_CHECKING:
    from multiprocessing.context import ForkServerContext
    from multiprocessing.process import BaseProcess

    from server.remote import ProcessRunner

log = logging.getLogger(__name__)

#: Seconds a request waits for its reply before it gives up (the worker is stuck or gone).
REPLY_TIMEOUT = 10.0
#: Seconds a closing pool waits for each worker to exit before it kills it.
CLOSE_TIMEOUT = 10.0


class WorkerLost(RuntimeError):
    """A request's worker died (or did not answer in ``REPLY_TIMEOUT`` s)."""


class _Reply:
    """One request's answer, resolved by the worker's reader thread: an Event that a thread
    blocks on (:meth:`Worker.request`), or an asyncio future of the event loop that awaits
    it (:meth:`Worker.ask`), resolved on that loop (``call_soon_threadsafe``)."""

    __slots__ = ("done", "error", "future", "loop", "value")

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.done = threading.Event()
        self.value: Any = None
        self.error: BaseException | None = None
        self.loop = loop
        self.future: asyncio.Future[None] | None = None if loop is None else loop.create_future()

    def settle(self, value: Any = None, error: BaseException | None = None) -> None:
        """The answer arrived (reader thread), or the worker died: ``error`` is raised to
        whoever waits (``RuntimeError``: the request failed there; ``WorkerLost``)."""
        self.value, self.error = value, error
        self.done.set()
        if self.loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closed: nobody awaits
                self.loop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        future = self.future
        if future is not None and not future.done():  # not given up on (REPLY_TIMEOUT)
            future.set_result(None)

    def outcome(self) -> Any:
        if self.error is not None:
            raise self.error
        return self.value


def _on_loop() -> bool:
    """Whether the calling thread runs an asyncio event loop (which must never block)."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return False
    return True


class Worker:
    """One worker process and the API process's end of its pipe."""

    def __init__(self, pool: WorkerPool, index: int, ctx: ForkServerContext) -> None:
        self.pool = pool
        self.index = index
        parent, child = ctx.Pipe(duplex=True)
        self.process: BaseProcess = ctx.Process(
            target=workerproc.main,
            args=(child, index, pool.grouped, pool.phases),
            name=f"hrn-worker-{index}",
            daemon=True,
        )
        self.process.start()
        child.close()
        self.conn: Connection = parent
        self.trials: dict[int, ProcessRunner] = {}
        self._send_lock = threading.Lock()
        self._replies: dict[int, _Reply] = {}
        self._ids = itertools.count(1)
        self.dead: str | None = None
        self._reader = threading.Thread(
            target=self._read, name=f"hrn-worker-{index}-reader", daemon=True
        )
        self._reader.start()

    @property
    def pid(self) -> int | None:
        return self.process.pid

    # -- to the worker -----------------------------------------------------------------------

    def send(self, kind: str, handle: int, *args: Any) -> None:
        """A message that wants no reply (create, start, stop...)."""
        self._send((kind, 0, handle, *args))

    def request(self, kind: str, handle: int, *args: Any) -> Any:
        """A message and its reply, blocking the calling thread (not an event loop's: that
        one uses :meth:`ask`); WorkerLost when the worker died or did not answer within
        ``REPLY_TIMEOUT``, RuntimeError when the request failed in the worker."""
        if _on_loop():
            raise RuntimeError(
                f"Worker.request({kind!r}) would block the event loop until worker "
                f"{self.index} answers: await Worker.ask there"
            )
        rid, reply = self._open(kind, handle, args, None)
        try:
            if reply.error is None and not reply.done.wait(REPLY_TIMEOUT):
                raise self._timed_out(kind)
        finally:
            self._replies.pop(rid, None)
        return reply.outcome()

    def ask(self, kind: str, handle: int, *args: Any) -> Awaitable[Any]:
        """A message sent now, from the event loop, and its reply to await: the loop runs
        on meanwhile (the reader thread resolves the reply on it). Requests are answered in
        the order they were sent, as :meth:`request`'s; the awaitable raises what
        :meth:`request` would (WorkerLost naming ``REPLY_TIMEOUT``, or the death)."""
        rid, reply = self._open(kind, handle, args, asyncio.get_running_loop())
        return self._answer(rid, reply, kind)

    def _open(
        self,
        kind: str,
        handle: int,
        args: tuple[Any, ...],
        loop: asyncio.AbstractEventLoop | None,
    ) -> tuple[int, _Reply]:
        """Register a reply and send its request (a send that fails settles it)."""
        rid = next(self._ids)
        reply = self._replies[rid] = _Reply(loop)
        try:
            if self.dead is not None:
                raise WorkerLost(self.dead)
            self._send((kind, rid, handle, *args))
        except WorkerLost as exc:
            self._replies.pop(rid, None)
            reply.settle(error=exc)
        return rid, reply

    async def _answer(self, rid: int, reply: _Reply, kind: str) -> Any:
        future = reply.future
        assert future is not None
        try:
            if reply.error is None:
                try:
                    await asyncio.wait_for(future, REPLY_TIMEOUT)
                except TimeoutError:
                    raise self._timed_out(kind) from None
        finally:
            self._replies.pop(rid, None)
        return reply.outcome()

    def _timed_out(self, kind: str) -> WorkerLost:
        return WorkerLost(
            f"worker {self.index} did not answer {kind} within REPLY_TIMEOUT = {REPLY_TIMEOUT} s"
        )

    def _send(self, msg: tuple[Any, ...]) -> None:
        try:
            with self._send_lock:
                self.conn.send(msg)
        except OSError as exc:
            raise WorkerLost(f"worker {self.index}: its pipe is closed ({exc})") from None

    # -- from the worker (reader thread) -----------------------------------------------------

    def _read(self) -> None:
        conn = self.conn
        while True:
            try:
                data = conn.recv_bytes()
            except (EOFError, OSError):
                break
            try:
                self._dispatch(data)
            except Exception:
                log.exception("worker %d: a message could not be handled", self.index)
        self._died()

    def _dispatch(self, data: bytes) -> None:
        if data[:1] == b"B":
            (
                _,
                priority,
                handle,
                k0,
                n,
                ticks,
                overruns,
                resyncs,
                human,
                stale,
                p50,
                p99,
                late_max,
            ) = BATCH.unpack_from(data)
            runner = self.trials.get(handle)
            if runner is not None:
                rows = np.frombuffer(data, np.float64, offset=BATCH.size).reshape(n, -1)
                timing = Timing(
                    ticks=ticks,
                    overruns=overruns,
                    resyncs=resyncs,
                    lateness_p50=p50,
                    lateness_p99=p99,
                    lateness_max=late_max,
                    priority=PRIORITIES[priority],
                    stale_share=stale / human if human else 0.0,  # as Runner.timing
                    human_ticks=human,
                )
                runner.batch(k0, rows, timing)
            return
        if data[:1] != PICKLED:
            raise ValueError(f"worker {self.index}: a message of unknown kind {data[:1]!r}")
        msg = pickle.loads(data[1:])
        kind = msg[0]
        if kind in ("reply", "failed"):
            reply = self._replies.get(msg[1])
            if reply is not None:
                if kind == "reply":
                    reply.settle(msg[2])
                else:
                    reply.settle(error=RuntimeError(msg[2]))
        elif kind == "links":
            runner = self.trials.get(msg[1])
            if runner is not None:
                runner.links(msg[2], msg[3])
        elif kind == "end":
            runner = self.trials.pop(msg[1], None)
            if runner is not None:
                runner.ended(msg[2])

    def _died(self) -> None:
        """The pipe closed: the process exited (or the pool closed it)."""
        self.process.join(CLOSE_TIMEOUT)
        code = self.process.exitcode
        self.dead = why = f"worker {self.index} died (exit code {code})"
        for reply in list(self._replies.values()):
            reply.settle(error=WorkerLost(why))
        lost = list(self.trials.values())
        self.trials.clear()
        if self.pool.closing:
            return
        log.error("%s: %d trial(s) interrupted; starting a replacement", why, len(lost))
        for runner in lost:
            runner.lost(why)
        self.pool.replace(self)

    def tick_timing(self) -> dict[str, Any] | None:
        """The worker's ``TickGroup.timing()`` (None: a thread per trial there)."""
        timing: dict[str, Any] | None = self.request("ticks", 0)
        return timing

    def close(self) -> None:
        """Ask the worker to end its trials and exit (the pool is closing)."""
        with contextlib.suppress(WorkerLost):
            self._send(("close", 0, 0))


#: A worker's tick-group phases when the server does not say: 4 grids dt / 4 apart, so that
#: a worker's trials queue in rounds of a quarter of them (the last tick of a round is late
#: by the work of those before it) for 4 wake-ups a tick (docs/speed.md).
PHASES = 4


class WorkerPool:
    """``size`` worker processes, started at the first :meth:`warm` or :meth:`place`.

    Parameters
    ----------
    size : int
        Worker processes, >= 1.
    grouped : bool
        Each worker steps all its trials on one ``TickGroup`` thread (False: a thread per
        trial, the way to compare; benchmarks/bench_tickgroup.py).
    phases : int
        The phases of each group's grid (``TickGroup(phases=...)``), >= 1; ``PHASES`` by
        default.
    """

    def __init__(self, size: int, grouped: bool = True, phases: int | None = None) -> None:
        phases = PHASES if phases is None else phases
        if size < 1:
            raise ValueError(f"a worker pool needs size >= 1 process, got {size}")
        if phases < 1:
            raise ValueError(f"a worker pool's tick groups need phases >= 1, got {phases}")
        self.size = size
        self.grouped = grouped
        self.phases = phases
        self.closing = False
        self.workers: list[Worker] = []
        self.restarts = 0
        self._lock = threading.Lock()
        self._handles = itertools.count(1)
        self._warming: threading.Thread | None = None

    def _started(self) -> list[Worker]:
        with self._lock:
            if self.closing:
                raise WorkerLost("the worker pool is closed")
            if not self.workers:
                ctx = multiprocessing.get_context("forkserver")
                ctx.set_forkserver_preload(["server.workerproc"])
                self.workers = [Worker(self, i, ctx) for i in range(self.size)]
            return self.workers

    @property
    def ready(self) -> bool:
        """Whether the processes are started (a start does not wait for them)."""
        return bool(self.workers)

    def start(self) -> None:
        """Start the processes now if they are not (blocking: the first start in a process
        starts the fork server, which imports the simulation, about a second)."""
        self._started()

    def warm(self) -> None:
        """Start the processes in the background, if they are not (a trial was created)."""
        with self._lock:
            if self.workers or self._warming is not None or self.closing:
                return
            self._warming = threading.Thread(target=self._warm, name="hrn-pool-start", daemon=True)
            self._warming.start()

    def _warm(self) -> None:
        try:
            self._started()
        except WorkerLost:
            pass  # closed meanwhile
        except Exception:
            log.exception("starting the worker pool failed")

    def place(self, runner: ProcessRunner) -> tuple[Worker, int]:
        """The worker with the fewest trials, now holding ``runner``, and its handle."""
        workers = self._started()
        with self._lock:
            worker = min(workers, key=lambda w: (len(w.trials), w.index))
            handle = next(self._handles)
            worker.trials[handle] = runner
        return worker, handle

    def replace(self, dead: Worker) -> None:
        """A new process in a dead worker's place (its reader thread)."""
        with self._lock:
            if self.closing or dead not in self.workers:
                return
            ctx = multiprocessing.get_context("forkserver")
            self.workers[dead.index] = Worker(self, dead.index, ctx)
            self.restarts += 1

    def describe(self) -> list[dict[str, Any]]:
        """Each worker: index, pid (None before the pool started), the trials it steps."""
        with self._lock:
            workers = list(self.workers)
        return [
            {
                "index": w.index,
                "pid": w.pid,
                "alive": w.dead is None and w.process.is_alive(),
                "trials": sorted(r.trial for r in list(w.trials.values())),
            }
            for w in workers
        ]

    def close(self, timeout: float = CLOSE_TIMEOUT) -> None:
        """Ask every worker to exit, and kill one that has not within ``timeout`` s."""
        with self._lock:
            self.closing = True
            workers, warming = list(self.workers), self._warming
        if warming is not None:
            warming.join(timeout)
            with self._lock:
                workers = list(self.workers)
        for w in workers:
            w.close()
        for w in workers:
            w.process.join(timeout)
            if w.process.is_alive():
                log.error("worker %d did not exit within %g s: killed", w.index, timeout)
                w.process.kill()
                w.process.join(timeout)
            w._reader.join(timeout)
            w.conn.close()
