"""The engines: batches, a process pool, a real Dask LocalCluster (server/engines.py)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar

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


def test_a_spread_of_one_or_less_is_one_batch_and_a_batch_has_one_job_at_least() -> None:
    for spread in (1, 0, -3):
        assert [len(b) for b in engines.batches(jobs(10), most=100, least=1, spread=spread)] == [10]
    # the most wins over the least, down to one job a batch
    assert [len(b) for b in engines.batches(jobs(3), most=1, least=5, spread=1)] == [1, 1, 1]
    assert [len(b) for b in engines.batches(jobs(3), most=0, least=0, spread=1)] == [1, 1, 1]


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


def test_a_batch_tells_why_a_run_ran_alone() -> None:
    run = small_sweep(1).runs()[0]
    alone = run.scenario.model_copy(
        update={"sim": run.scenario.sim.model_copy(update={"plant": "pymunk", "duration": 0.2})}
    )
    why = refusal(alone)
    assert why is not None
    doc = alone.model_dump(mode="json", exclude_none=True)
    (finished,) = engines.run_batch([("h", doc)])
    assert (finished.hash, finished.path, finished.reason) == ("h", "single", why)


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


# In-process stand-ins for the process pool and for distributed: what each engine asks of
# them, and what it tells `done`, checked in milliseconds (mutmut runs a mutant's tests
# fastest first, so a mutant of these paths fails here before any pool or cluster starts).


class FakeFuture:
    def __init__(self, value: Any = None, error: BaseException | None = None) -> None:
        self.value, self.error, self.released = value, error, False

    def result(self) -> Any:
        if self.error is not None:
            raise self.error
        return self.value

    def release(self) -> None:
        self.released = True


class FakePool:
    """A ProcessPoolExecutor that runs each batch when it is submitted, in this process."""

    made: ClassVar[list[FakePool]]  # set per test (monkeypatch)

    def __init__(self, max_workers: int, mp_context: Any) -> None:
        self.max_workers, self.mp_context = max_workers, mp_context
        self.submitted: list[tuple[Any, ...]] = []
        self.shutdowns: list[dict[str, bool]] = []
        FakePool.made.append(self)

    def submit(self, fn: Any, *args: Any) -> Any:
        import concurrent.futures

        self.submitted.append((fn, *args))
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        try:
            future.set_result(fn(*args))
        except Exception as exc:  # the pool's future holds the batch's error
            future.set_exception(exc)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self.shutdowns.append({"wait": wait, "cancel_futures": cancel_futures})


def real_jobs(n_per_kind: int = 1) -> list[list[engines.Job]]:
    """One batch per channel kind of the small sweep (its runs as jobs)."""
    runs = small_sweep(n_per_kind).runs()
    chunks: dict[str, list[engines.Job]] = {}
    for r in runs:
        chunks.setdefault(r.scenario.channel.kind, []).append((r.hash, r.document()))
    return list(chunks.values())


def test_a_batch_runs_on_the_kernel_it_is_given_not_the_environments(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    chunk = real_jobs()[0]
    monkeypatch.setenv(KERNEL_ENV, "cuda")  # no kernel: only a batch told its kernel runs
    with pytest.raises(ValueError, match=KERNEL_ENV):
        engines.run_batch(chunk)
    assert [f.hash for f in engines.run_batch(chunk, kernel="numpy")] == [h for h, _ in chunk]
    told: list[list[engines.Finished]] = []
    engines.run_serial([chunk, chunk], True, told.append, "numpy")
    assert [[f.hash for f in b] for b in told] == [[h for h, _ in chunk]] * 2
    assert all(f.rows is not None for b in told for f in b)
    engines.run_local([chunk], True, told.append, 4, "numpy")  # one batch: in this process
    assert len(told) == 3 and all(f.rows is not None for f in told[2])


def test_the_pool_is_spawned_of_as_many_workers_as_batches_at_most(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(engines, "ProcessPoolExecutor", FakePool)
    monkeypatch.setattr(FakePool, "made", [], raising=False)
    monkeypatch.setenv(KERNEL_ENV, "cuda")
    chunks = real_jobs()
    assert len(chunks) == 2
    told: list[list[engines.Finished]] = []
    engines.run_local(chunks, True, told.append, 5, "numpy")
    (pool,) = FakePool.made
    assert pool.max_workers == 2
    assert pool.mp_context.get_start_method() == "spawn"
    assert pool.submitted == [(engines.run_batch, c, True, "numpy") for c in chunks]
    assert pool.shutdowns == [{"wait": True, "cancel_futures": True}]
    assert sorted(f.hash for b in told for f in b) == sorted(h for c in chunks for h, _ in c)
    assert all(f.rows is not None for b in told for f in b)
    engines.run_local(chunks * 2, False, told.append, 3, "numpy")
    assert FakePool.made[1].max_workers == 3
    assert all(f.rows is None for b in told[2:] for f in b)
    # one worker, or one batch: no pool, the batches in this process
    engines.run_local(chunks, False, told.append, 1, "numpy")
    engines.run_local(chunks[:1], False, told.append, 2, "numpy")
    assert len(FakePool.made) == 2 and len(told) == 2 + 4 + 2 + 1
    # two workers and two batches: a pool
    engines.run_local(chunks, False, told.append, 2, "numpy")
    assert len(FakePool.made) == 3 and FakePool.made[2].max_workers == 2


def test_a_failed_batch_in_the_pool_is_raised_and_the_rest_cancelled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(engines, "ProcessPoolExecutor", FakePool)
    monkeypatch.setattr(FakePool, "made", [], raising=False)
    bad: list[engines.Job] = [("h", {"not": "a scenario"})]
    with pytest.raises(ValueError):
        engines.run_local([bad, bad], False, lambda _: None, 2, "numpy")
    assert FakePool.made[0].shutdowns == [{"wait": True, "cancel_futures": True}]


class FakeClient:
    """distributed.Client: of an address (with a timeout) or of a cluster; runs a submitted
    batch at once."""

    made: ClassVar[list[FakeClient]]  # set per test (monkeypatch)

    def __init__(self, target: Any, timeout: float | None = None) -> None:
        if isinstance(target, str) and target.startswith("refuse"):
            raise {"refuse-os": OSError, "refuse-value": ValueError}.get(target, TypeError)(
                "no answer"
            )
        self.target, self.timeout = target, timeout
        self.submitted: list[tuple[Any, ...]] = []
        self.futures: list[FakeFuture] = []
        self.cancelled: list[Any] = []
        self.entered = self.exited = False
        self.workers: dict[str, Any] = {}
        FakeClient.made.append(self)

    def __enter__(self) -> FakeClient:
        self.entered = True
        return self

    def __exit__(self, *exc: object) -> None:
        self.exited = True

    def submit(self, fn: Any, *args: Any, **kwargs: Any) -> FakeFuture:
        self.submitted.append((fn, *args, kwargs))
        try:
            future = FakeFuture(fn(*args))
        except Exception as exc:
            future = FakeFuture(error=exc)
        self.futures.append(future)
        return future

    def cancel(self, futures: Any) -> None:
        self.cancelled.append(futures)

    def scheduler_info(self) -> dict[str, Any]:
        return {"workers": self.workers} if self.workers is not None else {}


class FakeCluster:
    made: ClassVar[list[FakeCluster]]  # set per test (monkeypatch)

    def __init__(self, **kwargs: Any) -> None:
        self.kwargs, self.closed = kwargs, False
        FakeCluster.made.append(self)

    def __enter__(self) -> FakeCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.closed = True


@pytest.fixture
def fake_distributed(monkeypatch: pytest.MonkeyPatch) -> Any:
    import sys
    import types

    module = types.ModuleType("distributed")
    module.Client = FakeClient  # type: ignore[attr-defined]
    module.LocalCluster = FakeCluster  # type: ignore[attr-defined]
    module.as_completed = lambda futures: iter(list(futures))  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "distributed", module)
    monkeypatch.setattr(FakeClient, "made", [], raising=False)
    monkeypatch.setattr(FakeCluster, "made", [], raising=False)
    return module


def test_a_local_cluster_is_single_threaded_processes_on_loopback_only(
    fake_distributed: Any,
) -> None:
    with engines.dask_client(None, 3) as client:
        (cluster,) = FakeCluster.made
        assert client is FakeClient.made[0] and client.target is cluster
        assert client.entered and not client.exited and not cluster.closed
    assert client.exited and cluster.closed
    assert cluster.kwargs == {
        "n_workers": 3,
        "threads_per_worker": 1,
        "processes": True,
        "host": "127.0.0.1",
        "dashboard_address": None,
        "scheduler_kwargs": {"dashboard_address": "127.0.0.1:0"},
        "silence_logs": logging.ERROR,
    }
    assert engines.LOOPBACK == "127.0.0.1"


def test_a_scheduler_is_asked_within_the_connect_timeout(fake_distributed: Any) -> None:
    with engines.dask_client("tcp://10.0.0.1:8786", 3) as client:
        assert (client.target, client.timeout) == ("tcp://10.0.0.1:8786", engines.CONNECT_TIMEOUT)
        assert client.entered and not client.exited
    assert client.exited and FakeCluster.made == []
    assert engines.CONNECT_TIMEOUT == 10.0
    for address in ("refuse-os", "refuse-value", "refuse-type"):
        with pytest.raises(engines.EngineUnavailable) as exc, engines.dask_client(address, 1):
            pass
        assert str(exc.value) == (
            f"--scheduler {address!r}: no Dask scheduler answered within 10.0 s "
            "(CONNECT_TIMEOUT): no answer"
        )


def test_the_workers_of_a_cluster_are_counted_at_least_one(fake_distributed: Any) -> None:
    client = FakeClient("tcp://x")
    assert engines.dask_workers(client) == 1
    client.workers = {"a": {}, "b": {}, "c": {}}
    assert engines.dask_workers(client) == 3
    client.workers = None  # type: ignore[assignment]
    assert engines.dask_workers(client) == 1


def test_each_batch_is_one_impure_task_with_its_kernel_released_when_told(
    fake_distributed: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(KERNEL_ENV, "cuda")
    chunks = real_jobs()
    client = FakeClient("tcp://x")
    told: list[list[engines.Finished]] = []
    engines.run_dask(tuple(tuple(c) for c in chunks), True, told.append, client, "numpy")
    assert client.submitted == [
        (engines.run_batch, c, True, "numpy", {"pure": False}) for c in chunks
    ]
    assert all(type(s[1]) is list for s in client.submitted)
    assert [[f.hash for f in b] for b in told] == [[h for h, _ in c] for c in chunks]
    assert all(f.rows is not None for b in told for f in b)
    assert all(f.released for f in client.futures)
    assert client.cancelled == [client.futures]
    # a failed task: raised, every task cancelled, the ones before it told
    bad: list[engines.Job] = [("h", {"not": "a scenario"})]
    client = FakeClient("tcp://x")
    told = []
    with pytest.raises(ValueError):
        engines.run_dask([chunks[0], bad, chunks[1]], False, told.append, client, "numpy")
    assert len(told) == 1 and told[0][0].rows is None
    assert client.cancelled == [client.futures] and len(client.futures) == 3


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
