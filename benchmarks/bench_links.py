"""Cost of one tick with each link feature on (issue 11), against the constant-delay tick.
Run by hand:

    .venv/bin/python benchmarks/bench_links.py [--repeat 7] [--only n6|n1000] [--cpu]
        [--kernel numpy --kernel numba]

Prints medians. For n = 6 and n = 1000 robots on a ring with scattering at T = 0.5 s
(the kinematic plant), each feature alone on top of that baseline, then all together: the
network part (``Channel.couple``: the receivers, B, the schedule, the wave energy) and a
whole ``Simulation.step``, each as a median over repeats, and the ratio to the
constant-delay tick (the issue's target: at most 2x). A policy needs something missing to
act on, so the policy rows add 20% loss in bursts of 3 (compare them with that row too).
Each repeat runs a whole number of the schedule's chunks (1024 ticks, fewer for many lanes), so
drawing them is counted as often as a long trial draws them. Compare ratios within one run,
not absolute times across machines. ``--cpu`` times the process's CPU time instead of the
wall clock: on a machine that others load, a wall-clock repeat also counts the time the
process waited for a core. Each row runs with each ``--kernel`` in turn (``HRN_LINK_KERNEL``
set for the row, so the automatic choice from ``arrivalkernel.AUTO_LANES`` lanes does not
apply): the receiver by numpy, or by the compiled loops of server/arrivalkernel.py (the
block's plan and sums), server/tickkernel.py (its sends, bookkeeping and the controller's
test ahead) and server/tickjit.py (a wide receiver's tick); the same numbers either way. The
constant-delay row has no receiver, so its two lines differ only by noise.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
import timeit
from collections.abc import Sequence
from typing import Any

from bench_core import network_of as core_network
from bench_core import per_call

from server.arrivalkernel import KERNEL_ENV, KERNELS
from server.scenario import Scenario
from server.simulation import Simulation

#: A steps profile and a trace that keep the delay between 0.3 s and 0.7 s, like the
#: uniform and random-walk rows, so that every row's lines are about as deep.
STEPS = [[0.0, 0.5], [2.0, 0.3], [4.0, 0.7], [6.0, 0.4], [8.0, 0.6]]
TRACE = [[0.1 * i, 0.5 + 0.2 * math.sin(0.7 * i)] for i in range(400)]

LOSSY: dict[str, Any] = {"loss": 0.2, "loss_burst": 3.0}

#: (label, the [channel] keys on top of scattering at T = 0.5 s)
FEATURES: list[tuple[str, dict[str, Any]]] = [
    ("constant delay (baseline)", {}),
    ("jitter 0.02 s", {"jitter": 0.02}),
    ("loss 0.2", {"loss": 0.2}),
    ("loss 0.2, bursts of 3", LOSSY),
    ("send_every 2", {"send_every": 2}),
    ("uniform 0.3-0.7 s", {"delay_model": "uniform", "delay_min": 0.3, "delay_max": 0.7}),
    (
        "random-walk 0.3-0.7 s",
        {"delay_model": "random-walk", "delay_min": 0.3, "delay_max": 0.7},
    ),
    ("steps", {"delay_model": "steps", "delay_steps": STEPS}),
    ("trace (inline rows)", {"delay_model": "trace", "trace": TRACE}),
    ("bursty loss + hold", {**LOSSY, "policy": "hold"}),
    ("bursty loss + zero", {**LOSSY, "policy": "zero"}),
    ("bursty loss + passive-hold", {**LOSSY, "policy": "passive-hold"}),
    ("scaling", {"scaling": True}),
    ("tdpa", {"tdpa": True}),
    (
        "all together",
        {
            "delay_model": "random-walk",
            "delay_min": 0.3,
            "delay_max": 0.7,
            "jitter": 0.02,
            **LOSSY,
            "send_every": 2,
            "policy": "passive-hold",
            "scaling": True,
            "tdpa": True,
        },
    ),
]


def network_of(n: int, channel: dict[str, Any]) -> Scenario:
    """bench_core's networks, scattering at T = 0.5 s with ``channel`` on top."""
    return core_network(n, "kinematic", {"kind": "scattering", "delay": 0.5, **channel})


def cpu_per_call(fn: object, number: int, repeat: int) -> float:
    """bench_core's ``per_call`` on the process's CPU time."""
    times = timeit.repeat(fn, number=number, repeat=repeat, timer=time.process_time)  # type: ignore[arg-type]
    return statistics.median(times) / number


