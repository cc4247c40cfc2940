"""The load and fault suite, against real ``hrn serve`` subprocesses on loopback: the disk
filling up, SIGKILL during writes, a participant killed mid-trial (and the dead-man),
floods, reconnect storms and many observers.

Each test is bounded (a few seconds of trial time, a fixed number of clients) and stops by
itself; each prints its figure (ticks late, rows lost, ms) with ``-s``. No assertion is on a
time: the figures are printed, the assertions are on what was stored and answered.
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tests.disks import small_disk
from tests.servers import Live, process_server, recv

#: A model-driven trial that runs until stopped (well past any test here).
LONG = {"operator": "proportional", "overrides": {"sim.duration": 120.0}}


def until(check: Callable[[], Any], what: str, timeout: float = 20.0) -> Any:
    """Poll ``check`` until it returns something true (a bound, not a timed assertion)."""
    end = time.monotonic() + timeout
    while True:
        got = check()
        if got:
            return got
        assert time.monotonic() < end, f"gave up waiting for {what}"
        time.sleep(0.05)


def stored_rows(live: Live, trial: str) -> np.ndarray:
    csv = live.http.get(f"/api/trials/{trial}/samples.csv")
    assert csv.status_code == 200, csv.text
    lines = csv.text.splitlines()[1:]
    return np.array([[float(v) for v in line.split(",")] for line in lines]).reshape(len(lines), -1)


# -- the disk filling up -------------------------------------------------------------------


def test_the_disk_filling_up(tmp_path: Path) -> None:
    with small_disk(tmp_path, "4m") as disk:
        db = disk.path / "hrn.db"
        with process_server(tmp_path, db=db) as (live, proc):
            # An earlier trial, finished and stored.
            earlier = live.create(operator="proportional", overrides={"sim.duration": 0.5})
            live.act(earlier["id"], "start")
            live.wait_state(earlier["id"], "finished")
            earlier_rows = stored_rows(live, earlier["id"])
            assert len(earlier_rows) == 50

            # A trial running when the disk fills up.
            trial = live.create(**LONG)
            tid = trial["id"]
            with live.ws(trial, role="observer") as obs:
                recv(obs, "hello")
                live.act(tid, "start")
                until(lambda: live.trial(tid)["t"] > 0.5, "the trial to run")
                disk.fill()
                filled = time.monotonic()
                status = recv(obs, "status", timeout=20)
                while status["state"] == "running":
                    status = recv(obs, "status", timeout=20)
            # The websocket says interrupted, and why.
            assert status["state"] == "interrupted", status
            assert status["reason"].startswith("storage: ") and str(db) in status["reason"]
            assert "database or disk is full" in status["reason"]
            view = live.wait_state(tid, "interrupted")
            ran = view["ticks"]
            print(f"\ndisk full: the trial was interrupted {time.monotonic() - filled:.2f} s after")
            # Its events say so too (from memory: the disk has no room for them yet).
            events = live.events(tid)
            assert events[-1]["kind"] == "interrupted"
            assert events[-1]["reason"] == status["reason"]
            assert all(e["kind"] != "finish" for e in events)
            # And the server's log.
            log = proc.output()
            assert f"trial {tid}" in log and "storage: " in log and "Traceback" not in log

            # Creates answer 507 with the reason and leave nothing behind.
            rss0 = _rss(proc.proc.pid)
            for _ in range(50):
                r = live.http.post("/api/trials", json={"scenario": "fast", **LONG})
                assert r.status_code == 507, r.text
                assert r.json()["detail"].startswith("cannot create a trial: storage: ")
            grew = _rss(proc.proc.pid) - rss0
            print(f"disk full: 50 refused creates, server memory {grew / 2**20:+.1f} MiB")
            assert grew < 8 * 2**20  # each leaked trial held about 0.3 MiB and a fan-out

            # The earlier trial stays readable, bit for bit.
            assert live.trial(earlier["id"])["state"] == "finished"
            assert np.array_equal(stored_rows(live, earlier["id"]), earlier_rows)
            summary = live.http.get(f"/api/trials/{earlier['id']}/summary.json")
            assert summary.status_code == 200 and summary.json()["ticks"] == 50

            # Space returns: what was kept in memory is stored, and the server writes again.
            disk.free()
            until(
                lambda: live.http.post("/api/trials", json={"scenario": "fast"}).status_code == 201,
                "creates to succeed again",
            )
            rows = _rows_when(live, tid, ran)
            lost = ran - len(rows)
            print(f"disk full: {ran} ticks run, {len(rows)} stored after recovery: {lost} lost")
            assert lost == 0 and np.allclose(rows[:, 0], np.arange(ran) * 0.01)  # no hole
            stored = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
            try:
                (state,) = stored.execute(
                    "SELECT state FROM trials WHERE id = ?", (tid,)
                ).fetchone()
                kinds = [
                    k
                    for (k,) in stored.execute(
                        "SELECT kind FROM events WHERE trial = ? ORDER BY id", (tid,)
                    )
                ]
                (count,) = stored.execute("SELECT count(*) FROM trials").fetchone()
            finally:
                stored.close()
            assert state == "interrupted" and kinds[-1] == "interrupted"
            assert count == 3  # earlier, interrupted, and the create after recovery: no other
            again = live.create(operator="proportional", overrides={"sim.duration": 0.3})
            live.act(again["id"], "start")
            assert live.wait_state(again["id"], "finished")["ticks"] == 30
            assert "writable again" in proc.output()

            # Full again, and a restart: the server starts read-only and says so.
            disk.fill()
        with process_server(tmp_path, db=db) as (live, proc):
            out = proc.output()
            assert "READ-ONLY" in out and "storage: " in out
            assert live.trial(earlier["id"])["state"] == "finished"
            assert live.trial(tid)["state"] == "interrupted"
            assert len(stored_rows(live, earlier["id"])) == 50
            r = live.http.post("/api/trials", json={"scenario": "fast"})
            assert r.status_code == 503 and "read-only" in r.json()["detail"], r.text
            disk.free()
            until(
                lambda: live.http.post("/api/trials", json={"scenario": "fast"}).status_code == 201,
                "the read-only server to write again",
            )


def _rows_when(live: Live, trial: str, count: int) -> np.ndarray:
    end = time.monotonic() + 20
    while True:
        rows = stored_rows(live, trial)
        if len(rows) >= count or time.monotonic() > end:
            return rows
        time.sleep(0.1)


def _rss(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for process {pid}")
