"""What stepping live trials in worker processes costs and gives, run by hand:
``PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_workers.py``.

1. The tick's share of the crossing, in one thread (median of ``--repeats`` runs): what a
   worker adds to every tick (the shared slot's ``command`` read before it, ``put_tick``
   after it, with and without a shown row) beside what the in-process path does
   (``CommandGate.current``); and what the API process pays to read the newest tick for a
   frame (``Slot.tick``) beside the in-process ``runner.latest``.
2. Lateness with K concurrent trials: ``paper-delay`` (pymunk, dt = 10 ms), each driven by
   the proportional operator model (no sockets, no clients: the tick alone), for
   ``--seconds`` s, stepped in this process (``--workers 0``) and in a pool of ``--workers``
   processes; per K, the median over the trials of their lateness p50 and p99 and the total
   of overruns.

Not collected by pytest (outside tests/).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from bench_live_links import median_us

from server import scenario as scenario_mod
from server.command import CommandGate
from server.recorder import Recorder, TrialRecord
from server.rows import RowLayout
from server.runner import Latest
from server.scenario import Scenario
from server.slots import Slot
from server.trial import LiveTrial
from server.workers import WorkerPool

ROOT = Path(__file__).resolve().parents[1]
SPEC = "proportional:gain=1.0"


def crossing(width: int, repeats: int) -> None:
    gate = CommandGate(60.0, 0.25)
    gate.offer(1, (0.1, 0.0), time.monotonic(), 1.0)
    slot = Slot.create(width)
    try:
        row = np.zeros(width)
        latest = Latest(10, row, 3, 5)
        now = time.monotonic
        print(f"per tick (row of {width} floats), median of {repeats} runs:")
        cases: list[tuple[str, Callable[[], object]]] = [
            ("in-process input (gate.current)", lambda: gate.current(now())),
            ("worker: slot.command()", slot.command),
            ("worker: slot.put_tick (no shown row)", lambda: slot.put_tick(11, latest, None, 0, 0)),
            ("worker: slot.put_tick (shown row)", lambda: slot.put_tick(11, latest, row, 0, 0)),
            ("API: slot.tick() for a frame", slot.tick),
        ]
        for name, run in cases:
            print(f"  {name:<38s} {median_us(run, 20000, repeats):6.2f} us")
    finally:
        slot.close()


def record(s: Scenario, i: int) -> TrialRecord:
    return TrialRecord(
        id=f"b{i:03d}",
        created=0.0,
        scenario_name=s.name,
        scenario=s.resolved().model_dump(mode="json"),
        overrides={},
        participant=None,
        condition=None,
        operator=SPEC,
        autostart=False,
        token="p",
        observer_token="o",
        n=s.robots.count,
        state="created",
        columns=tuple(RowLayout.for_scenario(s, live=True).columns()),
    )


async def begin_trials(
    pool: WorkerPool | None, recorder: Recorder, s: Scenario, k: int
) -> list[LiveTrial]:
    """K trials of ``s`` recorded and begun (on ``pool``'s workers, or in this process)."""
    if pool is not None:
        await asyncio.to_thread(pool.start)
    trials = []
    for i in range(k):
        live = LiveTrial(record(s, i), s, recorder, pool=pool)
        recorder.create_trial(dataclasses.replace(live.record))
        trials.append(live)
    for live in trials:
        await live.begin()
    return trials


def lateness(k: int, workers: int, seconds: float, folder: Path) -> tuple[float, float, int]:
    """Median over K trials of lateness p50, p99 (ms), and the total overruns."""
    paper = scenario_mod.load(ROOT / "scenarios" / "paper-delay.toml")
    data = paper.model_dump()
    data["sim"] = {**data["sim"], "dt": 0.01, "duration": seconds}
    s = Scenario.model_validate(data)
    pool = WorkerPool(workers) if workers else None

    async def go() -> list[dict[str, float]]:
        recorder = Recorder(folder / f"bench-{k}-{workers}.db")
        trials = []
        try:
            trials = await begin_trials(pool, recorder, s, k)
            for live in trials:
                await asyncio.wait_for(live.finished.wait(), seconds * 3 + 30)
            return [live.runner.timing().as_dict() for live in trials]  # type: ignore[misc]
        finally:
            for live in trials:
                await live.broadcaster.aclose()
            recorder.close()

    try:
        timings = asyncio.run(go())
    finally:
        if pool is not None:
            pool.close()
    p50 = statistics.median(t["lateness_p50"] for t in timings) * 1e3
    p99 = statistics.median(t["lateness_p99"] for t in timings) * 1e3
    return p50, p99, int(sum(t["overruns"] for t in timings))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--trials", type=int, nargs="+", default=[2, 10, 20])
    args = ap.parse_args()
    crossing(
        RowLayout.for_scenario(
            scenario_mod.load(ROOT / "scenarios" / "paper-delay.toml"), live=True
        ).width,
        args.repeats,
    )
    print(f"\nlateness, paper-delay (pymunk, dt = 10 ms), {args.seconds:g} s per run:")
    print("  K   where         p50 (ms)  p99 (ms)  overruns")
    with tempfile.TemporaryDirectory() as tmp:
        for k in args.trials:
            for workers in (0, args.workers):
                p50, p99, over = lateness(k, workers, args.seconds, Path(tmp))
                where = "in-process" if workers == 0 else f"{workers} workers"
                print(f"  {k:<3d} {where:<12s}  {p50:8.3f}  {p99:8.3f}  {over:8d}")


if __name__ == "__main__":
    main()
