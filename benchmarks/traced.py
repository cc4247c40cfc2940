"""Run ``hrn serve`` with its fan-out's misses traced: ``python benchmarks/traced.py OUT -m
server serve ...`` (what ``bench_capacity.py --trace`` starts). When the process ends (even
by SIGTERM, as in ``profiled.py``) OUT gets one JSON object of wall-clock times
(``time.time()``, the clock the benchmark's clients record):

- ``missed``: each time a trial's frame clock gave up display periods (``late``: the loop
  woke more than a period late: how many periods, and how late; ``idle``: no new tick at
  any look), with the trial's id; ``p-late``, ``p-idle`` on the participant's clock;
- ``lag``: each time a watcher task on the event loop (a 2 ms sleep) woke more than LAG s
  late, with the main thread's CPU time and run-queue wait over that sleep (its
  ``schedstat``): CPU used means the loop was busy, a run-queue wait that it was runnable
  but not running (other processes had the cores), neither that it waited (the GIL, I/O);
- ``gc``: each garbage collection of the API process: its generation and duration;
- ``turns``: each event-loop turn whose callbacks ran longer than TURN s: its end, its
  callbacks' wall time, the main thread's CPU time over them, how many ran, and the longest
  few (name, duration);
- ``looks`` (inside each ``missed`` entry): the trial's last looks at its newest tick
  before the miss (loop time minus the frame's deadline, the tick index, whether new), and
  for ``idle`` how late the next tick landed against its own due time (``t0 + k dt`` on
  the loop clock, ``t0`` the earliest any tick of the trial was seen).

For finding where a participant's missing frames went (docs/server.md, "Round 17").
"""

from __future__ import annotations

import asyncio
import collections
import gc
import json
import math
import runpy
import signal
import sys
import threading
import time
from types import FrameType
from typing import Any

#: A watcher wake-up later than this (s) is recorded.
LAG = 0.004
#: The watcher's sleep (s).
WATCH = 0.002
#: A loop turn whose callbacks ran longer than this (s) is recorded.
TURN = 0.003
#: Looks kept per trial (for the context of a miss).
LOOKS = 8


def _exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def _schedstat(tid: int) -> tuple[int, int]:
    """CPU time and run-queue wait (ns) of thread ``tid`` of this process."""
    with open(f"/proc/self/task/{tid}/schedstat") as f:
        cpu, wait, _ = f.read().split()
    return int(cpu), int(wait)


def _looks(clock: object) -> list[Any]:
    """The clock's trial's last looks (ms after their frame's deadline, tick, new), and
    for the last one how late its tick was against the tick's due time (ms)."""
    looks = getattr(clock, "looks", None)
    if not looks:
        return []
    return list(looks)


def _name(callback: Any) -> str:
    """A loop callback's name: a task's coroutine, else the function's qualified name."""
    owner = getattr(callback, "__self__", None)
    if isinstance(owner, asyncio.Task):
        coro = owner.get_coro()
        return f"task {getattr(coro, '__qualname__', repr(coro))}"
    return str(getattr(callback, "__qualname__", repr(callback)))[:80]


def _trace_turns(trace: dict[str, list[Any]]) -> None:
    """Record the event loop's long turns (``trace["turns"]``): every callback's duration,
    summed per turn, the main thread's CPU over the turn, and the longest few."""
    trace["turns"] = []
    turn: list[tuple[float, Any]] = []
    handle_run = asyncio.events.Handle._run
    run_once = asyncio.base_events.BaseEventLoop._run_once  # type: ignore[attr-defined]

    def timed_run(self: asyncio.Handle) -> None:
        t = time.perf_counter()
        try:
            handle_run(self)
        finally:
            turn.append((time.perf_counter() - t, self._callback))  # type: ignore[attr-defined]

    def timed_once(self: asyncio.AbstractEventLoop) -> None:
        turn.clear()
        c0 = time.thread_time()
        run_once(self)
        busy = sum(d for d, _ in turn)
        if busy > TURN:
            cpu = time.thread_time() - c0
            top = sorted(turn, key=lambda e: -e[0])[:4]
            trace["turns"].append(
                (
                    time.time(),
                    round(1e3 * busy, 2),
                    round(1e3 * cpu, 2),
                    len(turn),
                    [(_name(cb), round(1e3 * d, 2)) for d, cb in top],
                )
            )

    asyncio.events.Handle._run = timed_run  # type: ignore[method-assign]
    asyncio.base_events.BaseEventLoop._run_once = timed_once  # type: ignore[attr-defined]


def _kind(clock: object, kind: str) -> str:
    """A miss's kind, marked ``p-`` on the participant's clock (one with slack)."""
    return f"p-{kind}" if getattr(clock, "slack", 1) > 1 else kind


def _trial(clock: object) -> str | None:
    trial: str | None = getattr(clock, "trial_id", None)
    return trial


