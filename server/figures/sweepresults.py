"""A sweep's results: ``sweep.json`` and ``results.csv`` of a sweep's folder (``hrn sweep``)
read into :class:`SweepResults`, the swept columns, the measures and one row per run, as
text. The map drawn from them is server/figures/sweepmap.py, which re-exports these names.

Nothing else of the sweep is read: not its scenario, not its cache, so a folder copied off a
cluster reads the same.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.figures.recorded import FigureError, FloatArray

#: The two files of a sweep's folder this module reads (docs/sweeps.md).
SWEEP_JSON = "sweep.json"
RESULTS_CSV = "results.csv"
#: results.csv's columns that are neither a swept key nor a measure.
BOOKKEEPING = ("run", "hash", "path", "reason")
#: The seed column ``seeds = N`` adds (a swept key).
SEED_KEY = "sim.seed"


@dataclass(frozen=True)
class SweepResults:
    """A sweep's results, as its folder holds them.

    ``keys``: the swept columns of results.csv in its order (grid keys, random keys,
    ``sim.seed``); ``random``: those drawn from ``[random]`` (continuous: no cells);
    ``measures``: every other column but the bookkeeping ones; ``rows``: one per run, each
    column's text as written (an empty cell is a null measure); ``label``: the sweep's
    scenario name (or the folder's name)."""

    keys: tuple[str, ...]
    random: frozenset[str]
    measures: tuple[str, ...]
    rows: tuple[dict[str, str], ...]
    label: str

    def column(self, name: str) -> FloatArray:
        """A measure's values, shape (runs,): NaN where the cell is empty (null)."""
        out = np.full(len(self.rows), np.nan)
        for i, row in enumerate(self.rows):
            text = row.get(name, "")
            if text == "":
                continue
            try:
                out[i] = float(text)
            except ValueError:
                raise FigureError(
                    f"{RESULTS_CSV}: run {row.get('run', i)}: {name} = {text!r} is not a number"
                ) from None
        return out

    def values(self, key: str) -> list[str]:
        """The distinct values of a swept key: ascending when each is a number, else in the
        order they first appear (a grid's order)."""
        seen = list(dict.fromkeys(row[key] for row in self.rows))
        numbers = [as_number(v) for v in seen]
        if all(n is not None for n in numbers):
            return [
                v for _, v in sorted(zip([float(n or 0.0) for n in numbers], seen, strict=True))
            ]
        return seen


def as_number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def is_sweep(folder: str | Path) -> bool:
    """Whether ``folder`` is a sweep's folder (it has ``sweep.json``)."""
    return (Path(folder) / SWEEP_JSON).is_file()


def load(folder: str | Path) -> SweepResults:
    """The results of the sweep in ``folder``; a FigureError saying which file is missing
    or what in it is not as ``hrn sweep`` writes it."""
    folder = Path(folder)
    try:
        doc = json.loads((folder / SWEEP_JSON).read_text())
    except FileNotFoundError:
        raise FigureError(f"{folder}: no {SWEEP_JSON}: not a sweep's folder") from None
    except json.JSONDecodeError as exc:
        raise FigureError(f"{folder / SWEEP_JSON}: not JSON ({exc})") from None
    sweep = doc.get("sweep") if isinstance(doc, dict) else None
    if not isinstance(sweep, dict):
        raise FigureError(f"{folder / SWEEP_JSON}: expected an object with a 'sweep' object")
    try:
        text = (folder / RESULTS_CSV).read_text()
    except FileNotFoundError:
        raise FigureError(
            f"{folder}: no {RESULTS_CSV} yet (the sweep writes it as its runs finish)"
        ) from None
    reader = csv.DictReader(text.splitlines())
    header = list(reader.fieldnames or [])
    if not header or header[0] != "run":
        raise FigureError(f"{folder / RESULTS_CSV}: expected a header starting with 'run'")
    rows = tuple(reader)
    for row in rows:
        if None in row or None in row.values():
            raise FigureError(
                f"{folder / RESULTS_CSV}: run {row.get('run')}: expected {len(header)} cells"
            )
    if not rows:
        raise FigureError(f"{folder / RESULTS_CSV}: no runs yet")
    grid = sweep.get("grid") or {}
    drawn = {k for k in (sweep.get("random") or {}) if k not in ("samples", "seed")}
    swept = {*grid, *drawn, SEED_KEY}
    keys = tuple(c for c in header if c in swept)
    measures = tuple(c for c in header if c not in swept and c not in BOOKKEEPING)
    name = sweep.get("scenario")
    label = Path(name).stem if isinstance(name, str) and name else folder.name
    return SweepResults(keys, frozenset(drawn), measures, rows, label)
