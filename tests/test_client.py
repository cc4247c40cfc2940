"""``hrn operate``'s client (server/client.py): a trial link driven against a websockets
server of the test's own on 127.0.0.1 (what it sends, measures and prints, and what it does
when the trial ends between a frame and its answer), and a whole session link walked against
a REST API of the test's own (httpx's MockTransport) with its trial on such a server."""

from __future__ import annotations

import asyncio
import io
import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
import pytest
from websockets.asyncio.server import ServerConnection, serve

from server import client
from server.operator import Idle, Precision, Proportional, Replay, Waypoints
from server.scenario import ScenarioError
from server.transfer import transfer

HELLO = {
    "type": "hello",
    "trial": "t1",
    "state": "running",
    "role": "participant",
    "reference": [1.0, 1.0],
    "heartbeat": 1.0,
    "rate": 100.0,
    "vmax": 0.2,
}


async def _run_against(handler: object) -> client.Report:
    async with serve(handler, "127.0.0.1", 0) as server:  # type: ignore[arg-type]
        port = next(iter(server.sockets)).getsockname()[1]
        return await asyncio.wait_for(
            client.operate(f"http://127.0.0.1:{port}/?trial=t1&token=x", "proportional"), 10
        )


def test_a_trial_that_ends_right_after_its_last_frame_ends_the_run_without_an_error() -> None:
    # The server sends its last frame and closes at once (the trial finished): the client's
    # answer to that frame meets a closed socket. That is the trial's end, not a crash
    # (it used to raise ConnectionClosedOK out of hrn operate, a session walk left mid-way).
    async def handler(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps(HELLO).decode())
        frame = {"type": "frame", "t": 0.01, "seq": -1, "z": [0.0, 0.0]}
        await ws.send(orjson.dumps(frame).decode())
        await ws.close(1000, "trial finished")

    report = asyncio.run(_run_against(handler))
    assert report.trial == "t1" and report.frames == 1
    assert report.commands == 0  # the one answer could not go out, and is not counted


def test_what_arrived_before_the_close_is_still_read() -> None:
    # The last frame, the status that the trial finished and the close arrive together: the
    # run ends with the state the status gave, whether or not the answer to the frame went out.
    async def handler(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps(HELLO).decode())
        await ws.send(
            orjson.dumps({"type": "frame", "t": 0.5, "seq": -1, "z": [0.2, 0.1]}).decode()
        )
        status = {"type": "status", "state": "finished", "t": 0.5, "reason": "duration"}
        await ws.send(orjson.dumps(status).decode())
        await ws.close(1000, "trial finished")

    report = asyncio.run(_run_against(handler))
    assert (report.state, report.frames, report.z, report.t) == ("finished", 1, (0.2, 0.1), 0.5)


# -- the link, the report, the model: what hrn operate reads and prints ----------------------


def test_a_participant_link_becomes_its_trials_websocket() -> None:
    assert client.websocket_url("http://h:1/?trial=T1&token=a+b") == (
        "ws://h:1/ws/trials/T1?role=participant&token=a+b"
    )
    assert client.websocket_url("https://h/?token=k&trial=T") == (
        "wss://h/ws/trials/T?role=participant&token=k"
    )
    for ws in ("ws://h/ws/trials/T?role=participant&token=k", "wss://h/x"):
        assert client.websocket_url(ws) == ws


@pytest.mark.parametrize("url", ["ftp://h/?trial=T&token=k", "h:1/?trial=T&token=k"])
def test_a_link_of_another_scheme_is_refused_naming_it(url: str) -> None:
    with pytest.raises(client.OperateError) as e:
        client.websocket_url(url)
    assert str(e.value) == (
        f"expected an http(s):// participant link or a ws(s):// URL, got {url!r}"
    )


