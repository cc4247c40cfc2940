"""The trial websocket against a real uvicorn server: roles, what each sees, commands
(finite, clamped, rate-limited, dead-man), rejoin, and the three disconnect policies."""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import itertools
import math
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from starlette.testclient import WebSocketTestSession
from starlette.websockets import WebSocketDisconnect
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from server import protocol
from server.api import stream
from server.api.stream import REPLY_RATE, _reason
from server.command import Flood
from tests.apps import App, closed, in_process, message
from tests.servers import Live, recv, send, thread_server, trial_token

ROBOT_KEYS = {"q", "eta", "xi", "energy", "metrics", "overruns"}
#: The heartbeat of the tests that are not about it (s).
SLOW_HEARTBEAT = 30.0
#: A trial that outlasts an in-process test on a loaded machine (the fast scenario's 4 s
#: ran out before a nice-19 mutation run's test had sent its command), and whose commands
#: outlast the gaps of such a run (the first frame echoing a command came after the 0.25 s
#: dead-man, with u_h zeroed).
LONG = {"sim.duration": 60.0, "display.deadman": 10.0}


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    with thread_server(tmp_path) as server:
        yield server


def frames_until(ws: ClientConnection, done: Any, timeout: float = 10.0) -> dict[str, Any]:
    end = time.monotonic() + timeout
    while True:
        msg = recv(ws, "frame", timeout=max(0.1, end - time.monotonic()))
        if done(msg):
            return msg


def refused(ws: ClientConnection) -> dict[str, Any]:
    err = recv(ws)
    assert err["type"] == "error"
    with pytest.raises(ConnectionClosed) as info:
        ws.recv(timeout=5)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1008
    return err


def test_participant_sees_z_only_observers_see_everything(live: Live) -> None:
    trial = live.create(participant="p01", condition="delay")
    with live.ws(trial) as p, live.ws(trial, "observer") as o, live.ws(trial, "experimenter") as e:
        hello = protocol.parse_server(p.recv(timeout=5))
        assert isinstance(hello, protocol.Hello) and hello.role == "participant"
        assert hello.reference == (2.3, 1.4) and hello.robots is None and hello.graph is None
        assert hello.condition is None and hello.participant is None
        assert hello.display["robots"] is False and hello.deadman == 0.25
        ohello = protocol.parse_server(o.recv(timeout=5))
        assert isinstance(ohello, protocol.Hello)
        assert ohello.robots is not None and ohello.robots["count"] == 6
        assert ohello.graph is not None and len(ohello.graph) == 6
        assert ohello.condition == "delay" and ohello.participant == "p01"
        assert recv(e, "hello")["role"] == "experimenter"
        live.act(trial["id"], "start")
        pf = frames_until(p, lambda m: m["k"] > 5)
        assert not ROBOT_KEYS & set(pf) and "condition" not in pf and len(pf["z"]) == 2
        protocol.parse_server(protocol.encode(pf))
        of = frames_until(o, lambda m: m["k"] > 5)
        assert (
            set(of) >= ROBOT_KEYS
            and len(of["q"]) == 6
            and set(of["energy"]) == {"S_rob", "S_ch", "W", "S0"}
        )
        assert set(frames_until(e, lambda m: m["k"] > 5)) >= ROBOT_KEYS
        send(o, type="command", seq=1, vx=0.1, vy=0.0)
        err = recv(o, "error")
        assert err["code"] == "read-only"
        send(o, type="ping", id=42)
        assert recv(o, "pong")["id"] == 42
    live.act(trial["id"], "stop")


def test_display_can_show_robots_to_the_participant(live: Live) -> None:
    trial = live.create(overrides={"display.robots": True, "display.graph": True})
    with live.ws(trial) as p:
        hello = recv(p, "hello")
        assert hello["robots"]["count"] == 6 and len(hello["graph"]) == 6
        frame = recv(p, "frame")
        assert len(frame["q"]) == 6 and "energy" not in frame


def test_refusals_close_with_1008(live: Live) -> None:
    trial = live.create()
    other = live.create()
    with live.ws(trial) as first:
        recv(first, "hello")
        with live.ws(trial) as second:
            assert refused(second)["code"] == "busy"
    with live.ws(trial, token="") as ws:
        assert refused(ws)["code"] == "forbidden"
    with live.ws(trial, token=other["participant_url"].split("token=")[1]) as ws:
        assert refused(ws)["code"] == "forbidden"  # another trial's link
    with live.ws(trial, "observer", token=trial["participant_url"].split("token=")[1]) as ws:
        assert refused(ws)["code"] == "forbidden"  # a participant cannot watch everything
    with live.ws(trial, "experimenter", token=trial["observer_url"].split("token=")[1]) as ws:
        assert refused(ws)["code"] == "forbidden"
    with live.ws(trial, "observer", token=trial["observer_url"].split("token=")[1]) as ws:
        assert recv(ws, "hello")["role"] == "observer"
    with live.ws(trial, "admin") as ws:
        assert refused(ws)["code"] == "forbidden"
    with live.ws({**trial, "id": "nope"}, "observer") as ws:
        assert refused(ws)["code"] == "not-found"
    driven = live.create(operator="proportional")
    with live.ws(driven) as ws:
        assert refused(ws)["code"] == "model-driven"


def test_commands_are_checked_clamped_applied_and_echoed(live: Live) -> None:
    trial = live.create()
    tid = trial["id"]
    live.act(tid, "start")
    with live.ws(trial) as p:
        recv(p, "hello")
        p.send('{"type": "command", "v": 1, "seq": 1, "vx": NaN, "vy": 0}')
        assert recv(p, "error")["code"] == "bad-message"
        send(p, type="command", seq=2, vx="fast", vy=0)
        assert recv(p, "error")["field"] == "vx"
        send(p, type="command", seq=3, vx=3.0, vy=4.0)  # 5 m/s: clamped to vmax = 1
        frame = frames_until(p, lambda m: m["seq"] == 3)
        assert frame["u"] == pytest.approx([0.6, 0.8])
        send(p, type="command", seq=4, vx=0.1, vy=-0.05)
        frame = frames_until(p, lambda m: m["seq"] == 4)
        assert frame["u"] == [0.1, -0.05]
    live.act(tid, "stop")
    cmds = live.http.get(f"/api/trials/{tid}/commands").json()
    assert [(c["seq"], c["status"]) for c in cmds] == [(3, "clamped"), (4, "ok")]
    assert cmds[0]["vx"] == 3.0 and cmds[0]["ux"] == pytest.approx(0.6) and cmds[0]["wall"] > 0