def main() -> None:
    if len(sys.argv) < 4 or sys.argv[2] != "-m":
        raise SystemExit("usage: traced.py OUT -m MODULE [ARGS...]")
    out, module = sys.argv[1], sys.argv[3]
    sys.argv = [module, *sys.argv[4:]]
    signal.signal(signal.SIGTERM, _exit)
    trace: dict[str, list[Any]] = {"missed": [], "lag": [], "gc": [], "turns": []}
    gc_start: list[float] = []

    def on_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            gc_start[:] = [time.perf_counter()]
        elif gc_start:
            trace["gc"].append((time.time(), info["generation"], time.perf_counter() - gc_start[0]))

    gc.callbacks.append(on_gc)
    _trace_turns(trace)

    from server import broadcast, frameclock, trial

    trial_init = trial.LiveTrial.__init__
    dt_of = [0.01]  # the trials' tick (the same scenario in the benchmark)

    def traced_init(self: trial.LiveTrial, *args: Any, **kw: Any) -> None:
        trial_init(self, *args, **kw)
        self.broadcaster.clock.trial_id = self.id  # type: ignore[attr-defined]
        self.broadcaster.participant_clock.trial_id = self.id  # type: ignore[attr-defined]
        dt_of[0] = self.broadcaster.frames.dt

    trial.LiveTrial.__init__ = traced_init  # type: ignore[method-assign]

    clock_next = frameclock.FrameClock.next
    clock_looked = frameclock.FrameClock.looked

    def traced_next(self: frameclock.FrameClock, now: float) -> float | None:
        late = self.late
        at = clock_next(self, now)
        if self.late != late:
            behind = now - (self.i or 0) * self.period
            trace["missed"].append(
                (
                    time.time(),
                    _kind(self, "late"),
                    _trial(self),
                    self.late - late,
                    behind,
                    _looks(self),
                )
            )
        return at

    def traced_looked(self: frameclock.FrameClock, fresh: bool, now: float) -> float | None:
        idle = self.idle
        at = clock_looked(self, fresh, now)
        if self.idle != idle:
            entry = [time.time(), _kind(self, "idle"), _trial(self), 1, 0.0, _looks(self), None]
            trace["missed"].append(entry)
            self.pending_idle = entry  # type: ignore[attr-defined]
        return at

    frameclock.FrameClock.next = traced_next  # type: ignore[method-assign]
    frameclock.FrameClock.looked = traced_looked  # type: ignore[method-assign]
    publish = broadcast.Broadcaster._publish

    def traced_publish(
        self: broadcast.Broadcaster, later: Any, participant: bool, seeing: bool
    ) -> tuple[bool, bool]:
        fresh = publish(self, later, participant, seeing)
        now = asyncio.get_running_loop().time()
        if participant:
            _look(self.participant_clock, fresh[0], self._part_k, now)
        if seeing:
            _look(self.clock, fresh[1], self._last_k, now)
        return fresh

    def _look(clock: frameclock.FrameClock, fresh: bool, k: int | None, now: float) -> None:
        looks = getattr(clock, "looks", None)
        if looks is None:
            looks = clock.looks = collections.deque(maxlen=LOOKS)  # type: ignore[attr-defined]
            clock.t0 = math.inf  # type: ignore[attr-defined]
            clock.dt = dt_of[0]  # type: ignore[attr-defined]
        due = (clock.i or 0) * clock.period
        looks.append((round(1e3 * (now - due), 2), k, fresh))
        if fresh and k:  # tick 0 is the state before the start: no arrival time
            clock.t0 = min(clock.t0, now - k * clock.dt)  # type: ignore[attr-defined]
            pending = getattr(clock, "pending_idle", None)
            if pending is not None:  # the tick the idle period waited for: how late it was
                clock.pending_idle = None  # type: ignore[attr-defined]
                landed = now - (clock.t0 + k * clock.dt)  # type: ignore[attr-defined]
                pending[6] = (k, round(1e3 * landed, 2), round(1e3 * (now - due), 2))

    broadcast.Broadcaster._publish = traced_publish  # type: ignore[method-assign]
    start = broadcast.Broadcaster.start
    watching: list[asyncio.Task[None]] = []
    tid = threading.main_thread().native_id
    assert tid is not None

    async def watch() -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            s0 = _schedstat(tid)
            await asyncio.sleep(WATCH)
            lag = loop.time() - t0 - WATCH
            if lag > LAG:
                s1 = _schedstat(tid)
                cpu, waited = (s1[0] - s0[0]) / 1e9, (s1[1] - s0[1]) / 1e9
                trace["lag"].append((time.time(), lag, cpu, waited))

    def traced_start(self: broadcast.Broadcaster) -> None:
        if not watching:
            watching.append(asyncio.get_running_loop().create_task(watch(), name="lag-watch"))
        start(self)

    broadcast.Broadcaster.start = traced_start  # type: ignore[method-assign]
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    finally:
        with open(out, "w") as f:
            json.dump(trace, f)


if __name__ == "__main__":
    main()
