"""Running a sweep: the cache, results.csv, sweep.json, --keep-samples (server/sweeprun.py)."""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path
from typing import Any

import pytest

from server import engines, headless, sweepcache, sweeprun
from server.batch import refusal
from server.batchrun import KERNEL_ENV, run_many
from server.sweep import Progress, Sweep, run_sweep, sweep_of
from server.sweepcache import CACHE_VERSION, cell, flatten

ROOT = Path(__file__).resolve().parents[1]
FAST = {"sim.plant": "kinematic", "sim.duration": 5}


@pytest.fixture(autouse=True)
def no_cluster(monkeypatch: pytest.MonkeyPatch) -> None:
    """No test here starts a Dask cluster (test_engines runs real ones): the local engine
    never asks for one, and a test of the Dask branch puts its own stand-in."""

    def refuse(scheduler: str | None, workers: int) -> Any:
        raise AssertionError(f"a Dask cluster was asked for ({scheduler!r}, {workers})")

    monkeypatch.setattr(engines, "dask_client", refuse)


def two_durations() -> Sweep:
    """Runs of two tick counts (1 s and 2 s), two each: two groups of the batch core."""
    return sweep_of(
        {"scenario": "paper-delay", "fixed": {"sim.plant": "kinematic"}}
        | {"grid": {"sim.duration": [1, 2], "graph.a": [0.2, 2.0]}},
        "t",
        ROOT,
    )


def make(grid: dict[str, Any], **more: Any) -> Sweep:
    return sweep_of({"scenario": "paper-delay", "fixed": FAST, "grid": grid, **more}, "t", ROOT)


def rows_of(out: Path) -> list[dict[str, str]]:
    with (out / "results.csv").open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def header_of(out: Path) -> list[str]:
    return (out / "results.csv").read_text(encoding="utf-8").splitlines()[0].split(",")


def test_results_csv_columns_are_run_hash_keys_measures_path_reason(tmp_path: Path) -> None:
    s = make({"graph.a": [0.2, 2.0]}, seeds=2)
    run_sweep(s, tmp_path, workers=1)
    summary = run_many([r.scenario for r in s.runs()])[0].summary  # the one batch it ran
    flat: dict[str, Any] = {}
    for name, value in summary["metrics"].items():
        flatten(name, value, flat)
    header = header_of(tmp_path)
    assert header == ["run", "hash", "graph.a", "sim.seed", *flat, "path", "reason"]
    assert "path_length_6" in header and "contacts.wall_events" in header
    assert "obstacle_events" not in " ".join(header)  # an empty list has no column
    first = rows_of(tmp_path)[0]
    assert first["graph.a"] == "0.2" and first["sim.seed"] == "0"
    for name, value in flat.items():
        assert first[name] == cell(value)
    assert first["arrival_time"] == ""  # None: empty, not "None"
    assert float(first["final_max_error"]) == summary["metrics"]["final_max_error"]


def test_a_rerun_computes_nothing_and_more_points_only_the_new_ones(tmp_path: Path) -> None:
    first = run_sweep(make({"graph.a": [0.2, 2.0]}), tmp_path, workers=1)
    assert (first["computed"], first["cached"]) == (2, 0)
    before = (tmp_path / "results.csv").read_bytes()
    again = run_sweep(make({"graph.a": [0.2, 2.0]}), tmp_path, workers=1)
    assert (again["computed"], again["cached"]) == (2 - 2, 2)
    assert (tmp_path / "results.csv").read_bytes() == before
    more = run_sweep(make({"graph.a": [0.1, 0.2, 1.0, 2.0]}), tmp_path, workers=1)
    assert (more["computed"], more["cached"]) == (2, 2)
    rows = rows_of(tmp_path)
    assert [r["graph.a"] for r in rows] == ["0.1", "0.2", "1.0", "2.0"]
    assert [r["run"] for r in rows] == ["0", "1", "2", "3"]
    old = {r["graph.a"]: r for r in csv.DictReader(before.decode().splitlines())}
    for r in rows:
        if r["graph.a"] in old:
            assert {k: v for k, v in r.items() if k != "run"} == {
                k: v for k, v in old[r["graph.a"]].items() if k != "run"
            }
    assert len(list((tmp_path / "cache").glob("*.json"))) == 4


