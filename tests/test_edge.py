"""The HTTP edge: the nesting scan of request bodies, and which answers get which policy."""

from __future__ import annotations

import json

import anyio
import pytest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.api.app import error_response
from server.api.edge import (
    API_CSP,
    MAX_BODY_DEPTH,
    PAGE_CSP,
    BodyLimits,
    SecurityHeaders,
    policy_for,
    too_deep,
)


def _nest(depth: int, open_: str = "[", close: str = "]") -> bytes:
    return (open_ * depth + close * depth).encode()


@pytest.mark.parametrize(("o", "c"), [("[", "]"), ('{"a":', "}")])
def test_nesting_at_the_limit_passes_and_one_more_is_refused(o: str, c: str) -> None:
    at, over = _nest(MAX_BODY_DEPTH, o, c), _nest(MAX_BODY_DEPTH + 1, o, c)
    if o == "[":
        json.loads(at)  # both are real JSON documents
    assert not too_deep(at)
    assert too_deep(over)


def test_siblings_do_not_add_up() -> None:
    assert not too_deep(b"[" + b"[1, 2], " * 1000 + b"[3]]")


def test_brackets_inside_strings_and_comments_do_not_count() -> None:
    deep = "[" * 100
    assert not too_deep(json.dumps({"description": deep, "q": '"' + deep}).encode())
    toml = f'a = \'{deep}\'\nb = "{deep}\\"{deep}"\n# {deep}\nc = """\n{deep}\n"""\n'
    assert not too_deep(toml.encode())
    assert not too_deep(f"d = '''{deep}\n{deep}'''\n".encode())


def test_toml_tables_and_inline_tables_count() -> None:
    assert too_deep(("x = " + "{a = " * 40 + "1" + "}" * 40).encode())
    assert not too_deep(
        b"[sim]\ndt = 0.01\n[[obstacles]]\npoints = [[0, 0], [1, 0], [1, 1]]\n" * 20
    )


def test_twenty_thousand_nested_arrays_are_seen_at_once() -> None:
    assert too_deep(b"x = " + _nest(20_000))


def test_pages_api_and_docs_get_their_policy() -> None:
    assert policy_for("/") == PAGE_CSP and policy_for("/web/js/api.js") == PAGE_CSP
    assert policy_for("/experimenter") == PAGE_CSP
    assert policy_for("/api/trials") == API_CSP
    assert policy_for("/docs") is None  # Swagger UI loads its code from a CDN
    assert "frame-ancestors 'none'" in PAGE_CSP and "'unsafe-inline'" not in PAGE_CSP


def test_a_page_may_connect_to_its_own_websocket_origin_only() -> None:
    csp = policy_for("/", "lab.local:8000")
    assert csp is not None
    assert "connect-src 'self' ws://lab.local:8000 wss://lab.local:8000;" in csp
    assert policy_for("/", "evil; script-src *") == PAGE_CSP  # not a host: not echoed


def test_nesting_at_the_limit_passes_when_there_are_more_brackets_beside_it() -> None:
    # More brackets than the limit in all, so the document is scanned: depth is counted
    # from zero, and closing a sibling brings it back down one level per bracket.
    twice = _nest(MAX_BODY_DEPTH) + b", " + _nest(MAX_BODY_DEPTH)
    assert not too_deep(b"[" + twice[1:-1] + b"]")
    assert not too_deep(twice)
    assert too_deep(b"[[], " + _nest(MAX_BODY_DEPTH) + b"]")  # 1 + 32 levels


def test_the_openapi_document_gets_the_api_policy() -> None:
    assert policy_for("/openapi.json") == API_CSP
    assert policy_for("/openapi.json.html") == PAGE_CSP


# -- the middlewares, as ASGI apps: what reaches the route, what the client gets --------


def _echo() -> tuple[ASGIApp, list[bytes]]:
    """An app that reads the whole body as ASGI says (``http.request`` messages until one
    without ``more_body``), answers it back and records it; then it listens for the
    client's disconnect, as a streaming answer does, and that must come from the client."""
    seen: list[bytes] = []

    async def app(scope: Scope, receive: Receive, send: Send) -> None:
        assert scope["path"] == "/api/x"
        body = b""
        while True:
            msg = await receive()
            assert msg["type"] == "http.request", msg
            body += msg.get("body", b"")
            if not msg.get("more_body", False):
                break
        assert await receive() == {"type": "http.disconnect"}
        seen.append(body)
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": body})

    return app, seen


