"""The fan-out process against a real server (uvicorn on 127.0.0.1, a free port): observers
get their frames through it, a status arrives, a ping is answered, and a fan-out process
killed with SIGKILL closes its observers with ``LOST_CLOSE`` while the trial and its
participant go on."""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import orjson
import pytest
from websockets.exceptions import ConnectionClosed

from server import fanoutproc
from server.fanout import LOST_CLOSE
from tests.servers import Live, recv, send, thread_server, write_fast

#: Longer than the fast scenario's 4 s: the trial outlives the test.
LONG = {"sim": {"duration": 30.0}}


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    write_fast(tmp_path / "shipped", "long", **LONG)
    with thread_server(tmp_path, fanout="process") as server:
        yield server


def _fanout_pids() -> list[int]:
    """This process's children running ``server.fanoutproc``."""
    pids: list[int] = []
    for task in os.listdir(f"/proc/{os.getpid()}/task"):
        with open(f"/proc/{os.getpid()}/task/{task}/children") as f:
            for pid in f.read().split():
                with open(f"/proc/{pid}/cmdline", "rb") as cmd:
                    if b"server.fanoutproc" in cmd.read():
                        pids.append(int(pid))
    return pids


def _adopted(pid: int) -> int:
    """How many client sockets the fan-out process ``pid`` holds (its channel aside)."""
    fds = os.listdir(f"/proc/{pid}/fd")
    sockets = 0
    for fd in fds:
        with contextlib.suppress(OSError):  # closed meanwhile
            sockets += os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:")
    return sockets - 1


def _until_adopted(n: int) -> int:
    """The fan-out process's pid, once it holds ``n`` client sockets (at most 10 s)."""
    end = time.monotonic() + 10
    while True:
        pids = _fanout_pids()
        if len(pids) == 1 and _adopted(pids[0]) == n:
            return pids[0]
        assert time.monotonic() < end, f"no fan-out process with {n} sockets: {pids}"
        time.sleep(0.02)


def _through_the_process(live: Live, n: int) -> None:
    """The API process's side of ``n`` adoptions (at most 10 s after the fan-out process
    holds their sockets): each client's messages go to the fan-out process, none to the
    event loop's writes, and each trial's frame goes there once (its publisher)."""
    fanout = live.app.state.server.fanout
    end = time.monotonic() + 10
    while True:
        adopted = list(fanout._sinks.values())
        routed = [a for a in adopted if a.client.adopted is a and a.client.idle]
        published = all(b.fanout is not None for b in list(fanout._keys))
        if len(routed) == len(adopted) == n and published:
            break
        assert time.monotonic() < end, f"{len(routed)} of {len(adopted)} adopted, not {n}"
        time.sleep(0.02)


def _frames(ws: object, n: int) -> list[dict[str, Any]]:
    return [recv(ws, "frame") for _ in range(n)]  # type: ignore[arg-type]


def test_observers_get_frames_status_and_pongs_through_the_fanout_process(live: Live) -> None:
    trial = live.create("long")
    with live.ws(trial, "observer") as o, live.ws(trial, "experimenter") as e:
        assert recv(o, "hello")["role"] == "observer"
        assert recv(e, "hello")["role"] == "experimenter"
        _frames(o, 1)  # a created trial: its one frame, then none until it starts
        _frames(e, 1)
        _until_adopted(2)  # both: their frames from now on through the process
        _through_the_process(live, 2)
        live.act(trial["id"], "start")
        for ws in (o, e):  # the status before the frames of the running trial
            while (msg := recv(ws))["type"] != "status":
                assert msg["type"] == "frame"
            assert msg["state"] == "running"
            later = _frames(ws, 3)
            assert all("xi" in f and "energy" in f for f in later)  # the observers' view
            ks = [f["k"] for f in later]
            assert ks == sorted(set(ks))  # each frame once, in order
        send(o, type="ping", id=7)
        assert recv(o, "pong")["id"] == 7
        send(o, type="command", seq=1, vx=0.1, vy=0.0)  # read-only: answered, stays open
        assert recv(o, "error")["code"] == "read-only"
        _frames(o, 2)
        o.ping().wait(5)  # a websocket ping: answered by the fan-out process
    live.act(trial["id"], "stop")
    timing = live.wait_state(trial["id"], "finished")["timing"]
    observer = timing["frames_by_role"]["observer"]
    assert observer["sent"] >= 6  # 1 before the adoption, the rest counted there
    assert timing["frame_latency_p50"] is not None


def test_a_killed_fanout_process_closes_its_observers_and_the_trial_goes_on(
    live: Live,
) -> None:
    trial = live.create("long")
    live.act(trial["id"], "start")
    with live.ws(trial) as p, live.ws(trial, "observer") as o:
        recv(p, "hello")
        recv(o, "hello")
        _frames(o, 3)
        pid = _until_adopted(1)
        _through_the_process(live, 1)
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                o.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == LOST_CLOSE == 1011
        # The participant and the trial go on; a new observer gets a new fan-out process.
        first = recv(p, "frame")["k"]
        end = time.monotonic() + 10
        while recv(p, "frame")["k"] < first + 20:
            assert time.monotonic() < end
        assert live.trial(trial["id"])["state"] == "running"
        with live.ws(trial, "observer") as again:
            recv(again, "hello")
            assert _until_adopted(1) != pid  # a new process
            _frames(again, 3)
    live.act(trial["id"], "stop")


def _count_frames(ws: Any, counts: list[int], i: int) -> None:
    """Count the frames ``ws`` gets until it is closed (a thread per client)."""
    with contextlib.suppress(ConnectionClosed, TimeoutError):
        while True:
            if orjson.loads(ws.recv(timeout=20))["type"] == "frame":
                counts[i] += 1


def test_a_trials_final_timing_counts_every_frame_its_observers_got(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # No periodic report within the trial: its final counts must come from asking the
    # fan-out process at its end, not from whichever report came last (up to REPORT s, 15
    # frames a client, behind).
    monkeypatch.setattr(fanoutproc, "REPORT", 60.0)
    write_fast(tmp_path / "shipped", "short", sim={"duration": 1.5})
    with thread_server(tmp_path, fanout="process") as live:
        trial = live.create("short")
        n = 3
        with contextlib.ExitStack() as stack:
            clients = [stack.enter_context(live.ws(trial, "observer")) for _ in range(n)]
            for ws in clients:
                recv(ws, "hello")
            _until_adopted(n)
            _through_the_process(live, n)
            counts = [0] * n
            readers = [
                threading.Thread(target=_count_frames, args=(ws, counts, i))
                for i, ws in enumerate(clients)
            ]
            for r in readers:
                r.start()
            live.act(trial["id"], "start")
            live.wait_state(trial["id"], "finished")
            for r in readers:  # the server closes them once the trial has ended
                r.join(20)
            assert not any(r.is_alive() for r in readers)
    # The timing recorded at the trial's end (the live view would count on since).
    with contextlib.closing(sqlite3.connect(tmp_path / "hrn.db")) as db:
        (stored,) = db.execute("SELECT timing FROM trials WHERE id = ?", (trial["id"],)).fetchone()
    timing = orjson.loads(stored)
    observer = timing["frames_by_role"]["observer"]
    got = sum(counts)
    assert min(counts) > 60  # the trial's frames, not only the first
    # At most the trial's last frame, published after its end was recorded, uncounted.
    assert got - n <= observer["sent"] <= got, (observer, counts)
    assert observer["offered"] == observer["sent"] + observer["dropped"] or (
        observer["offered"] - observer["sent"] - observer["dropped"] <= n
    ), observer
