"""Headless runs: a scenario and an operator model, as fast as the machine allows.

A scenario with a ``[driver]`` table runs on its real robots instead (:func:`run_on_robots`,
what ``hrn run`` does unless told ``--no-driver``): there is no real-time runner here, so each
tick is paced by ``server.drivers.paced.Paced`` (it sends the command, sleeps until the tick's
deadline on ``time.monotonic``, then reads the poses), and a tick whose command did not reach
the robots stops them and holds the trial time until the driver is healthy again, as the
live server pauses and resumes its trials. Every way out (the end, an error, Ctrl-C) zeroes
the robots.
"""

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
from server.drivers.paced import Paced
from server.drivers.session import RobotSession
from server.metrics import Metrics
from server.operator import OperatorModel, make_operator
from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import Simulation

FloatArray = NDArray[np.float64]

#: Rows per chunk handed to the metrics and the CSV writer.
CHUNK = 4096
#: On robots: how often a stopped run asks the driver whether it is healthy again (s), and
#: how long it must have been healthy before the run goes on (s).
ROBOT_POLL = 0.01
ROBOT_SETTLE = 0.1


@dataclass
class RunResult:
    rows: FloatArray
    """Shape (ticks, layout.width): every tick's sample (see server.rows)."""
    summary: dict[str, Any]
    layout: RowLayout | None = None
    """The rows' layout (``Simulation.layout``); None: rows without extras, read by their
    width."""


def run(
    scenario: Scenario,
    operator: OperatorModel | None = None,
    duration: float | None = None,
    progress: IO[str] | None = None,
    sink: Callable[[FloatArray], None] | None = None,
) -> RunResult:
    """Run a scenario for ``duration`` s (default ``sim.duration``) with an operator model
    (default the scenario's ``[operator]``). ``progress``: a terminal to draw a bar on;
    ``sink``: called with each chunk of rows as soon as it is simulated. The simulation
    only: a ``[driver]`` table is ignored here (see :func:`run_on_robots`)."""
    sim = Simulation(scenario)
    op = operator if operator is not None else make_operator(scenario)
    total = round((duration if duration is not None else scenario.sim.duration) / sim.dt)
    rows = sim.layout.empty(total)
    metrics = Metrics(sim.layout, sim.q_r, scenario.reference.tolerance, sim.dt, sim.motion.rest)
    bar = _Bar(progress, total) if progress is not None else None
    step, command = sim.step, op.command
    shown, reference = _shown(sim), _reference(sim)
    done = 0
    while done < total:
        end = min(done + CHUNK, total)
        for k in range(done, end):
            step(command(k * sim.dt, shown(), reference()), rows[k])
        metrics.update(rows[done:end])
        if sink is not None:
            sink(rows[done:end])
        done = end
        if bar is not None:
            bar.update(done)
    if bar is not None:
        bar.close()
    summary = summarize(
        scenario, metrics, sim.contacts().as_dict(), sim.s0, total, sim.link_summary()
    )
    sim.plant.close()
    return RunResult(rows, summary, sim.layout)


def run_on_robots(
    scenario: Scenario,
    operator: OperatorModel | None = None,
    duration: float | None = None,
    log: IO[str] | None = None,
    sink: Callable[[FloatArray], None] | None = None,
    timeout: float | None = None,
) -> RunResult:
    """Run a scenario with a ``[driver]`` table on its robots, in real time.

    Connects (at most ``timeout`` s, default ``session.READY_TIMEOUT``; raises
    ``DriverUnavailable`` naming the driver, its address and why), takes the measured
    poses as the initial positions in ``closed`` mode, then steps one tick every ``sim.dt``
    of wall time. A tick whose command did not reach the robots (link lost, stale pose)
    zeroes them and waits, with the trial time held, until the driver has been healthy for
    ``ROBOT_SETTLE`` s; ``log`` (a text stream) hears about every stop and every restart.
    The robots are zeroed and the link released on every way out, Ctrl-C included.
    """
    robots = RobotSession.open(scenario, timeout)
    try:
        scenario = robots.scenario
        sim = Simulation(scenario, plant=Paced(robots.plant))
        op = operator if operator is not None else make_operator(scenario)
        total = round((duration if duration is not None else scenario.sim.duration) / sim.dt)
        rows = sim.layout.empty(total)
        metrics = Metrics(
            sim.layout, sim.q_r, scenario.reference.tolerance, sim.dt, sim.motion.rest
        )
        _say(log, f"{robots.description}: ready; running {total} ticks in real time")
        step, command, check = sim.step, op.command, robots.tick_check
        shown, reference = _shown(sim), _reference(sim)
        done = 0
        while done < total:
            end = min(done + CHUNK, total)
            for k in range(done, end):
                step(command(k * sim.dt, shown(), reference()), rows[k])
                why = check()
                if why is not None:
                    robots.halt()
                    _say(log, f"t = {sim.t:.2f} s: robots stopped: {why}; waiting for the driver")
                    _wait_healthy(robots)
                    _say(log, f"t = {sim.t:.2f} s: driver healthy again: going on")
            metrics.update(rows[done:end])
            if sink is not None:
                sink(rows[done:end])
            done = end
        contacts = sim.contacts().as_dict()
    finally:
        robots.close()
    _say(log, f"{robots.description}: robots zeroed, link closed")
    return RunResult(
        rows,
        summarize(scenario, metrics, contacts, sim.s0, total, sim.link_summary()),
        sim.layout,
    )


