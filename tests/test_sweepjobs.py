"""The server's sweeps in this process (server/sweepjobs.py): the child process and its queue
replaced by a thread and a queue.Queue, so that what ``SweepJobs`` asks of them (a spawned,
non-daemon process named for the sweep, the reports read into the status, the end of each
kind, the stop) is checked in milliseconds; a folder's status read back; ``run_child``
with the sweep run replaced. test_api_sweeps runs real child processes behind the API."""

from __future__ import annotations

import json
import os
import queue
import threading
from collections.abc import Callable, Iterator, Mapping
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import pytest

from server import sweepjobs
from server.errors import Conflict, NotFound
from server.sweep import Progress, SweepError, sweep_of
from server.sweepjobs import INTERRUPTED, MAX_RUNNING_SWEEPS, MAX_SWEEP_RUNS, Status, SweepJobs

ROOT = Path(__file__).resolve().parents[1]
#: Seconds a test waits for a reader thread at most.
WAIT = 30.0


def small() -> Any:
    return sweep_of(
        {
            "scenario": "paper-delay",
            "fixed": {"sim.plant": "kinematic", "sim.duration": 1},
            "grid": {"graph.a": [1.0, 2.0], "channel.delay": [0.1, 0.2, 0.3]},
        },
        "t",
        ROOT,
    )


class FakeQueue:
    """A multiprocessing.Queue: a queue.Queue that answers Empty at once (a reader's
    0.5 s poll would make every test wait), and remembers being closed."""

    def __init__(self) -> None:
        self.items: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.timeouts: list[float] = []
        self.closed = False

    def put(self, item: tuple[str, Any]) -> None:
        self.items.put(item)

    def get(self, timeout: float) -> tuple[str, Any]:
        self.timeouts.append(timeout)
        return self.items.get(timeout=0.01)

    def close(self) -> None:
        self.closed = True


class FakeProcess:
    """A child process as a thread running ``target(*args)``; its exit code 0, or the
    code of a SystemExit it raised. ``stubborn``: terminate() does not end it."""

    def __init__(self, target: Callable[..., None], args: tuple[Any, ...], **kwargs: Any) -> None:
        self.target, self.args, self.kwargs = target, args, kwargs
        self.exitcode: int | None = None
        self.calls: list[str] = []
        self.joins: list[float | None] = []
        self.main_joins: list[float | None] = []
        self.stop = threading.Event()
        self.stubborn = False
        #: join() waits for it: a test may look at the live status the reader set at the
        #: end, before the reader drops it.
        self.hold = threading.Event()
        self.hold.set()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.target(*self.args)
            self.exitcode = 0
        except SystemExit as exc:
            self.exitcode = int(exc.code or 0)

    def start(self) -> None:
        self.calls.append("start")
        self._thread.start()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> None:
        main = threading.current_thread() is threading.main_thread()
        self.joins.append(timeout)
        self.main_joins += [timeout] if main else []
        if not main:  # the reader's join
            assert self.hold.wait(WAIT)
        self._thread.join(WAIT if timeout is None else min(timeout, 1.0))

    def terminate(self) -> None:
        self.calls.append("terminate")
        if not self.stubborn:
            self.stop.set()

    def kill(self) -> None:
        self.calls.append("kill")
        self.stop.set()


class FakeContext:
    def __init__(self) -> None:
        self.names: list[str] = []
        self.processes: list[FakeProcess] = []
        self.queues: list[FakeQueue] = []

    def get_context(self, name: str) -> FakeContext:
        self.names.append(name)
        return self

    def Queue(self) -> FakeQueue:
        q = FakeQueue()
        self.queues.append(q)
        return q

    def Process(self, **kwargs: Any) -> FakeProcess:
        p = FakeProcess(**kwargs)
        self.processes.append(p)
        return p


@pytest.fixture
def ctx(monkeypatch: pytest.MonkeyPatch) -> FakeContext:
    fake = FakeContext()
    monkeypatch.setattr(sweepjobs, "multiprocessing", fake)
    return fake


def flush(q: FakeQueue) -> None:
    """Wait until the reader took every report: a real child's queue is flushed into its
    pipe before the child exits."""
    while not q.items.empty():
        threading.Event().wait(0.001)


def scripted(*reports: tuple[str, Any], code: int = 0) -> Any:
    """A child that sends ``reports`` once its process' ``go`` is set, then exits with
    ``code`` (without reports when ``code`` is not 0)."""
    go = threading.Event()

    def child(document: Mapping[str, Any], base: str, out: str, workers: int, q: Any) -> None:
        assert go.wait(WAIT)
        for r in reports:
            q.put(r)
        flush(q)
        if code:
            raise SystemExit(code)

    child.go = go  # type: ignore[attr-defined]
    return child


