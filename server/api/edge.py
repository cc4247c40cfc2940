"""What every HTTP request passes through before a route, and every answer after it.

Two ASGI middlewares, both plain (no ``BaseHTTPMiddleware``, so streaming answers and the
websockets pass untouched):

- :class:`BodyLimits`: a request body over ``MAX_BODY_BYTES``, or nested deeper than
  ``MAX_BODY_DEPTH`` (arrays and tables, JSON or TOML), is refused with 413 before any route
  parses it, so no parser's recursion can blow up on a hostile document. A scenario is a
  few tables deep and a few kilobytes long; the limits are far above that.
- :class:`SecurityHeaders`: every answer says ``X-Content-Type-Options: nosniff``,
  ``X-Frame-Options: DENY`` and ``Referrer-Policy: no-referrer`` (links carry tokens); the
  pages get a Content-Security-Policy that allows only their own scripts, styles and
  websocket, and the API one that allows nothing (``PAGE_CSP``, ``API_CSP``).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable

import anyio
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.api.deps import HOST
from server.errors import HrnError, TooLarge

#: Largest request body (bytes): a scenario of thousands of robots is far below it.
MAX_BODY_BYTES = 4 * 1024 * 1024
#: Deepest nesting of arrays and tables in a request body (a scenario needs 5).
MAX_BODY_DEPTH = 32

#: The pages' policy: their own scripts, styles and websocket only; figures arrive as blobs.
PAGE_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
    "frame-ancestors 'none'"
)
#: The API's answers are data, never a document: nothing may load from them.
API_CSP = "default-src 'none'; frame-ancestors 'none'"
#: Routes whose pages come from FastAPI (Swagger UI, ReDoc load their code from a CDN).
DOCS = ("/docs", "/redoc")

Render = Callable[[HrnError], Response]

# Strings (JSON's and TOML's four kinds) and comments are skipped whole, so that a bracket
# inside them does not count; what remains are the brackets that nest.
_TOKENS = re.compile(
    rb'"""[\s\S]*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'[^\'\n]*\'|#[^\n]*|[\[\]{}]'
)
_OPEN = frozenset(b"[{")
_CLOSE = frozenset(b"]}")


def too_deep(body: bytes, limit: int = MAX_BODY_DEPTH) -> bool:
    """Whether arrays and tables nest more than ``limit`` deep in a JSON or TOML document.
    A document with at most ``limit`` brackets in all cannot, and is not scanned."""
    if body.count(b"[") + body.count(b"{") <= limit:
        return False
    depth = 0
    for m in _TOKENS.finditer(body):
        c = m.group()
        if len(c) != 1:
            continue  # a string or a comment
        if c[0] in _OPEN:
            depth += 1
            if depth > limit:
                return True
        elif c[0] in _CLOSE:
            depth = max(0, depth - 1)
    return False


def _too_big(size: int | str, limit: int) -> TooLarge:
    return TooLarge(
        f"the request body is {size} bytes; the limit is MAX_BODY_BYTES = {limit:,} bytes"
    )


class BodyLimits:
    """Refuse bodies over ``max_bytes`` or nested deeper than ``max_depth`` (413, answered
    by ``render``: the app's one error handler), before the route reads them."""

    def __init__(
        self,
        app: ASGIApp,
        render: Render,
        max_bytes: int = MAX_BODY_BYTES,
        max_depth: int = MAX_BODY_DEPTH,
    ) -> None:
        self.app, self.render = app, render
        self.max_bytes, self.max_depth = max_bytes, max_depth

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _has_body(scope["headers"]):
            await self.app(scope, receive, send)
            return
        error, body = await self._read(scope, receive)
        if error is None:
            deep = (
                too_deep(body, self.max_depth)
                if len(body) < 65536  # a long scan goes to a thread, off the event loop
                else await anyio.to_thread.run_sync(too_deep, body, self.max_depth)
            )
            if deep:
                error = TooLarge(
                    f"the request body nests arrays or tables deeper than MAX_BODY_DEPTH = "
                    f"{self.max_depth} levels (a scenario needs 5)"
                )
        if error is not None:
            await self.render(error)(scope, receive, send)
            return
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _read(self, scope: Scope, receive: Receive) -> tuple[HrnError | None, bytes]:
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared > self.max_bytes:
                    return _too_big(f"{declared:,}", self.max_bytes), b""
        chunks: list[bytes] = []
        size = 0
        while True:
            msg = await receive()
            if msg["type"] != "http.request":
                break  # the client left; the route will see the disconnect
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                return _too_big(f"over {self.max_bytes:,}", self.max_bytes), b""
            chunks.append(chunk)
            if not msg.get("more_body", False):
                break
        return None, b"".join(chunks)


def _has_body(headers: Iterable[tuple[bytes, bytes]]) -> bool:
    for name, value in headers:
        if name == b"transfer-encoding" or (name == b"content-length" and value != b"0"):
            return True
    return False


def policy_for(path: str, host: str | None = None) -> str | None:
    """The Content-Security-Policy of an answer at ``path`` (None for FastAPI's docs). A
    page's ``connect-src`` also names its own websocket origin, ``ws(s)://HOST`` (CSP 3
    lets ``'self'`` cover it; older browsers need it spelt out)."""
    if path.startswith("/api/") or path == "/openapi.json":
        return API_CSP
    if path.startswith(DOCS):
        return None
    if host and HOST.fullmatch(host):
        return PAGE_CSP.replace(
            "connect-src 'self'", f"connect-src 'self' ws://{host} wss://{host}"
        )
    return PAGE_CSP


class SecurityHeaders:
    """Add the security headers (module docstring) to every HTTP answer."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        host = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"host"), None)
        csp = policy_for(scope["path"], host)

        async def with_headers(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                headers = list(msg.get("headers", []))
                present = {k.lower() for k, _ in headers}
                for k, v in (
                    (b"x-content-type-options", b"nosniff"),
                    (b"x-frame-options", b"DENY"),
                    (b"referrer-policy", b"no-referrer"),
                    *([(b"content-security-policy", csp.encode())] if csp else []),
                ):
                    if k not in present:
                        headers.append((k, v))
                msg = {**msg, "headers": headers}
            await send(msg)

        await self.app(scope, receive, with_headers)
