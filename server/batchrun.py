"""Many headless runs at once: ``run_many(scenarios)``, what a sweep computes.

Scenarios that the batch core takes (``server.batch.refusal`` is None) are grouped by
``batch_key`` and their tick count, cut into batches of at most ``max_batch`` variants, and
each batch runs as one ``BatchSimulation`` driven by one ``BatchOperator``. The core writes
each tick's rows straight into a chunk laid out variant-last, (ticks, width, K), and the
chunk goes to the batch's ``server.metrics.BatchMetrics``: each variant's own measures (the
code of ``Metrics``, which is its one-trial case), so that no more than a chunk of rows is
held unless ``keep_rows``. Summaries are ``server.headless.summarize``'s, equal to what
``headless.run`` gives for the same scenario: to 1e-9 in floats (the core agrees to 1e-12 per
tick, the sums differ in order), ints and None exactly. A scenario the batch core refuses
runs ``headless.run`` on its own; its ``Outcome`` says so and why.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from server import batchkernel, headless
from server.batch import BatchRefused, BatchSimulation, batch_key, refusal
from server.batchoperator import BatchOperator
from server.kernelmetrics import CompiledMetrics
from server.metrics import BatchMetrics, Metrics
from server.reference import Motion
from server.rows import RowLayout
from server.scenario import Scenario

FloatArray = NDArray[np.float64]

#: Variants per BatchSimulation: the batch size that ran fastest per variant-tick
#: (docs/speed.md, "Sweeps").
BATCH_SIZE = 512
#: Most bytes of the metrics' largest temporary, one float per tick, robot and variant of
#: a chunk: larger fresh arrays have their pages faulted in anew on every pass, smaller
#: chunks pay the metrics' numpy calls more often (docs/speed.md, "Sweeps"). Rows of every
#: tick of every variant are kept only with ``keep_rows``.
CHUNK_BYTES = 2**19
#: Most ticks per chunk (as ``headless.CHUNK``), however small the batch.
CHUNK_TICKS = headless.CHUNK
#: A chunk's ticks come from n and these constants alone, never from how many variants
#: share the batch: the metrics add up chunk by chunk, so a chunk that depended on K would
#: give a variant other last bits beside other batch mates (a sweep's cache and both
#: engines rely on a run's numbers being its own).
CHUNK_BYTES_PER_VARIANT = CHUNK_BYTES // BATCH_SIZE
#: The environment variable that picks the batch tick's kernel when ``run_many`` is not
#: told (``numpy``, the default, or ``numba``): so a sweep's worker processes, local or on a
#: Dask cluster, take it from their environment.
KERNEL_ENV = "HRN_BATCH_KERNEL"


@dataclass(frozen=True)
class Outcome:
    """One run of ``run_many``."""

    summary: dict[str, Any]
    """Exactly ``headless.run(...).summary``'s structure (``summary.json``)."""
    path: Literal["batch", "single"]
    """How it ran: in a ``BatchSimulation``, or alone by ``headless.run``."""
    reason: str | None
    """Why it ran alone (the batch core's refusal), None on the batch path."""
    rows: FloatArray | None
    """Shape (ticks, layout.width): every tick's sample when ``keep_rows``, else None."""
    layout: RowLayout
    """The rows' layout."""


def ticks_of(scenario: Scenario) -> int:
    """The ticks ``headless.run`` steps for a scenario: its duration over its tick."""
    return round(scenario.sim.duration / scenario.sim.dt)


def run_many(
    scenarios: Sequence[Scenario],
    keep_rows: bool = False,
    max_batch: int = BATCH_SIZE,
    kernel: str | None = None,
) -> list[Outcome]:
    """Run every scenario for its ``sim.duration`` with its ``[operator]``, as
    ``headless.run`` does; the outcomes in input order. ``max_batch``: most variants per
    ``BatchSimulation`` (>= 1). ``kernel``: the batch tick's (``server.batchkernel.KERNELS``;
    None: the environment's ``HRN_BATCH_KERNEL``, else ``numpy``)."""
    if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
        raise ValueError(f"run_many: max_batch must be an int >= 1, got {max_batch!r}")
    kernel = batchkernel.check(kernel_of(kernel))
    out: list[Outcome | None] = [None] * len(scenarios)
    groups: list[tuple[tuple[object, ...], list[int]]] = []
    for i, s in enumerate(scenarios):
        why = refusal(s)
        if why is not None:
            out[i] = _single(s, why, keep_rows)
            continue
        key = (batch_key(s), ticks_of(s))
        for known, members in groups:  # keys compare by value, hashable or not
            if known == key:
                members.append(i)
                break
        else:
            groups.append((key, [i]))
    for _, members in groups:
        for start in range(0, len(members), max_batch):
            part = members[start : start + max_batch]
            done = _batch([scenarios[i] for i in part], keep_rows, kernel)
            for i, outcome in zip(part, done, strict=True):
                out[i] = outcome
    assert all(o is not None for o in out)  # every index is in one group or ran alone
    return [o for o in out if o is not None]


