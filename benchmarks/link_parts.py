"""Where a link tick's time goes (issue 11's 2x target): each part of a tick at n robots,
per tick, for each bench_links feature. Run by hand:

    .venv/bin/python benchmarks/link_parts.py [--robots 1000] [--rounds 5] [--kernel numba]
        [--only jitter --only loss ...]

Each part is the time spent in one call the tick makes, summed over a round of 1024 ticks
(whole chunks and blocks, so the chunk's draws and the block's plan count as often as in a
long trial) and divided by 1024; a row is the median over the rounds, the rounds of every
row interleaved so that a load that drifts moves them all. The parts:

- ``B``: the channel's product B V (the same call with and without links);
- ``chunk``: the schedule's chunk, its draws and arrivals (``Schedule._load``);
- ``sends``: a block's sends filed by arrival block (``InFlight.add_sends``); ``plan``: the
  block's plan;
- ``tick``: the tick's gather and energy sums; ``file``: the filing of the tick's messages;
- ``sums`` and ``sync``: the block's sums and counters;
- ``rest``: everything else, the Python around the calls (the timing wrappers' own cost,
  some 0.1 us a call, included).

The wall clock (``perf_counter_ns``) times the parts; compare rows of one run. Each round of
a feature runs beside a round of the constant-delay trial, and ``ratio`` is the median of
the rounds' ratios of the two ticks (as ``bench_links.py --paired``). The constant-delay row
has B and the rest only: for 2x, a feature's parts other than B may add at most that row's
whole tick.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

from bench_links import FEATURES, network_of

from server.arrivalkernel import KERNEL_ENV, KERNELS
from server.simulation import Simulation

TICKS = 1024
#: (part, the object's attribute path from the channel, the attribute timed)
PARTS = (
    ("B", "", "_apply"),
    ("chunk", "_rx._schedule", "_load"),
    ("sends", "_rx._flight", "add_sends"),
    ("plan", "_rx", "_planner"),
    ("tick", "_rx", "_tick"),
    ("file", "_rx", "_file_loop"),
    ("sums", "_rx._block_sums", "run"),
    ("sync", "_rx", "_sync_loop"),
)


def timed(f: Callable[..., Any], acc: dict[str, int], part: str) -> Callable[..., Any]:
    def call(*args: Any, **kw: Any) -> Any:
        t = time.perf_counter_ns()
        out = f(*args, **kw)
        acc[part] += time.perf_counter_ns() - t
        return out

    return call


def rounds_of(channel: dict[str, Any], robots: int) -> Callable[[], dict[str, float]]:
    """A trial of ``robots`` with ``channel``, its parts wrapped; a call runs a round and
    returns each part's us per tick, and the whole tick's (``total``)."""
    sim = Simulation(network_of(robots, channel))
    row = sim.layout.empty()
    acc = {part: 0 for part, _, _ in PARTS}
    for part, path, attr in PARTS:
        obj: Any = sim.channel
        for name in filter(None, path.split(".")):
            obj = getattr(obj, name, None)
        if obj is not None and getattr(obj, attr, None) is not None:
            setattr(obj, attr, timed(getattr(obj, attr), acc, part))

    def run() -> dict[str, float]:
        for part in acc:
            acc[part] = 0
        t = time.perf_counter_ns()
        for _ in range(TICKS):
            sim.step((0.05, 0.02), row)
        total = (time.perf_counter_ns() - t) / TICKS / 1e3
        got = {part: ns / TICKS / 1e3 for part, ns in acc.items()}
        return got | {"rest": total - sum(got.values()), "total": total}

    run()  # warm: the first chunk, the compiled loops loaded
    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=1000)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--kernel", choices=KERNELS, default="numba")
    p.add_argument("--only", action="append", help="features whose label starts so")
    args = p.parse_args()
    os.environ[KERNEL_ENV] = args.kernel
    rows = [
        (label, ch)
        for label, ch in FEATURES
        if not ch or not args.only or any(label.startswith(o) for o in args.only)
    ]
    runs = {label: rounds_of(ch, args.robots) for label, ch in rows}
    base_run = runs[rows[0][0]]
    got: dict[str, list[dict[str, float]]] = {label: [] for label in runs}
    for r in range(args.rounds):
        order = list(runs.items())
        for label, run in order if r % 2 == 0 else reversed(order):
            # each round of a feature beside a round of the baseline, the order swapped
            # each round (this VM's tick moves between two speeds, from second to second)
            if r % 2:
                part, base = run(), base_run()
            else:
                base, part = base_run(), run()
            got[label].append(part | {"ratio": part["total"] / base["total"]})
    cols = [part for part, _, _ in PARTS] + ["rest", "total"]
    print(
        f"n = {args.robots}, {args.kernel}: us per tick, median of {args.rounds} rounds x "
        f"{TICKS} ticks (wall clock)"
    )
    print(f"{'feature':<28}" + "".join(f"{c:>7}" for c in cols) + f"{'ratio':>7}")
    for label, runs_ in got.items():
        med = {c: statistics.median(x[c] for x in runs_) for c in [*cols, "ratio"]}
        print(
            f"{label:<28}" + "".join(f"{med[c]:>7.1f}" for c in cols) + f"{med['ratio']:>7.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
