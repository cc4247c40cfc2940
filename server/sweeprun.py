"""Running a sweep: its runs in, ``DIR/cache``, ``DIR/results.csv`` and ``DIR/sweep.json``
out (and ``DIR/runs/<run id>/`` with ``keep_samples``).

Every finished run is written to the cache as it arrives, so an interrupted sweep loses only
the batches in flight; a rerun computes only the runs whose hash no cache file holds, and
results.csv is rewritten from the cache, in run order, whichever engine ran what.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from server import batchkernel, engines, export, headless, sweepcache
from server.batchrun import kernel_of
from server.rows import RowLayout

if TYPE_CHECKING:
    from server.sweep import Run, Sweep

#: The layout of sweep.json (bumped when a key changes meaning).
SWEEP_JSON_VERSION = 1


@dataclass
class Progress:
    """How far a sweep is: ``done`` of ``total`` runs (``cached`` of them found in the
    cache), ``elapsed`` s since it started, ``rate`` computed runs per second."""

    done: int
    total: int
    cached: int
    elapsed: float
    rate: float

    @property
    def eta(self) -> float | None:
        """Seconds left at the current rate; None before any run was computed."""
        if self.done >= self.total:
            return 0.0
        return (self.total - self.done) / self.rate if self.rate > 0 else None


def run_sweep(
    sweep: Sweep,
    out: Path,
    engine: Literal["local", "dask"] = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    keep_samples: bool = False,
    progress: Callable[[Progress], None] | None = None,
    kernel: str | None = None,
) -> dict[str, Any]:
    """Run every run of ``sweep`` not in ``out/cache`` on ``engine``, then write
    results.csv and sweep.json (returned). ``workers``: processes (default every core);
    ``scheduler``: a Dask scheduler's address (``engine="dask"``; without it a LocalCluster
    of ``workers`` processes on loopback); ``progress``: told after every batch (a new
    Progress each time, so a listener may keep it); ``kernel``: the batch tick's
    (``server.batchkernel.KERNELS``; None: ``$HRN_BATCH_KERNEL`` of this process, else
    numpy), named in every run's hash and in sweep.json, and sent with every batch, so
    that a Dask worker's own environment does not choose it."""
    if engine not in engines.ENGINES:
        raise ValueError(f"engine must be one of {engines.ENGINES}, got {engine!r}")
    if workers is not None and (type(workers) is not int or workers < 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    kernel = batchkernel.check(kernel_of(kernel))  # here, before any worker starts
    started = datetime.now(UTC).isoformat(timespec="seconds")
    start = time.monotonic()
    runs = sweep.runs(kernel)  # before any file: a sweep with a bad run writes nothing
    out = Path(out)
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    by_hash: dict[str, list[Run]] = {}
    for run in runs:
        by_hash.setdefault(run.hash, []).append(run)
    missing = [h for h, group in by_hash.items() if not _have(cache, out, h, group, keep_samples)]
    computed_runs = sum(len(by_hash[h]) for h in missing)
    state = Progress(len(runs) - computed_runs, len(runs), len(runs) - computed_runs, 0.0, 0.0)
    computed = 0

    def done(finished: list[engines.Finished]) -> None:
        nonlocal computed
        for f in finished:
            sweepcache.store(cache, sweepcache.entry(f.hash, f.summary, f.path, f.reason))
            if keep_samples:
                for run in by_hash[f.hash]:
                    _keep(out, run, f)
            state.done += len(by_hash[f.hash])
            computed += len(by_hash[f.hash])
        state.elapsed = time.monotonic() - start
        state.rate = computed / state.elapsed if state.elapsed > 0 else 0.0
        if progress is not None:
            progress(replace(state))

    if progress is not None:
        progress(replace(state))
    jobs = [(h, by_hash[h][0].document()) for h in missing]
    groups = engines.groups_of([by_hash[h][0].scenario for h in missing])
    n = workers if workers is not None else engines.default_workers()
    if engine == "local":
        engines.run_local(engines.batches(jobs, groups), keep_samples, done, n, kernel)
    elif jobs:
        with engines.dask_client(scheduler, n) as client:
            if scheduler is not None and workers is None:
                n = engines.dask_workers(client)
            engines.run_dask(engines.batches(jobs, groups), keep_samples, done, client, kernel)
    items = {h: sweepcache.load(cache, h) for h in by_hash}
    lost = [h for h, item in items.items() if item is None]
    if lost:
        raise RuntimeError(f"{len(lost)} run(s) finished but are not in {cache}: {lost[:3]}")
    rows = [(run.index, run.values, items[run.hash]) for run in runs]
    sweepcache.write_atomic(
        out / "results.csv",
        sweepcache.results_csv(sweep.keys, ((i, v, e) for i, v, e in rows if e is not None)),
    )
    elapsed = time.monotonic() - start
    fallbacks = Counter(
        str(e["reason"]) for _, _, e in rows if e is not None and e["path"] != "batch"
    )
    meta = {
        "version": SWEEP_JSON_VERSION,
        "sweep": sweep.document,
        "runs": len(runs),
        "computed": computed_runs,
        "cached": len(runs) - computed_runs,
        "fallbacks": dict(sorted(fallbacks.items())),
        "engine": engine,
        "kernel": kernel,
        "workers": n,
        "started": started,
        "elapsed_s": elapsed,
        "runs_per_second": computed_runs / elapsed if elapsed > 0 else 0.0,
    }
    sweepcache.write_atomic(out / "sweep.json", json.dumps(meta, indent=2) + "\n")
    return meta


def _have(cache: Path, out: Path, hash_: str, group: list[Run], keep_samples: bool) -> bool:
    """Whether a run needs no computing: its cache entry exists and, with ``keep_samples``,
    every run folder of that hash holds this run's samples (a folder whose summary is of
    another scenario, left by a smaller sweep, does not count)."""
    if sweepcache.load(cache, hash_) is None:
        return False
    if not keep_samples:
        return True
    for run in group:
        folder = out / "runs" / run.id
        try:
            kept = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        if not (folder / "samples.csv").is_file() or kept.get("scenario") != _resolved(run):
            return False
    return True


def _resolved(run: Run) -> Any:
    return run.scenario.resolved().model_dump(mode="json")


def _keep(out: Path, run: Run, f: engines.Finished) -> None:
    """``out/runs/<run id>/samples.csv`` and ``summary.json``, as ``hrn run`` writes them;
    the summary last, so a folder with a summary is whole."""
    folder = out / "runs" / run.id
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "summary.json").unlink(missing_ok=True)
    if f.rows is not None:
        export.write_samples(
            folder / "samples.csv",
            (f.rows[i : i + headless.CHUNK] for i in range(0, len(f.rows), headless.CHUNK)),
            RowLayout.for_scenario(run.scenario),
        )
    sweepcache.write_atomic(folder / "summary.json", export.summary_json(f.summary))