def _single(scenario: Scenario, reason: str, keep_rows: bool) -> Outcome:
    result = headless.run(scenario)
    assert result.layout is not None  # headless.run always says its rows' layout
    rows = result.rows if keep_rows else None
    return Outcome(result.summary, "single", reason, rows, result.layout)


def kernel_of(kernel: str | None) -> str:
    """The kernel asked for: ``kernel``, else ``$HRN_BATCH_KERNEL``, else ``numpy``; a
    ValueError naming the variable when it names no kernel."""
    if kernel is not None:
        return kernel
    chosen = os.environ.get(KERNEL_ENV) or "numpy"
    if chosen not in batchkernel.KERNELS:
        raise ValueError(
            f"{KERNEL_ENV}: expected one of {', '.join(batchkernel.KERNELS)}, got {chosen!r}"
        )
    return chosen


def _batch(scenarios: list[Scenario], keep_rows: bool, kernel: str) -> list[Outcome]:
    """One BatchSimulation of scenarios that share a batch key and a tick count."""
    if len(scenarios) == 1:
        # numpy sums a lone variant's axis pairwise but K >= 2 variants one tick after
        # another: a batch of one runs beside a copy of itself, so that its numbers are
        # bit for bit those it gets in any batch.
        return _batch(scenarios * 2, keep_rows, kernel)[:1]
    try:
        # The default as the one-argument call it has always been (tests stand in for it).
        sim = (
            BatchSimulation(scenarios) if kernel == "numpy" else BatchSimulation(scenarios, kernel)
        )
    except BatchRefused as exc:  # a refusal of the set, not of one: each runs alone
        return [_single(s, f"the batch refused it: {exc}", keep_rows) for s in scenarios]
    op = BatchOperator.of(scenarios, kernel)
    layout, dt, K = sim.layout, sim.dt, sim.K
    ticks = ticks_of(scenarios[0])
    motions = [Motion.of(s) for s in scenarios]
    measures = BatchMetrics if kernel == "numpy" else CompiledMetrics
    metrics = measures(
        layout,
        np.array([m.at(0) for m in motions], dtype=np.float64),
        np.array([s.reference.tolerance for s in scenarios]),
        dt,
        np.array([m.rest for m in motions]),
    )
    kept = [layout.empty(ticks) for _ in scenarios] if keep_rows else []
    chunk = max(1, min(CHUNK_TICKS, CHUNK_BYTES_PER_VARIANT // (8 * layout.n)))
    # Variants on the last axis: each tick's rows (K, width) are buf[j].T, and every
    # column of a chunk is one contiguous (ticks, K) block for the metrics.
    buf = np.empty((chunk, layout.width, K))
    outs = [buf[j].T for j in range(chunk)]
    step, command = sim.step, op.command
    done = 0
    while done < ticks:
        end = min(done + chunk, ticks)
        for k in range(done, end):
            step(command(k * dt, sim.shown, sim.qr), outs[k - done])
        block = buf[: end - done]
        metrics.update(block)
        for i, rows in enumerate(kept):
            rows[done:end] = block[:, :, i]
        done = end
    contacts, links = sim.contacts(), sim.link_summaries()
    return [
        Outcome(
            headless.summarize(
                s, Metrics.trial(metrics, i), contacts[i], float(sim.s0[i]), ticks, links[i]
            ),
            "batch",
            None,
            kept[i] if keep_rows else None,
            layout,
        )
        for i, s in enumerate(scenarios)
    ]


__all__ = [
    "BATCH_SIZE",
    "CHUNK_BYTES",
    "CHUNK_BYTES_PER_VARIANT",
    "KERNEL_ENV",
    "Outcome",
    "kernel_of",
    "run_many",
    "ticks_of",
]
