"""The experimenter's urgent actions first: while one is in flight, the fan-out waits.

One event loop serves every socket. At load (many trials, each with its observers) it runs a
websocket send for nearly every client at every display frame, and a request waits behind
every callback that was ready before it, at each of the several loop turns it takes
(parsing, the route, the answer). An emergency stop must not: :class:`Urgent` (ASGI
middleware) marks each request to an ``URGENT`` route as in flight on the server's
:class:`Priority`, and every websocket send (``server.api.stream``) first waits for
:meth:`Priority.turn`, so from the request's first turn on the loop runs little but it. A
send waits at most ``HOLD`` s, and each client once per urgent request, so a request that
hangs (or an overloaded loop that makes it slow) never starves the frames.

The route itself never waits for the disk (the estop's event is stored by the writer within
its commit period) nor for a worker thread (its dependencies are coroutines). While it awaits
what is not the loop's work (a worker process's reply, a thread), it is set aside
(:meth:`Priority.away`): the loop has nothing of it to run then, and the fan-out (the estop's
own ``status`` to the clients first) goes on instead of waiting ``HOLD`` s for a worker's
round trip; the answer is urgent again.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections.abc import Awaitable
from typing import Any, TypeVar

from starlette.types import ASGIApp, Receive, Scope, Send

T = TypeVar("T")

#: The routes that go first: the emergency stops, then pause and stop.
URGENT = re.compile(r"/api/(estop|trials/[^/]+/(estop|pause|stop))")
#: The longest a send waits for urgent requests to be done (s).
HOLD = 0.02
#: The ASGI scope key that marks a request the middleware counts as urgent (``Urgent``).
SCOPE_KEY = "hrn.urgent"


def urgent(method: str, path: str) -> bool:
    """Whether a request goes first: a POST to an ``URGENT`` route."""
    return method == "POST" and URGENT.fullmatch(path) is not None


class Priority:
    """How many urgent requests are in flight (event loop only)."""

    def __init__(self, hold: float = HOLD) -> None:
        self.hold = hold
        self.urgent = 0
        #: Counts the urgent requests begun: a sender waits once per request at most.
        self.begun = 0
        self._clear = asyncio.Event()
        self._clear.set()

    def begin(self) -> None:
        self.urgent += 1
        self.begun += 1
        self._clear.clear()

    def end(self) -> None:
        self.urgent -= 1
        if self.urgent <= 0:
            self.urgent = 0
            self._clear.set()

    async def away(self, scope: Scope | Any, work: Awaitable[T]) -> T:
        """Await ``work`` (a worker's reply, a thread's) with the request of ``scope`` (its
        ASGI scope, or a starlette ``Request``) not in flight meanwhile, if it is an urgent
        one; in flight again (but not begun again: a sender waits once a request) after.
        (A ``Request`` is a Mapping of its scope: ``.get`` reads the scope's key.)"""
        if not scope.get(SCOPE_KEY):
            return await work
        self.end()
        try:
            return await work
        finally:
            self.urgent += 1
            self._clear.clear()

    async def turn(self) -> None:
        """Return once no urgent request is in flight, or after ``hold`` s at most."""
        if self.urgent:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._clear.wait(), self.hold)


class Urgent:
    """ASGI middleware: an ``URGENT`` request is in flight on ``priority`` until answered."""

    def __init__(self, app: ASGIApp, priority: Priority) -> None:
        self.app = app
        self.priority = priority

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not urgent(scope["method"], scope["path"]):
            await self.app(scope, receive, send)
            return
        scope[SCOPE_KEY] = True
        self.priority.begin()
        try:
            await self.app(scope, receive, send)
        finally:
            self.priority.end()
