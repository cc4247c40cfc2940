"""The server's sweeps: a sweep document in (``POST /api/sweeps``), its folder under the
server's sweeps folder out, run on the local engine in a child process while the server
goes on running live trials.

What flows through it: a validated :class:`~server.sweep.Sweep` and its document, to
:meth:`SweepJobs.start`, which makes ``SWEEPS/<id>/`` (``request.json``: the document as
posted and when), then starts one child process (``spawn``, niced) that runs
:func:`server.sweep.run_sweep` into that folder and reports its progress back through a
queue; a thread of the server reads the queue into the job's :class:`Status`. The child
writes what ``hrn sweep`` writes (``results.csv``, ``sweep.json``, ``cache/``), or
``error.txt`` when it fails. A folder is the whole record: after a restart each is listed
again, ``done`` when it has ``sweep.json``, else ``failed`` (with its error, or
"interrupted" when the server stopped first).

The limits, each named in its error: SWEEP_WORKERS worker processes for a sweep (the server
runs live trials: keep it low), MAX_RUNNING_SWEEPS (one at a time: a second is a Conflict),
MAX_SWEEP_RUNS runs in one sweep.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import queue
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from server.errors import Conflict, NotFound
from server.problems import Problem

if TYPE_CHECKING:
    from multiprocessing.process import BaseProcess

    from server.sweep import Sweep

#: Worker processes one sweep runs on (the local engine's ``workers``).
SWEEP_WORKERS = 1
#: Sweeps running at once; another is refused (409) until it ends.
MAX_RUNNING_SWEEPS = 1
#: Runs in one sweep posted to the server (``hrn sweep`` takes up to server.sweep's
#: SWEEP_LIMIT; a bigger one belongs on a workstation or a cluster).
MAX_SWEEP_RUNS = 5000
#: How much lower the child's CPU priority is than the server's (``os.nice``): a live
#: trial's ticks come first.
SWEEP_NICENESS = 10
#: A sweep's id: 12 hex digits (the folder's name; nothing else is a sweep).
ID_HEX = 12
#: The files of a sweep's folder the server adds to hrn sweep's.
REQUEST = "request.json"
ERROR = "error.txt"
#: Seconds a stopping child is given before it is killed.
STOP_GRACE = 5.0
#: Seconds the reader waits once more for a child found ended, for a report it sent last.
LAST_REPORT = 0.5
#: The error of a sweep whose server stopped while it ran (and of a folder left so).
INTERRUPTED = "interrupted: the server stopped before the sweep finished"

State = Literal["running", "done", "failed"]
#: A child process' function: (document, base, out, workers, reports).
Child = Callable[[Mapping[str, Any], str, str, int, "multiprocessing.Queue[tuple[str, Any]]"], None]


@dataclass
class Status:
    """A sweep as ``GET /api/sweeps/{id}`` answers: its progress (``done`` of ``total``
    runs, ``cached`` of them found in its cache, ``rate`` runs per second, ``eta`` seconds
    left or None) and, once failed, its ``error``."""

    id: str
    state: State
    total: int
    scenario: str
    keys: list[str]
    created: str
    done: int = 0
    cached: int = 0
    rate: float = 0.0
    eta: float | None = None
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "state": self.state,
            "done": self.done,
            "total": self.total,
            "cached": self.cached,
            "rate": self.rate,
            "eta": self.eta,
            "error": self.error,
            "scenario": self.scenario,
            "keys": list(self.keys),
            "created": self.created,
        }


def is_id(text: str) -> bool:
    return len(text) == ID_HEX and all(c in "0123456789abcdef" for c in text)


def check_size(sweep: Sweep) -> None:
    """A SweepError (422) naming MAX_SWEEP_RUNS when ``sweep`` has more runs."""
    from server.sweep import SweepError

    if len(sweep) > MAX_SWEEP_RUNS:
        raise SweepError(
            "sweep",
            [
                Problem(
                    "runs",
                    len(sweep),
                    f"a sweep on the server has at most {MAX_SWEEP_RUNS} runs "
                    "(MAX_SWEEP_RUNS); run a bigger one with hrn sweep",
                )
            ],
        )


class SweepJobs:
    """The sweeps of one server, in ``folder`` (one sub-folder each)."""

    def __init__(
        self, folder: Path, workers: int = SWEEP_WORKERS, target: Child | None = None
    ) -> None:
        self.folder = Path(folder)
        self.workers = workers
        #: What the child process runs (a module-level function, for ``spawn``).
        self.target: Child = target or run_child
        self._lock = threading.Lock()
        self._live: dict[str, Status] = {}
        self._children: dict[str, BaseProcess] = {}
        self._readers: dict[str, threading.Thread] = {}
        self._stopping = False

    # -- what is there ---------------------------------------------------------------------

    def running(self) -> list[str]:
        with self._lock:
            return [i for i, s in self._live.items() if s.state == "running"]

    def refuse_if_busy(self) -> None:
        """A Conflict naming MAX_RUNNING_SWEEPS when that many sweeps run."""
        with self._lock:
            self._refuse_if_busy()

    def _refuse_if_busy(self) -> None:
        busy = [i for i, s in self._live.items() if s.state == "running"]
        if len(busy) >= MAX_RUNNING_SWEEPS:
            raise Conflict(
                f"sweep {busy[0]} is running: the server runs {MAX_RUNNING_SWEEPS} sweep "
                "at a time (MAX_RUNNING_SWEEPS); wait until it is done"
            )

    def status(self, sweep_id: str) -> Status:
        """The sweep's status: live while it runs, else from its folder."""
        with self._lock:
            live = self._live.get(sweep_id)
            if live is not None:
                return Status(**vars(live))
        path = self.path(sweep_id)
        return self._from_folder(sweep_id, path)

    def path(self, sweep_id: str) -> Path:
        """The sweep's folder; NotFound when there is no such sweep."""
        path = self.folder / sweep_id
        if not is_id(sweep_id) or not (path / REQUEST).is_file():
            raise NotFound(f"no sweep {sweep_id!r}")
        return path

    def all(self) -> list[Status]:
        """Every sweep, the newest first."""
        found = []
        if self.folder.is_dir():
            for p in self.folder.iterdir():
                if is_id(p.name) and (p / REQUEST).is_file():
                    found.append(self.status(p.name))
        return sorted(found, key=lambda s: (s.created, s.id), reverse=True)

    def _from_folder(self, sweep_id: str, path: Path) -> Status:
        request = json.loads((path / REQUEST).read_text())
        total = int(request["runs"])
        base = Status(
            sweep_id,
            "failed",
            total,
            request["sweep"]["scenario"],
            request["keys"],
            request["created"],
        )
        if (path / "sweep.json").is_file():
            meta = json.loads((path / "sweep.json").read_text())
            base.state, base.done, base.cached = "done", total, int(meta.get("cached", 0))
            base.rate, base.eta = float(meta.get("runs_per_second", 0.0)), 0.0
        elif (path / ERROR).is_file():
            base.error = (path / ERROR).read_text().strip()
        else:
            base.error = INTERRUPTED
        return base

    # -- running one -----------------------------------------------------------------------

    def start(self, sweep: Sweep, base: Path) -> Status:
        """Start ``sweep`` (its scenario found in ``base``) in a child process; Conflict
        naming MAX_RUNNING_SWEEPS while another runs."""
        check_size(sweep)
        with self._lock:
            self._refuse_if_busy()
            sweep_id = secrets.token_hex(ID_HEX // 2)
            path = self.folder / sweep_id
            path.mkdir(parents=True)
            created = datetime.now(UTC).isoformat(timespec="seconds")
            request = {
                "sweep": sweep.document,
                "keys": sweep.keys,
                "runs": len(sweep),
                "created": created,
                "workers": self.workers,
            }
            (path / REQUEST).write_text(json.dumps(request, indent=2) + "\n")
            status = Status(
                sweep_id, "running", len(sweep), sweep.document["scenario"], sweep.keys, created
            )
            self._live[sweep_id] = status
            ctx = multiprocessing.get_context("spawn")
            reports: multiprocessing.Queue[tuple[str, Any]] = ctx.Queue()
            child = ctx.Process(
                target=self.target,
                args=(sweep.document, str(base), str(path), self.workers, reports),
                name=f"hrn-sweep-{sweep_id}",
                daemon=False,
            )
            child.start()
            self._children[sweep_id] = child
            reader = threading.Thread(
                target=self._read, args=(sweep_id, child, reports), daemon=True
            )
            self._readers[sweep_id] = reader
            reader.start()
            return Status(**vars(status))

    def _read(
        self, sweep_id: str, child: BaseProcess, reports: multiprocessing.Queue[tuple[str, Any]]
    ) -> None:
        """The child's reports into the sweep's status, until it ends."""
        path = self.folder / sweep_id
        while True:
            try:
                kind, body = reports.get(timeout=0.5)
            except queue.Empty:
                if child.is_alive():
                    continue
                try:  # its last report may have come between the wait and the check
                    kind, body = reports.get(timeout=LAST_REPORT)
                except queue.Empty:
                    kind = "failed"
                    with self._lock:
                        stopped = self._stopping
                    body = (
                        INTERRUPTED
                        if stopped
                        else f"the sweep's process ended with exit code {child.exitcode}"
                    )
            with self._lock:
                status = self._live[sweep_id]
                if kind == "progress":
                    status.done, status.cached, status.rate = body
                    left = status.total - status.done
                    status.eta = left / status.rate if status.rate > 0 else None
                    continue
                if kind == "done":
                    status.state, status.done, status.eta = "done", status.total, 0.0
                else:
                    status.state, status.error = "failed", str(body)
                    if not (path / ERROR).exists():
                        (path / ERROR).write_text(str(body) + "\n")
            break
        child.join(STOP_GRACE)
        reports.close()
        with self._lock:
            self._children.pop(sweep_id, None)
            self._live.pop(sweep_id, None)
            self._readers.pop(sweep_id, None)

    def wait(self, sweep_id: str, timeout: float) -> Status:
        """The sweep's status once it is no longer running (or after ``timeout`` s)."""
        with self._lock:
            reader = self._readers.get(sweep_id)
        if reader is not None:
            reader.join(timeout)
        return self.status(sweep_id)

    def close(self) -> None:
        """Stop every running sweep (the server is stopping): terminate, then kill."""
        with self._lock:
            self._stopping = True
            children = dict(self._children)
        for child in children.values():
            child.terminate()
        end = time.monotonic() + STOP_GRACE
        for child in children.values():
            child.join(max(0.0, end - time.monotonic()))
            if child.is_alive():
                child.kill()
                child.join()
        with self._lock:
            readers = list(self._readers.values())
        for reader in readers:
            reader.join(STOP_GRACE)


def run_child(
    document: Mapping[str, Any],
    base: str,
    out: str,
    workers: int,
    reports: multiprocessing.Queue[tuple[str, Any]],
) -> None:
    """The child process: run the sweep into ``out``, reporting progress, then done or the
    error (also written to ``error.txt``)."""
    from server.sweep import run_sweep, sweep_of

    os.nice(SWEEP_NICENESS)

    def progress(p: Any) -> None:
        reports.put(("progress", (p.done, p.cached, p.rate)))

    try:
        sweep = sweep_of(document, "sweep", Path(base))
        run_sweep(sweep, Path(out), engine="local", workers=workers, progress=progress)
    except Exception as exc:  # every failure is the sweep's, reported, never the server's
        message = f"{type(exc).__name__}: {exc}"
        Path(out, ERROR).write_text(message + "\n")
        reports.put(("failed", message))
        return
    reports.put(("done", None))