@pytest.mark.parametrize("url", ["http://h/?trial=T", "http://h/?token=k", "http://h/"])
def test_a_link_without_trial_or_token_is_refused(url: str) -> None:
    with pytest.raises(client.OperateError) as e:
        client.websocket_url(url)
    assert str(e.value) == (
        f"the link must carry ?trial=ID&token=T (the participant_url of a trial), got {url!r}"
    )


def test_a_session_link_gives_base_session_and_token() -> None:
    assert client.session_link("http://h:8/?session=S&token=k") == ("http://h:8", "S", "k")
    assert client.session_link("https://h/app/?token=k&session=S") == ("https://h/app", "S", "k")
    for bad in ("ws://h/?session=S&token=k", "http://h/?session=S", "http://h/?token=k"):
        with pytest.raises(client.OperateError) as e:
            client.session_link(bad)
        assert str(e.value) == (
            "expected a session link http(s)://HOST/?session=ID&token=T (the session_url "
            f"of an enrolment), got {bad!r}"
        )


def test_answers_are_json_inline_or_in_a_file(tmp_path: Path) -> None:
    assert client.read_answers(None) == {}
    assert client.read_answers(' {"a": 1}') == {"a": 1}
    f = tmp_path / "a.json"
    f.write_text('{"b": "x"}', encoding="utf-8")
    assert client.read_answers(str(f)) == {"b": "x"}
    missing = str(tmp_path / "none.json")
    with pytest.raises(client.OperateError) as e:
        client.read_answers(missing)
    assert str(e.value) == (
        f"--answers: expected a JSON object or a file holding one, got {missing!r} "
        "(No such file or directory)"
    )
    with pytest.raises(client.OperateError, match=r"^--answers: not JSON: "):
        client.read_answers("{nope")
    f.write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(client.OperateError) as e:
        client.read_answers(str(f))
    assert str(e.value) == "--answers: expected a JSON object from item name to value, got list"


def test_a_questionnaire_is_answered_as_given_and_the_rest_at_the_midpoint() -> None:
    items: list[dict[str, Any]] = [
        {"kind": "tlx", "name": "mental"},
        {"kind": "likert", "name": "sure", "points": 5},
    ]
    assert client.answers_for(items, {}) == {"mental": 50, "sure": 3}
    assert client.answers_for(items, {"sure": 1, "other": 9}) == {"mental": 50, "sure": 1}


def test_the_report_as_json_and_as_text() -> None:
    empty = client.Report(trial="t", state="created")
    assert empty.as_dict() == {
        "trial": "t", "state": "created", "t": 0.0, "z": None, "distance": None,
        "frames": 0, "commands": 0, "round_trip_p50": None, "round_trip_p99": None,
        "ping_p50": None, "ping_p99": None, "errors": [],
    }  # fmt: skip
    assert empty.text() == (
        "trial t: created at t = 0.00 s; z unknown\n"
        "  0 frames, 0 commands\n"
        "  command-to-frame round trip p50 n/a, p99 n/a (0 commands)\n"
        "  websocket ping p50 n/a, p99 n/a"
    )
    r = client.Report(trial="t", state="finished", t=2.5, z=(0.3, 0.4), reference=(0.0, 0.0),
                      frames=10, commands=9, round_trips=[i / 1e3 for i in range(1, 102)],
                      pings=[0.002, 0.004])  # fmt: skip
    d = r.as_dict()
    assert d["z"] == [0.3, 0.4] and d["distance"] == pytest.approx(0.5)
    # 1 ms ... 101 ms: the median is 51 ms, the 99th percentile 100 ms
    assert (d["round_trip_p50"], d["round_trip_p99"]) == pytest.approx((0.051, 0.1))
    assert (d["ping_p50"], d["ping_p99"]) == pytest.approx((0.003, 0.00398))
    assert r.text() == (
        "trial t: finished at t = 2.50 s; z = (0.300, 0.400), 0.500 m from q_r\n"
        "  10 frames, 9 commands\n"
        "  command-to-frame round trip p50 51.0 ms, p99 100.0 ms (101 commands)\n"
        "  websocket ping p50 3.0 ms, p99 4.0 ms"
    )
    no_ref = client.Report(z=(0.1, 0.2))
    assert no_ref.as_dict()["distance"] is None and "z unknown" in no_ref.text()


