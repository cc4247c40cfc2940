"""The app in the test process, without a socket: ``create_app`` of a tmp-folder Settings
behind Starlette's TestClient (an ``httpx.Client`` whose transport calls the ASGI app, with
the lifespan run and websockets through ``websocket_connect``). For the fast tests of the
api modules, which mutation testing runs (docs/testing.md); the live-server tests that need
a real socket or process use ``tests/servers.py``."""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import anyio
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketTestSession
from starlette.websockets import WebSocketDisconnect

from server.api.app import create_app
from server.api.deps import Server
from tests.servers import TOKEN, TrialCalls, settings, trial_token

#: The address the in-process app says it is bound to; TestClient sends it as ``Host``.
BASE = "http://127.0.0.1:8000"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@dataclass
class App(TrialCalls):
    """An app running in this process: its REST client, its folders, its state."""

    http: TestClient
    tmp: Path
    poll = 0.02  # no socket between: read the state more often

    @property
    def server(self) -> Server:
        server: Server = self.http.app.state.server  # type: ignore[attr-defined]
        return server

    def ws(
        self,
        trial: dict[str, Any],
        role: str = "participant",
        token: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> WebSocketTestSession:
        tok = (
            token if token is not None else (trial_token(trial) if role == "participant" else TOKEN)
        )
        return self.http.websocket_connect(
            f"/ws/trials/{trial['id']}?role={role}&token={tok}", headers=dict(headers or {})
        )


@contextlib.contextmanager
def in_process(tmp: Path, auth: bool = True, **kw: Any) -> Iterator[App]:
    """The app of ``settings(tmp, 8000, **kw)`` with its lifespan running; its client sends
    the experimenter token unless ``auth`` is false."""
    app = create_app(settings(tmp, 8000, **kw))
    with TestClient(app, base_url=BASE, headers=AUTH if auth else None) as http:
        yield App(http, tmp)


def message(ws: WebSocketTestSession, kind: str | None = None, timeout: float = 5.0) -> Any:
    """The next message the server sent on ``ws`` (of ``kind``, skipping others), parsed;
    ``WebSocketDisconnect`` (with its code and reason) once the server closed it; an
    assertion error after ``timeout`` s without one."""
    end = time.monotonic() + timeout

    async def get() -> Any:
        with anyio.fail_after(max(0.01, end - time.monotonic())):
            return await ws._send_rx.receive()

    while True:
        try:
            msg = ws.portal.call(get)
        except TimeoutError:
            raise AssertionError(f"no {kind or 'message'} within {timeout} s") from None
        ws._raise_on_close(msg)
        data = json.loads(msg["text"])
        if kind is None or data["type"] == kind:
            return data


def closed(ws: WebSocketTestSession, timeout: float = 5.0) -> WebSocketDisconnect:
    """Read until the server closes ``ws``; the close (``.code``, ``.reason``)."""
    try:
        while True:
            message(ws, timeout=timeout)
    except WebSocketDisconnect as close:
        return close