def test_commands_are_rate_limited(live: Live) -> None:
    trial = live.create(overrides={"display.command_rate": 20})
    live.act(trial["id"], "start")
    with live.ws(trial) as p:
        recv(p, "hello")
        t0 = time.monotonic()
        for seq in range(100):  # 100/s: read one by one (a burst read at once is
            send(p, type="command", seq=seq, vx=0.01, vy=0.0)  # applied newest only)
            time.sleep(0.01)
        elapsed = time.monotonic() - t0
        err = recv(p, "error")
        assert err["code"] == "rate-limit" and "command_rate = 20 commands/s" in err["message"]
    # Dropped commands are counted in rate-limited events, not stored one row each (the
    # last count is recorded when the participant leaves).
    end = time.monotonic() + 10
    while True:
        events = live.events(trial["id"])
        dropped = sum(e["dropped"] for e in events if e["kind"] == "rate-limited")
        if any(e["kind"] == "disconnect" for e in events) or time.monotonic() > end:
            break
        time.sleep(0.05)
    live.act(trial["id"], "stop")
    cmds = live.http.get(f"/api/trials/{trial['id']}/commands").json()
    ok = [c for c in cmds if c["status"] == "ok"]
    # What the server read in one go is applied newest only (the rest superseded, counted).
    superseded = sum(e["superseded"] for e in live.events(trial["id"]) if e["kind"] == "superseded")
    assert len(ok) == len(cmds) and dropped + superseded == 100 - len(ok) and dropped > 0
    assert 1 <= len(ok) <= 2 + 20 * (elapsed + 0.5)  # burst of 0.1 s (min 2) + 20/s


def _burst(p: ClientConnection, messages: list[bytes]) -> None:
    """Send ``messages`` as text frames in one write (the server reads them in one go, as
    it finds a backlog when its loop comes back to a connection late)."""
    with p.send_context():
        for m in messages:
            p.protocol.send_text(m)
        p.socket.sendall(b"".join(p.protocol.data_to_send()))


