"""The engines: batches, a process pool, a real Dask LocalCluster (server/engines.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from server import engines, headless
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


def test_batches_keep_the_order_and_give_every_worker_two() -> None:
    cut = engines.batches(jobs(10), workers=2, most=100)
    assert [len(b) for b in cut] == [3, 3, 3, 1]
    assert [j for b in cut for j in b] == jobs(10)
    assert [len(b) for b in engines.batches(jobs(10), workers=1, most=4)] == [4, 4, 2]
    assert [len(b) for b in engines.batches(jobs(3), workers=8, most=4)] == [1, 1, 1]
    assert engines.batches([], workers=2, most=4) == []


def test_batches_do_not_mix_groups() -> None:
    groups = ["a", "b", "a", "b", "a", "c"]
    cut = engines.batches(jobs(6), workers=1, most=2, groups=groups)
    assert [[h for h, _ in b] for b in cut] == [["h0", "h2"], ["h4"], ["h1", "h3"], ["h5"]]


def test_a_batch_gives_what_headless_run_gives() -> None:
    runs = small_sweep(1).runs()
    finished = engines.run_batch([(r.hash, r.document()) for r in runs], keep_rows=True)
    assert [f.hash for f in finished] == [r.hash for r in runs]
    for run, f in zip(runs, finished, strict=True):
        single = headless.run(run.scenario)
        assert f.summary == single.summary
        assert f.rows is not None and (f.rows == single.rows).all()
    without = engines.run_batch([(runs[0].hash, runs[0].document())])
    assert without[0].rows is None


@pytest.mark.timeout(240)
def test_local_and_dask_give_the_same_results_csv_byte_for_byte(tmp_path: Path) -> None:
    sweep = small_sweep()
    serial = run_sweep(sweep, tmp_path / "serial", workers=1)
    local = run_sweep(sweep, tmp_path / "local", engine="local", workers=2)
    dask = run_sweep(sweep, tmp_path / "dask", engine="dask", workers=2)
    texts = {
        name: (tmp_path / name / "results.csv").read_bytes() for name in ("serial", "local", "dask")
    }
    assert texts["local"] == texts["serial"]
    assert texts["dask"] == texts["serial"]
    assert texts["serial"].count(b"\n") == 1 + 6
    for meta, engine in ((serial, "local"), (local, "local"), (dask, "dask")):
        assert meta["engine"] == engine
        assert meta["computed"] == 6 and meta["cached"] == 0
    assert (local["workers"], dask["workers"]) == (2, 2)
    # the cache files are the same too, whoever wrote them
    for f in (tmp_path / "serial" / "cache").iterdir():
        assert (tmp_path / "dask" / "cache" / f.name).read_bytes() == f.read_bytes()


def test_dask_without_distributed_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)
    with (
        pytest.raises(RuntimeError, match=r"pip install -e '\.\[dask\]'"),
        engines.dask_client(None, 1),
    ):
        pass
