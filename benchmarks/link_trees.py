"""Two checkouts' link ticks side by side (issue 11's speed, a change against what it
changed): one worker process for each tree, taking turns round by round, one running at a
time, so that both see the same minutes of this VM's two speeds. Run by hand:

    .venv/bin/python benchmarks/link_trees.py OLD_TREE NEW_TREE [--rounds 7] [--robots 1000]
        [--kernel numba] [--only jitter --only loss ...]

A tree is a checkout's root (``git worktree add /tmp/old REV``). Each worker builds
bench_links' trials with its own tree's code, warms each up, then on each request runs 1024
ticks of one trial (4096 below 1000 robots) and answers their CPU time. Each round runs
every row in both trees, the order of the two swapped from row to row and round to round.
``B - A`` is the median of the rounds' differences and ``B / A`` of their ratios (per tick);
read a few per cent as noise. Compare rows of one run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from typing import IO

TICKS_WIDE = 1024
TICKS = 4096


def worker(tree: str, robots: int, only: list[str] | None) -> None:
    """Answer each label read from stdin with its trial's CPU us per tick."""
    sys.path[:0] = [tree, os.path.join(tree, "benchmarks")]
    from bench_links import FEATURES, network_of

    from server.simulation import Simulation

    trials = {}
    for label, channel in FEATURES:
        if channel and only and not any(label.startswith(o) for o in only):
            continue
        sim = Simulation(network_of(robots, channel))
        row = sim.layout.empty()
        for _ in range(512):
            sim.step((0.05, 0.02), row)
        trials[label] = (sim, row)
    ticks = TICKS_WIDE if robots >= 1000 else TICKS
    print("\t".join(trials), flush=True)
    for line in sys.stdin:
        sim, row = trials[line.strip()]
        t = time.process_time_ns()
        for _ in range(ticks):
            sim.step((0.05, 0.02), row)
        print((time.process_time_ns() - t) / ticks / 1e3, flush=True)


def ask(pipes: tuple[IO[str], IO[str]], label: str) -> float:
    send, answer = pipes
    send.write(label + "\n")
    send.flush()
    return float(answer.readline())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("trees", nargs=2, help="two checkouts' roots: A, then B")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--robots", type=int, default=1000)
    p.add_argument("--kernel", choices=("numpy", "numba"), default="numba")
    p.add_argument("--only", action="append", help="features whose label starts so")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        worker(args.worker, args.robots, args.only)
        return
    env = os.environ | {"HRN_LINK_KERNEL": args.kernel}
    extra = [f"--only={o}" for o in args.only or []]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                __file__,
                *args.trees,
                f"--robots={args.robots}",
                *extra,
                f"--worker={tree}",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for tree in args.trees
    ]
    pipes = [(w.stdin, w.stdout) for w in procs if w.stdin and w.stdout]
    labels = [line.rstrip("\n").split("\t") for line in (out.readline() for _, out in pipes)]
    if labels[0] != labels[1]:
        raise SystemExit(f"the trees' trials differ: {labels[0]} against {labels[1]}")
    got: dict[str, tuple[list[float], list[float]]] = {label: ([], []) for label in labels[0]}
    for r in range(args.rounds):
        for j, label in enumerate(labels[0]):
            for i in (0, 1) if (r + j) % 2 == 0 else (1, 0):
                got[label][i].append(ask(pipes[i], label))
    print(
        f"n = {args.robots}, {args.kernel}: CPU us per tick, medians of {args.rounds} rounds; "
        f"A = {args.trees[0]}, B = {args.trees[1]}"
    )
    print(f"{'feature':<28}{'A':>8}{'B':>8}{'B - A':>8}{'B / A':>8}")
    for label, (a, b) in got.items():
        diff = statistics.median(y - x for x, y in zip(a, b, strict=True))
        ratio = statistics.median(y / x for x, y in zip(a, b, strict=True))
        print(
            f"{label:<28}{statistics.median(a):>8.1f}{statistics.median(b):>8.1f}"
            f"{diff:>+8.1f}{ratio:>8.3f}",
            flush=True,
        )
    for proc in procs:
        if proc.stdin:
            proc.stdin.close()
        proc.wait()


if __name__ == "__main__":
    main()
