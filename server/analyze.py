"""``hrn analyze DIR_OR_TRIAL [--model proportional|precision] [--db PATH] [--out DIR]``: a
recorded trial in, its operator analysis out (``operator.json`` and ``operator.png``).

A trial is a folder written by ``hrn run --out`` (its ``samples.csv`` and ``summary.json``;
the files are written into it), or the id of a trial in the server's database (``--db``,
else ``HRN_DB``, else the server's default), read without writing to it (a running server
keeps its trials); its files go to ``--out``, by default ``./TRIAL-figures`` as for
``hrn plot``. The server serves the same analysis as ``GET /api/trials/{id}/operator.json``
and the figure ``operator``.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from server import dataset, tables
from server.figures.recorded import TRIAL_ID, FigureError, Recorded, load, trial_label
from server.fitting import MODELS
from server.identify import Analysis, Signals, analyze

#: The files written, beside the trial's other outputs.
JSON_NAME = "operator.json"
PNG_NAME = "operator.png"


def operator_json(analysis: Analysis) -> str:
    """``operator.json``'s text: the analysis (``Analysis.as_json``), indented, NaN-free."""
    return json.dumps(analysis.as_json(), indent=2, allow_nan=False) + "\n"


def of_trial(trial: Recorded, model: str = "proportional") -> Analysis:
    """The operator analysis of a recorded trial."""
    return analyze(Signals.of_trial(trial), model)


def from_db(db: str | Path, trial: str) -> Recorded:
    """A trial stored in the server's database ``db``, read only (its rows and its summary:
    the stored one, or measured now from the rows of an unfinished trial)."""
    path = Path(db)
    if not path.is_file():
        raise FigureError(f"{path}: no such database (give --db PATH or set HRN_DB)")
    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)
    except sqlite3.Error as exc:
        raise FigureError(f"{path}: cannot open the trial database: {exc}") from None
    conn.row_factory = sqlite3.Row
    try:
        row = conn.execute(
            "SELECT id AS trial, scenario_name, participant, condition, summary, scenario, "
            "timing FROM trials WHERE id = ?",
            (trial,),
        ).fetchone()
        if row is None:
            raise FigureError(f"{path}: no trial with id {trial!r}")
        layout = tables.trial_layout(conn, trial)
        chunks = [
            np.frombuffer(data, dtype="<f8").reshape(count, layout.width)
            for count, data in conn.execute(
                "SELECT rows, data FROM samples WHERE trial = ? ORDER BY k0", (trial,)
            )
        ]
        summary = dataset.trial_summary(conn, row)
    except sqlite3.Error as exc:
        raise FigureError(f"{path}: cannot read trial {trial}: {exc}") from None
    finally:
        conn.close()
    if not chunks or summary is None:
        raise FigureError(f"{path}: trial {trial} has no samples yet: nothing to analyse")
    label = trial_label(row["scenario_name"], row["participant"], row["condition"], trial)
    return Recorded(np.concatenate(chunks), summary, label, layout.columns())


def write(analysis: Analysis, label: str, out: str | Path) -> list[Path]:
    """Write ``operator.json`` and ``operator.png`` into ``out``; return their paths."""
    from server.figures.canvas import png
    from server.figures.identified import draw

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    js, pic = out / JSON_NAME, out / PNG_NAME
    js.write_text(operator_json(analysis), encoding="utf-8")
    pic.write_bytes(png(draw(analysis, label)))
    return [js, pic]


def add_command(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``hrn analyze`` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "analyze",
        help="measure the operator of a trial: G(jw), the fitted model, its passivity",
        description="The operator of a recorded trial, measured: the frequency response from "
        "e = q_r - z to u_h (Welch, instrumental through q_r when it moves), the model fitted "
        "on the time series, and the passivity indices. Writes operator.json and operator.png "
        "beside the trial's outputs. A trial is a folder written by hrn run --out, or the id "
        "of a trial in the server's database.",
    )
    p.add_argument(
        "trial", metavar="DIR_OR_TRIAL", help="an hrn run --out folder, or a server's trial id"
    )
    p.add_argument(
        "--model", choices=MODELS, default="proportional", help="the model fitted (proportional)"
    )
    p.add_argument(
        "--db",
        metavar="PATH",
        help="the server's trial database, for a trial id (default HRN_DB, else the server's)",
    )
    p.add_argument(
        "--out", help="folder for the files (default: the trial's folder, or ./TRIAL-figures)"
    )
    p.set_defaults(func=cmd_analyze)


def _database(given: str | None) -> Path:
    if given:
        return Path(given)
    from server.api.deps import Settings

    return Settings.from_env().db


def _summary_line(data: dict[str, Any]) -> str:
    if not data["conclusive"]:
        return "not conclusive: " + "; ".join(data["reasons"])
    fit, band = data["fit"], data["passive_band_upper"]
    return (
        f"K = {fit['gain']:.3g} 1/s, tau = {fit['delay']:.3g} s, T = {fit['lag']:.3g} s "
        f"(VAF {fit['vaf']:.1f}%); passive up to {band['fit']:.3g} rad/s (fit), "
        f"{band['estimate']:.3g} rad/s (estimate); shortage {data['shortage']:.3g}"
    )


def cmd_analyze(args: argparse.Namespace) -> int:
    """``hrn analyze``: write the files; errors as one line on stderr, exit code 1."""
    started = time.perf_counter()
    spec = str(args.trial)
    try:
        path = Path(spec)
        if path.exists() or not TRIAL_ID.fullmatch(spec):
            trial = load(path)
            default = path.parent if path.is_file() else path
        else:
            trial = from_db(_database(args.db), spec)
            default = Path(f"{spec}-figures")
        analysis = of_trial(trial, args.model)
        written = write(analysis, trial.label, Path(args.out) if args.out else default)
    except FigureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    took = time.perf_counter() - started
    print(f"{trial.label}: {_summary_line(analysis.as_json())} ({took:.1f} s)")
    for p in written:
        print(f"  wrote {p}")
    return 0


__all__ = ["JSON_NAME", "PNG_NAME", "add_command", "from_db", "of_trial", "operator_json", "write"]