def test_the_model_is_built_from_what_hello_shows() -> None:
    m = client.model_from_hello("proportional:gain=2", HELLO)
    assert isinstance(m, Proportional)
    # u_h = sat_vmax(K (q_r - z)) with the trial's vmax 0.2, on the frame period 1/rate
    qr = np.array(HELLO["reference"])
    np.testing.assert_allclose(m.command(0.0, np.array([0.95, 1.0]), qr), [0.1, 0.0])
    np.testing.assert_allclose(m.command(0.01, np.array([0.0, 1.0]), qr), [0.2, 0.0])
    fast = client.model_from_hello("proportional:gain=2,vmax=0.5", HELLO)
    np.testing.assert_allclose(fast.command(0.0, np.array([0.0, 1.0]), qr), [0.5, 0.0])
    assert isinstance(client.model_from_hello("waypoints:points=[[0,0]]", HELLO), Waypoints)
    mcruer = client.model_from_hello("precision:gain=2,lead=0.5,neuromuscular=0.1", HELLO)
    assert isinstance(mcruer, Precision) and mcruer.vmax == 0.2  # the trial's limit
    assert mcruer.unit == transfer("precision", 0.01, 1.0, 0.0, 0.0, 0.5, 0.1)  # 1/rate
    assert isinstance(client.model_from_hello("none", {**HELLO, "reference": None}), Idle)
    with pytest.raises(client.OperateError) as e:
        client.model_from_hello("proportional", {**HELLO, "reference": None})
    assert str(e.value) == "this trial does not show q_r to participants: a model cannot aim"
    with (
        pytest.raises(client.OperateError, match="waypoints")
        if False
        else pytest.raises(client.OperateError)
    ):
        client.model_from_hello("waypoints", {k: v for k, v in HELLO.items() if k != "reference"})
    with pytest.raises(client.OperateError) as e:
        client.model_from_hello("replay", HELLO)
    assert str(e.value) == "replay needs a file: replay:file=out/samples.csv"
    with pytest.raises(ScenarioError) as s:
        client.model_from_hello("proportional:gain=-1", HELLO)
    assert "--operator" in str(s.value) and "not a valid operator model" in str(s.value)


def test_a_replay_model_plays_its_file(tmp_path: Path) -> None:
    f = tmp_path / "samples.csv"
    f.write_text("t,uh_x,uh_y\n0.0,0.1,0.2\n", encoding="utf-8")
    assert isinstance(client.model_from_hello(f"replay:file={f}", HELLO), Replay)


# -- operate against a websockets server of the test's own ------------------------------------


def test_a_refusal_or_an_unexpected_first_message_is_an_error() -> None:
    async def refuse(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps({"type": "error", "message": "bad token"}).decode())

    with pytest.raises(client.OperateError) as e:
        asyncio.run(_run_against(refuse))
    assert str(e.value) == "refused: bad token"

    async def frame_first(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps({"type": "frame", "t": 0.0, "seq": -1, "z": [0, 0]}).decode())

    with pytest.raises(client.OperateError) as e:
        asyncio.run(_run_against(frame_first))
    assert str(e.value) == "expected a hello message first, got 'frame'"


def test_a_trial_that_hides_z_cannot_be_operated() -> None:
    async def handler(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps(HELLO).decode())
        await ws.send(orjson.dumps({"type": "frame", "t": 0.0, "seq": -1, "z": None}).decode())
        await ws.wait_closed()

    with pytest.raises(client.OperateError) as e:
        asyncio.run(_run_against(handler))
    assert str(e.value) == "this trial does not show z to participants"


