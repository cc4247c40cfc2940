"""The load and fault suite, against real ``hrn serve`` subprocesses on loopback: the disk
filling up, SIGKILL during writes, a participant killed mid-trial (and the dead-man),
floods, reconnect storms and many observers.

Each test is bounded (a few seconds of trial time, a fixed number of clients) and stops by
itself; each prints its figure (ticks late, rows lost, ms) with ``-s``. No assertion is on a
time: the figures are printed, the assertions are on what was stored and answered.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
import pytest
from websockets.exceptions import ConnectionClosed

from tests.disks import small_disk
from tests.servers import FAST, TOKEN, Live, Process, process_server, recv, send

AUTH = {"Authorization": f"Bearer {TOKEN}"}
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
        with process_server(tmp_path, args=["--db", str(db)]) as (live, proc):
            # An earlier trial, finished and stored.
            earlier = live.create(operator="proportional", overrides={"sim.duration": 0.5})
            live.act(earlier["id"], "start")
            live.wait_state(earlier["id"], "finished")
            earlier_rows = stored_rows(live, earlier["id"])
            assert len(earlier_rows) == 50

            # A trial created before the disk fills up, and one running when it does.
            waiting = live.create(operator="proportional", overrides={"sim.duration": 0.3})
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
            r = live.http.post(f"/api/trials/{waiting['id']}/start")
            assert r.status_code == 507, r.text
            assert r.json()["detail"].startswith(f"cannot start trial {waiting['id']}: storage: ")
            assert live.trial(waiting["id"])["state"] == "created"
            print(f"disk full: 50 refused creates, server memory {grew / 2**20:+.1f} MiB")
            assert grew < 8 * 2**20  # each leaked trial held about 0.3 MiB and a fan-out

            # Still interrupted, well after the end (its state is not stored yet: the
            # server keeps showing it from memory), in the list too.
            time.sleep(0.6)
            assert live.trial(tid)["state"] == "interrupted"
            listed = {t["id"]: t["state"] for t in live.http.get("/api/trials").json()}
            assert listed[tid] == "interrupted" and listed[earlier["id"]] == "finished"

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
            assert count == 4  # earlier, waiting, interrupted, and one created after recovery
            live.act(waiting["id"], "start")
            assert live.wait_state(waiting["id"], "finished")["ticks"] == 30
            assert "writable again" in proc.output()

            # Full again, and a restart: the server starts read-only and says so.
            disk.fill()
        with process_server(tmp_path, args=["--db", str(db)]) as (live, proc):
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
        # A clean stop (the write-ahead log goes), then the disk fills up and the server
        # starts: no room even for the WAL index a reader needs, and still every read works.
        assert not Path(f"{db}-wal").exists()
        disk.fill()
        with process_server(tmp_path, args=["--db", str(db)]) as (live, proc):
            assert "READ-ONLY" in proc.output()
            assert np.array_equal(stored_rows(live, earlier["id"]), earlier_rows)
            assert len(stored_rows(live, tid)) == ran
            summary = live.http.get(f"/api/trials/{tid}/summary.json")
            assert summary.status_code == 200 and summary.json()["ticks"] == ran
            assert live.events(tid)[-1]["reason"] == status["reason"]
            r = live.http.post("/api/trials", json={"scenario": "fast"})
            assert r.status_code == 503 and "read-only" in r.json()["detail"], r.text
            disk.free()
            until(
                lambda: live.http.post("/api/trials", json={"scenario": "fast"}).status_code == 201,
                "the read-only server to write again",
            )


def test_a_create_that_meets_the_disk_filling_up_leaves_nothing_behind(tmp_path: Path) -> None:
    # The disk fills between the check and the write: the store fails during the create.
    from server.errors import StorageFull
    from server.recorder import Recorder
    from server.registry import Trials
    from server.scenario import Scenario

    with small_disk(tmp_path, "4m") as disk:
        recorder = Recorder(disk.path / "hrn.db")

        async def main() -> None:
            trials = Trials(recorder)
            try:
                disk.fill()
                assert recorder.failure is None  # it does not know yet
                with pytest.raises(StorageFull, match="cannot create a trial: storage: "):
                    await trials.create(Scenario.parse(FAST), "fast", {}, "p", None, None, False)
                assert trials.all_live() == []
                fanouts = [t for t in asyncio.all_tasks() if t.get_name() == "broadcast"]
                assert fanouts == []  # no 60 Hz broadcaster left running
                disk.free()
                await asyncio.to_thread(recorder.flush)
                assert recorder.failure is None
                assert recorder.trials() == []  # the failed create was dropped, not kept
                made = await trials.create(Scenario.parse(FAST), "fast", {}, "p", None, None, False)
                assert [t.id for t in recorder.trials()] == [made.id]
            finally:
                await trials.shutdown()

        try:
            asyncio.run(main())
        finally:
            recorder.close()
        print("\ncreate during the fill: 507, no live trial, no fan-out, no record")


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


# -- SIGKILL during writes -----------------------------------------------------------------


def test_sigkill_during_writes_repeated(tmp_path: Path) -> None:
    db = tmp_path / "hrn.db"
    kept: dict[str, int] = {}  # trial -> rows stored, as found after its kill
    proc = Process(tmp_path)
    try:
        for round_ in range(3):
            with httpx.Client(base_url=proc.base, headers=AUTH, timeout=30) as http:
                live = Live(proc.base, tmp_path, http)
                trials = [live.create(**LONG)["id"] for _ in range(2)]
                for tid in trials:
                    live.act(tid, "start")
                # Kill at a different moment of the batches each round.
                last, at = trials[-1], 0.6 + 0.13 * round_
                until(lambda: live.trial(last)["t"] > at, "ticks")  # noqa: B023
                seen = {tid: live.trial(tid)["ticks"] for tid in trials}
                proc.kill()
            proc.stop()
            check = sqlite3.connect(db)
            try:
                (ok,) = check.execute("PRAGMA integrity_check").fetchone()
            finally:
                check.close()
            assert ok == "ok"
            proc = Process(tmp_path)
            with httpx.Client(base_url=proc.base, headers=AUTH, timeout=30) as http:
                live = Live(proc.base, tmp_path, http)
                for tid, count in kept.items():  # earlier rounds' trials: as they were left
                    assert live.trial(tid)["state"] == "interrupted"
                    assert len(stored_rows(live, tid)) == count
                for tid in trials:
                    view = live.trial(tid)
                    rows = stored_rows(live, tid)
                    assert view["state"] == "interrupted" and view["ticks"] == len(rows)
                    assert np.allclose(rows[:, 0], np.arange(len(rows)) * 0.01)  # no hole
                    assert live.events(tid)[-1]["kind"] == "interrupted"
                    lost = seen[tid] - len(rows)
                    print(
                        f"\nSIGKILL {round_ + 1}: integrity {ok}; trial {tid}: {seen[tid]} "
                        f"ticks seen before the kill, {len(rows)} stored ({lost} rows lost "
                        "at most, the last batch)"
                    )
                    # At most the batch in flight and the writer's gathering: well under 1 s.
                    assert lost < 100
                    kept[tid] = len(rows)
    finally:
        proc.stop()


# -- a participant killed mid-trial, and the dead-man --------------------------------------


def test_a_participant_killed_mid_trial_and_the_dead_man(tmp_path: Path) -> None:
    with process_server(tmp_path) as (live, _):
        trial = live.create(participant="p", overrides={"sim.duration": 120.0})
        tid = trial["id"]
        op = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server",
                "operate",
                trial["participant_url"],
                "--operator",
                "proportional:gain=3",
                "--duration",
                "60",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            until(lambda: live.trial(tid)["participant_connected"], "the participant")
            live.act(tid, "start")
            until(lambda: live.trial(tid)["t"] > 1.0, "commands to flow")
            # Frozen first (its socket stays open): only the dead-man can zero u_h.
            op.send_signal(signal.SIGSTOP)
            stopped = time.monotonic()
            until(lambda: time.monotonic() - stopped > 0.6, "the dead-man", timeout=5)
            op.send_signal(signal.SIGKILL)
            op.wait(10)
            view = live.wait_state(tid, "paused")  # the scenario's on_disconnect: pause
            assert not view["participant_connected"]
        finally:
            if op.poll() is None:
                op.kill()
                op.wait(10)
        events = live.events(tid)
        assert [e["kind"] for e in events[-2:]] == ["disconnect", "pause"]
        assert events[-1]["by"] == "participant"
        commands = live.http.get(f"/api/trials/{tid}/commands").json()
        last = max(c["t"] for c in commands if c["status"] != "ignored")
        rows = stored_rows(live, tid)
        t, uh = rows[:, 0], rows[:, 3:5]
        assert np.abs(uh[t <= last]).max() > 0  # the participant did steer
        after = t > last
        zero = np.flatnonzero(after & ~np.any(uh != 0, axis=1))
        assert zero.size, "u_h never went to zero after the last command"
        first_zero = t[zero[0]]
        assert not np.any(uh[t >= first_zero]), "u_h came back without a command"
        ms = (first_zero - last) * 1000
        print(
            f"\ndead-man: u_h = 0 {ms:.0f} ms (trial time) after the last command "
            "(display.deadman: 250 ms by default); "
            f"trial paused on the kill, {len(rows)} rows stored"
        )
        live.act(tid, "stop")


# -- reconnect storms and many observers ---------------------------------------------------


def test_a_reconnect_storm(tmp_path: Path) -> None:
    with process_server(tmp_path) as (live, _):
        trial = live.create(participant="p", overrides={"sim.duration": 120.0})
        tid = trial["id"]
        with live.ws(trial) as p:
            recv(p, "hello")
            live.act(tid, "start")
            recv(p, "frame")
        storms = 40
        refused = 0
        for i in range(storms):
            with live.ws(trial) as p, live.ws(trial, role="observer") as o:
                assert recv(p, "hello")["role"] == "participant"
                recv(o, "hello")
                send(p, type="command", seq=i, vx=0.1, vy=0.0)
                if i % 10 == 0:
                    # The rule holds all along: one participant at a time.
                    with live.ws(trial) as second:
                        msg = recv(second, "error")
                        assert msg["code"] == "busy", msg
                        refused += 1
        view = until(
            lambda: (v := live.trial(tid))["clients"] == 0 and not v["participant_connected"] and v,
            "every client to be gone",
        )
        kinds = [e["kind"] for e in live.events(tid)]
        print(
            f"\nreconnect storm: {storms} participant + observer reconnects, {refused} second "
            f"participants refused; {view['clients']} clients left; "
            f"{view['timing']['overruns']} overruns, lateness p99 "
            f"{view['timing']['lateness_p99'] * 1000:.2f} ms"
        )
        assert kinds.count("rejoin") == storms and kinds.count("disconnect") == storms + 1
        assert view["state"] == "paused"  # the last disconnect paused it, as the rule says
        with live.ws(trial) as p:  # and the participant can still come back
            recv(p, "hello")
            live.wait_state(tid, "running")
        live.act(tid, "stop")


def test_many_observers(tmp_path: Path) -> None:
    with process_server(tmp_path) as (live, _):
        trial = live.create(participant="p", overrides={"sim.duration": 120.0})
        tid = trial["id"]
        observers = 50
        seconds = 3.0
        counts = [0] * observers
        stop = threading.Event()

        def watch(i: int) -> None:
            with live.ws(trial, role="observer") as o:
                while not stop.is_set():
                    try:
                        o.recv(timeout=1)
                    except TimeoutError:
                        continue
                    counts[i] += 1

        with live.ws(trial) as p, heartbeat(p):
            recv(p, "hello")
            live.act(tid, "start")
            alone = _frames(p, 1.0)
            threads = [threading.Thread(target=watch, args=(i,)) for i in range(observers)]
            for th in threads:
                th.start()
            until(lambda: live.trial(tid)["clients"] == observers + 1, "the observers")
            crowded = _frames(p, seconds)
            stop.set()
            for th in threads:
                th.join(10)
            view = live.trial(tid)
        print(
            f"\n{observers} observers: participant frames {alone:.0f}/s alone, "
            f"{crowded:.0f}/s among them (display rate 60/s); observers got "
            f"{min(counts)}..{max(counts)} frames each; {view['timing']['overruns']} overruns, "
            f"lateness p99 {view['timing']['lateness_p99'] * 1000:.2f} ms"
        )
        assert crowded > 0 and min(counts) > 0  # everyone was served all along
        live.act(tid, "stop")


@contextlib.contextmanager
def heartbeat(ws: Any, every: float = 0.25) -> Iterator[None]:
    """Ping from a thread while the test reads (a quiet participant counts as gone)."""
    stop = threading.Event()

    def beat() -> None:
        i = 0
        while not stop.wait(every):
            try:
                send(ws, type="ping", id=i)
            except ConnectionClosed:
                return
            i += 1

    th = threading.Thread(target=beat, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(5)


def _frames(ws: Any, seconds: float) -> float:
    """Frames a second that ``ws`` receives over ``seconds`` (answering none)."""
    end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < end:
        try:
            msg = orjson.loads(ws.recv(timeout=max(0.01, end - time.monotonic())))
        except TimeoutError:
            break
        n += msg["type"] == "frame"
    return n / seconds


# -- floods ---------------------------------------------------------------------------------


def test_a_participant_flood(tmp_path: Path) -> None:
    with process_server(tmp_path) as (live, _):
        trial = live.create(
            participant="p",
            overrides={"sim.duration": 120.0, "display.on_disconnect": "continue"},
        )
        tid = trial["id"]
        db = tmp_path / "hrn.db"
        with live.ws(trial) as p, live.ws(trial, role="observer") as o:
            recv(p, "hello")
            recv(o, "hello")
            live.act(tid, "start")
            recv(o, "frame")
            size0 = _db_bytes(db)
            sent, closed = 0, None
            got: list[float] = []
            seconds = 3.0
            t0 = time.monotonic()

            def observe() -> None:
                while time.monotonic() - t0 < seconds:
                    try:
                        msg = orjson.loads(o.recv(timeout=0.5))
                    except (TimeoutError, ConnectionClosed):
                        continue
                    if msg["type"] == "frame":
                        got.append(time.monotonic() - t0)

            watcher = threading.Thread(target=observe)
            watcher.start()
            while time.monotonic() - t0 < seconds:
                try:
                    for _ in range(200):
                        send(p, type="command", seq=sent, vx=0.1, vy=0.0)
                        sent += 1
                except ConnectionClosed as exc:
                    closed = exc.rcvd.code if exc.rcvd is not None else None
                    break
            watcher.join(10)
            live.http.post(f"/api/trials/{tid}/pause")  # flushes what was queued
            grown = _db_bytes(db) - size0
            view = live.trial(tid)
        timing = view["timing"]
        print(
            f"\nflood: {sent} commands in {seconds:.0f} s ({sent / seconds:.0f}/s), closed with "
            f"{closed}; database +{grown / 1e6:.2f} MB; observer frames "
            f"{len(got) / seconds:.0f}/s, in the last second {sum(g > seconds - 1 for g in got)}; "
            f"{timing['overruns']} overruns, lateness p99 {timing['lateness_p99'] * 1000:.2f} ms"
        )
        assert view["state"] == "paused"  # it was running until the pause above
        assert closed in (None, 1008)
        assert any(g > seconds - 1 for g in got)  # frames flowed to the end of the flood
        assert grown < 1_000_000


def _db_bytes(db: Path) -> int:
    return sum(os.path.getsize(f) for f in (db, Path(f"{db}-wal")) if os.path.exists(f))
