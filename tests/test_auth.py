"""Access rules without a server: which websocket Origins may connect."""

from __future__ import annotations

import pytest

from server.api.auth import origin_refusal
from server.api.deps import Settings

LOCAL = Settings(host="127.0.0.1", port=8000, token="t")


def test_clients_without_an_origin_are_not_browsers_and_pass() -> None:
    assert origin_refusal(LOCAL, {"host": "127.0.0.1:8000"}) is None


@pytest.mark.parametrize(
    "origin", ["http://127.0.0.1:8000", "http://localhost:8000", "https://[::1]:8000"]
)
def test_the_servers_own_pages_pass(origin: str) -> None:
    assert origin_refusal(LOCAL, {"origin": origin, "host": "127.0.0.1:8000"}) is None


@pytest.mark.parametrize(
    "origin",
    [
        "http://evil.example",
        "http://localhost:8001",  # another local web app
        "http://127.0.0.1.evil.example:8000",
        "null",
        "file://",
        "http://127.0.0.1:notaport",
    ],
)
def test_other_origins_are_refused_saying_why(origin: str) -> None:
    why = origin_refusal(LOCAL, {"origin": origin, "host": "127.0.0.1:8000"})
    assert why is not None and "not allowed" in why and "--public-url" in why


def test_a_proxied_server_allows_its_public_origin_and_forwarded_host() -> None:
    s = Settings(host="127.0.0.1", port=8000, token="t", public_url="https://lab.example/hrn")
    assert origin_refusal(s, {"origin": "https://lab.example", "host": "lab.example"}) is None
    assert origin_refusal(s, {"origin": "http://lab.example", "host": "lab.example"}) is None
    assert origin_refusal(s, {"origin": "https://lab.example:444", "host": "x"}) is not None
    lab = Settings(host="0.0.0.0", port=8000, token="t", allowed_hosts=("lab.local",))
    assert (
        origin_refusal(lab, {"origin": "http://lab.local:8000", "host": "lab.local:8000"}) is None
    )
    assert (
        origin_refusal(lab, {"origin": "http://lab.local:9", "host": "lab.local:8000"}) is not None
    )