def _reference(sim: Simulation) -> Callable[[], FloatArray]:
    """What the operator model reads each tick as q_r(t), without a copy."""
    return lambda: sim.qr_view


def _shown(sim: Simulation) -> Callable[[], FloatArray]:
    """What the operator model reads each tick: the z it is shown (``Simulation.shown_z``,
    through the display link), without a copy. Without human links, z itself (one property
    read, as before)."""
    if sim.human is None:
        return lambda: sim.z_view
    return lambda: sim.shown_view


def _wait_healthy(robots: RobotSession) -> None:
    """Block until the driver has been healthy for ``ROBOT_SETTLE`` s (Ctrl-C ends it)."""
    since: float | None = None
    while True:
        now = time.monotonic()
        if not robots.health().ok:
            since = None
        elif since is None:
            since = now
        elif now - since >= ROBOT_SETTLE:
            return
        time.sleep(ROBOT_POLL)


def _say(log: IO[str] | None, text: str) -> None:
    if log is not None:
        print(f"hrn run: {text}", file=log, flush=True)


def summarize(
    scenario: Scenario,
    metrics: Metrics,
    contacts: dict[str, object] | None,
    s0: float,
    ticks: int,
    links: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``summary.json`` of a trial: the resolved scenario, the operator model, the
    measures. One construction for ``hrn run`` and the live server, so their files agree.

    ``contacts``: the plant's counts (``Contacts.as_dict``), None when unknown (a trial
    interrupted by a crash); ``s0``: the storage S[0]; ``links``: the channel's link
    counters (``Simulation.link_summary``), a ``links`` key only when given (the link layer
    ran).
    """
    result = metrics.result()
    result["contacts"] = contacts
    result["s0"] = s0
    summary = {
        "scenario": scenario.resolved().model_dump(mode="json"),
        "operator": scenario.operator.model_dump(mode="json", exclude_none=True),
        "dt": scenario.sim.dt,
        "ticks": ticks,
        "metrics": result,
    }
    if links is not None:
        summary["links"] = links
    return summary


def write(result: RunResult, out: str | Path, samples: bool = True) -> None:
    """``out/samples.csv`` (unless ``samples`` is False: already written by a
    ``CsvWriter``) and ``out/summary.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if samples:
        export.write_samples(
            out / "samples.csv",
            (result.rows[i : i + 16384] for i in range(0, len(result.rows), 16384)),
            result.layout or RowLayout.of_width(result.rows.shape[1]),
        )
    (out / "summary.json").write_text(export.summary_json(result.summary), encoding="utf-8")


def run_to(
    scenario: Scenario,
    out: str | Path,
    duration: float | None = None,
    progress: IO[str] | None = None,
    robots: bool = True,
    log: IO[str] | None = None,
) -> RunResult:
    """``run`` with ``samples.csv`` written by a second process as the run goes, then
    ``summary.json``: what ``hrn run`` does. A scenario with a ``[driver]`` table runs on
    its robots (:func:`run_on_robots`, telling ``log``) unless ``robots`` is False."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    writer = export.CsvWriter(out / "samples.csv", RowLayout.for_scenario(scenario))
    try:
        if robots and scenario.driver is not None:
            result = run_on_robots(scenario, duration=duration, log=log, sink=writer.put)
        else:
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
