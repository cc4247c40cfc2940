"""Run ``hrn serve`` with its fan-out's misses traced: ``python benchmarks/traced.py OUT -m
server serve ...`` (what ``bench_capacity.py --trace`` starts). When the process ends (even
by SIGTERM, as in ``profiled.py``) OUT gets one JSON object of wall-clock times
(``time.time()``, the clock the benchmark's clients record):

- ``missed``: each time a trial's frame clock gave up display periods (``late``: the loop
  woke more than a period late: how many periods, and how late; ``idle``: no new tick at
  any look), with the trial's id;
- ``lag``: each time a watcher task on the event loop (a 2 ms sleep) woke more than LAG s
  late, with the main thread's CPU time and run-queue wait over that sleep (its
  ``schedstat``): CPU used means the loop was busy, a run-queue wait that it was runnable
  but not running (other processes had the cores), neither that it waited (the GIL, I/O);
- ``gc``: each garbage collection of the API process: its generation and duration.

For finding where a participant's missing frames went (docs/server.md, "Round 17").
"""

from __future__ import annotations

import asyncio
import gc
import json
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


def _exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def _schedstat(tid: int) -> tuple[int, int]:
    """CPU time and run-queue wait (ns) of thread ``tid`` of this process."""
    with open(f"/proc/self/task/{tid}/schedstat") as f:
        cpu, wait, _ = f.read().split()
    return int(cpu), int(wait)


def _trial(clock: object) -> str | None:
    trial: str | None = getattr(clock, "trial_id", None)
    return trial


def main() -> None:
    if len(sys.argv) < 4 or sys.argv[2] != "-m":
        raise SystemExit("usage: traced.py OUT -m MODULE [ARGS...]")
    out, module = sys.argv[1], sys.argv[3]
    sys.argv = [module, *sys.argv[4:]]
    signal.signal(signal.SIGTERM, _exit)
    trace: dict[str, list[Any]] = {"missed": [], "lag": [], "gc": []}
    gc_start: list[float] = []

    def on_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            gc_start[:] = [time.perf_counter()]
        elif gc_start:
            trace["gc"].append((time.time(), info["generation"], time.perf_counter() - gc_start[0]))

    gc.callbacks.append(on_gc)

    from server import broadcast, frameclock, trial

    trial_init = trial.LiveTrial.__init__

    def traced_init(self: trial.LiveTrial, *args: Any, **kw: Any) -> None:
        trial_init(self, *args, **kw)
        self.broadcaster.clock.trial_id = self.id  # type: ignore[attr-defined]

    trial.LiveTrial.__init__ = traced_init  # type: ignore[method-assign]

    clock_next = frameclock.FrameClock.next
    clock_looked = frameclock.FrameClock.looked

    def traced_next(self: frameclock.FrameClock, now: float) -> float | None:
        late = self.late
        at = clock_next(self, now)
        if self.late != late:
            behind = now - (self.i or 0) * self.period
            trace["missed"].append((time.time(), "late", _trial(self), self.late - late, behind))
        return at

    def traced_looked(self: frameclock.FrameClock, fresh: bool, now: float) -> float | None:
        idle = self.idle
        at = clock_looked(self, fresh, now)
        if self.idle != idle:
            trace["missed"].append((time.time(), "idle", _trial(self), 1, 0.0))
        return at

    frameclock.FrameClock.next = traced_next  # type: ignore[method-assign]
    frameclock.FrameClock.looked = traced_looked  # type: ignore[method-assign]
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
