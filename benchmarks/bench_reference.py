"""Cost of a moving reference per tick. Run by hand:

    .venv/bin/python benchmarks/bench_reference.py [--repeat 7]

Prints medians of ``Simulation.step`` (kinematic plant, scattering at T = 0.5 s) for each
``reference.motion`` at n = 6 and n = 1000 robots: ``none`` (today's path), ``steps`` (a
jump every second: q_r changes on few ticks), ``multisine`` and ``path`` (q_r changes on
every tick, so the channel's wave offsets move every tick). The motions run interleaved,
repeat by repeat, so that a busy machine slows them alike. Compare ratios within one run.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

from benchmarks.bench_core import network_of
from server.scenario import Scenario
from server.simulation import Simulation

MOTIONS: dict[str, dict[str, Any]] = {
    "none": {},
    "steps": {"motion": "steps", "interval": 1.0, "moves": 1000, "jump": [0.05, 0.1]},
    "multisine": {"motion": "multisine", "frequencies": [0.05, 0.1, 0.2, 0.4], "amplitude": 0.02},
    "path": {"motion": "path", "points": [[1.0, 1.0], [1.2, 1.0]], "times": [300.0, 600.0]},
}


def scenario(n: int, motion: dict[str, Any]) -> Scenario:
    base = network_of(n, "kinematic")
    data = base.model_dump()
    data["reference"] = {**data["reference"], **motion}
    if motion.get("motion") == "path":  # the path's knots inside this field
        x, y = data["reference"]["position"]
        data["reference"]["points"] = [[x + 0.2, y], [x + 0.2, y + 0.2]]
    return Scenario.parse(data)


def tick_us(s: Scenario, ticks: int) -> float:
    sim = Simulation(s)
    out = sim.layout.empty()
    for _ in range(50):  # warm: the first block of q_r, the offsets' sums
        sim.step((0.01, 0.0), out)
    t0 = time.perf_counter()
    for _ in range(ticks):
        sim.step((0.01, 0.0), out)
    return (time.perf_counter() - t0) / ticks * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    print("one Simulation.step, median of", args.repeat, "(us)")
    print(f"{'n':>6} " + " ".join(f"{m:>10}" for m in MOTIONS))
    for n, ticks in ((6, 5000), (1000, 300)):
        runs = {m: scenario(n, ref) for m, ref in MOTIONS.items()}
        times: dict[str, list[float]] = {m: [] for m in MOTIONS}
        for _ in range(args.repeat):
            for m, s in runs.items():
                times[m].append(tick_us(s, ticks))
        print(f"{n:>6} " + " ".join(f"{statistics.median(times[m]):>10.1f}" for m in MOTIONS))


if __name__ == "__main__":
    main()