@pytest.fixture
def jobs(tmp_path: Path) -> Iterator[SweepJobs]:
    j = SweepJobs(tmp_path / "sweeps", workers=3)
    yield j
    j.close()


def until(check: Callable[[], bool]) -> None:
    for _ in range(int(WAIT / 0.005)):
        if check():
            return
        threading.Event().wait(0.005)
    raise AssertionError("not within WAIT")


def test_a_status_as_json_has_every_field_and_its_own_keys() -> None:
    keys = ["graph.a"]
    s = Status("0123456789ab", "running", 6, "fast", keys, "2026-01-01T00:00:00+00:00")
    d = s.as_dict()
    assert d == {
        "id": "0123456789ab",
        "state": "running",
        "done": 0,
        "total": 6,
        "cached": 0,
        "rate": 0.0,
        "eta": None,
        "error": None,
        "scenario": "fast",
        "keys": ["graph.a"],
        "created": "2026-01-01T00:00:00+00:00",
    }
    assert list(d) == list(s.as_dict())
    assert d["keys"] is not keys


def test_an_id_is_twelve_lowercase_hex_digits() -> None:
    assert sweepjobs.ID_HEX == 12
    assert sweepjobs.is_id("0123456789ab") and sweepjobs.is_id("cdefcdefcdef")
    for bad in ("0123456789a", "0123456789abc", "0123456789AB", "0123456789ag", "", "X" * 12):
        assert not sweepjobs.is_id(bad)


def test_a_sweep_of_more_than_max_sweep_runs_is_refused_naming_it() -> None:
    class Big:
        def __init__(self, n: int) -> None:
            self.n = n

        def __len__(self) -> int:
            return self.n

    assert MAX_SWEEP_RUNS == 5000
    sweepjobs.check_size(Big(MAX_SWEEP_RUNS))  # type: ignore[arg-type]
    with pytest.raises(SweepError) as exc:
        sweepjobs.check_size(Big(MAX_SWEEP_RUNS + 1))  # type: ignore[arg-type]
    assert exc.value.source == "sweep"
    assert [(p.field, p.value, p.message) for p in exc.value.problems] == [
        (
            "runs",
            5001,
            "a sweep on the server has at most 5000 runs (MAX_SWEEP_RUNS); "
            "run a bigger one with hrn sweep",
        )
    ]


def test_a_start_spawns_one_named_child_and_writes_the_request(
    ctx: FakeContext, jobs: SweepJobs, tmp_path: Path
) -> None:
    child = scripted(("done", None))
    go = child.go
    jobs.target = child
    sweep = small()
    started = jobs.start(sweep, tmp_path / "base")
    sid = started.id
    assert sweepjobs.is_id(sid)
    assert ctx.names == ["spawn"]
    (process,) = ctx.processes
    (q,) = ctx.queues
    folder = tmp_path / "sweeps" / sid
    assert process.target is child and process.calls == ["start"]
    assert process.args == (sweep.document, str(tmp_path / "base"), str(folder), 3, q)
    assert process.kwargs == {"name": f"hrn-sweep-{sid}", "daemon": False}
    request = json.loads((folder / sweepjobs.REQUEST).read_text())
    assert request == {
        "sweep": sweep.document,
        "keys": ["graph.a", "channel.delay"],
        "runs": 6,
        "created": started.created,
        "workers": 3,
    }
    assert (folder / sweepjobs.REQUEST).read_text() == json.dumps(request, indent=2) + "\n"
    when = datetime.fromisoformat(started.created)  # in UTC, to the second
    assert when.utcoffset() == timedelta(0) and when.microsecond == 0
    assert (started.state, started.total, started.scenario) == ("running", 6, "paper-delay")
    assert (started.keys, started.done, started.eta) == (["graph.a", "channel.delay"], 0, None)
    # the caller's copy, not the live status
    started.done = 5
    assert jobs.status(sid).done == 0 and jobs.running() == [sid]
    with pytest.raises(Conflict) as exc:
        jobs.start(sweep, tmp_path)
    assert str(exc.value) == (
        f"sweep {sid} is running: the server runs {MAX_RUNNING_SWEEPS} sweep at a time "
        "(MAX_RUNNING_SWEEPS); wait until it is done"
    )
    with pytest.raises(Conflict):
        jobs.refuse_if_busy()
    assert len(ctx.processes) == 1 and len(list((tmp_path / "sweeps").iterdir())) == 1
    process.hold.clear()
    go.set()
    until(lambda: jobs.status(sid).state != "running")
    done = jobs.status(sid)  # live, the reader held in the child's join
    assert (done.state, done.done, done.eta, done.error) == ("done", 6, 0.0, None)
    assert jobs.running() == [] and not q.closed
    process.hold.set()
    jobs.wait(sid, WAIT)
    assert q.closed
    # dropped: read from its folder now (the fake child wrote no sweep.json)
    assert jobs.status(sid).error == INTERRUPTED
    assert process.joins[0] == sweepjobs.STOP_GRACE == 5.0
    jobs.refuse_if_busy()  # the slot is free


