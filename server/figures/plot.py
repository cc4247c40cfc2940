"""``hrn plot DIR_OR_TRIAL [--compare OTHER] [--out DIR]``: a recorded trial (a folder written
by ``hrn run``, or a trial id on a running server) in, its figures' PNG files out.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from server.figures.canvas import png
from server.figures.comparison import comparison
from server.figures.recorded import TRIAL_ID, FigureError, Recorded, fetch, load
from server.figures.single import FIGURES


def write(trial: Recorded, out: str | Path, other: Recorded | None = None) -> list[Path]:
    """Write every figure of ``trial`` (and, with ``other``, ``compare.png``) to ``out``;
    return the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, draw in FIGURES.items():
        path = out / f"{name}.png"
        path.write_bytes(png(draw(trial)))
        written.append(path)
    if other is not None:
        path = out / "compare.png"
        path.write_bytes(png(comparison(trial, other)))
        written.append(path)
    return written


# -- hrn plot --------------------------------------------------------------------------------


def add_command(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``hrn plot`` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "plot",
        help="draw the paper's figures of a trial (PNG)",
        description="Draw the paper's figures of a recorded trial: trajectories, x(t) and "
        "y(t), u_h(t), the energy balance; with --compare, both trials overlaid. A trial is "
        "a folder written by hrn run, or the id of a trial on a running server.",
    )
    p.add_argument(
        "trial",
        metavar="DIR_OR_TRIAL",
        help="a folder with samples.csv and summary.json, or a server's trial id",
    )
    p.add_argument("--compare", metavar="OTHER", help="a second trial to compare with")
    p.add_argument(
        "--out",
        help="folder for the PNGs (default: the trial's folder, or "
        "./TRIAL-figures for a server's trial)",
    )
    p.add_argument(
        "--server",
        metavar="URL",
        help="the server of a trial id (default HRN_URL, else http://127.0.0.1:8000)",
    )
    p.add_argument("--token", help="the experimenter token (default HRN_TOKEN)")
    p.set_defaults(func=cmd_plot)


def _open(spec: str, args: argparse.Namespace) -> Recorded:
    path = Path(spec)
    if path.exists() or not TRIAL_ID.fullmatch(spec):
        return load(path)
    url = args.server or os.environ.get("HRN_URL") or "http://127.0.0.1:8000"
    token = args.token or os.environ.get("HRN_TOKEN")
    if not token:
        raise FigureError(
            f"{spec}: a trial on a server needs the experimenter token: --token T or HRN_TOKEN"
        )
    return fetch(url, token, spec)


def cmd_plot(args: argparse.Namespace) -> int:
    """``hrn plot``: write the PNGs; errors as one line on stderr, exit code 1."""
    started = time.perf_counter()
    try:
        trial = _open(args.trial, args)
        other = _open(args.compare, args) if args.compare else None
        if args.out:
            out = Path(args.out)
        elif Path(args.trial).exists():
            p = Path(args.trial)
            out = p.parent if p.is_file() else p
        else:
            out = Path(f"{args.trial}-figures")
        written = write(trial, out, other)
    except FigureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    took = time.perf_counter() - started
    print(f"{trial.label}: {len(written)} figures in {took:.1f} s")
    for path in written:
        print(f"  wrote {path}")
    return 0