def test_every_frame_is_answered_with_the_models_command_and_round_trips_measured() -> None:
    got: list[dict[str, Any]] = []

    async def handler(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps({**HELLO, "heartbeat": 0.4}).decode())
        z = [0.0, 1.0]
        await ws.send(orjson.dumps({"type": "frame", "t": 0.0, "seq": -1, "z": z}).decode())
        async for raw in ws:
            msg = orjson.loads(raw)
            got.append(msg)
            if msg["type"] == "ping":
                await ws.send(orjson.dumps({"type": "pong", "id": msg.get("id")}).decode())
                await ws.send(orjson.dumps({"type": "pong", "id": 99}).decode())  # not ours
            elif msg["type"] == "command":
                if msg["seq"] == 2:
                    await ws.send(orjson.dumps({"type": "error", "message": "slow"}).decode())
                    status = {"type": "status", "state": "finished", "t": 0.03, "reason": "d"}
                    await ws.send(orjson.dumps(status).decode())
                    return
                # the next frame applies this command (and, for seq 1, all before it)
                t = 0.01 * (msg["seq"] + 1)
                frame = {"type": "frame", "t": t, "seq": msg["seq"], "z": z}
                await ws.send(orjson.dumps(frame).decode())

    log = io.StringIO()

    async def run() -> client.Report:
        async with serve(handler, "127.0.0.1", 0) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            url = f"http://127.0.0.1:{port}/?trial=t1&token=x"
            return await asyncio.wait_for(client.operate(url, "proportional:gain=2", log=log), 10)

    report = asyncio.run(run())
    commands = [m for m in got if m["type"] == "command"]
    assert [m["seq"] for m in commands] == [0, 1, 2]
    for m in commands:  # toward q_r = (1, 1) from (0, 1), capped at the trial's vmax
        assert (m["vx"], m["vy"]) == pytest.approx((0.2, 0.0))
    pings = [m for m in got if m["type"] == "ping"]
    assert pings and pings[0].get("id") == 0  # the first ping is a measured one
    assert (report.state, report.t, report.frames, report.commands) == ("finished", 0.03, 3, 3)
    assert len(report.round_trips) == 2 and all(0 < x < 10 for x in report.round_trips)
    assert len(report.pings) == 1 and 0 < report.pings[0] < 10
    assert report.errors == [{"type": "error", "message": "slow"}]
    assert report.reference == (1.0, 1.0) and report.z == (0.0, 1.0)
    assert log.getvalue().splitlines() == ["server: slow", "t = 0.03 s: finished (d)"]


def test_a_created_trial_says_it_waits_or_calls_ready_and_frames_are_not_answered() -> None:
    got: list[str] = []

    async def handler(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps({**HELLO, "state": "created", "heartbeat": 0.2}).decode())
        await ws.send(orjson.dumps({"type": "frame", "t": 0.0, "seq": -1, "z": [0, 0]}).decode())
        async for raw in ws:
            got.append(orjson.loads(raw)["type"])
            if len(got) >= 3:  # pings keep coming while nothing is to be answered
                status = {"type": "status", "state": "interrupted", "t": 0.0}
                await ws.send(orjson.dumps(status).decode())
                return

    async def run(**kw: Any) -> client.Report:
        async with serve(handler, "127.0.0.1", 0) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            url = f"ws://127.0.0.1:{port}/ws/trials/t1?role=participant&token=x"
            return await asyncio.wait_for(client.operate(url, **kw), 10)

    log = io.StringIO()
    report = asyncio.run(run(log=log))
    assert (report.state, report.frames, report.commands) == ("interrupted", 1, 0)
    assert got[:3] == ["ping", "ping", "ping"]
    assert log.getvalue().splitlines() == [
        "trial t1 is created: waiting for the experimenter to start it",
        "t = 0.00 s: interrupted (None)",
    ]
    called: list[bool] = []

    async def ready() -> None:
        called.append(True)

    got.clear()
    log = io.StringIO()
    assert asyncio.run(run(log=log, ready=ready)).state == "interrupted"
    assert called == [True] and "waiting" not in log.getvalue()