def test_progress_reports_set_the_counts_and_the_eta(ctx: FakeContext, jobs: SweepJobs) -> None:
    go = threading.Event()
    told = threading.Event()

    def child(document: Any, base: str, out: str, workers: int, q: Any) -> None:
        q.put(("progress", (2, 1, 0.0)))
        q.put(("progress", (4, 1, 0.5)))
        told.set()
        assert go.wait(WAIT)
        q.put(("failed", "ValueError: boom"))
        flush(q)

    jobs.target = child
    sid = jobs.start(small(), ROOT).id
    ctx.processes[0].hold.clear()
    assert told.wait(WAIT)
    # both progress reports read: done 4 of 6 at 0.5 runs/s, 4 s left
    until(lambda: jobs.status(sid).done == 4)
    s = jobs.status(sid)
    assert (s.state, s.done, s.cached, s.rate, s.eta) == ("running", 4, 1, 0.5, 4.0)
    go.set()
    until(lambda: jobs.status(sid).state != "running")
    end = jobs.status(sid)
    assert (end.state, end.error, end.done, end.eta) == ("failed", "ValueError: boom", 4, 4.0)
    ctx.processes[0].hold.set()
    jobs.wait(sid, WAIT)
    assert ctx.queues[0].timeouts[0] == 0.5
    # Ended: the server lets go of its child and its reader (close has nothing to stop).
    assert jobs._children == {} and jobs._readers == {}


def test_a_rate_of_zero_has_no_eta(ctx: FakeContext, jobs: SweepJobs) -> None:
    go = threading.Event()
    read = threading.Event()

    def child(document: Any, base: str, out: str, workers: int, q: Any) -> None:
        q.put(("progress", (3, 3, 0.0)))
        read.set()
        assert go.wait(WAIT)
        q.put(("done", None))
        flush(q)

    jobs.target = child
    sid = jobs.start(small(), ROOT).id
    assert read.wait(WAIT)
    until(lambda: jobs.status(sid).done == 3)
    s = jobs.status(sid)
    assert (s.done, s.cached, s.rate, s.eta) == (3, 3, 0.0, None)
    go.set()
    jobs.wait(sid, WAIT)
    assert jobs.running() == []


def test_a_failure_is_written_to_error_txt_unless_the_child_wrote_it(
    ctx: FakeContext, jobs: SweepJobs, tmp_path: Path
) -> None:
    child = scripted(("failed", "RuntimeError: lost"))
    jobs.target = child
    sid = jobs.start(small(), ROOT).id
    child.go.set()
    s = jobs.wait(sid, WAIT)
    assert (s.state, s.error) == ("failed", "RuntimeError: lost")
    error = tmp_path / "sweeps" / sid / sweepjobs.ERROR
    assert error.read_text() == "RuntimeError: lost\n"
    assert jobs.status(sid).error == "RuntimeError: lost"  # now from the folder
    # a child that wrote its own error.txt keeps it
    child = scripted(("failed", "short"))
    jobs.target = child
    sid = jobs.start(small(), ROOT).id
    (tmp_path / "sweeps" / sid / sweepjobs.ERROR).write_text("the child's own words\n")
    child.go.set()
    assert jobs.wait(sid, WAIT).error == "the child's own words"
    assert (tmp_path / "sweeps" / sid / sweepjobs.ERROR).read_text() == "the child's own words\n"


