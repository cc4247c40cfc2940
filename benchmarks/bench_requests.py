"""How long a control of trials stepped in workers holds the event loop, run by hand:
``PYTHONPATH=$PWD nice -n 19 .venv/bin/python benchmarks/bench_requests.py``.

K concurrent trials of ``paper-delay`` (pymunk, dt = 10 ms), each driven by the proportional
operator model, in a real pool of ``--workers`` processes (no sockets: the loop's own work
is the controls and a heartbeat). Each round is an emergency stop of every trial then a
resume of every trial (as ``POST /api/estop`` does: every ``LiveTrial.estop()`` made, then
awaited together), ``--rounds`` rounds ``--gap`` s apart. Two modes in one invocation, the
order reversed every other repeat:

- ``awaited`` (this code): ``ProcessRunner.ask``, the reply awaited while the loop runs on;
- ``blocking`` (the code before): the same controls, but each request's reply waited for on
  the event loop's thread (``threading.Event.wait``, as ``Worker.request`` did there), one
  trial after the other.

Per round: the time the loop spent inside the K synchronous ``estop()`` calls (**blocked**:
for ``blocking`` every round trip, for ``awaited`` the sends), the time until every estop
had landed and been recorded (**landed**), and the longest gap between two beats of a 1 ms
heartbeat coroutine during the round (**gap**: what a frame due meanwhile waited). And the
API process's CPU (``time.process_time``) over the rounds, per round, with the run's wall
time. Prints every run, then the medians over the repeats. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench_workers import begin_trials

from server import scenario as scenario_mod
from server.recorder import Recorder
from server.remote import Change, ProcessRunner, _now
from server.scenario import Scenario
from server.trial import LiveTrial
from server.workers import REPLY_TIMEOUT, WorkerPool

ROOT = Path(__file__).resolve().parents[1]


def blocking_ask(self: ProcessRunner, kind: Change, *args: Any) -> Any:
    """``ProcessRunner.ask`` as the code before it behaved: the loop's thread waits for the
    worker's reply (``Worker.request`` without its refusal on the loop)."""
    worker = self._worker
    assert worker is not None
    rid, reply = worker._open(kind, self._handle, args, None)
    try:
        reply.done.wait(REPLY_TIMEOUT)
    finally:
        worker._replies.pop(rid, None)
    return _now(self._landed(kind, reply.outcome()))


async def heartbeat(beats: list[float], stop: asyncio.Event) -> None:
    while not stop.is_set():
        beats.append(time.perf_counter())
        await asyncio.sleep(0.001)


def longest_gap(beats: list[float], t0: float, t1: float) -> float:
    inside = [b for b in beats if t0 <= b <= t1]
    before = [b for b in beats if b < t0][-1:]
    after = [b for b in beats if b > t1][:1]
    points = before + inside + after
    return max((b - a for a, b in itertools.pairwise(points)), default=0.0)


def one_run(k: int, mode: str, args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    paper = scenario_mod.load(ROOT / "scenarios" / "paper-delay.toml")
    data = paper.model_dump()
    seconds = 3.0 + args.rounds * (args.gap + 0.1) + 10
    data["sim"] = {**data["sim"], "dt": 0.01, "duration": seconds}
    s = Scenario.model_validate(data)
    pool = WorkerPool(args.workers)
    real_ask = ProcessRunner.ask
    if mode == "blocking":
        ProcessRunner.ask = blocking_ask  # type: ignore[method-assign,assignment]
    out: dict[str, Any] = {"k": k, "mode": mode, "blocked": [], "landed": [], "gap": []}

    async def go() -> None:
        recorder = Recorder(folder / f"bench-{k}-{mode}-{time.monotonic_ns()}.db")
        trials: list[LiveTrial] = []
        beats: list[float] = []
        stop = asyncio.Event()
        beat = asyncio.create_task(heartbeat(beats, stop))
        try:
            trials.extend(await begin_trials(pool, recorder, s, k))
            await asyncio.sleep(1.0)
            cpu0, wall0 = time.process_time(), time.perf_counter()
            for _ in range(args.rounds):
                t0 = time.perf_counter()
                landings = [live.estop() for live in trials]
                t1 = time.perf_counter()
                await asyncio.gather(*landings)
                t2 = time.perf_counter()
                await asyncio.sleep(0.005)  # a beat after the landing
                out["blocked"].append(t1 - t0)
                out["landed"].append(t2 - t0)
                out["gap"].append(longest_gap(beats, t0, t2))
                await asyncio.gather(*[live.resume() for live in trials])
                await asyncio.sleep(args.gap)
            out["cpu"] = (time.process_time() - cpu0) / args.rounds
            out["wall"] = time.perf_counter() - wall0
            for live in trials:
                await asyncio.to_thread(live.stop)
        finally:
            stop.set()
            await beat
            for live in trials:
                await live.broadcaster.aclose()
            recorder.close()

    try:
        asyncio.run(go())
    finally:
        ProcessRunner.ask = real_ask  # type: ignore[method-assign]
        pool.close()
    for key in ("blocked", "landed", "gap"):
        values = out.pop(key)
        out[f"{key}_p50"] = statistics.median(values) * 1e3
        out[f"{key}_max"] = max(values) * 1e3
    out["cpu"] *= 1e3
    return out


COLUMNS = (
    ("blocked_p50", "blocked p50", ".2f"),
    ("blocked_max", "blocked max", ".2f"),
    ("landed_p50", "landed p50", ".2f"),
    ("landed_max", "landed max", ".2f"),
    ("gap_p50", "gap p50", ".2f"),
    ("gap_max", "gap max", ".2f"),
    ("cpu", "API CPU/round", ".2f"),
    ("wall", "wall (s)", ".1f"),
)


def line(r: dict[str, Any]) -> str:
    cells = [f"{r['k']:>3d}  {r['mode']:<8s}"]
    cells += [f"{r[key]:>{len(title)}{fmt}}" for key, title, fmt in COLUMNS]
    return "  ".join(cells)


def header() -> str:
    return "  ".join(["  K  mode    ", *(title for _, title, _ in COLUMNS)]) + "   (ms)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, nargs="+", default=[20], help="K (20)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (2)")
    parser.add_argument("--rounds", type=int, default=20, help="estop+resume rounds (20)")
    parser.add_argument("--gap", type=float, default=0.2, help="s between rounds (0.2)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per K and mode (3)")
    args = parser.parse_args()
    sys.setswitchinterval(0.0005)  # as hrn serve's (server/api/commands.py)
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        print(header(), flush=True)
        for rep in range(args.repeats):
            for k in args.trials:
                modes = ["blocking", "awaited"]
                for mode in modes if rep % 2 == 0 else modes[::-1]:
                    r = one_run(k, mode, args, Path(tmp))
                    runs.append(r)
                    print(line(r), flush=True)
    print("\nmedians of", args.repeats)
    print(header())
    for k in args.trials:
        for mode in ("blocking", "awaited"):
            mine = [r for r in runs if r["k"] == k and r["mode"] == mode]
            med = {key: statistics.median(r[key] for r in mine) for key, _, _ in COLUMNS}
            print(line({"k": k, "mode": mode, **med}))


if __name__ == "__main__":
    main()