def test_a_backlog_of_commands_applies_the_newest_and_answers_every_message(
    live: Live, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A held input's newest value wins: of the commands read together only the last is
    applied (before, each went through the rate limit in turn, which dropped the newest
    ones and applied old ones for as long as the backlog lasted); each message is still
    checked (an error for the bad one, a pong for the ping) and the rest counted."""
    monkeypatch.setattr(stream, "HEARTBEAT", SLOW_HEARTBEAT)  # it sends nothing after
    trial = live.create(overrides={**LONG, "display.on_disconnect": "continue"})
    tid = trial["id"]
    live.act(tid, "start")
    n = 150  # valid commands: over the rate limit's burst (10 at 100/s), under the flood's
    cmd = b'{"type":"command","v":1,"seq":%d,"vx":0.01,"vy":0.0}'
    burst = [cmd % seq for seq in range(n - 1)]
    burst[70:70] = [
        b'{"type":"command","v":1,"seq":1,"vx":"fast","vy":0}',
        b'{"type":"ping","id":7}',
    ]
    burst.append(b'{"type":"command","v":1,"seq":%d,"vx":0.2,"vy":-0.1}' % (n - 1))
    with live.ws(trial) as p:
        recv(p, "hello")
        _burst(p, burst)
        seen: list[dict[str, Any]] = []
        end = time.monotonic() + 10
        while not any(m["type"] == "frame" and m["seq"] == n - 1 for m in seen):
            seen.append(recv(p, timeout=max(0.01, end - time.monotonic())))
        assert seen[-1]["u"] == [0.2, -0.1]
        assert [m["field"] for m in seen if m["type"] == "error"] == ["vx"]
        assert [m["id"] for m in seen if m["type"] == "pong"] == [7]
        still_live(live, trial, p)
    end = time.monotonic() + 10  # the last count is recorded as the participant leaves
    events = live.events(tid)
    while not any(e["kind"] == "disconnect" for e in events):
        assert time.monotonic() < end, events
        time.sleep(0.05)
        events = live.events(tid)
    live.act(tid, "stop")
    cmds = live.http.get(f"/api/trials/{tid}/commands").json()
    superseded = sum(e["superseded"] for e in events if e["kind"] == "superseded")
    dropped = sum(e["dropped"] for e in events if e["kind"] == "rate-limited")
    # Nothing dropped: no backlog went through the rate limit; every command is accounted.
    assert dropped == 0 and superseded + len(cmds) == n and len(cmds) < n // 10
    assert cmds[-1]["seq"] == n - 1 and cmds[-1]["status"] == "ok"


def test_dead_man_zeroes_a_stale_command(live: Live) -> None:
    trial = live.create()
    live.act(trial["id"], "start")
    with live.ws(trial) as p:
        recv(p, "hello")
        send(p, type="command", seq=1, vx=0.2, vy=0.0)
        sent = time.monotonic()
        frame = frames_until(p, lambda m: m["seq"] == 1)
        assert frame["u"] == [0.2, 0.0]
        zero = frames_until(p, lambda m: m["u"] == [0.0, 0.0], timeout=3)
        waited = time.monotonic() - sent
        assert 0.2 <= waited <= 1.5  # 250 ms dead-man, generous margins
        assert zero["seq"] == 1
    live.act(trial["id"], "stop")


def test_a_reloaded_page_rejoins_where_it_was(live: Live) -> None:
    trial = live.create()
    tid = trial["id"]
    live.act(tid, "start")
    with live.ws(trial) as p:
        recv(p, "hello")
        frames_until(p, lambda m: m["t"] > 0.4)
    view = live.wait_state(tid, "paused")  # default policy: pause on disconnect
    assert view["pause_reason"] == "disconnect"
    t = view["t"]
    with live.ws(trial) as p:
        hello = recv(p, "hello")
        assert hello["t"] == pytest.approx(t) and len(hello["trail"]) >= 5
        first = [recv(p) for _ in range(3)]
        # The state as it was, then the resume, then the newest frame at once.
        assert [(m["type"], m.get("state")) for m in first] == [
            ("status", "paused"),
            ("status", "running"),
            ("frame", None),
        ]
        assert first[1]["reason"] == "rejoin"
        assert first[2]["t"] == pytest.approx(t - 0.01)  # the sample of the last tick
        frames_until(p, lambda m: m["t"] > t + 0.1)
    expected = ["created", "start", "connect", "disconnect", "pause", "rejoin", "resume"]
    expected.append("disconnect")
    live.wait_state(tid, "paused")  # the second disconnect is recorded, then the pause
    kinds = [e["kind"] for e in live.events(tid)]
    assert kinds[:8] == expected
    live.act(tid, "stop")


@pytest.mark.parametrize("policy", ["continue", "model"])
def test_disconnect_policies_continue_and_model(live: Live, policy: str) -> None:
    trial = live.create(overrides={"display.on_disconnect": policy})
    tid = trial["id"]
    with live.ws(trial, "observer") as o:
        live.act(tid, "start")
        with live.ws(trial) as p:
            recv(p, "hello")
            frames_until(p, lambda m: m["t"] > 0.2)
        status = recv(o, "status", timeout=5)
        while status["reason"] != "disconnect":
            status = recv(o, "status", timeout=5)
        assert status["state"] == "running" and status["participant_connected"] is False
        time.sleep(0.3)
        assert live.trial(tid)["state"] == "running"
        after = status["t"] + 0.05
        frame = frames_until(o, lambda m: m["t"] > after)  # skip frames buffered earlier
        if policy == "model":
            assert status["control"] == "model"
            assert frame["u"] != [0.0, 0.0]  # the proportional model drives toward q_r
        else:
            assert status["control"] == "human" and frame["u"] == [0.0, 0.0]
    kinds = [e["kind"] for e in live.events(tid)]
    assert "disconnect" in kinds and "pause" not in kinds
    assert ("model_takeover" in kinds) == (policy == "model")
    if policy == "model":
        with live.ws(trial) as p:  # the participant comes back and takes over again
            hello = recv(p, "hello")
            assert hello["control"] == "model"  # the hello is sent before the takeover
            assert recv(p, "status")["control"] == "human"
        assert "human_takeover" in [e["kind"] for e in live.events(tid)]
    live.act(tid, "stop")


def test_autostart_and_finish_close_the_socket(live: Live) -> None:
    trial = live.create(autostart=True, overrides={"sim.duration": 0.5})
    with live.ws(trial) as p:
        assert recv(p, "hello")["state"] == "created"
        states = []
        with pytest.raises(ConnectionClosed) as info:
            while True:
                msg = recv(p)
                if msg["type"] == "status":
                    states.append(msg["state"])
        assert info.value.rcvd is not None and info.value.rcvd.code == 1000
        assert states[-1] == "finished" and "running" in states
    with live.ws(trial, "observer") as o:
        assert refused(o)["code"] == "not-found"  # finished: read it over REST


# -- hostile input, floods and a frozen client (issue 8: repros 1, 2, 3, 9, 11) --------------


def still_live(live: Live, trial: dict[str, Any], p: ClientConnection) -> None:
    """The trial runs on: frames keep coming to the participant and to a new observer,
    its time moves, and REST answers."""
    t0 = recv(p, "frame")["t"]
    assert frames_until(p, lambda m: m["t"] >= t0 + 0.2)["t"] >= t0 + 0.2
    with live.ws(trial, "observer") as o:
        assert recv(o, "hello")["role"] == "observer"
        first = recv(o, "frame")
        assert frames_until(o, lambda m: m["k"] >= first["k"] + 10)
    view = live.trial(trial["id"])
    assert view["state"] == "running", view
    assert live.http.get(f"/api/trials/{trial['id']}/commands").status_code == 200


@pytest.mark.parametrize(
    ("raw", "field", "rule"),
    [
        # repro 1: a string of digits was coerced to an int the frame encoder cannot encode
        ('"seq": "99999999999999999999999999", "vx": 0.1, "vy": 0', "seq", "an integer"),
        ('"seq": 99999999999999999999999999, "vx": 0.1, "vy": 0', "seq", "an integer"),
        # repro 2: 2^63 was applied, but SQLite cannot store it
        ('"seq": 9223372036854775808, "vx": 0.1, "vy": 0', "seq", "SEQ_LIMIT = 2^53"),
        ('"seq": 9007199254740992, "vx": 0.1, "vy": 0', "seq", "SEQ_LIMIT = 2^53"),
        ('"seq": true, "vx": 0.1, "vy": 0', "seq", "not a boolean"),
        ('"seq": 1.0, "vx": 0.1, "vy": 0', "seq", "an integer"),
        # issue 11: strings and booleans are not numbers
        ('"seq": 1, "vx": "0.1", "vy": 0', "vx", "not a string"),
        ('"seq": 1, "vx": 0.1, "vy": true', "vy", "not a boolean"),
        ('"seq": 1, "vx": 1e308, "vy": 0', "vx", "COMMAND_LIMIT"),
    ],
)
def test_a_bad_number_is_refused_and_the_trial_runs_on(
    live: Live, raw: str, field: str, rule: str
) -> None:
    trial = live.create()
    tid = trial["id"]
    live.act(tid, "start")
    with live.ws(trial) as p:
        recv(p, "hello")
        p.send('{"type": "command", "v": 1, ' + raw + "}")
        err = recv(p, "error")
        assert err["code"] == "bad-message" and err["field"] == field, err
        assert rule in err["message"] and f"command.{field}" in err["message"], err
        assert "value" in err  # the value as sent (or its repr)
        send(p, type="command", seq=2**53 - 1, vx=0.1, vy=0.0)  # the largest seq allowed
        echoed = frames_until(p, lambda m: m["seq"] == 2**53 - 1)
        assert echoed["u"] == [0.1, 0.0]
        still_live(live, trial, p)
        assert live.http.post(f"/api/trials/{tid}/pause").status_code == 200
        assert live.http.post("/api/trials", json={"scenario": "fast"}).status_code == 201
    cmds = live.http.get(f"/api/trials/{tid}/commands")
    assert cmds.status_code == 200
    assert [c["seq"] for c in cmds.json()] == [2**53 - 1]
    live.act(tid, "stop")


def _db_bytes(tmp: Path) -> int:
    """The database's size once its WAL is checkpointed (the WAL file itself only grows
    until a checkpoint, whatever is stored)."""
    conn = sqlite3.connect(tmp / "hrn.db", timeout=30)
    try:
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        pages, size = (
            conn.execute(f"PRAGMA {p}").fetchone()[0] for p in ("page_count", "page_size")
        )
    finally:
        conn.close()
    return int(pages) * int(size)


def test_a_flood_costs_the_disk_nothing_and_is_closed_with_1008(live: Live) -> None:
    """repro 3: dropped commands were stored one row each (10 s: +50 MB)."""
    trial = live.create(overrides={"display.on_disconnect": "continue", "sim.duration": 60})
    tid = trial["id"]
    live.act(tid, "start")
    live.http.get(f"/api/trials/{tid}/events")  # flushes: the baseline is on disk
    before = _db_bytes(live.tmp)
    sent = 0
    msg = b'{"type":"command","v":1,"seq":%d,"vx":0.05,"vy":0.0}'
    t0 = time.monotonic()
    url = f"{live.ws_base}/ws/trials/{tid}?role=participant&token={trial_token(trial)}"
    # max_queue=None: the frames it does not read meanwhile do not stop it reading the close.
    with connect(url, compression=None, max_queue=None, close_timeout=2) as p:
        recv(p, "hello")
        with pytest.raises(ConnectionClosed) as info:
            while sent < 400_000 and time.monotonic() - t0 < 5:  # bounded either way
                p.send((msg % sent).decode())
                sent += 1
            while time.monotonic() - t0 < 40:  # not closed yet: wait for it
                p.recv(timeout=5)
        closed_after = time.monotonic() - t0
    rcvd = info.value.rcvd
    assert rcvd is not None and rcvd.code == 1008, rcvd
    assert "message flood" in rcvd.reason and "FLOOD_FACTOR" in rcvd.reason
    with live.ws(trial) as p:  # the participant may come back; the trial ran on
        recv(p, "hello")
        send(p, type="ping", id=1)
        still_live(live, trial, p)
    live.act(tid, "stop")
    events = live.events(tid)
    dropped = sum(e["dropped"] for e in events if e["kind"] == "rate-limited")
    cmds = live.http.get(f"/api/trials/{tid}/commands").json()
    growth = _db_bytes(live.tmp) - before  # samples included (about 25 kB a second here)
    print(
        f"\nflood: {sent} commands in {closed_after:.2f} s until the 1008 close; "
        f"{len(cmds)} stored, {dropped} counted as dropped; DB +{growth / 1e3:.0f} kB"
    )
    # What was read together was superseded but for its newest; the rest met the rate limit.
    superseded = sum(e["superseded"] for e in events if e["kind"] == "superseded")
    assert dropped + superseded > 0 and len(cmds) + dropped + superseded <= sent
    assert all(c["status"] != "rate-limited" for c in cmds)
    assert growth < 1_000_000  # done-when: the database grows by less than 1 MB


def test_the_commands_route_pages(live: Live) -> None:
    trial = live.create()
    tid = trial["id"]
    live.act(tid, "start")
    with live.ws(trial) as p:
        recv(p, "hello")
        for seq in range(6):  # each read on its own (commands read together: the newest)
            send(p, type="command", seq=seq, vx=0.01, vy=0.0)
            frames_until(p, lambda m, seq=seq: m["seq"] == seq)
            time.sleep(0.02)  # under the rate
    live.act(tid, "stop")
    url = f"/api/trials/{tid}/commands"
    page = live.http.get(url, params={"limit": 4})
    assert [c["seq"] for c in page.json()] == [0, 1, 2, 3]
    assert 'rel="next"' in page.headers["link"] and "offset=4" in page.headers["link"]
    rest = live.http.get(url, params={"limit": 4, "offset": 4})
    assert [c["seq"] for c in rest.json()] == [4, 5] and "link" not in rest.headers
    assert set(rest.json()[0]) == {"wall", "t", "seq", "vx", "vy", "ux", "uy", "status"}
    too_many = live.http.get(url, params={"limit": 10**6})
    assert too_many.status_code == 422


def test_a_frozen_participant_is_disconnected_by_its_heartbeat(live: Live) -> None:
    """repro 9: a SIGSTOPped client with its socket open ran on for 37 s."""
    trial = live.create(overrides={"sim.duration": 60})
    tid = trial["id"]
    live.act(tid, "start")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server", "operate", trial["participant_url"], "--duration", "60"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        end = time.monotonic() + 20
        while "connect" not in [e["kind"] for e in live.events(tid)]:
            assert time.monotonic() < end and proc.poll() is None, "hrn operate did not join"
            time.sleep(0.05)
        time.sleep(0.5)  # it drives for a while
        assert live.trial(tid)["state"] == "running"
        proc.send_signal(signal.SIGSTOP)
        stopped = time.time()
        end = time.monotonic() + 15  # well under uvicorn's ping timeout (20 s + 20 s)
        while True:
            events = live.events(tid)
            gone = [e for e in events if e["kind"] == "disconnect"]
            if gone or time.monotonic() > end:
                break
            time.sleep(0.02)
        assert gone, "no disconnect event within 15 s of SIGSTOP"
        print(f"\nheartbeat: disconnect {1e3 * (gone[0]['wall'] - stopped):.0f} ms after SIGSTOP")
        assert gone[0]["policy"] == "pause" and gone[0]["reason"].startswith("heartbeat")
        view = live.trial(tid)
        assert view["state"] == "paused" and view["pause_reason"] == "disconnect"
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
        proc.wait(10)
    live.act(tid, "stop")


def test_hello_announces_the_heartbeat_and_an_idle_pinging_participant_stays(
    live: Live,
) -> None:
    trial = live.create()
    with live.ws(trial) as p:
        hello = recv(p, "hello")
        assert hello["heartbeat"] == protocol.HEARTBEAT
        end = time.monotonic() + 3 * protocol.HEARTBEAT
        n = 0
        while time.monotonic() < end:
            send(p, type="ping", id=n)
            assert recv(p, "pong")["id"] == n
            n += 1
            time.sleep(protocol.HEARTBEAT / 4)
        assert live.trial(trial["id"])["participant_connected"] is True
    with live.ws(trial) as p:  # silent: closed with the heartbeat's code, the reason named
        recv(p, "hello")
        with pytest.raises(ConnectionClosed) as info:
            while True:
                p.recv(timeout=10)
        assert info.value.rcvd is not None and info.value.rcvd.code == protocol.HEARTBEAT_CLOSE
        assert "HEARTBEAT = 1 s" in info.value.rcvd.reason


def test_refusals_do_not_tell_a_valid_link_token_from_a_wrong_one(live: Live) -> None:
    trial = live.create()
    other = live.create()
    link = trial_token(other)  # a valid token, of another trial
    wrong = "x" * len(link)
    texts = []
    for token in (link, wrong):
        r = live.http.get("/api/trials", headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 403
        texts.append(r.json()["detail"])
        with live.ws(trial, token=token) as ws:
            texts.append(refused(ws)["message"])
        with live.ws(trial, "observer", token=token) as ws:
            texts.append(refused(ws)["message"])
    assert texts[:3] == texts[3:], texts


def test_replies_to_a_burst_of_bad_messages_are_limited(live: Live) -> None:
    """A client that sends garbage gets at most REPLY_RATE errors a second (plus the
    burst), so its queue of replies cannot grow with what it sends; the trial runs on."""
    from server.api.stream import REPLY_RATE

    trial = live.create()
    live.act(trial["id"], "start")
    with live.ws(trial) as p:
        recv(p, "hello")
        t0 = time.monotonic()
        for i in range(300):
            p.send(f'{{"type": "command", "v": 1, "seq": "{i}", "vx": 0, "vy": 0}}')
        send(p, type="ping", id="last")
        errors = 0
        while True:  # everything sent is answered (or not) before the pong of the last ping
            msg = recv(p)
            if msg["type"] == "error":
                errors += 1
            if msg["type"] == "pong":
                break
        elapsed = time.monotonic() - t0
        print(f"\n300 bad messages in {elapsed:.2f} s: {errors} errors sent back")
        assert 1 <= errors <= REPLY_RATE * (1 + elapsed)
        still_live(live, trial, p)
    live.act(trial["id"], "stop")


# -- the same websocket in the test process (tests/apps.py): fast, for mutation testing --


@pytest.fixture
def app(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[App]:
    # A long heartbeat: on a loaded machine (mutation runs at nice 19 beside other suites)
    # a test's own steps between two of its participant's messages took more than the 1 s
    # HEARTBEAT, and the participant was closed mid-test. The heartbeat's own test puts
    # the real one back.
    monkeypatch.setattr(stream, "HEARTBEAT", SLOW_HEARTBEAT)
    with in_process(tmp_path) as running:
        yield running


def _refusal(ws: WebSocketTestSession) -> tuple[dict[str, Any], WebSocketDisconnect]:
    err = message(ws)
    assert err["type"] == "error"
    return err, closed(ws)


def _cmd(seq: int, vx: float = 0.1, vy: float = 0.0) -> str:
    return protocol.command(seq, (vx, vy))


def test_in_process_each_refusal_says_why_then_closes_with_1008(app: App) -> None:
    trial = app.create()
    cases: list[tuple[dict[str, Any], str, str | None, str, str]] = [
        ({**trial, "id": "nope"}, "observer", None, "not-found", "no trial with id 'nope'"),
        (trial, "participant", "", "forbidden", "role participant needs ?token=: the trial's"),
        (trial, "admin", None, "forbidden", "role must be participant, observer or exp"),
        (trial, "experimenter", "wrong", "forbidden", "the token does not open role exp"),
    ]
    for target, role, token, code, start in cases:
        with app.ws(target, role, token=token) as ws:
            err, close = _refusal(ws)
        assert (err["code"], close.code) == (code, 1008), (role, err)
        assert err["message"].startswith(start), err
        assert close.reason == err["message"][:123]


def test_in_process_a_long_refusal_is_cut_to_123_bytes_in_the_close(app: App) -> None:
    trial = app.create()
    with app.ws(trial, headers={"origin": "http://" + "e" * 200 + ".example"}) as ws:
        err, close = _refusal(ws)
    assert len(err["message"].encode()) > 123
    assert close.reason == err["message"].encode()[:123].decode()


def test_a_close_reason_never_splits_a_character() -> None:
    assert _reason("é" * 100) == "é" * 61  # 122 bytes: the 62nd would need 124
    assert _reason("short") == "short"


def test_in_process_a_trial_that_ended_points_to_its_data(app: App) -> None:
    tid = app.create()["id"]
    app.act(tid, "stop")
    trial = {"id": tid}
    with app.ws(trial, "observer") as ws:
        err, _ = _refusal(ws)
    assert err == {
        "type": "error",
        "v": 1,
        "code": "not-found",
        "message": f"trial {tid} is finished: nothing to stream; its data is at "
        f"/api/trials/{tid}/samples.csv",
    }
    rec = app.server.recorder.trial(app.create()["id"])
    assert rec is not None
    old = dataclasses.replace(rec, id="old", state="interrupted", token="a", observer_token="b")
    app.server.recorder.create_trial(old)
    app.server.recorder.flush()
    with app.ws({"id": "old"}, "observer") as ws:
        err, _ = _refusal(ws)
    assert err["message"].startswith("trial old is interrupted: nothing to stream")


def test_in_process_a_model_driven_trial_and_a_second_participant_are_refused(
    app: App,
) -> None:
    driven = app.create(operator="proportional")
    with app.ws(driven) as ws:
        err, _ = _refusal(ws)
    assert (err["code"], err["message"]) == (
        "model-driven",
        f"trial {driven['id']} is driven by operator model 'proportional'",
    )
    with app.ws(driven, "observer") as ws:  # watching it is fine
        assert message(ws)["type"] == "hello"
    trial = app.create()
    with app.ws(trial) as first:
        assert message(first, "hello")["role"] == "participant"
        with app.ws(trial) as second:
            err, _ = _refusal(second)
        assert (err["code"], err["message"]) == (
            "busy",
            f"trial {trial['id']} already has a participant connected",
        )
        with app.ws(trial, "observer") as o:  # observers are not participants
            assert message(o)["type"] == "hello"


def test_in_process_each_role_gets_its_hello_then_frames(app: App) -> None:
    trial = app.create(overrides=LONG)
    for role in ("participant", "observer", "experimenter"):
        with app.ws(trial, role) as ws:
            hello = message(ws)
            assert (hello["type"], hello["role"]) == ("hello", role)
            assert message(ws, "frame")["k"] == 0  # the newest frame at once


def test_in_process_a_participant_joins_and_leaves_its_trial(app: App) -> None:
    trial = app.create(overrides=LONG)
    tid = trial["id"]
    with app.ws(trial, "observer") as o:
        message(o, "hello")
        with app.ws(trial) as p:
            message(p, "hello")
            assert app.trial(tid)["participant_connected"] is True
            assert app.trial(tid)["clients"] == 2
        status = message(o, "status")
        assert status["participant_connected"] is True  # the join
        status = message(o, "status")
        assert status["participant_connected"] is False  # the leave
        assert app.trial(tid)["clients"] == 1
    kinds = [e["kind"] for e in app.http.get(f"/api/trials/{tid}/events").json()]
    assert kinds == ["created", "connect", "disconnect"]
    assert app.trial(tid)["clients"] == 0


def test_in_process_commands_are_applied_and_echoed_and_others_are_read_only(
    app: App,
) -> None:
    trial = app.create(overrides=LONG)
    tid = trial["id"]
    app.act(tid, "start")
    with app.ws(trial) as p, app.ws(trial, "observer") as o:
        message(p, "hello")
        message(o, "hello")
        p.send_text(_cmd(3, 3.0, 4.0))  # 5 m/s: clamped to vmax = 1
        frame = message(p, "frame")
        while frame["seq"] != 3:
            frame = message(p, "frame")
        assert frame["u"] == pytest.approx([0.6, 0.8])
        p.send_bytes(_cmd(4, 0.1, -0.05).encode())  # a binary message is read the same
        while frame["seq"] != 4:
            frame = message(p, "frame")
        assert frame["u"] == [0.1, -0.05]
        o.send_text(_cmd(5))
        assert message(o, "error") == {
            "type": "error",
            "v": 1,
            "code": "read-only",
            "message": "role observer is read-only: only the participant sends commands",
        }
    app.act(tid, "stop")
    cmds = app.http.get(f"/api/trials/{tid}/commands").json()
    assert [(c["seq"], c["status"]) for c in cmds] == [(3, "clamped"), (4, "ok")]


def test_in_process_pings_are_answered_and_bad_messages_named(app: App) -> None:
    trial = app.create(overrides=LONG)
    with app.ws(trial) as p:
        message(p, "hello")
        before = time.time()
        p.send_text(protocol.encode({"type": "ping", "v": 1, "id": 42}))
        pong = message(p, "pong")
        assert pong["id"] == 42 and before <= pong["ts"] <= time.time()
        p.send_text(protocol.encode({"type": "ping", "v": 1}))
        assert "id" not in message(p, "pong")
        p.send_bytes(b"")
        err = message(p, "error")
        assert err["code"] == "bad-message"
        assert err["message"].startswith("expected a JSON object, got invalid JSON: Input is a")
        p.send_text('{"type": "command", "v": 1, "seq": 1, "vx": "fast", "vy": 0}')
        err = message(p, "error")
        assert (err["code"], err["field"], err["value"]) == ("bad-message", "vx", "fast")
        assert "command.vx" in err["message"]


def test_in_process_a_participant_over_the_command_rate_is_told_once(app: App) -> None:
    trial = app.create(overrides={**LONG, "display.command_rate": 20})
    tid = trial["id"]
    app.act(tid, "start")
    with app.ws(trial) as p:
        message(p, "hello")
        for seq in range(40):
            p.send_text(_cmd(seq, 0.01))
        err = message(p, "error")
        assert err["code"] == "rate-limit" and err["field"] == "seq"
        assert err["message"] == (
            "at most display.command_rate = 20 commands/s are accepted; the excess is "
            "dropped (and counted)"
        )
        assert isinstance(err["value"], int) and err["value"] > 0
        p.send_text(protocol.encode({"type": "ping", "v": 1, "id": "end"}))
        while (msg := message(p))["type"] != "pong":  # everything before the ping is read
            assert msg["type"] != "error", msg  # told once, not once per command
    app.act(tid, "stop")


def test_in_process_replies_to_a_burst_are_limited(app: App) -> None:
    trial = app.create(overrides=LONG)
    with app.ws(trial) as p:
        message(p, "hello")
        t0 = time.monotonic()
        for i in range(100):
            p.send_text(f'{{"type": "command", "v": 1, "seq": "{i}", "vx": 0, "vy": 0}}')
        for i in range(100):
            p.send_text(protocol.encode({"type": "ping", "v": 1, "id": i}))
        p.send_text(_cmd(1))  # not a participant's trial running: a command, no reply
        errors = pongs = 0
        while pongs < 100:
            try:
                msg = message(p, timeout=0.5)
            except AssertionError:
                break  # the rest of the replies was not sent
            errors += msg["type"] == "error"
            pongs += msg["type"] == "pong"
        elapsed = time.monotonic() - t0
        print(f"\n100 bad messages, 100 pings in {elapsed:.2f} s: {errors} errors, {pongs} pongs")
        assert REPLY_RATE <= errors <= REPLY_RATE * (1 + elapsed)
        assert REPLY_RATE <= pongs <= REPLY_RATE * (1 + elapsed)


def test_in_process_a_silent_participant_is_closed_by_its_heartbeat(
    app: App, monkeypatch: pytest.MonkeyPatch
) -> None:
    dropped: list[object] = []  # only a flood's connection is dropped unread
    monkeypatch.setattr(stream, "_stop_reading", dropped.append)
    monkeypatch.setattr(stream, "HEARTBEAT", protocol.HEARTBEAT)
    trial = app.create(overrides=LONG)
    tid = trial["id"]
    app.act(tid, "start")
    with app.ws(trial, "observer") as o, app.ws(trial) as p:
        message(o, "hello")
        assert message(p, "hello")["heartbeat"] == protocol.HEARTBEAT
        close = closed(p, timeout=10 * protocol.HEARTBEAT)  # a bound: loaded runs are slow
        assert close.code == protocol.HEARTBEAT_CLOSE
        assert re.fullmatch(
            r"heartbeat lapsed: no message for \d+\.\d\d s; the limit is HEARTBEAT = 1 s "
            r"\(send a ping when idle\)",
            close.reason,
        ), close.reason
        status = message(o, "status")  # the observer stays, and sees the pause
        while status["state"] != "paused":
            status = message(o, "status")
        assert status["reason"] == "disconnect"
    assert dropped == []
    gone = [
        e for e in app.http.get(f"/api/trials/{tid}/events").json() if e["kind"] == "disconnect"
    ]
    assert len(gone) == 1 and re.fullmatch(r"heartbeat: silent for \d+\.\d\d s", gone[0]["reason"])
    app.act(tid, "stop")


def test_in_process_a_flooding_client_is_closed_with_1008(
    app: App, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The flood rule of server.command, at 5 messages a second for one window (the server
    # runs 200/s for FLOOD_SECONDS = 3 s): what the websocket does with a flood.
    monkeypatch.setattr(stream, "flood_limit", lambda rate: 5.0)
    monkeypatch.setattr(stream, "Flood", functools.partial(Flood, seconds=1))
    dropped: list[object] = []  # the flooding connection is dropped, an ordinary one not
    monkeypatch.setattr(stream, "_stop_reading", dropped.append)
    trial = app.create(overrides={**LONG, "display.on_disconnect": "continue"})
    tid = trial["id"]
    app.act(tid, "start")
    with app.ws(trial) as p:
        message(p, "hello")
        for i in range(12):
            p.send_text(protocol.encode({"type": "ping", "v": 1, "id": i}))
        close = closed(p, timeout=5)
    assert close.code == 1008
    assert close.reason == Flood(5.0, seconds=1).reason()
    assert app.trial(tid)["state"] == "running"  # the trial runs on
    assert len(dropped) == 1
    with app.ws(trial) as p:  # and the participant may come back
        assert message(p, "hello")["type"] == "hello"
    with app.ws(trial, "observer") as o:
        assert message(o, "hello")["type"] == "hello"
    assert len(dropped) == 1
    app.act(tid, "stop")


class _Inner(asyncio.Protocol):
    """A server connection as uvicorn's protocol holds it: its transport, what it read,
    and the ASGI ``receive`` that the websocket reaches it through."""

    def __init__(self) -> None:
        self.transport: asyncio.Transport | None = None
        self.read: list[bytes] = []
        self.lost = asyncio.Event()
        self.paused = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self.read.append(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost.set()

    def pause_writing(self) -> None:
        self.paused += 1

    def resume_writing(self) -> None:
        self.paused -= 1

    async def receive(self) -> dict[str, Any]:
        return {"type": "websocket.disconnect"}


def test_a_flooding_connection_is_read_no_more_and_dropped_soon_after() -> None:
    async def scenario() -> tuple[list[bytes], bool, float, int]:
        loop = asyncio.get_running_loop()
        inner = _Inner()
        server = await loop.create_server(lambda: inner, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        while inner.transport is None:
            await asyncio.sleep(0.01)
        writer.write(b"before")
        while not inner.read:
            await asyncio.sleep(0.01)
        inner.transport.pause_reading()  # as uvicorn does while the app is busy
        ws = type("WS", (), {"_receive": inner.receive})()
        t0 = time.monotonic()
        stream._stop_reading(ws)  # type: ignore[arg-type]
        assert inner.transport.is_reading()  # what arrives is read, and dropped
        protocol_now = inner.transport.get_protocol()
        protocol_now.pause_writing()  # the server's own protocol still hears of these
        protocol_now.resume_writing()
        protocol_now.pause_writing()
        assert protocol_now.eof_received() is None
        writer.write(b"after" * 1000)  # discarded unparsed
        await asyncio.wait_for(inner.lost.wait(), 5)
        dropped = time.monotonic() - t0
        eof = await asyncio.wait_for(reader.read(), 5) == b""
        writer.close()
        await writer.wait_closed()
        server.close()
        await server.wait_closed()
        return inner.read, eof, dropped, inner.paused

    read, eof, dropped, paused = asyncio.run(scenario())
    assert read == [b"before"] and eof and paused == 1
    assert stream.FLOOD_DROP_AFTER * 0.9 <= dropped < 5


def test_without_uvicorns_transport_a_flood_close_is_the_ordinary_one() -> None:
    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        inner = _Inner()
        server = await loop.create_server(lambda: inner, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        _, writer = await asyncio.open_connection("127.0.0.1", port)
        while inner.transport is None:
            await asyncio.sleep(0.01)
        inner.transport.close()
        ws = type("WS", (), {"_receive": inner.receive})()
        stream._stop_reading(ws)  # type: ignore[arg-type]
        assert inner.transport.get_protocol() is inner  # closing already: left alone
        plain = type("WS", (), {})()
        plain._receive = lambda: None  # a function, not a protocol's method
        stream._stop_reading(plain)
        writer.close()
        await writer.wait_closed()
        server.close()
        await server.wait_closed()

    asyncio.run(scenario())


def _replies(ws: WebSocketTestSession) -> dict[str, int]:
    """The replies that come within 0.3 s of each other, by type (frames left out)."""
    seen: dict[str, int] = {}
    while True:
        try:
            msg = message(ws, timeout=0.3)
        except AssertionError:
            return seen
        if msg["type"] != "frame":
            seen[msg["type"]] = seen.get(msg["type"], 0) + 1


def test_in_process_reply_budgets_refill_with_time(app: App) -> None:
    # REPLY_RATE errors and REPLY_RATE pongs a second, each budget on its own.
    trial = app.create(overrides=LONG)
    bad = '{"type": "command", "v": 1, "seq": "x", "vx": 0, "vy": 0}'
    with app.ws(trial, "observer") as o:
        message(o, "hello")
        t0 = time.monotonic()
        for i in range(30):
            o.send_text(bad)
            o.send_text(protocol.encode({"type": "ping", "v": 1, "id": i}))
        elapsed = time.monotonic() - t0
        burst = _replies(o)
        assert REPLY_RATE <= burst["error"] <= REPLY_RATE * (1 + elapsed) + 1
        assert REPLY_RATE <= burst["pong"] <= REPLY_RATE * (1 + elapsed) + 1
        time.sleep(0.3)  # 6 of each come back (REPLY_RATE = 20/s), more if the wait is longer
        o.send_text(_cmd(1))  # an observer's command: a read-only error
        o.send_text(bad)
        o.send_text(protocol.encode({"type": "ping", "v": 1, "id": "later"}))
        assert _replies(o) == {"error": 2, "pong": 1}


# -- a moving reference (issue 12) -----------------------------------------------------------

#: FAST with a reference that jumps at t = 1 s and 2 s.
STEPS = {"reference.motion": "steps", "reference.interval": 1.0, "reference.moves": 2}


def collect(ws: ClientConnection, done: Any, ping: bool = True) -> list[dict[str, Any]]:
    """Every frame until ``done(message)`` (the message that is done is not kept); with
    ``ping``, a ping at once and then every quarter of the heartbeat (a participant keeps
    its heartbeat; at most 4 a second, far under the reply limit)."""
    out: list[dict[str, Any]] = []
    pinged = -1.0
    while True:
        if ping and time.monotonic() - pinged >= protocol.HEARTBEAT / 4:
            send(ws, type="ping")
            pinged = time.monotonic()
        msg = recv(ws, timeout=10)
        if done(msg):
            return out
        if msg["type"] == "frame":
            out.append(msg)


def until_finished(ws: ClientConnection, ping: bool = True) -> list[dict[str, Any]]:
    """Every frame up to the trial's end (its ``finished`` status)."""
    return collect(ws, lambda m: m["type"] == "status" and m["state"] == "finished", ping)


