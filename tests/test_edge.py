"""The HTTP edge: the nesting scan of request bodies, and which answers get which policy."""

from __future__ import annotations

import json

import pytest

from server.api.edge import API_CSP, MAX_BODY_DEPTH, PAGE_CSP, policy_for, too_deep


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
