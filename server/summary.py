"""summary.json of a stored trial, measured from its stored rows.

The live server measures a trial's summary from the samples in the database, in the same
chunks as ``hrn run`` (``headless.CHUNK``), so that every float sums in the same order and
the two files are equal for the same scenario and inputs, but for one key: the server's has
``timing``, how the trial kept time (``LiveTrial.timing``: the real-time loop's
``runner.Timing.as_dict``, ticks, overruns, resyncs, lateness p50/p99/max in s, the thread's
priority, the stale share; the fan-out's frame latency and frame counts,
``Broadcaster.stats``; ``degraded``, the reasons of ``server.degraded``; null while the
trial has not ended; docs/server.md), which ``hrn run`` does not write: it does not run in
real time.
"""

from __future__ import annotations

import sqlite3
from typing import Any

import numpy as np

from server import export, headless
from server.metrics import Metrics
from server.operator import with_operator
from server.recorder import FloatArray, Recorder, TrialRecord
from server.reference import rest_of
from server.rows import RowLayout, layout_of
from server.scenario import Scenario
from server.simulation import Simulation


def measure(
    conn: sqlite3.Connection,
    trial: str,
    layout: RowLayout | int,
    scenario: Scenario,
    contacts: dict[str, object] | None,
    s0: float,
    ticks: int,
    timing: dict[str, Any] | None,
    links: dict[str, Any] | None = None,
) -> str:
    """summary.json of a trial from its stored rows, measured in the same chunks as
    ``hrn run`` so that every float sums in the same order and the files are equal, with
    the trial's ``timing`` last. ``layout``: the trial's rows' (``TrialRecord.layout``; an
    int n for rows without extras); ``links``: the channel's link counters at the end
    (``Simulation.link_summary``; they are not in the rows), None when unknown."""
    layout = layout_of(layout)
    ref = scenario.reference
    metrics = Metrics(layout, np.array(ref.position), ref.tolerance, scenario.sim.dt, rest_of(ref))
    pending: list[FloatArray] = []
    have = 0
    for count, data in conn.execute(
        "SELECT rows, data FROM samples WHERE trial = ? ORDER BY k0", (trial,)
    ):
        pending.append(np.frombuffer(data, dtype="<f8").reshape(count, layout.width))
        have += count
        while have >= headless.CHUNK:
            block = np.concatenate(pending)
            metrics.update(block[: headless.CHUNK])
            rest = block[headless.CHUNK :]
            pending, have = [rest], len(rest)
    if have:
        metrics.update(np.concatenate(pending))
    summary = headless.summarize(scenario, metrics, contacts, s0, ticks, links)
    summary["timing"] = timing
    return export.summary_json(summary)


def summary_of(recorder: Recorder, rec: TrialRecord) -> str:
    """summary.json of a stored trial: the one written when it finished, else (running,
    paused, interrupted) one measured now from the samples stored so far, with unknown
    contacts."""
    if rec.summary is not None:
        return rec.summary
    scenario = Scenario.parse(rec.scenario, source=f"trial {rec.id}")
    if rec.operator:  # the model that drives it, as the finished trial's summary says
        scenario = with_operator(scenario, rec.operator)
    s0 = Simulation(scenario).s0
    conn = recorder.reader()  # also on a disk too full for the WAL index
    try:
        ticks = int(
            conn.execute(
                "SELECT COALESCE(SUM(rows), 0) FROM samples WHERE trial = ?", (rec.id,)
            ).fetchone()[0]
        )
        return measure(conn, rec.id, rec.layout, scenario, None, s0, ticks, rec.timing)
    finally:
        conn.close()