def recorded_qr(live: Live, tid: str) -> dict[int, tuple[float, float]]:
    """q_r of each recorded tick (samples.csv's qr columns), by tick index."""
    lines = live.http.get(f"/api/trials/{tid}/samples.csv").text.strip().splitlines()
    head = lines[0].split(",")
    at = head.index("qr_x"), head.index("qr_y")
    rows = [list(map(float, line.split(","))) for line in lines[1:]]
    return {k: (r[at[0]], r[at[1]]) for k, r in enumerate(rows)}


def test_a_client_sees_q_r_move_on_a_steps_reference(live: Live) -> None:
    """Every frame of the participant and the observers carries q_r, which jumps twice, as
    the recorded qr columns say, at the tick of the frame; hello says it moves and, to a
    client joining after a jump, where q_r is then."""
    trial = live.create(overrides={**STEPS, "sim.duration": 2.5})
    tid = trial["id"]
    with live.ws(trial) as p, live.ws(trial, "observer") as o:
        hello = protocol.parse_server(p.recv(timeout=5))
        assert isinstance(hello, protocol.Hello) and hello.reference_moves is True
        assert hello.reference == (2.3, 1.4)
        assert recv(o, "hello")["reference_moves"] is True
        send(p, type="ping")
        live.act(tid, "start")
        seen = collect(p, lambda m: m["type"] == "frame" and m["t"] > 1.2)
        with live.ws(trial, "observer") as late:
            moved = recv(late, "hello")
            assert tuple(moved["reference"]) != (2.3, 1.4)
            assert 0.3 - 1e-9 <= math.dist(moved["reference"], (2.3, 1.4)) <= 0.5 + 1e-9
        seen += until_finished(p)
        watched = until_finished(o, ping=False)  # read after the end: the socket closed
    recorded = recorded_qr(live, tid)
    for frames in (seen, watched):
        assert frames and all("qr" in f for f in frames)
        for f in frames:  # the tick's q_r (samples.csv: 12 significant digits)
            assert math.dist(f["qr"], recorded[f["k"]]) < 1e-9, (f["k"], f["qr"])
    values = {tuple(f["qr"]) for f in watched}
    assert len(values) == 3, values  # the start, then two jumps
    jumps = [f["t"] for a, f in itertools.pairwise(watched) if a["qr"] != f["qr"]]
    assert len(jumps) == 2 and 1.0 <= jumps[0] < 2.0 <= jumps[1], jumps
    assert moved["reference"] in [list(v) for v in values]


