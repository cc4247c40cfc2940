"""The capacity benchmark's options (``bench_capacity.py``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def parser(description: str) -> argparse.ArgumentParser:
    """``bench_capacity.py``'s command line."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--k", default="1,5,10,20,40", help="trial counts, comma-separated")
    ap.add_argument("--seconds", type=float, default=20.0, help="measured window per run")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds before the window")
    ap.add_argument("--repeat", type=int, default=3, help="runs per K (medians reported)")
    ap.add_argument("--observers", type=int, default=5, help="observers per trial")
    ap.add_argument("--procs", type=int, default=4, help="client processes (1 participants)")
    ap.add_argument("--nice", type=int, default=0, help="niceness of the client processes")
    ap.add_argument("--workers", help="hrn serve --workers (default: the server's default)")
    ap.add_argument(
        "--max-trials",
        help="hrn serve --max-trials (default: the largest K, when the server has the option)",
    )
    ap.add_argument(
        "--root",
        type=Path,
        action="append",
        help="the checkout whose server is measured (default this one): to compare servers "
        "with the same clients; repeated, each repeat runs every root in turn (A/B in one "
        "invocation), and the rows are marked [1], [2]... after the first",
    )
    ap.add_argument(
        "--client",
        choices=("lean", "websockets"),
        default="lean",
        help="the clients (participants and observers; a slow observer is always "
        "websockets'): websockets' sans-I/O protocol on a plain asyncio protocol (lean, the "
        "default: less of the machine's CPU, which the server shares), or its asyncio client",
    )
    ap.add_argument(
        "--serve-args",
        action="append",
        metavar="ARGS",
        help="more options of hrn serve, one string split as a shell would (e.g. "
        "'--fanout process'); repeated, each repeat runs every root with each in turn (A/B "
        "of server configurations in one invocation), the rows marked as --root's",
    )
    ap.add_argument("--slow-observer", action="store_true", help="add the slow-observer runs")
    ap.add_argument(
        "--quiet",
        type=float,
        metavar="CORES",
        help="before each run, wait until the rest of the machine uses less than CORES cores",
    )
    ap.add_argument("--quiet-wait", type=float, default=300.0, help="longest wait for --quiet (s)")
    ap.add_argument(
        "--early-snapshot",
        action="store_true",
        help="read the trials' timing EARLY_SNAPSHOT s before the window, not at its start "
        "(the overruns then count from there)",
    )
    ap.add_argument("--json", action="store_true", help="every run and the medians as JSON")
    ap.add_argument(
        "--trace",
        type=Path,
        metavar="DIR",
        help="trace each server's fan-out (traced.py) into DIR, and say what it saw around "
        "each participant gap",
    )
    ap.add_argument("--profile", type=Path, metavar="DIR", help="cProfile each server into DIR")
    ap.add_argument(
        "--profile-how",
        choices=("sample", "cpu", "wall"),
        default="sample",
        help="--profile: stack samples (default), or cProfile by CPU time or wall clock",
    )
    return ap
