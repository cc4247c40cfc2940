"""Cost of a variant-tick in ``BatchSimulation`` against one ``Simulation.step``. By hand:

    .venv/bin/python benchmarks/bench_batch.py [--repeat 5] [--ticks 2000] [--sizes 1,16,...]

The scenario is paper-delay on the kinematic plant (the ring of six, scattering, 0.5 s),
each variant with its own gain a and delay (so the delay lines differ in length), u_h
constant (the operator models are server/batchoperator.py's, not timed here). Prints, per
batch size K, the median over ``repeat`` runs of the time of one tick divided by K, and
the single simulation's median tick for comparison. Also: the same with every variant at
the one delay of 0.5 s (the lines one ring, read and rewritten a slot at a time in place).
Times are the process's CPU time (``time.process_time``), so that other processes on a
shared machine do not count; the wall time of the same runs is printed beside them.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from server.batch import BatchSimulation
from server.scenario import Scenario
from server.simulation import Simulation


def variants(k: int, uniform: bool) -> list[Scenario]:
    """K paper-delay variants: a in [0.1, 2], delay in [0.1, 1] s (0.5 s when uniform)."""
    rng = np.random.default_rng(7)
    out = []
    for _ in range(k):
        delay = 0.5 if uniform else float(rng.uniform(0.1, 1.0))
        out.append(
            Scenario.parse(
                {
                    "sim": {"plant": "kinematic"},
                    "graph": {"a": float(rng.uniform(0.1, 2.0))},
                    "channel": {"delay": delay},
                }
            )
        )
    return out


def per_variant_tick(k: int, ticks: int, repeat: int, uniform: bool) -> tuple[float, float]:
    """Median CPU and wall seconds per variant-tick of K variants stepped ``ticks`` ticks."""
    cpu, wall = [], []
    for _ in range(repeat):
        batch = BatchSimulation(variants(k, uniform))
        u = np.full((k, 2), 0.01)
        out = batch.layout.empty(k)
        step = batch.step
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(ticks):
            step(u, out)
        cpu.append((time.process_time() - c0) / (ticks * k))
        wall.append((time.perf_counter() - w0) / (ticks * k))
    return statistics.median(cpu), statistics.median(wall)


def single_tick(ticks: int, repeat: int) -> tuple[float, float]:
    """Median CPU and wall seconds per tick of one Simulation (the same scenario)."""
    cpu, wall = [], []
    for _ in range(repeat):
        sim = Simulation(variants(1, True)[0])
        row = sim.layout.empty()
        u = (0.01, 0.01)
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(ticks):
            sim.step(u, row)
        cpu.append((time.process_time() - c0) / ticks)
        wall.append((time.perf_counter() - w0) / ticks)
    return statistics.median(cpu), statistics.median(wall)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--sizes", default="1,16,64,128,256,512,1000")
    args = ap.parse_args()
    one, one_wall = single_tick(args.ticks, args.repeat)
    print(
        f"single Simulation.step: {one * 1e6:.2f} us CPU a tick, {one_wall * 1e6:.2f} us wall "
        f"(medians of {args.repeat})"
    )
    print("us per variant-tick, CPU (wall), medians; delays 0.1 to 1 s, and all 0.5 s")
    print(f"{'K':>6} {'delays differ':>18} {'one delay':>18} {'x single':>9}")
    for k in (int(s) for s in args.sizes.split(",")):
        ticks = max(50, args.ticks * 64 // max(k, 64))
        mixed, mixed_wall = per_variant_tick(k, ticks, args.repeat, uniform=False)
        same, same_wall = per_variant_tick(k, ticks, args.repeat, uniform=True)
        a = f"{mixed * 1e6:.3f} ({mixed_wall * 1e6:.3f})"
        b = f"{same * 1e6:.3f} ({same_wall * 1e6:.3f})"
        print(f"{k:>6} {a:>18} {b:>18} {one / mixed:>9.1f}")


if __name__ == "__main__":
    main()
