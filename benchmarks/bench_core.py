"""Cost of one tick, and how much faster than real time ``hrn run`` is. Run by hand:

    .venv/bin/python benchmarks/bench_core.py [--repeat 7]

Prints medians. Ticks: the network alone (``Channel.couple``: delay lines, couplings, wave
energy), a whole ``Simulation.step`` with the kinematic plant, and with the pymunk plant, for
n = 6, 100, 1000 robots on a ring with scattering at T = 0.5 s. Whole process: ``hrn run
scenarios/paper-delay.toml`` for 600 simulated seconds at dt = 0.01 s, CSV written, as a
fresh process each time. Compare ratios within one run, not absolute times across machines.
"""

from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path
from typing import Any

import numpy as np

from server.scenario import Scenario
from server.simulation import Simulation

ROOT = Path(__file__).resolve().parent.parent


def network_of(n: int, plant: str, channel: dict[str, Any] | None = None) -> Scenario:
    """The paper's set-up at n = 6, a square field at larger n; ``channel`` keys on top."""
    ch = {"channel": channel} if channel else {}
    if n == 6:
        return Scenario.parse({**ch, "sim": {"plant": plant}})
    side = math.ceil(math.sqrt(n)) * 3 * 0.06 + 1.0
    size = max(3.5, 2 * side)
    return Scenario.parse(
        {
            "field": {"width": size, "height": size},
            "robots": {"count": n, "initial": [size / 2, size / 2], "accessible": [1, 2]},
            "reference": {"position": [size / 4, size / 4]},
            **ch,
            "sim": {"plant": plant},
        }
    )


def per_call(fn: object, number: int, repeat: int) -> float:
    times = timeit.repeat(fn, number=number, repeat=repeat)  # type: ignore[arg-type]
    return statistics.median(times) / number


def bench_ticks(repeat: int) -> None:
    print("one tick, median of", repeat, "(us)")
    print(f"{'n':>6} {'network':>10} {'kinematic':>10} {'pymunk':>10}")
    for n in (6, 100, 1000):
        number = 20000 if n == 6 else (2000 if n == 100 else 300)
        sim = Simulation(network_of(n, "kinematic"))
        net = per_call(sim.channel.couple, number, repeat)
        row = np.empty(8 + 4 * n)
        sim = Simulation(network_of(n, "kinematic"))
        kin = per_call(lambda s=sim, r=row: s.step((0.05, 0.02), r), number, repeat)
        sim = Simulation(network_of(n, "pymunk"))
        pym = per_call(lambda s=sim, r=row: s.step((0.05, 0.02), r), number, repeat)
        print(f"{n:>6} {net * 1e6:>10.1f} {kin * 1e6:>10.1f} {pym * 1e6:>10.1f}")


def bench_process(repeat: int) -> None:
    print(f"\nhrn run paper-delay, 600 s simulated, whole process, median of {repeat}")
    for plant in ("kinematic", "pymunk"):
        walls = []
        with tempfile.TemporaryDirectory() as tmp:
            for _ in range(repeat):
                t0 = time.perf_counter()
                subprocess.run(
                    [
                        sys.executable,
                        "-m",
                        "server",
                        "run",
                        str(ROOT / "scenarios" / "paper-delay.toml"),
                        "--duration",
                        "600",
                        "--set",
                        f"sim.plant={plant}",
                        "--out",
                        tmp,
                    ],
                    check=True,
                    capture_output=True,
                )
                walls.append(time.perf_counter() - t0)
        wall = statistics.median(walls)
        print(f"  {plant:>9}: {wall:.2f} s, {600 / wall:.0f}x real time")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=7)
    args = p.parse_args()
    bench_ticks(args.repeat)
    bench_process(max(3, args.repeat // 2 + 1))


if __name__ == "__main__":
    main()