def bench(n: int, repeat: int, cpu: bool = False, kernels: Sequence[str] = ("numpy",)) -> None:
    """Each row with each of ``kernels`` (the receiver's, ``HRN_LINK_KERNEL``) one after
    the other, so that an A/B of the kernels shares the machine's load row by row."""
    per_call_ = cpu_per_call if cpu else per_call
    number = 4 * 1024 if n == 6 else 1024
    clock = "CPU" if cpu else "wall"
    print(
        f"\nn = {n}: one tick, median of {repeat} x {number} ticks ({clock} us; ratio to constant)"
    )
    print(f"{'feature':<28} {'kernel':<6} {'network':>9} {'ratio':>6} {'tick':>9} {'ratio':>6}")
    base: dict[str, tuple[float, float]] = {}
    for label, channel in FEATURES:
        for kernel in kernels:
            os.environ[KERNEL_ENV] = kernel
            s = network_of(n, channel)
            sim = Simulation(s)
            net = per_call_(sim.channel.couple, number, repeat)
            sim = Simulation(s)
            row = sim.layout.empty()
            tick = per_call_(lambda s_=sim, r=row: s_.step((0.05, 0.02), r), number, repeat)
            if not channel:
                base[kernel] = (net, tick)
            b_net, b_tick = base[kernel]
            print(
                f"{label:<28} {kernel:<6} {net * 1e6:>9.1f} {net / b_net:>6.2f} "
                f"{tick * 1e6:>9.1f} {tick / b_tick:>6.2f}",
                flush=True,
            )


def paired(n: int, repeat: int, cpu: bool, kernel: str) -> None:
    """The tick ratio by pairs: a constant-delay trial and the feature's run side by side
    in this process, ``number`` ticks of one then of the other (the order swapped each
    round), ``repeat`` rounds; each round's ratio is of two runs a fraction of a second
    apart, so a load that drifts over a minute (another tenant's, a clock's) cancels in it.
    Prints the medians of each's tick and of the rounds' ratios."""
    clock = time.process_time if cpu else time.perf_counter
    number = 4 * 1024 if n == 6 else 1024
    os.environ[KERNEL_ENV] = kernel
    print(
        f"\nn = {n}, {kernel}: one tick by pairs, median of {repeat} rounds x {number} ticks "
        f"({'CPU' if cpu else 'wall'} us; the median of the rounds' ratios)"
    )
    print(f"{'feature':<28} {'baseline':>9} {'tick':>9} {'ratio':>6} {'min':>6} {'max':>6}")

    def runner(channel: dict[str, Any]) -> Any:
        sim = Simulation(network_of(n, channel))
        row = sim.layout.empty()

        def run() -> float:
            t0 = clock()
            for _ in range(number):
                sim.step((0.05, 0.02), row)
            return (clock() - t0) / number

        run()  # warm: the first chunk's draws, compiled loops loaded
        return run

    base = runner({})
    for label, channel in FEATURES[1:]:
        feature = runner(channel)
        b_t, f_t, ratios = [], [], []
        for r in range(repeat):
            if r % 2:
                f, b = feature(), base()
            else:
                b, f = base(), feature()
            b_t.append(b)
            f_t.append(f)
            ratios.append(f / b)
        print(
            f"{label:<28} {statistics.median(b_t) * 1e6:>9.1f} "
            f"{statistics.median(f_t) * 1e6:>9.1f} {statistics.median(ratios):>6.2f} "
            f"{min(ratios):>6.2f} {max(ratios):>6.2f}",
            flush=True,
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--only", choices=("n6", "n1000"), default=None)
    p.add_argument("--cpu", action="store_true", help="time CPU, not the wall clock")
    p.add_argument(
        "--kernel",
        action="append",
        choices=KERNELS,
        help="the receiver's kernel (repeat for an A/B, row by row; default: numpy and numba)",
    )
    p.add_argument(
        "--paired",
        action="store_true",
        help="each feature's tick against a constant-delay trial run beside it, round by round",
    )
    args = p.parse_args()
    kernels = args.kernel or list(KERNELS)
    for n in (6, 1000):
        if args.only in (None, f"n{n}"):
            if args.paired:
                for kernel in kernels:
                    paired(n, args.repeat, args.cpu, kernel)
            else:
                bench(n, args.repeat, args.cpu, kernels)


if __name__ == "__main__":
    main()
