"""A sweep by the batch path against single ``hrn run`` processes. Run by hand:

    .venv/bin/python benchmarks/bench_sweep.py [--runs 1000] [--singles 20] [--repeat 3]
        [--kernel numpy] [--kernel numba]

The runs: ``paper-delay`` for 600 simulated s on the kinematic plant, ``graph.a`` and
``channel.delay`` varied over a grid (scattering, dt = 0.01 s: 60,000 ticks of 6 robots).

- batch: ``server.batchrun.run_many`` on the runs, split in two halves over 2 worker
  processes (scenarios built in the workers; the time is the pool's wall time, start-up
  included: with ``--kernel numba`` also numba's import and the loading of its compiled
  loops from its cache, which the first run fills), for each ``--kernel`` (default numpy).
- single: ``--singles`` of the same runs (evenly picked) by the real CLI,
  ``hrn run scenarios/paper-delay.toml --set sim.plant=kinematic --set graph.a=.. --set
  channel.delay=.. --out DIR``, 2 processes at a time (fair on 2 cores), scaled to the
  runs; and the same one at a time (sequential).

Prints medians over ``--repeat``, the ratio, the aggregate (simulated / wall time) and the
cost per robot-tick (core time: wall x 2 cores / (runs x ticks x n)) against the
arithmetic floor: the flops of one tick of n = 6 (``tick_flops``) at the rate of one core
(a single-threaded matrix product, measured in a subprocess). Compare within one run, not
across machines.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper-delay.toml"
DURATION = 600.0
DT = 0.01
N = 6
WORKERS = 2


def grid(runs: int) -> list[tuple[float, float]]:
    """``runs`` (graph.a, channel.delay) pairs: a 40 x 25 grid for 1,000, the first
    ``runs`` of a grid 40 wide otherwise (a in [0.1, 2] 1/s, delay in [0.02, 1] s)."""
    rows = -(-runs // 40)
    gains = np.linspace(0.1, 2.0, 40)
    delays = np.linspace(0.02, 1.0, max(rows, 2))
    pairs = [(float(a), float(d)) for d in delays for a in gains]
    return pairs[:runs]


def overrides(a: float, delay: float) -> list[str]:
    return ["sim.plant=kinematic", f"graph.a={a!r}", f"channel.delay={delay!r}"]


def _batch_part(job: tuple[list[tuple[float, float]], str]) -> tuple[int, int, float]:
    """Run the pairs by run_many on a kernel in this worker: (runs on the batch path, runs,
    the CPU time it took, s)."""
    cpu = time.process_time()
    from server.batchrun import run_many
    from server.scenario import loads

    pairs, kernel = job
    text = SCENARIO.read_text(encoding="utf-8")
    scenarios = [loads(text, str(SCENARIO), overrides(a, d)) for a, d in pairs]
    outcomes = run_many(scenarios, kernel=kernel)
    return sum(o.path == "batch" for o in outcomes), len(outcomes), time.process_time() - cpu


def time_batch(pairs: list[tuple[float, float]], kernel: str = "numpy") -> tuple[float, float]:
    """The pool's wall time and its workers' CPU time (s; robust to other load)."""
    half = (len(pairs) + 1) // 2
    parts = [(pairs[:half], kernel), (pairs[half:], kernel)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(WORKERS) as pool:
        done = list(pool.map(_batch_part, parts))
    wall = time.perf_counter() - t0
    batched = sum(b for b, _, _ in done)
    if batched != len(pairs):
        raise SystemExit(f"bench_sweep: only {batched} of {len(pairs)} runs took the batch path")
    return wall, sum(c for _, _, c in done)


def hrn() -> list[str]:
    """The installed ``hrn`` script beside this interpreter (the real CLI)."""
    script = Path(sys.executable).parent / "hrn"
    return [str(script)] if script.exists() else [sys.executable, "-m", "server"]


def time_singles(pairs: list[tuple[float, float]], at_once: int) -> float:
    """Wall time of one ``hrn run`` process per pair, at most ``at_once`` at a time."""
    with tempfile.TemporaryDirectory() as tmp:
        cmds = [
            [
                *hrn(),
                "run",
                str(SCENARIO),
                *[x for o in overrides(a, d) for x in ("--set", o)],
                "--out",
                str(Path(tmp) / str(i)),
            ]
            for i, (a, d) in enumerate(pairs)
        ]
        t0 = time.perf_counter()
        running: list[subprocess.Popen[bytes]] = []
        for cmd in cmds:
            if len(running) == at_once:
                _wait(running.pop(0))
            running.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        for p in running:
            _wait(p)
        return time.perf_counter() - t0


def _wait(p: subprocess.Popen[bytes]) -> None:
    _, err = p.communicate()
    if p.returncode:
        raise SystemExit(f"bench_sweep: {p.args!r} failed: {err.decode()[-2000:]}")


def tick_flops(n: int, edges: int) -> dict[str, int]:
    """The floating-point operations of one tick of ``scattering`` with n robots and
    ``edges`` edges, per term, counted on the model's equations (docs/model.md) on both
    columns x and y; each multiply, add, subtract, divide or square root counts one.

    Per half-edge and column (2-vectors [q; xi]): r = A^-1 (M x - c s) is M x (6), c s
    (2), the difference (2), A^-1 times it (6); p = M (r - x) is 2 + 6; the wave sent
    (sigma r - p) / c is 2 + 2 + 2: 30. S_ch moves by the energy of the wave sent less that
    of the wave read, |s - s_q|^2 each: (1 + 2 + 1) x 2 + 2 = 10.
    """
    half = 2 * edges
    terms = {
        "waves and couplings": half * 2 * 30,
        "mu_i (sum over the edges of i)": (half - n) * 4,
        "v = mu^q + delta u_h": 2 * 2,
        "q += h v, xi += h mu^xi": n * 4 * 2,
        "z (mean of 2 robots)": 2 * 2,
        "S_rob": n * (2 + 4 + 3) + n + 2,
        "S_ch": half * 2 * 10,
        "W": 2 + 2 + 1 + 1 + 1,
        "operator (proportional, capped)": 2 + 2 + 4 + 1 + 1 + 2,
    }
    return terms


def core_rate() -> float:
    """Flops per second of one core: a single-threaded 1000 x 1000 matrix product, median
    of 5, in a subprocess whose BLAS was told to use one thread."""
    code = (
        "import time, statistics, numpy as np\n"
        "a = np.random.default_rng(0).random((1000, 1000)); b = a.copy(); a @ b\n"
        "ts = []\n"
        "for _ in range(5):\n"
        "    t0 = time.perf_counter(); a @ b; ts.append(time.perf_counter() - t0)\n"
        "print(2e9 / statistics.median(ts))\n"
    )
    one = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, **one},
        capture_output=True,
        text=True,
        check=True,
    )
    return float(out.stdout.strip())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1000, help="runs by the batch path")
    p.add_argument("--singles", type=int, default=20, help="runs by single processes")
    p.add_argument("--repeat", type=int, default=3, help="repeats; medians are printed")
    p.add_argument(
        "--kernel",
        action="append",
        choices=["numpy", "numba"],
        help="the batch tick's kernel (run_many's kernel=), repeatable; default numpy",
    )
    args = p.parse_args()
    kernels: list[str] = args.kernel or ["numpy"]
    pairs = grid(args.runs)
    picked: list[tuple[float, float]] = []
    if args.singles > 0:
        picked = pairs[:: max(1, len(pairs) // args.singles)][: args.singles]
    scale = len(pairs) / max(1, len(picked))
    ticks = round(DURATION / DT)
    print(
        f"paper-delay, {DURATION:.0f} s, kinematic, dt = {DT}: {len(pairs)} runs "
        f"(graph.a x channel.delay), {len(picked)} single processes scaled by {scale:g}; "
        f"medians of {args.repeat}; {os.cpu_count()} cores; load average "
        f"{os.getloadavg()[0]:.1f} at the start"
    )
    batch: dict[str, list[float]] = {k: [] for k in kernels}
    cpu: dict[str, list[float]] = {k: [] for k in kernels}
    pair2: list[float] = []
    seq: list[float] = []
    for r in range(args.repeat):
        for kernel in kernels:
            wall, used = time_batch(pairs, kernel)
            batch[kernel].append(wall)
            cpu[kernel].append(used)
        if picked:
            pair2.append(time_singles(picked, WORKERS) * scale)
            seq.append(time_singles(picked, 1) * scale)
        print(
            f"  repeat {r + 1}: "
            + ", ".join(
                f"batch ({k}) {batch[k][-1]:.1f} s (CPU {cpu[k][-1]:.1f} s)" for k in kernels
            )
            + (
                f", single 2 at a time {pair2[-1]:.1f} s, single sequential {seq[-1]:.1f} s"
                if picked
                else ""
            )
            + f"; load average {os.getloadavg()[0]:.1f}",
            flush=True,
        )
    s2 = statistics.median(pair2) if pair2 else None
    s1 = statistics.median(seq) if seq else None
    if s2 is not None and s1 is not None:
        print(f"single hrn run, 2 at a time:   {s2:.1f} s scaled ({s2 / len(pairs):.2f} s a run)")
        print(f"single hrn run, sequential:    {s1:.1f} s scaled ({s1 / len(pairs):.2f} s a run)")
    flops = tick_flops(N, N)
    total = sum(flops.values())
    rate = core_rate()
    floor = total / N / rate
    for kernel in kernels:
        b = statistics.median(batch[kernel])
        print(
            f"batch path ({kernel}, {WORKERS} workers): {b:.1f} s for {len(pairs)} runs "
            f"({', '.join(f'{x:.1f}' for x in batch[kernel])}), "
            f"{b / len(pairs) * 1e3:.1f} ms a run"
        )
        if s2 is not None and s1 is not None:
            print(f"  ratio: {s2 / b:.1f}x (against 2 at a time), {s1 / b:.1f}x (sequential)")
        print(f"  aggregate: {len(pairs) * DURATION / b:,.0f}x real time")
        c = statistics.median(cpu[kernel])
        print(
            f"  the workers' CPU time: {c:.1f} s ({c / WORKERS:.1f} s a core; "
            f"{c / (len(pairs) * ticks) * 1e6:.2f} us a variant-tick)"
        )
        cost = b * WORKERS / (len(pairs) * ticks * N)
        print(f"  per variant-tick: {b * WORKERS / (len(pairs) * ticks) * 1e6:.2f} us of core time")
        print(
            f"  per robot-tick: {cost * 1e9:.0f} ns of core time; floor {total} flops a tick "
            f"({total / N:.0f} a robot) at {rate / 1e9:.1f} GFLOP/s a core = "
            f"{floor * 1e9:.1f} ns: {cost / floor:.0f}x the floor"
        )
    for name, f in flops.items():
        print(f"    {name}: {f}")


if __name__ == "__main__":
    main()
