"""A thread per trial against one ``TickGroup`` per worker, run by hand:
``PYTHONPATH=$PWD nice -n 19 .venv/bin/python benchmarks/bench_tickgroup.py``.

K concurrent trials of ``paper-delay`` (pymunk, dt = 10 ms), each driven by the proportional
operator model (no sockets, no clients: the ticks alone), stepped in a real pool of
``--workers`` processes, once with ``WorkerPool(grouped=False)`` (a runner thread per trial,
as before) and with ``grouped=True`` (one stepping thread per worker) for each of
``--phases`` (``TickGroup(phases=P)``: the trials spread over P shifted grids), in one
invocation, the order of the modes reversed every other repeat. Per run:

- the worker processes' CPU (``/proc/PID/stat`` utime + stime) per second of wall time,
  over the middle of the run (from 1 s after the last start to 1 s before the first end),
  and their context switches per second (every thread's, ``/proc/PID/task/*/status``);
- each trial's lateness p50 and p99 (``Runner.timing`` at its end): the median over the
  trials of each, and the worst trial's p99; the overruns of all;
- grouped: each worker's ``TickGroup.timing`` (the lateness of the first and of the last
  tick of a round, and rounds per second).

Prints every run, then the medians of ``--repeats`` runs per K and mode. Not collected by
pytest (outside tests/).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from bench_flood import cpu_seconds
from bench_workers import begin_trials

from server import scenario as scenario_mod
from server.recorder import Recorder
from server.scenario import Scenario
from server.workers import WorkerPool

ROOT = Path(__file__).resolve().parents[1]
#: Seconds cut at each end of a run before the CPU is read (starts, ends).
MARGIN = 1.0


def switches(pid: int) -> int:
    """Context switches so far of the live threads of ``pid``."""
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "status").read_text()
        except OSError:
            continue  # ended meanwhile
        for line in text.splitlines():
            if line.startswith(("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches")):
                total += int(line.split()[1])
    return total


def one_run(k: int, phases: int, workers: int, seconds: float, folder: Path) -> dict[str, Any]:
    """One run of K trials; ``phases`` 0: a thread per trial, else a group of that many."""
    paper = scenario_mod.load(ROOT / "scenarios" / "paper-delay.toml")
    data = paper.model_dump()
    data["sim"] = {**data["sim"], "dt": 0.01, "duration": seconds}
    s = Scenario.model_validate(data)
    pool = WorkerPool(workers, grouped=phases > 0, phases=max(1, phases))
    out: dict[str, Any] = {"k": k, "phases": phases}

    async def go() -> list[dict[str, Any]]:
        recorder = Recorder(folder / f"bench-{k}-{phases}-{time.monotonic_ns()}.db")
        trials = []
        try:
            trials = await begin_trials(pool, recorder, s, k)
            pids = [w.pid for w in pool.workers if w.pid is not None]
            await asyncio.sleep(MARGIN)
            c0, s0, t0 = sum(map(cpu_seconds, pids)), sum(map(switches, pids)), time.monotonic()
            await asyncio.sleep(max(0.5, seconds - 2 * MARGIN - 0.5))
            c1, s1, t1 = sum(map(cpu_seconds, pids)), sum(map(switches, pids)), time.monotonic()
            out["cpu"] = (c1 - c0) / (t1 - t0)
            out["switches"] = (s1 - s0) / (t1 - t0)
            for live in trials:
                await asyncio.wait_for(live.finished.wait(), seconds * 3 + 30)
            groups = [await asyncio.to_thread(w.tick_timing) for w in pool.workers]
            out["groups"] = [g for g in groups if g is not None]
            return [live.runner.timing().as_dict() for live in trials]  # type: ignore[misc]
        finally:
            for live in trials:
                await live.broadcaster.aclose()
            recorder.close()

    try:
        timings = asyncio.run(go())
    finally:
        pool.close()
    out["p50"] = statistics.median(t["lateness_p50"] for t in timings) * 1e3
    out["p99"] = statistics.median(t["lateness_p99"] for t in timings) * 1e3
    out["worst_p99"] = max(t["lateness_p99"] for t in timings) * 1e3
    out["overruns"] = sum(int(t["overruns"]) for t in timings)
    groups = out["groups"]
    if groups:
        out["first_p50"] = max(g["first_p50"] for g in groups) * 1e3
        out["last_p50"] = max(g["last_p50"] for g in groups) * 1e3
        out["last_p99"] = max(g["last_p99"] for g in groups) * 1e3
        out["rounds"] = sum(g["rounds"] for g in groups) / seconds
    return out


COLUMNS = (
    ("cpu", "CPU (cores)", 11, ".3f"),
    ("switches", "switches/s", 10, ".0f"),
    ("p50", "p50 (ms)", 8, ".3f"),
    ("p99", "p99 (ms)", 8, ".3f"),
    ("worst_p99", "worst p99", 9, ".3f"),
    ("overruns", "overruns", 8, ".0f"),
    ("first_p50", "1st p50", 7, ".3f"),
    ("last_p50", "last p50", 8, ".3f"),
    ("last_p99", "last p99", 8, ".3f"),
    ("rounds", "rounds/s", 8, ".0f"),
)


def line(r: dict[str, Any]) -> str:
    mode = f"group/{r['phases']}" if r["phases"] else "threads"
    cells = [f"{r['k']:>3d}  {mode:<8s}"]
    for key, _, width, fmt in COLUMNS:
        v = r.get(key)
        cells.append(f"{v:>{width}{fmt}}" if v is not None else " " * (width - 1) + "-")
    return "  ".join(cells)


def header() -> str:
    return "  ".join(["  K  mode    "] + [f"{name:>{width}s}" for _, name, width, _ in COLUMNS])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--trials", type=int, nargs="+", default=[10, 20])
    ap.add_argument("--phases", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    print(
        f"paper-delay (pymunk, dt = 10 ms), proportional operator, no clients, "
        f"{args.workers} workers, {args.seconds:g} s a run; load average "
        f"{os.getloadavg()[0]:.2f} at the start"
    )
    print(header())
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            for k in args.trials:
                modes = [0, *args.phases]
                for phases in modes if rep % 2 == 0 else modes[::-1]:
                    r = one_run(k, phases, args.workers, args.seconds, Path(tmp))
                    runs.append(r)
                    print(line(r), flush=True)
    print(f"\nmedians of {args.repeats} (load average {os.getloadavg()[0]:.2f} at the end):")
    print(header())
    for k in args.trials:
        for phases in (0, *args.phases):
            mine = [r for r in runs if r["k"] == k and r["phases"] == phases]
            med: dict[str, Any] = {"k": k, "phases": phases}
            for key, *_ in COLUMNS:
                values = [r[key] for r in mine if key in r]
                if values:
                    med[key] = statistics.median(values)
            print(line(med))


if __name__ == "__main__":
    main()