def test_a_changed_fixed_value_or_duration_is_a_new_run(tmp_path: Path) -> None:
    run_sweep(make({"graph.a": [0.2]}), tmp_path, workers=1)
    other = sweep_of(
        {
            "scenario": "paper-delay",
            "fixed": {**FAST, "sim.duration": 4},
            "grid": {"graph.a": [0.2]},
        },
        "t",
        ROOT,
    )
    meta = run_sweep(other, tmp_path, workers=1)
    assert (meta["computed"], meta["cached"]) == (1, 0)
    assert rows_of(tmp_path)[0]["duration"] == "4.0"


def test_a_broken_or_foreign_cache_file_is_computed_again(tmp_path: Path) -> None:
    s = make({"graph.a": [0.2, 2.0, 3.0]})
    run_sweep(s, tmp_path, workers=1)
    good = (tmp_path / "results.csv").read_bytes()
    h0, h1, h2 = (r.hash for r in s.runs())
    (tmp_path / "cache" / f"{h0}.json").write_text('{"hash": "', encoding="utf-8")
    item = json.loads((tmp_path / "cache" / f"{h1}.json").read_text(encoding="utf-8"))
    (tmp_path / "cache" / f"{h1}.json").write_text(
        json.dumps({**item, "cache_version": CACHE_VERSION + 1}), encoding="utf-8"
    )
    (tmp_path / "cache" / f"{h2}.json").write_text(json.dumps({**item}), encoding="utf-8")
    meta = run_sweep(s, tmp_path, workers=1)
    assert (meta["computed"], meta["cached"]) == (3, 0)
    assert (tmp_path / "results.csv").read_bytes() == good


def test_runs_with_the_same_scenario_are_computed_once(tmp_path: Path) -> None:
    meta = run_sweep(make({"graph.a": [0.2, 0.2, 2.0]}), tmp_path, workers=1)
    assert meta["runs"] == 3 and meta["computed"] == 3 and meta["cached"] == 0
    assert len(list((tmp_path / "cache").glob("*.json"))) == 2
    rows = rows_of(tmp_path)
    assert rows[0]["hash"] == rows[1]["hash"] != rows[2]["hash"]


def test_sweep_json_records_the_sweep_and_its_timing(tmp_path: Path) -> None:
    s = make({"graph.a": [0.2, 2.0]}, operator="proportional:gain=0.4")
    before = time.monotonic()
    meta = run_sweep(s, tmp_path, workers=1)
    assert 0 < meta["elapsed_s"] <= time.monotonic() - before  # since its own start
    assert list(meta) == [
        "version",
        "sweep",
        "runs",
        "computed",
        "cached",
        "fallbacks",
        "engine",
        "kernel",
        "workers",
        "started",
        "elapsed_s",
        "runs_per_second",
    ]
    assert meta["sweep"] == {
        "scenario": "paper-delay",
        "operator": "proportional:gain=0.4",
        "seeds": 1,
        "grid": {"graph.a": [0.2, 2.0]},
        "random": {},
        "fixed": FAST,
    }
    assert meta["version"] == 1 and meta["engine"] == "local" and meta["workers"] == 1
    assert meta["kernel"] == "numpy"
    assert meta["started"].endswith("+00:00")
    assert meta["elapsed_s"] > 0 and meta["runs_per_second"] > 0
    assert meta["runs_per_second"] == meta["computed"] / meta["elapsed_s"]
    assert (tmp_path / "sweep.json").read_text(encoding="utf-8") == json.dumps(
        meta, indent=2
    ) + "\n"
    paths = [r["path"] for r in rows_of(tmp_path)]
    reasons = [r["reason"] for r in rows_of(tmp_path)]
    expected: dict[str, int] = {}
    for p, r in zip(paths, reasons, strict=True):
        if p != "batch":
            expected[r] = expected.get(r, 0) + 1
    assert meta["fallbacks"] == expected


def test_progress_is_told_from_the_cached_count_to_the_end(tmp_path: Path) -> None:
    def short(values: list[float]) -> Sweep:
        fixed = {**FAST, "sim.duration": 0.5}
        return sweep_of(
            {"scenario": "paper-delay", "fixed": fixed, "grid": {"graph.a": values}}, "t", ROOT
        )

    run_sweep(short([0.2]), tmp_path, workers=1)
    seen: list[Progress] = []

    def tell(p: Progress) -> None:
        seen.append(p)

    began = time.monotonic()
    values = [0.2 + 0.01 * i for i in range(1, 130)] + [0.2]  # 129 to compute
    cut = engines.batches([(f"h{i}", {}) for i in range(129)])
    assert len(cut) >= 2  # 64, 64, 1 on two cores
    run_sweep(short(values), tmp_path, workers=1, progress=tell)
    dones = [1 + sum(len(b) for b in cut[:i]) for i in range(len(cut) + 1)]
    assert [(p.done, p.cached, p.total) for p in seen] == [(d, 1, 130) for d in dones]
    assert seen[0].eta is None and seen[0].rate == 0.0 and seen[0].elapsed == 0.0
    assert all(p.elapsed <= time.monotonic() - began for p in seen)
    assert seen[-1].eta == 0.0
    assert all(p.rate > 0 and p.elapsed > 0 for p in seen[1:])
    mid = seen[1]
    assert mid.rate == pytest.approx(len(cut[0]) / mid.elapsed)
    assert mid.eta == pytest.approx((mid.total - mid.done) / mid.rate)