def _call(
    app: ASGIApp, messages: list[Message], headers: list[tuple[bytes, bytes]], path: str = "/api/x"
) -> tuple[list[Message], int]:
    """Run ``app`` on one request; what it sent, and how many messages it received."""
    sent: list[Message] = []
    queue = list(messages)
    received = 0

    async def receive() -> Message:
        nonlocal received
        received += 1
        return queue.pop(0) if queue else {"type": "http.disconnect"}

    async def send(msg: Message) -> None:
        sent.append(msg)

    scope = {"type": "http", "method": "POST", "path": path, "headers": headers}
    anyio.run(app, scope, receive, send)
    return sent, received


def _status(sent: list[Message]) -> int:
    status: int = sent[0]["status"]
    return status


def _detail(sent: list[Message]) -> str:
    detail: str = json.loads(b"".join(m.get("body", b"") for m in sent[1:]))["detail"]
    return detail


def _limits(max_bytes: int = 10, max_depth: int = 2) -> tuple[BodyLimits, list[bytes]]:
    app, seen = _echo()
    return BodyLimits(app, render=error_response, max_bytes=max_bytes, max_depth=max_depth), seen


def _body(data: bytes) -> Message:
    return {"type": "http.request", "body": data, "more_body": False}


def test_a_body_at_the_size_limit_reaches_the_route_whole() -> None:
    limits, seen = _limits()
    sent, received = _call(limits, [_body(b"0123456789")], [(b"content-length", b"10")])
    assert _status(sent) == 200 and seen == [b"0123456789"] and received == 2
    assert sent[1]["body"] == b"0123456789"


def test_a_declared_length_over_the_limit_is_413_before_the_body_is_read() -> None:
    limits, seen = _limits(max_bytes=1000)
    sent, received = _call(limits, [_body(b"x" * 1001)], [(b"content-length", b"1001")])
    assert _status(sent) == 413 and seen == [] and received == 0
    assert _detail(sent) == (
        "the request body is 1,001 bytes; the limit is MAX_BODY_BYTES = 1,000 bytes"
    )


def test_a_streamed_body_is_counted_as_it_arrives() -> None:
    limits, seen = _limits(max_bytes=1000)
    chunks = [
        {"type": "http.request", "body": b"x" * 600, "more_body": True},
        {"type": "http.request", "body": b"x" * 401, "more_body": True},
        {"type": "http.request", "body": b"never read", "more_body": False},
    ]
    sent, received = _call(limits, chunks, [(b"transfer-encoding", b"chunked")])
    assert _status(sent) == 413 and seen == [] and received == 2
    assert _detail(sent) == (
        "the request body is over 1,000 bytes; the limit is MAX_BODY_BYTES = 1,000 bytes"
    )
    ok = [
        {"type": "http.request", "body": b"x" * 600, "more_body": True},
        {"type": "http.request", "body": b"y" * 400, "more_body": False},
    ]
    sent, _ = _call(limits, ok, [(b"transfer-encoding", b"chunked")])
    assert _status(sent) == 200 and seen == [b"x" * 600 + b"y" * 400]


def test_a_length_that_is_no_number_is_counted_as_the_body_arrives() -> None:
    limits, seen = _limits()
    sent, _ = _call(limits, [_body(b"short")], [(b"content-length", b"five")])
    assert _status(sent) == 200 and seen == [b"short"]
    sent, _ = _call(limits, [_body(b"x" * 11)], [(b"content-length", b"five")])
    assert _status(sent) == 413 and seen == [b"short"]


def test_a_client_that_leaves_mid_body_reaches_the_route_with_what_came() -> None:
    limits, seen = _limits()
    part = [{"type": "http.request", "body": b"abc", "more_body": True}]
    sent, _ = _call(limits, part, [(b"transfer-encoding", b"chunked")])
    # the route reads b"abc" (replayed), then the disconnect from the real receive
    assert _status(sent) == 200 and seen == [b"abc"]


def test_a_body_nested_too_deep_is_413_naming_the_limit() -> None:
    limits, seen = _limits(max_bytes=1 << 20, max_depth=2)
    sent, _ = _call(limits, [_body(b"[[[1]]]")], [(b"content-length", b"7")])
    assert _status(sent) == 413 and seen == []
    assert _detail(sent) == (
        "the request body nests arrays or tables deeper than MAX_BODY_DEPTH = 2 levels "
        "(a scenario needs 5)"
    )
    sent, _ = _call(limits, [_body(b"[[1], [2]]")], [(b"content-length", b"10")])
    assert _status(sent) == 200 and seen == [b"[[1], [2]]"]


