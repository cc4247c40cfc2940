"""The engines: batches, a process pool, a real Dask LocalCluster (server/engines.py)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest

from server import engines
from server.batch import batch_key, refusal
from server.batchrun import KERNEL_ENV, run_many, ticks_of
from server.sweep import run_sweep, sweep_of

ROOT = Path(__file__).resolve().parents[1]


def small_sweep(runs_per_kind: int = 3) -> Any:
    return sweep_of(
        {
            "scenario": "paper-delay",
            "seeds": 1,
            "fixed": {"sim.plant": "kinematic", "sim.duration": 5},
            "grid": {"channel.kind": ["delayed", "scattering"]},
            "random": {"channel.delay": [0.0, 1.0], "graph.a": [0.1, 2.0]}
            | {"samples": runs_per_kind, "seed": 11},
        },
        "engines.toml",
        ROOT,
    )


def jobs(n: int) -> list[engines.Job]:
    return [(f"h{i}", {"i": i}) for i in range(n)]


def test_batches_keep_the_order_in_spread_batches() -> None:
    cut = engines.batches(jobs(10), most=100, least=1, spread=4)
    assert [len(b) for b in cut] == [3, 3, 3, 1]
    assert [j for b in cut for j in b] == jobs(10)
    assert [len(b) for b in engines.batches(jobs(10), most=2, least=1, spread=4)] == [2] * 5
    assert [len(b) for b in engines.batches(jobs(10), least=1, spread=2)] == [5, 5]
    assert engines.batches([]) == []


def test_batches_are_between_the_least_and_the_most() -> None:
    def sizes(n: int) -> list[int]:
        return [len(b) for b in engines.batches(jobs(n), spread=4)]

    assert (engines.MIN_BATCH, engines.BATCH_SIZE) == (64, 512)
    assert sizes(3) == [3]
    assert sizes(64) == [64]
    assert sizes(100) == [64, 36]
    assert sizes(128) == [64, 64]  # four would be 32 each
    assert sizes(300) == [75, 75, 75, 75]
    assert sizes(1000) == [250, 250, 250, 250]
    assert sizes(1025) == [257, 257, 257, 254]
    assert sizes(3000) == [512] * 5 + [440]


def test_the_default_spread_is_two_batches_per_core(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(engines.os, "cpu_count", lambda: 3)
    assert engines.SPREAD_PER_CORE == 2
    assert [len(b) for b in engines.batches(jobs(600))] == [100] * 6
    monkeypatch.setattr(engines.os, "cpu_count", lambda: None)
    assert [len(b) for b in engines.batches(jobs(600))] == [300, 300]
    assert [len(b) for b in engines.batches(jobs(1500))] == [512, 512, 476]


def test_batches_do_not_mix_groups() -> None:
    groups = [0, 1, 0, 1, 0, 2]
    cut = engines.batches(jobs(6), groups, most=2, least=1)
    assert [[h for h, _ in b] for b in cut] == [["h0", "h2"], ["h4"], ["h1", "h3"], ["h5"]]


def test_a_batch_gives_what_run_many_gives_for_its_documents() -> None:
    runs = small_sweep(1).runs()
    finished = engines.run_batch([(r.hash, r.document()) for r in runs], keep_rows=True)
    assert [f.hash for f in finished] == [r.hash for r in runs]
    outcomes = run_many([r.scenario for r in runs], keep_rows=True)
    for f, o in zip(finished, outcomes, strict=True):
        assert (f.summary, f.path, f.reason) == (o.summary, o.path, o.reason)
        assert f.rows is not None and o.rows is not None and (f.rows == o.rows).all()
    without = engines.run_batch([(r.hash, r.document()) for r in runs])
    assert [f.rows for f in without] == [None] * len(runs)
    assert [f.summary for f in without] == [f.summary for f in finished]


def test_groups_are_equal_for_runs_that_can_share_a_batch() -> None:
    runs = small_sweep(2).runs()
    scenarios = [r.scenario for r in runs]
    groups = engines.groups_of(scenarios)
    for i, a in enumerate(scenarios):
        for j, b in enumerate(scenarios):
            same = (batch_key(a), ticks_of(a)) == (batch_key(b), ticks_of(b))
            assert (groups[i] == groups[j]) == same
    assert groups[0] == 0
    pymunk = [
        s.model_copy(update={"sim": s.sim.model_copy(update={"plant": "pymunk"})})
        for s in scenarios[:2]
    ]
    assert refusal(pymunk[0]) is not None
    assert engines.groups_of([*pymunk, scenarios[0]]) == [0, 0, 1]
    longer = scenarios[0].model_copy(
        update={"sim": scenarios[0].sim.model_copy(update={"duration": 6.0})}
    )
    assert engines.groups_of([scenarios[0], longer]) == [0, 1]


def serial_and(engine: engines.Engine, tmp_path: Path) -> None:
    """The small sweep run in this process and on ``engine`` with 2 workers, compared byte
    for byte (results.csv and every cache file) and by their sweep.json."""
    # Two durations: two groups of runs, so two batches, and the pool or the cluster runs
    # them (one batch would run in this process).
    sweep = sweep_of(
        {
            "scenario": "paper-delay",
            "seeds": 1,
            "fixed": {"sim.plant": "kinematic"},
            "grid": {"channel.kind": ["delayed", "scattering"], "sim.duration": [4, 5]},
            "random": {"graph.a": [0.1, 2.0], "samples": 2, "seed": 11},
        },
        "engines.toml",
        ROOT,
    )
    jobs = [(r.hash, r.document()) for r in sweep.runs()]
    assert len(engines.batches(jobs, engines.groups_of([r.scenario for r in sweep.runs()]))) > 1
    serial = run_sweep(sweep, tmp_path / "serial", workers=1)
    other = run_sweep(sweep, tmp_path / engine, engine=engine, workers=2)
    text = (tmp_path / "serial" / "results.csv").read_bytes()
    assert (tmp_path / engine / "results.csv").read_bytes() == text
    assert text.count(b"\n") == 1 + 8
    assert (serial["engine"], other["engine"]) == ("local", engine)
    for meta in (serial, other):
        assert meta["computed"] == 8 and meta["cached"] == 0
    assert other["workers"] == 2
    # the cache files are the same too, whoever wrote them
    for f in (tmp_path / "serial" / "cache").iterdir():
        assert (tmp_path / engine / "cache" / f.name).read_bytes() == f.read_bytes()


# Two tests, not one: the process pool's is shorter, so mutmut (which runs a mutant's tests
# fastest first, stopping at the first failure) sees a mutant of the shared path fail
# there before any Dask cluster starts (docs/testing.md, engines.py).
@pytest.mark.timeout(240)
def test_a_local_pool_gives_the_same_results_csv_byte_for_byte(tmp_path: Path) -> None:
    serial_and("local", tmp_path)


@pytest.mark.timeout(240)
def test_dask_gives_the_same_results_csv_byte_for_byte(tmp_path: Path) -> None:
    serial_and("dask", tmp_path)


@pytest.mark.timeout(240)
def test_dask_on_a_running_schedulers_address_counts_its_workers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from distributed import LocalCluster

    sweep = small_sweep(2)
    serial = tmp_path / "serial"
    run_sweep(sweep, serial, workers=1)
    # workers whose environment names no kernel: the sweep's own kernel travels with each
    # task (a worker left to choose would fail the batch)
    monkeypatch.setenv(KERNEL_ENV, "cuda")
    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
        silence_logs=logging.ERROR,
    ) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        meta = run_sweep(
            sweep, tmp_path / "remote", engine="dask", scheduler=address, kernel="numpy"
        )
        assert (meta["engine"], meta["workers"], meta["computed"]) == ("dask", 1, 4)
        told = run_sweep(
            sweep, tmp_path / "told", engine="dask", scheduler=address, workers=5, kernel="numpy"
        )
        assert told["workers"] == 5
    for name in ("remote", "told"):
        assert (tmp_path / name / "results.csv").read_bytes() == (
            serial / "results.csv"
        ).read_bytes()


def test_dask_without_distributed_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)
    with (
        pytest.raises(engines.EngineUnavailable, match=r"pip install -e '\.\[dask\]'"),
        engines.dask_client(None, 1),
    ):
        pass


def test_a_scheduler_that_does_not_answer_is_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket

    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    monkeypatch.setattr(engines, "CONNECT_TIMEOUT", 1.0)
    address = f"tcp://127.0.0.1:{port}"
    with pytest.raises(engines.EngineUnavailable) as exc:
        run_sweep(small_sweep(1), tmp_path, engine="dask", scheduler=address)
    assert f"--scheduler {address!r}: no Dask scheduler answered within 1.0 s" in str(exc.value)
    assert "CONNECT_TIMEOUT" in str(exc.value)