def test_keep_samples_writes_each_runs_samples_and_summary(tmp_path: Path) -> None:
    s = make({"graph.a": [0.2, 2.0]})
    run_sweep(s, tmp_path, workers=1)
    assert not (tmp_path / "runs").exists()
    meta = run_sweep(s, tmp_path, workers=1, keep_samples=True)
    assert meta["computed"] == 2  # the cache held no samples
    outcomes = run_many([r.scenario for r in s.runs()], keep_rows=True)
    for run, o in zip(s.runs(), outcomes, strict=True):
        folder = tmp_path / "runs" / run.id
        assert o.rows is not None
        headless.write(headless.RunResult(o.rows, o.summary, o.layout), tmp_path / "one" / run.id)
        for name in ("samples.csv", "summary.json"):
            assert (folder / name).read_bytes() == (tmp_path / "one" / run.id / name).read_bytes()
    again = run_sweep(s, tmp_path, workers=1, keep_samples=True)
    assert again["computed"] == 0
    # a folder left by another sweep, holding another run, is not this run's
    swapped = make({"graph.a": [2.0, 0.2]})
    meta = run_sweep(swapped, tmp_path, workers=1, keep_samples=True)
    assert meta["computed"] == 2
    for run in swapped.runs():
        kept = json.loads((tmp_path / "runs" / run.id / "summary.json").read_text("utf-8"))
        assert kept["scenario"]["graph"]["a"] == run.values["graph.a"]


def test_an_unknown_engine_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="engine must be one of"):
        run_sweep(make({"graph.a": [0.2]}), tmp_path, engine="slurm")  # type: ignore[arg-type]


def test_a_sweep_with_a_bad_run_writes_nothing(tmp_path: Path) -> None:
    from server.sweep import SweepError

    with pytest.raises(SweepError, match="in run 1"):
        run_sweep(make({"graph.a": [0.2, -1.0]}), tmp_path / "out", workers=1)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("workers", [0, -1, 1.5, True])
def test_workers_must_be_a_positive_integer(tmp_path: Path, workers: Any) -> None:
    with pytest.raises(ValueError, match=f"workers must be an integer >= 1, got {workers!r}"):
        run_sweep(make({"graph.a": [0.2]}), tmp_path, workers=workers)


def test_a_run_the_batch_core_refuses_runs_single_and_says_why(tmp_path: Path) -> None:
    s = sweep_of(
        {
            "scenario": "paper-delay",
            "fixed": {"sim.duration": 1},
            "grid": {"sim.plant": ["pymunk", "kinematic"]},
        },
        "t",
        ROOT,
    )
    meta = run_sweep(s, tmp_path / "a" / "b", workers=1)  # parents made too
    pymunk, kinematic = rows_of(tmp_path / "a" / "b")
    why = refusal(s.runs()[0].scenario)
    assert why is not None and why.startswith("sim.plant = 'pymunk'")
    assert (pymunk["path"], pymunk["reason"]) == ("single", why)
    assert (kinematic["path"], kinematic["reason"]) == ("batch", "")
    assert meta["fallbacks"] == {why: 1}
    cached = json.loads((tmp_path / "a/b/cache" / f"{s.runs()[0].hash}.json").read_text("utf-8"))
    assert (cached["path"], cached["reason"]) == ("single", why)


def test_the_default_workers_are_every_core(tmp_path: Path) -> None:
    meta = run_sweep(make({"graph.a": [0.2]}), tmp_path)
    assert meta["workers"] == (os.cpu_count() or 1)