class RacedQueue(FakeQueue):
    """The reader's poll times out just before the child's last report lands and the child
    exits: the first ``get`` waits for both, then answers Empty."""

    def __init__(self, ctx: FakeContext) -> None:
        super().__init__()
        self.ctx, self.raced = ctx, False

    def get(self, timeout: float) -> tuple[str, Any]:
        if not self.raced:
            self.raced = True
            until(lambda: not self.items.empty())
            process = self.ctx.processes[0]
            process._thread.join(WAIT)
            process.hold.clear()  # the test reads the live status before the reader ends
            raise queue.Empty
        return super().get(timeout)


def test_a_report_that_lands_as_the_child_ends_is_read_not_taken_for_a_failure(
    ctx: FakeContext, jobs: SweepJobs, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    raced = RacedQueue(ctx)
    monkeypatch.setattr(ctx, "Queue", lambda: raced)

    def child(document: Mapping[str, Any], base: str, out: str, workers: int, q: Any) -> None:
        q.put(("done", None))  # and exits at once, before the reader takes it

    jobs.target = child
    sid = jobs.start(small(), ROOT).id
    until(lambda: jobs.status(sid).state != "running")
    s = jobs.status(sid)
    ctx.processes[0].hold.set()
    jobs.wait(sid, WAIT)
    assert (s.state, s.error) == ("done", None)
    assert raced.timeouts == [sweepjobs.LAST_REPORT]
    assert not (tmp_path / "sweeps" / sid / sweepjobs.ERROR).exists()


def test_a_child_that_ends_without_a_word_failed_with_its_exit_code(
    ctx: FakeContext, jobs: SweepJobs, tmp_path: Path
) -> None:
    child = scripted(code=3)
    jobs.target = child
    sid = jobs.start(small(), ROOT).id
    child.go.set()
    s = jobs.wait(sid, WAIT)
    assert (s.state, s.error) == ("failed", "the sweep's process ended with exit code 3")
    assert (tmp_path / "sweeps" / sid / sweepjobs.ERROR).read_text() == (
        "the sweep's process ended with exit code 3\n"
    )
    assert jobs.running() == []


def test_close_terminates_then_kills_and_the_sweep_is_interrupted(
    ctx: FakeContext, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sweepjobs, "STOP_GRACE", 0.2)

    def child(document: Any, base: str, out: str, workers: int, q: Any) -> None:
        process = next(p for p in ctx.processes if p.args[2] == out)
        assert process.stop.wait(WAIT)

    jobs = SweepJobs(tmp_path / "sweeps", target=child)
    sid = jobs.start(small(), ROOT).id
    (process,) = ctx.processes
    process.stubborn = True
    jobs.close()
    assert process.calls == ["start", "terminate", "kill"]
    assert not process.is_alive()
    # what is left of the grace once every child was told, then until it is gone
    (grace, after_kill) = process.main_joins
    assert grace is not None and 0.0 <= grace <= 0.2 and after_kill is None
    s = jobs.status(sid)
    assert (s.state, s.error) == ("failed", INTERRUPTED)
    assert (tmp_path / "sweeps" / sid / sweepjobs.ERROR).read_text() == INTERRUPTED + "\n"
    assert INTERRUPTED == "interrupted: the server stopped before the sweep finished"
    # one that ends when terminated is not killed
    jobs = SweepJobs(tmp_path / "sweeps", target=child)
    jobs.start(small(), ROOT)
    jobs.close()
    assert ctx.processes[1].calls == ["start", "terminate"]


def test_close_waits_for_a_reader_its_grace_only_and_wait_its_timeout(
    ctx: FakeContext, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sweepjobs, "STOP_GRACE", 0.2)
    child = scripted(("done", None))
    jobs = SweepJobs(tmp_path / "sweeps", target=child)
    sid = jobs.start(small(), ROOT).id
    (process,) = ctx.processes
    process.hold.clear()  # the reader, once told, is held in its join of the child
    assert jobs.wait(sid, 0.05).state == "running"  # not done within the timeout
    child.go.set()
    until(lambda: jobs.status(sid).state == "done")
    jobs.close()  # returns with the reader still held
    (reader,) = [t for t in threading.enumerate() if t.name.endswith("(_read)")]
    assert reader.is_alive() and reader.daemon
    process.hold.set()
    reader.join(WAIT)
    assert jobs.running() == []


def write_folder(
    root: Path, sid: str, created: str, meta: dict[str, Any] | None = None, error: str = ""
) -> Path:
    folder = root / sid
    folder.mkdir(parents=True)
    request = {
        "sweep": {"scenario": "fast"},
        "keys": ["graph.a"],
        "runs": 7,
        "created": created,
        "workers": 1,
    }
    (folder / sweepjobs.REQUEST).write_text(json.dumps(request))
    if meta is not None:
        (folder / "sweep.json").write_text(json.dumps(meta))
    if error:
        (folder / sweepjobs.ERROR).write_text(error)
    return folder


def test_folders_are_read_back_newest_first(tmp_path: Path) -> None:
    root = tmp_path / "sweeps"
    assert SweepJobs(root).all() == []  # no folder yet
    write_folder(root, "aaaaaaaaaaaa", "2026-01-02", {"cached": 2, "runs_per_second": 1.5})
    write_folder(root, "bbbbbbbbbbbb", "2026-01-01", error="  ValueError: x\n\n")
    write_folder(root, "cccccccccccc", "2026-01-02", {})
    write_folder(root, "dddddddddddd", "2026-01-03")
    write_folder(root, "not-an-id", "2026-01-04")
    (root / "eeeeeeeeeeee").mkdir()  # no request.json
    jobs = SweepJobs(root)
    listed = jobs.all()
    assert [s.id for s in listed] == [
        "dddddddddddd",
        "cccccccccccc",
        "aaaaaaaaaaaa",
        "bbbbbbbbbbbb",
    ]
    by = {s.id: s for s in listed}
    a = by["aaaaaaaaaaaa"]
    assert (a.state, a.done, a.total, a.cached, a.rate, a.eta, a.error) == (
        "done",
        7,
        7,
        2,
        1.5,
        0.0,
        None,
    )
    assert (a.scenario, a.keys, a.created) == ("fast", ["graph.a"], "2026-01-02")
    c = by["cccccccccccc"]
    assert (c.state, c.cached, c.rate, c.eta) == ("done", 0, 0.0, 0.0)
    assert type(c.rate) is float and type(c.cached) is int
    b = by["bbbbbbbbbbbb"]
    assert (b.state, b.error, b.done, b.eta) == ("failed", "ValueError: x", 0, None)
    assert by["dddddddddddd"].error == INTERRUPTED and by["dddddddddddd"].state == "failed"
    assert jobs.status("aaaaaaaaaaaa") == a
    assert jobs.path("aaaaaaaaaaaa") == root / "aaaaaaaaaaaa"
    for bad in ("not-an-id", "eeeeeeeeeeee", "ffffffffffff"):
        with pytest.raises(NotFound) as exc:
            jobs.status(bad)
        assert str(exc.value) == f"no sweep {bad!r}"


def test_the_child_runs_the_sweep_niced_on_the_local_engine_and_reports(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    niced: list[int] = []
    monkeypatch.setattr(os, "nice", niced.append)
    asked: list[dict[str, Any]] = []

    def run_sweep(sweep: Any, out: Path, **kwargs: Any) -> dict[str, Any]:
        asked.append({"sweep": sweep, "out": out, **kwargs})
        kwargs["progress"](Progress(2, 6, 1, 0.5, 4.0))
        return {}

    monkeypatch.setattr("server.sweep.run_sweep", run_sweep)
    q = FakeQueue()
    document = small().document
    sweepjobs.run_child(document, str(ROOT), str(tmp_path), 2, q)  # type: ignore[arg-type]
    assert niced == [sweepjobs.SWEEP_NICENESS] and sweepjobs.SWEEP_NICENESS == 10
    (call,) = asked
    assert call["sweep"].document == document and call["out"] == tmp_path
    assert (call["engine"], call["workers"]) == ("local", 2)
    assert [q.items.get_nowait() for _ in range(2)] == [("progress", (2, 1, 4.0)), ("done", None)]
    assert not (tmp_path / sweepjobs.ERROR).exists()


def test_a_failing_child_writes_and_reports_its_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(os, "nice", lambda n: None)
    q = FakeQueue()
    bad = {**small().document, "grid": {"graph.nope": [1]}}
    sweepjobs.run_child(bad, str(ROOT), str(tmp_path), 1, q)  # type: ignore[arg-type]
    kind, message = q.items.get_nowait()
    assert kind == "failed" and message.startswith("SweepError: sweep: ")
    assert "graph.nope" in message
    assert (tmp_path / sweepjobs.ERROR).read_text() == message + "\n"
    assert q.items.empty()

    def broken(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr("server.sweep.run_sweep", broken)
    sweepjobs.run_child(small().document, str(ROOT), str(tmp_path), 1, q)  # type: ignore[arg-type]
    assert q.items.get_nowait() == ("failed", "RuntimeError: disk full")
    assert (tmp_path / sweepjobs.ERROR).read_text() == "RuntimeError: disk full\n"