def test_a_display_delay_leaves_q_r_on_time(live: Live) -> None:
    """Under display.delay = 0.5 s the participant's frames are 0.5 s late, q_r in them is
    not: frames showing a tick before the jump (k < 100) already carry the jumped q_r."""
    overrides = {**STEPS, "reference.moves": 1, "sim.duration": 1.8, "display.delay": 0.5}
    trial = live.create(overrides=overrides)
    with live.ws(trial) as p:
        assert recv(p, "hello")["reference_moves"] is True
        send(p, type="ping")
        live.act(trial["id"], "start")
        seen = until_finished(p)
    recorded = recorded_qr(live, trial["id"])
    start, jumped = recorded[0], recorded[100]
    assert start != jumped and recorded[99] == start  # the jump at t = 1.0 s, tick 100
    early = [f for f in seen if 50 <= f["k"] < 100 and math.dist(f["qr"], jumped) < 1e-9]
    assert early, [(f["k"], f["qr"]) for f in seen if f["k"] >= 40][:10]
    # Their z is the shown tick's (late), not the newest one's.
    assert all(f["t"] == pytest.approx(f["k"] * 0.01) for f in early)


def test_a_still_reference_is_said_to_stay_and_no_frame_carries_it(live: Live) -> None:
    trial = live.create()
    with live.ws(trial) as p, live.ws(trial, "observer") as o:
        hello = recv(p, "hello")
        assert hello["reference_moves"] is False and hello["reference"] == [2.3, 1.4]
        assert recv(o, "hello")["reference_moves"] is False
        send(p, type="ping")
        live.act(trial["id"], "start")
        for ws, ping in ((p, True), (o, False)):
            frames = collect(ws, lambda m: m.get("k", 0) > 20, ping)
            assert frames and not any("qr" in f for f in frames)
    live.act(trial["id"], "stop")
    # A participant not shown q_r is not told whether it moves.
    hidden = live.create(overrides={**STEPS, "display.reference": False})
    with live.ws(hidden) as p:
        hello = recv(p, "hello")
        assert "reference" not in hello and "reference_moves" not in hello
        send(p, type="ping")
        live.act(hidden["id"], "start")
        frames = collect(p, lambda m: m.get("k", 0) > 20)
        assert frames and not any("qr" in f for f in frames)
    live.act(hidden["id"], "stop")
