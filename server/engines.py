"""Engines: batches of scenario documents in, finished runs out, as each batch finishes.

What flows through here: a batch is a list of ``(hash, scenario document)``: plain,
picklable data, so a worker process (or a Dask worker on another machine, with hrn-testbed
installed) parses the scenario itself. :func:`run_batch` runs one batch through
``run_many`` and returns one :class:`Finished` per document. The engines only decide where
a batch runs: ``serial`` (this process), ``local`` (a process pool), ``dask`` (a
``distributed`` cluster); each hands every finished batch to ``done`` as it arrives.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from server.scenario import Scenario

FloatArray = NDArray[np.float64]
Engine = Literal["local", "dask"]
#: The engines ``run_sweep`` and ``hrn sweep --engine`` accept.
ENGINES: tuple[Engine, ...] = ("local", "dask")

Job = tuple[str, dict[str, Any]]
"""A run to compute: its hash and its scenario's document."""


@dataclass(frozen=True)
class Finished:
    """One computed run: what its cache entry holds, and its rows when asked for."""

    hash: str
    summary: dict[str, Any]
    path: str
    reason: str | None
    rows: FloatArray | None


def run_batch(jobs: Sequence[Job], keep_rows: bool = False) -> list[Finished]:
    """Run one batch (in whatever process this is): each document parsed, then all of them
    through ``run_many``, results in the order of ``jobs``."""
    scenarios = [Scenario.model_validate(doc) for _, doc in jobs]
    outcomes = _run_many(scenarios, keep_rows=keep_rows)
    return [
        Finished(h, o.summary, o.path, o.reason, o.rows)
        for (h, _), o in zip(jobs, outcomes, strict=True)
    ]


@dataclass(frozen=True)
class _Outcome:
    summary: dict[str, Any]
    path: str
    reason: str | None
    rows: FloatArray | None


def _run_many(scenarios: Sequence[Scenario], keep_rows: bool = False) -> list[_Outcome]:
    """A stand-in for server.batchrun.run_many until it is merged: one headless run each."""
    from server import headless

    out = []
    for s in scenarios:
        result = headless.run(s)
        out.append(
            _Outcome(
                result.summary, "single", "no batch core yet", result.rows if keep_rows else None
            )
        )
    return out


def default_workers() -> int:
    """Worker processes when not told: every core."""
    return os.cpu_count() or 1


def batches(jobs: Sequence[Job], workers: int, most: int) -> list[list[Job]]:
    """``jobs`` cut into batches of at most ``most``, and small enough that every worker
    gets at least two (so progress moves and a kill loses little), in order."""
    size = max(1, min(most, -(-len(jobs) // (2 * max(workers, 1)))))
    return [list(jobs[i : i + size]) for i in range(0, len(jobs), size)]


def run_serial(
    chunks: Sequence[Sequence[Job]], keep_rows: bool, done: Callable[[list[Finished]], None]
) -> None:
    """Every batch in this process, one after another."""
    for chunk in chunks:
        done(run_batch(chunk, keep_rows))
