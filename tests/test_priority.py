"""The experimenter's urgent routes first (server/api/priority.py): which requests are
urgent, the websocket sends waiting for them (at most HOLD), and the middleware marking an
estop in flight on the app's Priority."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from starlette.requests import Request

from server.api.priority import HOLD, SCOPE_KEY, Priority, Urgent, urgent
from tests.apps import App, in_process


@pytest.mark.parametrize(
    ("method", "path", "expected"),
    [
        ("POST", "/api/estop", True),
        ("POST", "/api/trials/abc123/estop", True),
        ("POST", "/api/trials/abc123/pause", True),
        ("POST", "/api/trials/abc123/stop", True),
        ("POST", "/api/trials/abc123/start", False),
        ("POST", "/api/trials/abc123/resume", False),
        ("GET", "/api/trials/abc123/estop", False),
        ("POST", "/api/trials/a/b/estop", False),
        ("POST", "/api/trials//estop", False),
        ("POST", "/api/estop/x", False),
        ("POST", "/x/api/estop", False),
        ("GET", "/api/trials", False),
    ],
)
def test_the_emergency_stops_pause_and_stop_are_urgent(
    method: str, path: str, expected: bool
) -> None:
    assert urgent(method, path) is expected


def test_a_send_waits_until_the_urgent_requests_are_done() -> None:
    async def run() -> list[str]:
        p = Priority(hold=10.0)
        order: list[str] = []
        p.begin()
        p.begin()

        async def sender() -> None:
            await p.turn()
            order.append("sent")

        task = asyncio.create_task(sender())
        for _ in range(5):
            await asyncio.sleep(0)
        order.append("first done")
        p.end()
        for _ in range(5):
            await asyncio.sleep(0)
        order.append("second done")
        p.end()
        for _ in range(5):  # woken by the last end, within a few turns of the loop
            await asyncio.sleep(0)
        assert task.done() and p.urgent == 0
        return order

    assert asyncio.run(run()) == ["first done", "second done", "sent"]


def test_a_send_waits_at_most_hold_and_not_at_all_when_nothing_is_urgent() -> None:
    async def run() -> tuple[bool, bool]:
        p = Priority(hold=0.01)
        await asyncio.wait_for(p.turn(), 5.0)  # nothing urgent
        p.begin()
        waited = asyncio.create_task(p.turn())
        await asyncio.sleep(0)
        pending = not waited.done()
        await asyncio.wait_for(waited, 5.0)  # the hold ends it
        p.end()
        p.end()  # one end too many stays at zero
        return pending, p.urgent == 0

    assert asyncio.run(run()) == (True, True)
    assert 0 < HOLD <= 0.05


def test_the_middleware_holds_the_fan_out_while_an_urgent_request_runs() -> None:
    seen: list[tuple[str, int, Any, Any]] = []
    p = Priority()

    async def app(scope: Any, receive: Any, send: Any) -> None:
        seen.append((scope["path"], p.urgent, receive, send))

    mw = Urgent(app, p)

    async def run() -> None:
        await mw({"type": "http", "method": "POST", "path": "/api/estop"}, "r1", "s1")
        await mw({"type": "http", "method": "GET", "path": "/api/load"}, "r2", "s2")
        await mw({"type": "websocket", "path": "/api/estop"}, "r3", "s3")

    asyncio.run(run())
    assert seen == [
        ("/api/estop", 1, "r1", "s1"),
        ("/api/load", 0, "r2", "s2"),
        ("/api/estop", 0, "r3", "s3"),
    ]
    assert p.urgent == 0


def test_an_urgent_request_that_fails_is_no_longer_in_flight() -> None:
    p = Priority()

    async def app(scope: Any, receive: Any, send: Any) -> None:
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        asyncio.run(Urgent(app, p)({"type": "http", "method": "POST", "path": "/api/estop"}, 0, 0))
    assert p.urgent == 0


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with in_process(tmp_path, max_trials=4) as a:
        yield a


def test_an_estop_answers_paused_and_its_event_is_stored(app: App) -> None:
    t = app.create("fast", operator="proportional", overrides={"sim.duration": 30.0})["id"]
    app.act(t, "start")
    r = app.http.post(f"/api/trials/{t}/estop")
    assert r.status_code == 200 and r.json()["state"] == "paused"
    assert r.json()["pause_reason"] == "estop"
    kinds = [e["kind"] for e in app.http.get(f"/api/trials/{t}/events").json()]
    assert kinds[-1] == "estop"
    assert app.http.post("/api/estop").json() == {"stopped": [t]}
    assert app.server.priority.urgent == 0
    app.act(t, "stop")


def test_a_websocket_send_goes_after_the_urgent_requests() -> None:
    from server.api.stream import _sender

    class Socket:
        def __init__(self) -> None:
            self.sent: list[str] = []

        async def send_text(self, text: str) -> None:
            self.sent.append(text)

    async def run() -> list[str]:
        p, ws = Priority(hold=10.0), Socket()
        send = _sender(ws, p)  # type: ignore[arg-type]
        await send("a")
        p.begin()
        task = asyncio.create_task(send("b"))
        for _ in range(5):
            await asyncio.sleep(0)
        ws.sent.append("estop answered")
        p.end()
        await task
        # A request in flight that this client waited for already: it does not wait again.
        p.hold = 0.001
        p.begin()
        await send("c")  # waits the hold once
        task = asyncio.create_task(send("d"))
        await asyncio.sleep(0)
        assert task.done()  # no second wait for the same request
        p.begin()
        task = asyncio.create_task(send("e"))
        await asyncio.sleep(0)
        pending = not task.done()  # a new request: it waits again
        p.end()
        p.end()
        await task
        assert pending
        return ws.sent

    assert asyncio.run(run()) == ["a", "estop answered", "b", "c", "d", "e"]


def test_an_urgent_request_awaiting_a_worker_is_set_aside_meanwhile() -> None:
    p = Priority(hold=10.0)
    seen: list[tuple[str, int, int]] = []

    async def app(scope: Any, receive: Any, send: Any) -> None:
        seen.append(("route", p.urgent, p.begun))

        async def worker() -> str:
            seen.append(("worker", p.urgent, p.begun))
            return "landed"

        assert await p.away(scope, worker()) == "landed"
        seen.append(("answer", p.urgent, p.begun))

    async def run() -> None:
        await Urgent(app, p)({"type": "http", "method": "POST", "path": "/api/estop"}, 0, 0)

    asyncio.run(run())
    # Not in flight while the worker answers; in flight again for the answer, not begun again.
    assert seen == [("route", 1, 1), ("worker", 0, 1), ("answer", 1, 1)]
    assert p.urgent == 0


def test_a_request_set_aside_comes_back_beside_another_in_flight() -> None:
    """Two estops in flight: one awaiting its worker leaves one in flight, and both are in
    flight again once it has its reply (a count, not a flag). A starlette Request is a
    Mapping of its scope, so ``away`` takes one as it takes the scope."""
    p = Priority(hold=10.0)
    scope = {"type": "http", "method": "POST", "path": "/api/estop", SCOPE_KEY: True}
    p.begin()
    p.begin()
    seen: list[int] = []

    async def worker() -> None:
        seen.append(p.urgent)

    asyncio.run(p.away(Request(scope), worker()))
    assert seen == [1] and p.urgent == 2
    p.end()
    p.end()
    assert p.urgent == 0


def test_a_send_waiting_for_an_urgent_request_goes_once_it_awaits_a_worker() -> None:
    async def run() -> list[str]:
        p = Priority(hold=10.0)
        order: list[str] = []
        reply: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        scope = {"type": "http", "method": "POST", "path": "/api/estop"}

        async def app(scope: Any, receive: Any, send: Any) -> None:
            await p.away(scope, reply)
            order.append("answered")

        p_task = asyncio.create_task(Urgent(app, p)(scope, 0, 0))
        await asyncio.sleep(0)  # the request is in flight, then awaits its worker

        async def sender() -> None:
            await p.turn()
            order.append("sent")

        s_task = asyncio.create_task(sender())
        for _ in range(5):
            await asyncio.sleep(0)
        order.append("worker replies")
        reply.set_result(None)
        await asyncio.gather(p_task, s_task)
        return order

    assert asyncio.run(run()) == ["sent", "worker replies", "answered"]


def test_a_request_not_counted_urgent_is_not_set_aside() -> None:
    async def run() -> tuple[int, int]:
        p = Priority()
        p.begin()  # another urgent request in flight

        async def work() -> int:
            return p.urgent

        during = await p.away({"type": "http", "method": "GET", "path": "/api/load"}, work())
        return during, p.urgent

    assert asyncio.run(run()) == (1, 1)


def test_an_estop_route_sets_its_request_aside(app: App, monkeypatch: pytest.MonkeyPatch) -> None:
    t = app.create("fast", operator="proportional", overrides={"sim.duration": 30.0})["id"]
    app.act(t, "start")
    p = app.server.priority
    during: list[int] = []  # urgent requests in flight while each route awaits its landing
    away = p.away

    async def counted(scope: Any, work: Any) -> Any:
        async def landing() -> Any:
            result = await work
            during.append(p.urgent)
            return result

        return await away(scope, landing())

    monkeypatch.setattr(p, "away", counted)
    assert app.http.post(f"/api/trials/{t}/estop").status_code == 200
    assert app.http.post("/api/estop").json() == {"stopped": [t]}
    assert during == [0, 0] and p.urgent == 0
    app.act(t, "stop")
