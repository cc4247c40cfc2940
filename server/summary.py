"""summary.json of a stored trial, measured from its stored rows.

The live server measures a trial's summary from the samples in the database, in the same
chunks as ``hrn run`` (``headless.CHUNK``), so that every float sums in the same order and
the two files are equal for the same scenario and inputs.
"""

from __future__ import annotations

import sqlite3

import numpy as np

from server import export, headless
from server.metrics import Metrics
from server.recorder import FloatArray, Recorder, TrialRecord
from server.scenario import Scenario
from server.simulation import Simulation


def measure(
    conn: sqlite3.Connection,
    trial: str,
    n: int,
    scenario: Scenario,
    contacts: dict[str, object] | None,
    s0: float,
    ticks: int,
) -> str:
    """summary.json of a trial from its stored rows, measured in the same chunks as
    ``hrn run`` so that every float sums in the same order and the files are equal."""
    metrics = Metrics(
        n, np.array(scenario.reference.position), scenario.reference.tolerance, scenario.sim.dt
    )
    pending: list[FloatArray] = []
    have = 0
    for count, data in conn.execute(
        "SELECT rows, data FROM samples WHERE trial = ? ORDER BY k0", (trial,)
    ):
        pending.append(np.frombuffer(data, dtype="<f8").reshape(count, 8 + 4 * n))
        have += count
        while have >= headless.CHUNK:
            block = np.concatenate(pending)
            metrics.update(block[: headless.CHUNK])
            rest = block[headless.CHUNK :]
            pending, have = [rest], len(rest)
    if have:
        metrics.update(np.concatenate(pending))
    return export.summary_json(headless.summarize(scenario, metrics, contacts, s0, ticks))


def summary_of(recorder: Recorder, rec: TrialRecord) -> str:
    """summary.json of a stored trial: the one written when it finished, else (running,
    paused, interrupted) one measured now from the samples stored so far, with unknown
    contacts."""
    if rec.summary is not None:
        return rec.summary
    scenario = Scenario.parse(rec.scenario, source=f"trial {rec.id}")
    s0 = Simulation(scenario).s0
    conn = sqlite3.connect(recorder.path, timeout=30.0)
    try:
        ticks = int(
            conn.execute(
                "SELECT COALESCE(SUM(rows), 0) FROM samples WHERE trial = ?", (rec.id,)
            ).fetchone()[0]
        )
        return measure(conn, rec.id, rec.n, scenario, None, s0, ticks)
    finally:
        conn.close()
