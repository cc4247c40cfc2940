"""Headless runs: a scenario and an operator model, as fast as the machine allows."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from server import export
from server.metrics import Metrics
from server.operator import OperatorModel, make_operator
from server.scenario import Scenario
from server.simulation import Simulation

FloatArray = NDArray[np.float64]

#: Rows per chunk handed to the metrics and the CSV writer.
CHUNK = 4096


@dataclass
class RunResult:
    rows: FloatArray
    """Shape (ticks, 8 + 4n): every tick's sample (see simulation.columns)."""
    summary: dict[str, Any]


def run(
    scenario: Scenario,
    operator: OperatorModel | None = None,
    duration: float | None = None,
    progress: IO[str] | None = None,
    sink: Callable[[FloatArray], None] | None = None,
) -> RunResult:
    """Run a scenario for ``duration`` s (default ``sim.duration``) with an operator model
    (default the scenario's ``[operator]``). ``progress``: a terminal to draw a bar on;
    ``sink``: called with each chunk of rows as soon as it is simulated."""
    sim = Simulation(scenario)
    op = operator if operator is not None else make_operator(scenario)
    total = round((duration if duration is not None else scenario.sim.duration) / sim.dt)
    n = sim.n
    rows = np.empty((total, 8 + 4 * n))
    metrics = Metrics(n, sim.q_r, scenario.reference.tolerance, sim.dt)
    bar = _Bar(progress, total) if progress is not None else None
    step, command = sim.step, op.command
    done = 0
    while done < total:
        end = min(done + CHUNK, total)
        for k in range(done, end):
            step(command(k * sim.dt, sim.z_view), rows[k])
        metrics.update(rows[done:end])
        if sink is not None:
            sink(rows[done:end])
        done = end
        if bar is not None:
            bar.update(done)
    if bar is not None:
        bar.close()
    summary = summarize(scenario, metrics, sim.contacts().as_dict(), sim.s0, total)
    sim.plant.close()
    return RunResult(rows, summary)


def summarize(
    scenario: Scenario,
    metrics: Metrics,
    contacts: dict[str, object] | None,
    s0: float,
    ticks: int,
) -> dict[str, Any]:
    """The ``summary.json`` of a trial: the resolved scenario, the operator model, the
    measures. One construction for ``hrn run`` and the live server, so their files agree.

    ``contacts``: the plant's counts (``Contacts.as_dict``), None when unknown (a trial
    interrupted by a crash); ``s0``: the storage S[0].
    """
    result = metrics.result()
    result["contacts"] = contacts
    result["s0"] = s0
    return {
        "scenario": scenario.resolved().model_dump(mode="json"),
        "operator": scenario.operator.model_dump(mode="json", exclude_none=True),
        "dt": scenario.sim.dt,
        "ticks": ticks,
        "metrics": result,
    }


def write(result: RunResult, out: str | Path, samples: bool = True) -> None:
    """``out/samples.csv`` (unless ``samples`` is False: already written by a
    ``CsvWriter``) and ``out/summary.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if samples:
        n = (result.rows.shape[1] - 8) // 4
        export.write_samples(
            out / "samples.csv",
            (result.rows[i : i + 16384] for i in range(0, len(result.rows), 16384)),
            n,
        )
    (out / "summary.json").write_text(export.summary_json(result.summary), encoding="utf-8")


def run_to(
    scenario: Scenario,
    out: str | Path,
    duration: float | None = None,
    progress: IO[str] | None = None,
) -> RunResult:
    """``run`` with ``samples.csv`` written by a second process as the run goes, then
    ``summary.json``: what ``hrn run`` does."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    writer = export.CsvWriter(out / "samples.csv", scenario.robots.count)
    try:
        result = run(scenario, duration=duration, progress=progress, sink=writer.put)
    finally:
        writer.close()
    write(result, out, samples=False)
    return result


class _Bar:
    """A one-line progress bar, drawn only after the run has taken a second."""

    def __init__(self, stream: IO[str], total: int) -> None:
        self.stream, self.total = stream, max(total, 1)
        self.start = time.monotonic()
        self.drawn = False

    def update(self, done: int) -> None:
        elapsed = time.monotonic() - self.start
        if elapsed < 1.0:
            return
        frac = done / self.total
        width = 30
        fill = int(frac * width)
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        self.stream.write(
            f"\r[{'#' * fill}{'.' * (width - fill)}] {frac:6.1%}  {elapsed:5.1f}s, {eta:5.1f}s left"
        )
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()


def progress_stream() -> IO[str] | None:
    """stderr when it is a terminal, else None (nothing extra when piped)."""
    return sys.stderr if sys.stderr.isatty() else None
