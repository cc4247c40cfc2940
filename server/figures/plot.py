"""``hrn plot DIR_OR_TRIAL [--compare OTHER] [--out DIR]``: a recorded trial (a folder written
by ``hrn run``, or a trial id on a running server) in, its figures' PNG files out; and
``hrn plot DIR --x KEY [--y KEY] --measure NAME [--facet KEY] [--out FILE]`` on a sweep's
folder (it has ``sweep.json``): its map (:mod:`server.figures.sweepmap`) in one PNG.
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
from server.figures.sweepmap import default_out, is_sweep, render

#: The options only a sweep's folder takes (``hrn plot DIR`` with ``sweep.json``).
SWEEP_OPTIONS = ("x", "y", "measure", "facet")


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
        help="draw the paper's figures of a trial, or a sweep's map (PNG)",
        description="Draw the paper's figures of a recorded trial: trajectories, x(t) and "
        "y(t), u_h(t), the energy balance; with --compare, both trials overlaid. A trial is "
        "a folder written by hrn run, or the id of a trial on a running server. On a "
        "sweep's folder (written by hrn sweep, with sweep.json): the map of one measure "
        "over --x (and --y), the median over every other swept key (seeds), one panel per "
        "value of --facet; runs that never arrived and runs that broke passivity marked.",
    )
    p.add_argument(
        "trial",
        metavar="DIR_OR_TRIAL",
        help="a folder with samples.csv and summary.json, a server's trial id, or a sweep's folder",
    )
    p.add_argument("--compare", metavar="OTHER", help="a second trial to compare with")
    p.add_argument(
        "--out",
        help="folder for the PNGs (default: the trial's folder, or "
        "./TRIAL-figures for a server's trial); for a sweep, the PNG file (default "
        "DIR/map-MEASURE.png)",
    )
    p.add_argument("--x", metavar="KEY", help="a sweep's map: the swept key across")
    p.add_argument(
        "--y", metavar="KEY", help="a sweep's map: the swept key up (a heat map; none: lines)"
    )
    p.add_argument(
        "--measure", metavar="NAME", help="a sweep's map: the measure (a results.csv column)"
    )
    p.add_argument("--facet", metavar="KEY", help="a sweep's map: one panel per value of KEY")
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
    if is_sweep(args.trial):
        return _plot_sweep(args, started)
    given = [f"--{name}" for name in SWEEP_OPTIONS if getattr(args, name, None) is not None]
    if given:
        print(
            f"error: {', '.join(given)}: only for a sweep's folder (one with sweep.json); "
            f"{args.trial} is a trial",
            file=sys.stderr,
        )
        return 1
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


def _plot_sweep(args: argparse.Namespace, started: float) -> int:
    """``hrn plot`` on a sweep's folder: its map, into ``--out`` or ``DIR/map-MEASURE.png``."""
    if args.compare:
        print("error: --compare: only for trials, not a sweep's folder", file=sys.stderr)
        return 1
    try:
        data = render(args.trial, args.x, args.y, args.measure, args.facet)
    except FigureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    out = Path(args.out) if args.out else default_out(args.trial, args.measure)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    took = time.perf_counter() - started
    print(f"{args.trial}: map of {args.measure} in {took:.1f} s")
    print(f"  wrote {out}")
    return 0