def test_a_long_body_is_scanned_for_depth_too() -> None:
    # 64 KiB and more are scanned off the event loop; the answer is the same.
    limits, seen = _limits(max_bytes=1 << 20, max_depth=2)
    deep = b"[[[" + b" " * 70_000 + b"]]]"
    sent, _ = _call(limits, [_body(deep)], [(b"content-length", str(len(deep)).encode())])
    assert _status(sent) == 413 and "MAX_BODY_DEPTH = 2" in _detail(sent)
    flat = b"[[" + b" " * 70_000 + b"], []]"
    sent, _ = _call(limits, [_body(flat)], [(b"content-length", str(len(flat)).encode())])
    assert _status(sent) == 200 and seen == [flat]


def test_requests_without_a_body_pass_untouched() -> None:
    limits, seen = _limits(max_bytes=1)
    for headers in ([], [(b"content-length", b"0")], [(b"x-other", b"12")]):
        # the route gets the real receive: the body the client sends anyway reaches it
        sent, _ = _call(limits, [_body(b"unread by the middleware")], headers)
        assert _status(sent) == 200
    assert seen == [b"unread by the middleware"] * 3


def test_websockets_pass_the_body_limits_untouched() -> None:
    got: list[Scope] = []

    async def app(scope: Scope, receive: Receive, send: Send) -> None:
        got.append(scope)
        await send(await receive())

    sent: list[Message] = []

    async def receive() -> Message:
        return {"type": "websocket.connect"}

    async def send(msg: Message) -> None:
        sent.append(msg)

    scope = {"type": "websocket", "path": "/ws/trials/x", "headers": [(b"content-length", b"99")]}
    anyio.run(BodyLimits(app, render=error_response, max_bytes=1), scope, receive, send)
    anyio.run(SecurityHeaders(app), scope, receive, send)
    assert got == [scope, scope] and sent == [{"type": "websocket.connect"}] * 2


def _answer(headers: list[tuple[bytes, bytes]] | None) -> ASGIApp:
    async def app(scope: Scope, receive: Receive, send: Send) -> None:
        assert scope["type"] == "http" and await receive() == {"type": "http.disconnect"}
        start = {"type": "http.response.start", "status": 200}
        await send(start if headers is None else {**start, "headers": headers})
        await send({"type": "http.response.body", "body": b"page"})

    return app


def test_every_answer_gets_the_security_headers_once() -> None:
    sent, _ = _call(SecurityHeaders(_answer([(b"x-a", b"1")])), [], [], path="/api/trials")
    assert sent[0]["headers"] == [
        (b"x-a", b"1"),
        (b"x-content-type-options", b"nosniff"),
        (b"x-frame-options", b"DENY"),
        (b"referrer-policy", b"no-referrer"),
        (b"content-security-policy", API_CSP.encode()),
    ]
    assert sent[1] == {"type": "http.response.body", "body": b"page"}
    # a header the route set itself is kept, not doubled
    own = [(b"X-Frame-Options", b"SAMEORIGIN")]
    sent, _ = _call(SecurityHeaders(_answer(own)), [], [], path="/docs")
    assert sent[0]["headers"] == [
        (b"X-Frame-Options", b"SAMEORIGIN"),
        (b"x-content-type-options", b"nosniff"),
        (b"referrer-policy", b"no-referrer"),
    ]


def test_a_page_answer_names_the_websocket_of_its_host() -> None:
    headers = [(b"host", b"lab.local:8000"), (b"accept", b"text/html")]
    sent, _ = _call(SecurityHeaders(_answer([])), [], headers, path="/")
    csp = dict(sent[0]["headers"])[b"content-security-policy"].decode()
    assert csp == policy_for("/", "lab.local:8000") and "ws://lab.local:8000" in csp
    sent, _ = _call(SecurityHeaders(_answer([])), [], [], path="/")
    assert dict(sent[0]["headers"])[b"content-security-policy"] == PAGE_CSP.encode()


def test_a_request_message_may_leave_out_its_body_and_more_body() -> None:
    # ASGI: "body" defaults to b"" and "more_body" to False.
    limits, seen = _limits()
    parts: list[Message] = [
        {"type": "http.request", "more_body": True},
        {"type": "http.request", "body": b"tail"},
    ]
    sent, received = _call(limits, parts, [(b"transfer-encoding", b"chunked")])
    assert _status(sent) == 200 and seen == [b"tail"] and received == 3


def test_an_answer_without_headers_gets_the_security_headers() -> None:
    sent, _ = _call(SecurityHeaders(_answer(None)), [], [], path="/api/trials")
    assert dict(sent[0]["headers"])[b"x-frame-options"] == b"DENY"