def test_a_duration_ends_the_run_while_the_trial_goes_on() -> None:
    async def handler(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps({**HELLO, "heartbeat": 0.2}).decode())
        await ws.wait_closed()

    async def run() -> client.Report:
        async with serve(handler, "127.0.0.1", 0) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            url = f"http://127.0.0.1:{port}/?trial=t1&token=x"
            return await asyncio.wait_for(client.operate(url, duration=0.2), 10)

    report = asyncio.run(run())
    assert (report.state, report.frames) == ("running", 0)


def test_hrn_operate_prints_the_report_or_the_refusal(capsys: pytest.CaptureFixture[str]) -> None:
    assert client.main("http://h/?trial=T&token=k", None, None, False, answers="{}") == 2
    assert capsys.readouterr().err == (
        "error: --answers is for a session link (?session=ID&token=T)\n"
    )
    assert client.main("ftp://h/", None, None, False) == 1
    assert capsys.readouterr().err.startswith("error: expected an http(s)://")
    assert client.main("ws://127.0.0.1:9/ws/trials/T?token=k", None, None, True) == 1
    assert capsys.readouterr().err.startswith("error: cannot connect to ws://127.0.0.1:9/")


# -- a whole session: the REST walk (httpx's MockTransport) and its trial (websockets) -------


class Server:
    """A study session's REST API as the walk sees it: the views it answers in turn, and
    every call it got."""

    def __init__(self, views: list[dict[str, Any]], monkeypatch: pytest.MonkeyPatch) -> None:
        self.views = list(views)
        self.calls: list[tuple[str, str, Any, str]] = []
        self.failures: list[httpx.Response | Exception] = []
        real = httpx.AsyncClient

        def handle(request: httpx.Request) -> httpx.Response:
            body = json.loads(request.content) if request.content else None
            self.calls.append(
                (request.method, request.url.path, body, request.headers["authorization"])
            )
            if self.failures:
                failure = self.failures.pop(0)
                if isinstance(failure, Exception):
                    raise failure
                return failure
            return httpx.Response(200, json=self.views.pop(0))

        def make(**kw: Any) -> httpx.AsyncClient:
            return real(transport=httpx.MockTransport(handle), **kw)

        monkeypatch.setattr(httpx, "AsyncClient", make)


def view(kind: str, index: int, **step: Any) -> dict[str, Any]:
    return {"state": "active", "current": {"index": index, "kind": kind, **step}}


DONE = {"state": "finished", "progress": [5, 5], "current": {"index": 5, "kind": "done"}}
QUESTIONS = {"items": [{"kind": "tlx", "name": "mental"},
                       {"kind": "likert", "name": "sure", "points": 7}]}  # fmt: skip


