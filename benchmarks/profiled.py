"""Run a module with its main thread profiled between two signals:
``python benchmarks/profiled.py OUT HOW -m server serve ...`` (what ``bench_capacity.py
--profile`` starts; it sends SIGUSR1 at its window's start and SIGUSR2 at its end). The
profile is written when the process ends, even by SIGTERM: ``python -m cProfile`` writes
nothing then, and uvicorn, after its clean shutdown, raises the SIGTERM it caught again with
the handler it found at start; the handler found here raises SystemExit instead.

HOW is one of

- ``sample``: a thread looks at the main thread's stack every SAMPLE_PERIOD s and charges
  it the CPU time the main thread used since the previous look (its ``schedstat``, in ns):
  what a function costs in CPU, not in wall time, so that time spent descheduled on a busy
  machine, or waiting for the GIL, or idle, counts for nothing. OUT gets the microseconds
  of each stack (``a;b;c N`` lines, the flame-graph format), OUT.txt the functions by own
  and inclusive CPU. It costs the main thread little (a sample takes the GIL for some 20
  us). Stacks whose innermost Python frame is the selector's ``select`` are the loop's wait
  for work and its system call (``idle``).
- ``cpu``: cProfile timed by the main thread's CPU time (``time.thread_time``): exact call
  counts, but a system call per function call: the thread runs about 2x slower.
- ``wall``: cProfile by the wall clock (waits included).

Only the main thread is seen (the event loop: the fan-out, the websockets, the REST).
"""

from __future__ import annotations

import cProfile
import runpy
import signal
import sys
import threading
import time
from collections import Counter
from types import FrameType

#: Seconds between two samples of ``sample``.
SAMPLE_PERIOD = 0.001
#: The frame that means the event loop waits for work.
IDLE = ("selectors.py", "select")


def _exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def _cpu_ns(tid: int | None) -> int:
    """CPU time (ns) thread ``tid`` of this process has used (``/proc``'s schedstat)."""
    with open(f"/proc/self/task/{tid}/schedstat") as f:
        return int(f.read().split()[0])


class Sampler:
    """Charges the main thread's stacks with its CPU time while ``on``, from a thread of its
    own."""

    def __init__(self) -> None:
        self.main = threading.main_thread().ident
        self.tid = threading.main_thread().native_id
        self.stacks: Counter[tuple[str, ...]] = Counter()
        self.on = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sampler", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last: int | None = None
        while not self._stop.wait(SAMPLE_PERIOD):
            if not self.on:
                last = None
                continue
            used = _cpu_ns(self.tid)
            if last is None:
                last = used
                continue
            ns, last = used - last, used
            frame = sys._current_frames().get(self.main)  # type: ignore[arg-type]
            stack: list[str] = []
            while frame is not None:
                code = frame.f_code
                name = code.co_filename.rsplit("/", 1)[-1]
                stack.append(f"{name}:{code.co_firstlineno}({code.co_name})")
                frame = frame.f_back
            if stack and stack[0].startswith(IDLE[0]) and stack[0].endswith(f"({IDLE[1]})"):
                stack.insert(0, "idle")
            self.stacks[tuple(reversed(stack))] += ns // 1000

    def dump(self, out: str) -> None:
        self._stop.set()
        with open(out, "w") as f:
            for stack, n in self.stacks.most_common():
                f.write(f"{';'.join(stack)} {n}\n")
        total = sum(self.stacks.values()) or 1
        own: Counter[str] = Counter()
        inclusive: Counter[str] = Counter()
        for stack, n in self.stacks.items():
            own[stack[-1]] += n
            for fn in set(stack):
                inclusive[fn] += n
        with open(out + ".txt", "w") as f:
            f.write(
                f"{total / 1e6:.3f} s of the main thread's CPU, sampled every "
                f"{SAMPLE_PERIOD * 1e3:g} ms\n"
            )
            f.write("\nown CPU (share, ms, function):\n")
            for fn, n in own.most_common(50):
                f.write(f"{100 * n / total:6.2f} % {n / 1e3:9.1f}  {fn}\n")
            f.write("\ninclusive CPU (share, ms, function):\n")
            for fn, n in inclusive.most_common(100):
                f.write(f"{100 * n / total:6.2f} % {n / 1e3:9.1f}  {fn}\n")


def main() -> None:
    if len(sys.argv) < 5 or sys.argv[2] not in ("sample", "wall", "cpu") or sys.argv[3] != "-m":
        raise SystemExit("usage: profiled.py OUT sample|wall|cpu -m MODULE [ARGS...]")
    out, how, module = sys.argv[1], sys.argv[2], sys.argv[4]
    sys.argv = [module, *sys.argv[5:]]
    signal.signal(signal.SIGTERM, _exit)
    sampler: Sampler | None = None
    prof: cProfile.Profile | None = None
    if how == "sample":
        sampler = Sampler()
    else:
        prof = cProfile.Profile(time.thread_time) if how == "cpu" else cProfile.Profile()

    def start(signum: int, frame: FrameType | None) -> None:
        if sampler is not None:
            sampler.on = True
        elif prof is not None:
            prof.enable()

    def stop(signum: int, frame: FrameType | None) -> None:
        if sampler is not None:
            sampler.on = False
        elif prof is not None:
            prof.disable()

    signal.signal(signal.SIGUSR1, start)
    signal.signal(signal.SIGUSR2, stop)
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    finally:
        if sampler is not None:
            sampler.dump(out)
        elif prof is not None:
            prof.disable()
            prof.dump_stats(out)


if __name__ == "__main__":
    main()
