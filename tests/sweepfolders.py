"""Synthetic sweep folders for the sweep figure tests: ``sweep.json`` and ``results.csv``
as ``hrn sweep`` writes them (docs/sweeps.md), over a small grid with made-up measures
(:func:`arrival`, :func:`excess`) that leave some cells never arrived or not passive."""

from __future__ import annotations

import csv
import itertools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

KINDS = ["scattering", "delayed"]
DELAYS = [0.25, 1.0, 4.0]
GAINS = [0.2, 2.0]


def arrival(kind: str, delay: float, a: float, seed: int) -> str:
    """The synthetic arrival time: none when the delayed scheme's a x T > 1 (and, to leave
    one cell half arrived, for seed 1 of delayed at T = 1, a = 0.2)."""
    if kind == "delayed" and (a * delay > 1 or (delay == 1.0 and a == 0.2 and seed == 1)):
        return ""
    return repr(50.0 + 10 * a * delay + seed)


def excess(kind: str, a: float) -> float:
    return 1e-5 if kind == "scattering" else 0.3 * a


def write_sweep(
    folder: Path,
    grid: dict[str, list[Any]] | None = None,
    seeds: int = 2,
    rows: Sequence[dict[str, Any]] | None = None,
    random: dict[str, Any] | None = None,
) -> Path:
    """A sweep's folder as ``hrn sweep`` writes it: its sweep.json and results.csv (rows of
    :func:`arrival` and :func:`excess` over KINDS x DELAYS x GAINS x seeds unless given)."""
    folder.mkdir(parents=True, exist_ok=True)
    grid = (
        grid
        if grid is not None
        else {"channel.kind": KINDS, "channel.delay": DELAYS, "graph.a": GAINS}
    )
    doc = {
        "scenario": "paper-delay",
        "seeds": seeds,
        "grid": grid,
        "random": random or {},
        "fixed": {},
    }
    (folder / "sweep.json").write_text(json.dumps({"version": 1, "sweep": doc, "runs": 0}))
    if rows is None:
        made = []
        for k, (kind, delay, a) in enumerate(itertools.product(KINDS, DELAYS, GAINS)):
            for s in range(seeds):
                made.append(
                    {
                        "run": len(made),
                        "hash": f"h{k}{s}",
                        "channel.kind": kind,
                        "channel.delay": repr(delay),
                        "graph.a": repr(a),
                        "sim.seed": s,
                        "arrival_time": arrival(kind, delay, a, s),
                        "final_max_error": repr(
                            1e-6 * (1 + s) if kind == "scattering" else a * delay
                        ),
                        "path_length_1": repr(1.0 + s),
                        "contacts.total_events": 0,
                        "passivity_excess": repr(excess(kind, a)),
                        "path": "batch",
                        "reason": "",
                    }
                )
        rows = made
    with (folder / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return folder