def test_a_run_folder_being_rewritten_has_no_summary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_sweep(make({"graph.a": [0.2]}), tmp_path, workers=1, keep_samples=True)
    folder = tmp_path / "runs" / "00000"
    assert (folder / "summary.json").is_file()

    def broken(*args: Any, **kwargs: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(sweeprun.export, "write_samples", broken)
    with pytest.raises(OSError, match="disk full"):
        run_sweep(make({"graph.a": [0.3]}), tmp_path, workers=1, keep_samples=True)
    assert not (folder / "summary.json").exists()  # so the next run computes it again


def test_a_kept_run_without_its_samples_or_a_readable_summary_is_computed_again(
    tmp_path: Path,
) -> None:
    s = make({"graph.a": [0.2, 2.0]})
    run_sweep(s, tmp_path, workers=1, keep_samples=True)
    first, second = (tmp_path / "runs" / r.id for r in s.runs())
    samples = (first / "samples.csv").read_bytes()
    (first / "samples.csv").unlink()  # the summary still says this run
    assert run_sweep(s, tmp_path, workers=1, keep_samples=True)["computed"] == 1
    assert (first / "samples.csv").read_bytes() == samples
    for broken in ("{", None):  # not JSON, then no summary at all
        if broken is None:
            (second / "summary.json").unlink()
        else:
            (second / "summary.json").write_text(broken, encoding="utf-8")
        assert run_sweep(s, tmp_path, workers=1, keep_samples=True)["computed"] == 1
        assert json.loads((second / "summary.json").read_text("utf-8"))["scenario"]
    assert run_sweep(s, tmp_path, workers=1, keep_samples=True)["computed"] == 0


def test_a_batch_holds_only_runs_that_can_share_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Runs of two tick counts, on one worker: run_sweep cuts them apart (run_many would
    regroup a mixed batch, so only the cut shows it)."""
    from server.batch import batch_key
    from server.batchrun import ticks_of

    cut: list[list[tuple[Any, ...]]] = []
    real = engines.run_local

    def run_local(chunks: Any, *args: Any) -> None:
        cut.extend(chunks)
        real(chunks, *args)

    monkeypatch.setattr(engines, "run_local", run_local)
    s = two_durations()
    run_sweep(s, tmp_path, workers=1)
    by_hash = {r.hash: r.scenario for r in s.runs()}
    keys = [{(batch_key(by_hash[h]), ticks_of(by_hash[h])) for h, _ in chunk} for chunk in cut]
    assert [len(k) for k in keys] == [1, 1] and sum(len(c) for c in cut) == 4


def test_a_finished_run_missing_from_the_cache_is_an_error_naming_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sweepcache, "store", lambda cache, entry: None)
    s = make({"graph.a": [0.1, 0.2, 1.0, 2.0]})
    lost = [r.hash for r in s.runs()]
    with pytest.raises(RuntimeError) as exc:
        run_sweep(s, tmp_path, workers=1)
    assert str(exc.value) == (f"4 run(s) finished but are not in {tmp_path / 'cache'}: {lost[:3]}")
    assert not (tmp_path / "results.csv").exists()


def test_each_kernel_has_its_own_cache_entries_and_sweep_json_names_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("numba")
    monkeypatch.delenv(KERNEL_ENV, raising=False)
    s = make({"graph.a": [0.2, 2.0]})
    first = run_sweep(s, tmp_path, workers=1)
    assert first["kernel"] == "numpy"
    numpy_rows = rows_of(tmp_path)
    assert [r["hash"] for r in numpy_rows] == [r.hash for r in s.runs()]
    # numpy's results are not the compiled kernel's (1e-12, not bit for bit): computed again
    compiled = run_sweep(s, tmp_path, workers=1, kernel="numba")
    assert (compiled["kernel"], compiled["computed"], compiled["cached"]) == ("numba", 2, 0)
    rows = rows_of(tmp_path)
    assert [r["hash"] for r in rows] == [r.hash for r in s.runs("numba")]
    assert not {r["hash"] for r in rows} & {r["hash"] for r in numpy_rows}
    assert len(list((tmp_path / "cache").glob("*.json"))) == 4
    for a, b in zip(numpy_rows, rows, strict=True):
        assert list(a) == list(b)
        assert (a["path"], b["path"]) == ("batch", "batch")
        for column in a:
            try:
                want = float(a[column])
            except ValueError:  # the hash, the path, an empty cell, a boolean
                assert column == "hash" or b[column] == a[column], column
                continue
            assert float(b[column]) == pytest.approx(want, rel=1e-9, abs=1e-12), column
    # and each kernel finds its own again, named by the argument or by the environment
    assert run_sweep(s, tmp_path, workers=1)["computed"] == 0
    monkeypatch.setenv(KERNEL_ENV, "numba")
    told = run_sweep(s, tmp_path, workers=1)
    assert (told["kernel"], told["computed"]) == ("numba", 0)
    assert [r["hash"] for r in rows_of(tmp_path)] == [r["hash"] for r in rows]


def test_the_sweeps_kernel_is_sent_with_every_batch_not_left_to_the_worker(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a worker whose environment names no kernel would fail the batch if it chose one
    monkeypatch.setenv(KERNEL_ENV, "cuda")
    s = sweep_of(  # two tick counts: two batches, so the pool runs
        {"scenario": "paper-delay", "grid": {"sim.duration": [1, 2]}}
        | {"fixed": {"sim.plant": "kinematic"}},
        "t",
        ROOT,
    )
    assert len(engines.batches([(r.hash, r.document()) for r in s.runs()], [0, 1])) == 2
    for workers in (1, 2):
        meta = run_sweep(s, tmp_path / str(workers), workers=workers, kernel="numpy")
        assert (meta["kernel"], meta["computed"]) == ("numpy", 2)
    assert (tmp_path / "1" / "results.csv").read_bytes() == (
        tmp_path / "2" / "results.csv"
    ).read_bytes()


def test_an_unknown_kernel_in_the_environment_is_named_and_writes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(KERNEL_ENV, "cuda")
    with pytest.raises(
        ValueError, match=r"HRN_BATCH_KERNEL: expected one of numpy, numba, got 'cuda'"
    ):
        run_sweep(make({"graph.a": [0.2]}), tmp_path / "out", workers=1)
    with pytest.raises(ValueError, match=r"kernel: expected one of numpy, numba, got 'fortran'"):
        run_sweep(make({"graph.a": [0.2]}), tmp_path / "out", workers=1, kernel="fortran")
    assert not (tmp_path / "out").exists()


def test_the_dask_path_keeps_samples_and_counts_the_workers_it_is_told(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """run_sweep's Dask branch with the cluster replaced (test_engines runs real ones):
    what it hands the client and run_dask, and the workers sweep.json names."""
    from contextlib import contextmanager

    asked: list[tuple[Any, ...]] = []
    client = object()

    @contextmanager
    def dask_client(scheduler: str | None, workers: int) -> Any:
        asked.append(("client", scheduler, workers))
        yield client

    def run_dask(chunks: Any, keep_rows: bool, done: Any, on: Any, kernel: str) -> None:
        asked.append(("run", keep_rows, on, kernel))
        ticks.append([{by_hash[h] for h, _ in chunk} for chunk in chunks])
        engines.run_serial(chunks, keep_rows, done, kernel)

    monkeypatch.setattr(engines, "dask_client", dask_client)
    monkeypatch.setattr(engines, "run_dask", run_dask)
    monkeypatch.setattr(engines, "dask_workers", lambda c: 7 if c is client else -1)
    ticks: list[list[set[float]]] = []
    s = make({"graph.a": [0.2, 2.0]})
    by_hash = {r.hash: r.scenario.sim.duration for r in s.runs()}
    two = two_durations()
    by_hash |= {r.hash: r.scenario.sim.duration for r in two.runs()}
    run_sweep(two, tmp_path / "two", engine="dask", workers=3)
    assert sorted(map(sorted, ticks[0])) == [[1.0], [2.0]]  # one batch per tick count
    asked.clear()
    meta = run_sweep(s, tmp_path / "a", engine="dask", workers=3, keep_samples=True)
    assert asked == [("client", None, 3), ("run", True, client, "numpy")]
    assert (meta["engine"], meta["workers"], meta["computed"]) == ("dask", 3, 2)
    for run in s.runs():
        assert (tmp_path / "a" / "runs" / run.id / "samples.csv").is_file()
    asked.clear()
    meta = run_sweep(s, tmp_path / "b", engine="dask", scheduler="tcp://h:1", kernel="numpy")
    assert asked == [
        ("client", "tcp://h:1", engines.default_workers()),
        ("run", False, client, "numpy"),
    ]
    assert meta["workers"] == 7 and not (tmp_path / "b" / "runs").exists()
    asked.clear()
    meta = run_sweep(s, tmp_path / "c", engine="dask", scheduler="tcp://h:1", workers=2)
    assert asked[0] == ("client", "tcp://h:1", 2) and meta["workers"] == 2
    # nothing to compute: no cluster at all
    asked.clear()
    meta = run_sweep(s, tmp_path / "c", engine="dask", scheduler="tcp://h:1", workers=2)
    assert asked == [] and (meta["computed"], meta["cached"]) == (0, 2)