def test_a_session_is_walked_step_by_step_to_its_end(monkeypatch: pytest.MonkeyPatch) -> None:
    trial_msgs: list[dict[str, Any]] = []
    rest: Server

    async def handler(ws: ServerConnection) -> None:
        assert ws.request is not None
        trial_msgs.append({"path": ws.request.path})
        await ws.send(orjson.dumps({**HELLO, "state": "created", "heartbeat": 0.4}).decode())
        for _ in range(50):  # the walk posts ready once connected
            if any(c[2] == {"ready": True} for c in rest.calls):
                break
            await asyncio.sleep(0.01)
        status = {"type": "status", "state": "finished", "t": 1.0, "reason": "duration"}
        await ws.send(orjson.dumps(status).decode())

    async def run() -> tuple[dict[str, Any], str]:
        async with serve(handler, "127.0.0.1", 0) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            out = io.StringIO()
            url = f"http://127.0.0.1:{port}/?session=S1&token=tok"
            end = await asyncio.wait_for(client.walk(url, None, {"sure": 6, "x": 1}, out=out), 10)
            return end, out.getvalue()

    trial = view("trial", 2, state="created", condition="delay", operator="none",
                 websocket="/ws/trials/T9", participant_token="ptok")  # fmt: skip
    rest = Server(
        [
            view("consent", 0),
            view("instructions", 1),
            trial,
            {**trial, "current": {**trial["current"], "state": "ready"}},  # ready's answer
            view("questionnaire", 3, data=QUESTIONS),
            view("trial", 4, state="interrupted", trial="T8"),
            DONE,
        ],
        monkeypatch,
    )
    end, out = asyncio.run(run())
    assert end == DONE
    assert [c[:3] for c in rest.calls] == [
        ("GET", "/api/sessions/S1", None),
        ("POST", "/api/sessions/S1/steps/0", {"accept": True, "scripted": True}),
        ("POST", "/api/sessions/S1/steps/1", {}),
        ("POST", "/api/sessions/S1/steps/2", {"ready": True}),
        ("GET", "/api/sessions/S1", None),
        ("POST", "/api/sessions/S1/steps/3", {"answers": {"mental": 50, "sure": 6}}),
        ("POST", "/api/sessions/S1/steps/4", {"repeat": True}),
    ]
    assert {c[3] for c in rest.calls} == {"Bearer tok"}
    assert trial_msgs == [{"path": "/ws/trials/T9?role=participant&token=ptok"}]
    lines = [json.loads(x) for x in out.splitlines()]
    assert lines[:2] == [{"step": 0, "kind": "consent"}, {"step": 1, "kind": "instructions"}]
    assert {k: lines[2][k] for k in ("step", "kind", "condition", "operator", "state", "t")} == {
        "step": 2, "kind": "trial", "condition": "delay", "operator": "none",
        "state": "finished", "t": 1.0,
    }  # fmt: skip
    assert lines[3] == {"step": 3, "kind": "questionnaire", "answers": {"mental": 50, "sure": 6}}
    assert lines[4] == {"step": 4, "kind": "trial", "repeat": "T8"}
    assert lines[5] == {"session": "S1", "state": "finished", "progress": [5, 5]}


def test_a_trial_step_without_an_operator_model_says_how_to_give_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    Server([view("practice", 0, state="created", condition="warm")], monkeypatch)
    with pytest.raises(client.OperateError) as e:
        asyncio.run(client.walk("http://h/?session=S&token=k"))
    assert str(e.value) == (
        "step 0 (practice, condition 'warm'): no operator model: give --operator, or an "
        "operator to the study's condition"
    )


def test_a_step_the_walk_does_not_know_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    Server([view("done", 3)], monkeypatch)
    with pytest.raises(client.OperateError) as e:
        asyncio.run(client.walk("http://h/?session=S&token=k"))
    assert str(e.value) == "step 3: a done step while the session is active"


def test_a_walk_gives_up_after_its_duration(monkeypatch: pytest.MonkeyPatch) -> None:
    Server([view("consent", 0)], monkeypatch)
    with pytest.raises(client.OperateError) as e:
        asyncio.run(client.walk("http://h/?session=S&token=k", duration=-1.0))
    assert str(e.value) == "gave up after -1.0 s at step 0 (consent)"


def test_a_session_that_is_not_active_is_returned_at_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rest = Server([{"state": "withdrawn", "progress": [1, 5]}], monkeypatch)
    out = io.StringIO()
    end = asyncio.run(client.walk("https://h/?session=S&token=k", out=out))
    assert end["state"] == "withdrawn" and len(rest.calls) == 1
    assert json.loads(out.getvalue()) == {"session": "S", "state": "withdrawn",
                                          "progress": [1, 5]}  # fmt: skip


