"""Engines: batches of scenario documents in, finished runs out, as each batch finishes.

What flows through here: a batch is a list of ``(hash, scenario document)``: plain,
picklable data, so a worker process (or a Dask worker on another machine, with hrn-testbed
installed) parses the scenario itself. :func:`run_batch` runs one batch through
``run_many`` and returns one :class:`Finished` per document. The engines only decide where
a batch runs: ``serial`` (this process), ``local`` (a process pool), ``dask`` (a
``distributed`` cluster); each hands every finished batch to ``done`` as it arrives.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from server.batch import batch_key, refusal
from server.batchrun import BATCH_SIZE, run_many, ticks_of
from server.errors import Unavailable
from server.scenario import Scenario

FloatArray = NDArray[np.float64]
Engine = Literal["local", "dask"]
#: The engines ``run_sweep`` and ``hrn sweep --engine`` accept.
ENGINES: tuple[Engine, ...] = ("local", "dask")

#: Where a LocalCluster of ``--engine dask`` listens: this machine only.
LOOPBACK = "127.0.0.1"
#: Seconds to wait for a Dask scheduler named by ``--scheduler`` to answer.
CONNECT_TIMEOUT = 10.0
#: The smallest batch cut (unless there are fewer runs): below it the per-tick cost of a
#: batch is mostly overhead (docs/sweeps.md, "Engines and batches").
MIN_BATCH = 64
#: Batches per core of the machine that cuts them (between MIN_BATCH and BATCH_SIZE runs
#: each): two, so that every core has work, progress moves and a kill loses little.
SPREAD_PER_CORE = 2

Job = tuple[str, dict[str, Any]]
"""A run to compute: its hash and its scenario's document."""


class EngineUnavailable(Unavailable):
    """An engine that cannot run here: a missing package, a scheduler that does not
    answer; the message says which and what to do."""


@dataclass(frozen=True)
class Finished:
    """One computed run: what its cache entry holds, and its rows when asked for."""

    hash: str
    summary: dict[str, Any]
    path: str
    reason: str | None
    rows: FloatArray | None


def run_batch(
    jobs: Sequence[Job], keep_rows: bool = False, kernel: str | None = None
) -> list[Finished]:
    """Run one batch (in whatever process this is): each document parsed, then all of them
    through ``run_many`` on ``kernel`` (None: this process's ``$HRN_BATCH_KERNEL``, else
    numpy), results in the order of ``jobs``."""
    scenarios = [Scenario.model_validate(doc) for _, doc in jobs]
    outcomes = run_many(scenarios, keep_rows=keep_rows, kernel=kernel)
    return [
        Finished(h, o.summary, o.path, o.reason, o.rows)
        for (h, _), o in zip(jobs, outcomes, strict=True)
    ]


def groups_of(scenarios: Sequence[Scenario]) -> list[int]:
    """Which runs can share a batch: one number per scenario, equal for equal
    ``(batch_key, ticks)``; every scenario the batch core refuses in one group (each runs
    alone anyway). Keys are compared by value, as ``run_many`` compares them."""
    keys: list[object] = []
    out = []
    for s in scenarios:
        key: object = None if refusal(s) is not None else (batch_key(s), ticks_of(s))
        for i, known in enumerate(keys):
            if known == key:
                out.append(i)
                break
        else:
            keys.append(key)
            out.append(len(keys) - 1)
    return out


def default_workers() -> int:
    """Worker processes when not told: every core."""
    return os.cpu_count() or 1


