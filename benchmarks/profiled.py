"""Run a module under cProfile and write the profile when it ends, even by SIGTERM:
``python benchmarks/profiled.py OUT CLOCK -m server serve ...`` (what ``bench_capacity.py
--profile`` starts). CLOCK ``wall`` times functions by the wall clock (waits included);
``cpu`` by the main thread's own CPU time (``time.thread_time``), so that on a machine
shared with other work what a function costs is not mixed with the time the thread was
descheduled or waited for the GIL.

``python -m cProfile`` writes nothing when the process ends by a signal, and uvicorn, after
its clean shutdown, raises the SIGTERM it caught again with the handler it found at start.
The handler found here raises SystemExit instead, so the profile is written on the way out.
Only the main thread is profiled (the event loop: the fan-out, the websockets, the REST).
"""

from __future__ import annotations

import cProfile
import runpy
import signal
import sys
import time
from types import FrameType


def _exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def main() -> None:
    if len(sys.argv) < 5 or sys.argv[2] not in ("wall", "cpu") or sys.argv[3] != "-m":
        raise SystemExit("usage: profiled.py OUT wall|cpu -m MODULE [ARGS...]")
    out, clock, module = sys.argv[1], sys.argv[2], sys.argv[4]
    sys.argv = [module, *sys.argv[5:]]
    signal.signal(signal.SIGTERM, _exit)
    prof = cProfile.Profile(time.thread_time) if clock == "cpu" else cProfile.Profile()
    prof.enable()
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    finally:
        prof.disable()
        prof.dump_stats(out)


if __name__ == "__main__":
    main()