def test_a_refused_call_names_the_call_its_status_and_detail(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rest = Server([], monkeypatch)
    rest.failures = [httpx.Response(409, json={"detail": "not your step"})]
    with pytest.raises(client.OperateError) as e:
        asyncio.run(client.walk("http://h/?session=S&token=k"))
    assert str(e.value) == "GET /api/sessions/S: 409: not your step"
    rest.failures = [httpx.Response(500, text="<html>oops")]
    with pytest.raises(client.OperateError) as e:
        asyncio.run(client.walk("http://h/?session=S&token=k"))
    assert str(e.value) == "GET /api/sessions/S: 500: <html>oops"
    rest.failures = [httpx.Response(400, json={"x": 1})]
    with pytest.raises(client.OperateError) as e:
        asyncio.run(client.walk("http://h/?session=S&token=k"))
    assert str(e.value) == "GET /api/sessions/S: 400: None"


def test_a_server_that_restarts_is_waited_for_then_given_up_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    sleeps: list[float] = []

    async def no_wait(s: float) -> None:
        sleeps.append(s)

    monkeypatch.setattr(asyncio, "sleep", no_wait)
    rest = Server([{"state": "finished", "progress": [1, 1]}], monkeypatch)
    rest.failures = [httpx.ConnectError("refused"), httpx.ConnectError("refused")]
    assert asyncio.run(client.walk("http://h/?session=S&token=k"))["state"] == "finished"
    assert sleeps == [0.5, 0.5] and len(rest.calls) == 3
    monkeypatch.setattr(client, "RECONNECT_SECONDS", -1.0)
    rest.failures = [httpx.ConnectError("down")]
    with pytest.raises(client.OperateError) as e:
        asyncio.run(client.walk("http://h/?session=S&token=k"))
    assert str(e.value) == "GET /api/sessions/S: the server does not answer: down"


def test_hrn_operate_of_a_session_link_walks_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    Server([DONE, {"state": "withdrawn", "progress": [0, 5]}], monkeypatch)
    assert client.main("http://h/?session=S&token=k", None, None, False, answers="{}") == 0
    assert json.loads(capsys.readouterr().out)["state"] == "finished"
    assert client.main("http://h/?session=S&token=k", None, None, False) == 1  # not finished
    assert client.main("http://h/?session=S&token=k", None, None, False, answers="{") == 1
    assert capsys.readouterr().err.startswith("error: --answers: not JSON")


def test_hrn_operate_of_a_trial_link_prints_its_report(capsys: pytest.CaptureFixture[str]) -> None:
    import threading

    from websockets.sync.server import ServerConnection as SyncConnection
    from websockets.sync.server import serve as sync_serve

    def handler(ws: SyncConnection) -> None:
        ws.send(orjson.dumps(HELLO).decode())
        ws.send(orjson.dumps({"type": "frame", "t": 0.5, "seq": -1, "z": [0.7, 0.6]}).decode())
        status = {"type": "status", "state": "finished", "t": 0.5, "reason": "duration"}
        ws.send(orjson.dumps(status).decode())

    with sync_serve(handler, "127.0.0.1", 0) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        url = f"http://127.0.0.1:{server.socket.getsockname()[1]}/?trial=t1&token=x"
        try:
            assert client.main(url, None, None, True) == 0
            d = json.loads(capsys.readouterr().out)
            assert (d["trial"], d["state"], d["z"], d["frames"]) == (
                "t1",
                "finished",
                [0.7, 0.6],
                1,
            )
            assert d["distance"] == pytest.approx(0.5)
            assert client.main(url, "none", None, False) == 0
            out, err = capsys.readouterr()
            assert out.splitlines()[0] == (
                "trial t1: finished at t = 0.50 s; z = (0.700, 0.600), 0.500 m from q_r"
            )
            assert err == "t = 0.50 s: finished (duration)\n"
        finally:
            server.shutdown()
            thread.join(10)