def batches(
    jobs: Sequence[Job],
    groups: Sequence[int] | None = None,
    most: int = BATCH_SIZE,
    least: int = MIN_BATCH,
    spread: int | None = None,
) -> list[list[Job]]:
    """``jobs`` cut into batches, in order: ``spread`` batches of equal size (default
    SPREAD_PER_CORE per core of this machine), but none bigger than ``most`` nor (unless
    there are fewer jobs) smaller than ``least``. Jobs of one group (``groups[i]`` is job
    i's: runs that can share a batch) are cut apart from the others, groups in the order
    they first appear.

    The cut depends on the jobs (and this machine), never on the engine or the workers;
    a run's numbers do not depend on its batch anyway (``run_many`` gives each run the same
    bits in any batch), so the cut is only about keeping every core busy."""
    if spread is None:
        spread = SPREAD_PER_CORE * default_workers()
    size = max(1, min(most, max(least, -(-len(jobs) // max(spread, 1)))))
    by_group: dict[int | None, list[Job]] = {}
    for i, job in enumerate(jobs):
        by_group.setdefault(groups[i] if groups is not None else None, []).append(job)
    return [group[i : i + size] for group in by_group.values() for i in range(0, len(group), size)]


def run_serial(
    chunks: Sequence[Sequence[Job]],
    keep_rows: bool,
    done: Callable[[list[Finished]], None],
    kernel: str | None = None,
) -> None:
    """Every batch in this process, one after another."""
    for chunk in chunks:
        done(run_batch(chunk, keep_rows, kernel))


def run_local(
    chunks: Sequence[Sequence[Job]],
    keep_rows: bool,
    done: Callable[[list[Finished]], None],
    workers: int,
    kernel: str | None = None,
) -> None:
    """Every batch in a pool of ``workers`` processes, ``done`` told of each as it finishes.
    The processes are spawned, not forked: a fork of a process with threads (a progress
    bar's, a server's) may deadlock. On an error or Ctrl-C the batches not started are
    dropped."""
    if workers <= 1 or len(chunks) <= 1:
        run_serial(chunks, keep_rows, done, kernel)
        return
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(workers, len(chunks)), mp_context=context)
    try:
        futures = [pool.submit(run_batch, chunk, keep_rows, kernel) for chunk in chunks]
        for future in as_completed(futures):
            done(future.result())
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


@contextmanager
def dask_client(scheduler: str | None, workers: int) -> Iterator[Any]:
    """A ``distributed.Client`` of the scheduler at ``scheduler``, or of a LocalCluster of
    ``workers`` single-threaded processes listening on loopback only (no dashboard)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise EngineUnavailable(
            "--engine dask needs dask and distributed: pip install -e '.[dask]'"
        ) from None
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)  # type: ignore[no-untyped-call]
        except (OSError, ValueError, TypeError) as exc:
            raise EngineUnavailable(
                f"--scheduler {scheduler!r}: no Dask scheduler answered within "
                f"{CONNECT_TIMEOUT} s (CONNECT_TIMEOUT): {exc}"
            ) from None
        with client:
            yield client
        return
    with (
        LocalCluster(  # type: ignore[no-untyped-call]
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host=LOOPBACK,
            dashboard_address=None,
            # without a dashboard the scheduler still serves its HTTP routes (health,
            # metrics), on port 8787 unless told: a second cluster would warn that the
            # port is taken. Any free port on loopback instead.
            scheduler_kwargs={"dashboard_address": f"{LOOPBACK}:0"},
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,  # type: ignore[no-untyped-call]
    ):
        yield client


def dask_workers(client: Any) -> int:
    """How many workers the cluster behind ``client`` has now (at least 1)."""
    return max(1, len(client.scheduler_info().get("workers", {})))


def run_dask(
    chunks: Sequence[Sequence[Job]],
    keep_rows: bool,
    done: Callable[[list[Finished]], None],
    client: Any,
    kernel: str | None = None,
) -> None:
    """Every batch as a Dask task of ``run_batch`` on ``client``'s cluster (its workers
    import hrn-testbed), ``done`` told of each as it finishes."""
    from distributed import as_completed as dask_completed

    futures = [
        client.submit(run_batch, list(chunk), keep_rows, kernel, pure=False) for chunk in chunks
    ]
    try:
        for future in dask_completed(futures):  # type: ignore[no-untyped-call]
            done(future.result())
            future.release()
    finally:
        client.cancel(futures)
