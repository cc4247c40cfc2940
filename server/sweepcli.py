"""``hrn sweep SWEEP.toml --out DIR [--engine local|dask] [--scheduler tcp://H:P]
[--workers N] [--kernel numpy|numba] [--keep-samples] [--quiet]``: run a sweep
(server/sweep.py), with a progress bar on a terminal, and say in one last line what was
computed and where the results are."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from server.batchkernel import KERNELS
from server.engines import ENGINES


def add_command(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a sweep: a scenario over a grid, random draws and seeds, cached",
        description="Run every run of a sweep file not yet in DIR/cache; write "
        "DIR/results.csv (a row per run) and DIR/sweep.json. See docs/sweeps.md.",
    )
    p.add_argument("sweep", help="a sweep TOML file (see sweeps/)")
    p.add_argument("--out", required=True, help="folder for cache/, results.csv, sweep.json")
    p.add_argument(
        "--engine",
        choices=ENGINES,
        default="local",
        help="local: worker processes on this machine (default); dask: Dask tasks on "
        "--scheduler, or on a LocalCluster of --workers processes without it",
    )
    p.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler, tcp://HOST:PORT")
    p.add_argument(
        "--workers", type=int, metavar="N", help="worker processes (default: every core)"
    )
    p.add_argument(
        "--kernel",
        choices=KERNELS,
        help="the batch tick's kernel (default: $HRN_BATCH_KERNEL, else numpy); a run's "
        "cache entry is its kernel's own",
    )
    p.add_argument(
        "--keep-samples",
        action="store_true",
        help="also write DIR/runs/<run id>/samples.csv and summary.json of every run",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from server.batchkernel import KernelUnavailable, check
    from server.batchrun import kernel_of
    from server.engines import EngineUnavailable
    from server.sweep import load_sweep, run_sweep

    if args.workers is not None and args.workers < 1:
        print(f"error: --workers must be at least 1 (got {args.workers})", file=sys.stderr)
        return 2
    if args.scheduler and args.engine != "dask":
        print("error: --scheduler needs --engine dask", file=sys.stderr)
        return 2
    try:
        kernel = check(kernel_of(args.kernel))
    except (ValueError, KernelUnavailable) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    sweep = load_sweep(args.sweep)
    out = Path(args.out)
    try:
        with _bar(not args.quiet and sys.stderr.isatty()) as progress:
            meta = run_sweep(
                sweep,
                out,
                engine=args.engine,
                workers=args.workers,
                scheduler=args.scheduler,
                keep_samples=args.keep_samples,
                progress=progress,
                kernel=kernel,
            )
    except EngineUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(summary_line(meta, out))
    return 0


def summary_line(meta: dict[str, Any], out: Path) -> str:
    """The last line of ``hrn sweep``: runs, computed, cached, fallbacks, where."""
    falls = meta["fallbacks"]
    fallen = sum(falls.values())
    why = "; ".join(f"{n} {reason}" for reason, n in falls.items())
    return (
        f"{meta['runs']} runs: {meta['computed']} computed, {meta['cached']} cached, "
        f"{fallen} single-run fallbacks"
        + (f" ({why})" if why else "")
        + f"; results in {out / 'results.csv'}"
    )


@contextmanager
def _bar(show: bool) -> Iterator[Callable[[Any], None] | None]:
    """A rich progress bar on stderr (runs done, runs/s, time left), or None."""
    if not show:
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    bar = Progress(
        TextColumn("sweep"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]:.1f} runs/s, {task.fields[left]} left"),
        console=Console(stderr=True),
        transient=False,
    )
    task = bar.add_task("sweep", total=None, rate=0.0, left="?")

    def update(p: Any) -> None:
        eta = p.eta
        left = "?" if eta is None else f"{eta:.0f} s"
        bar.update(task, completed=p.done, total=p.total, rate=p.rate, left=left)

    with bar:
        yield update
