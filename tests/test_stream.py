"""The trial websocket against a real uvicorn server: roles, what each sees, commands
(finite, clamped, rate-limited, dead-man), rejoin, and the three disconnect policies."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection

from server import protocol
from tests.servers import Live, recv, send, thread_server

ROBOT_KEYS = {"q", "eta", "xi", "energy", "metrics", "overruns"}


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
        for seq in range(100):
            send(p, type="command", seq=seq, vx=0.01, vy=0.0)
        elapsed = time.monotonic() - t0
        err = recv(p, "error")
        assert err["code"] == "rate-limit" and "20 commands/s" in err["message"]
    live.act(trial["id"], "stop")
    cmds = live.http.get(f"/api/trials/{trial['id']}/commands").json()
    ok = [c for c in cmds if c["status"] == "ok"]
    assert len(cmds) == 100
    assert 2 <= len(ok) <= 2 + 20 * (elapsed + 0.5)  # burst of 0.1 s (min 2) + 20/s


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
