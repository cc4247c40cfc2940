"""Access rules without a server: which websocket Origins may connect."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from starlette.websockets import WebSocketDisconnect

from server.api.auth import origin_refusal, websocket_refusal
from server.api.deps import Settings
from server.recorder import TrialRecord
from tests.apps import App, in_process
from tests.servers import TOKEN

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


# -- the tokens, through the app in the test process (tests/apps.py) --------------------

NEEDS = (
    "this endpoint needs the experimenter token: send 'Authorization: Bearer TOKEN' "
    "(hrn serve prints it at start; HRN_TOKEN sets it)"
)
NOT_IT = (
    "the token sent is not the experimenter token (a participant or observer link's "
    "token opens only its own trial's websocket)"
)


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with in_process(tmp_path) as running:
        yield running


@pytest.mark.parametrize("header", [None, "Basic dGVzdDp0ZXN0", "Bearer", "Token " + TOKEN])
def test_a_request_without_a_bearer_token_is_401_asking_for_one(
    app: App, header: str | None
) -> None:
    r = app.http.get("/api/trials", headers={"Authorization": header or ""})
    assert r.status_code == 401
    assert r.json() == {"detail": NEEDS}
    assert r.headers["www-authenticate"] == "Bearer"


def test_another_token_is_403_with_one_text_whatever_it_is(app: App) -> None:
    trial = app.create()
    rec = app.server.recorder.trial(trial["id"])
    assert rec is not None
    for token in ("wrong", rec.token, rec.observer_token, TOKEN + "x", TOKEN[:-1]):
        r = app.http.get("/api/trials", headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 403 and r.json() == {"detail": NOT_IT}, token
    r = app.http.get("/api/trials", headers={"Authorization": f"bearer {TOKEN}"})
    assert r.status_code == 200  # the scheme is not case-sensitive


def _record(app: App) -> TrialRecord:
    rec = app.server.recorder.trial(app.create()["id"])
    assert rec is not None
    return rec


def test_each_role_opens_with_its_own_token_only(app: App) -> None:
    rec = _record(app)
    other = _record(app)
    server = app.server
    opens = {
        "participant": {rec.token},
        "observer": {TOKEN, rec.observer_token},
        "experimenter": {TOKEN},
    }
    tokens = [TOKEN, rec.token, rec.observer_token, other.token, other.observer_token, "x"]
    for role, allowed in opens.items():
        for token in tokens:
            why = websocket_refusal(server, rec, role, token)
            assert (why is None) is (token in allowed), (role, token, why)
    assert websocket_refusal(server, rec, "participant", TOKEN) == (
        f"the token does not open role participant of trial {rec.id}: it needs the trial's "
        "participant link token"
    )
    assert websocket_refusal(server, rec, "observer", rec.token) == (
        f"the token does not open role observer of trial {rec.id}: it needs the experimenter "
        "token or the trial's observer link token"
    )
    assert websocket_refusal(server, rec, "experimenter", rec.observer_token) == (
        f"the token does not open role experimenter of trial {rec.id}: it needs the "
        "experimenter token"
    )


@pytest.mark.parametrize(
    ("role", "needs"),
    [
        ("participant", "the trial's participant link token"),
        ("observer", "the experimenter token or the trial's observer link token"),
        ("experimenter", "the experimenter token"),
    ],
)
def test_a_role_without_a_token_says_which_it_needs(app: App, role: str, needs: str) -> None:
    rec = _record(app)
    for token in (None, ""):
        assert websocket_refusal(app.server, rec, role, token) == (
            f"role {role} needs ?token=: {needs}"
        )


def test_an_unknown_role_is_named(app: App) -> None:
    rec = _record(app)
    assert websocket_refusal(app.server, rec, "admin", TOKEN) == (
        "role must be participant, observer or experimenter, got 'admin'"
    )


ALLOWED = "this server's pages (hrn serve --public-url, --allowed-host)"


def test_a_refused_origin_is_named_cut_to_sixty_characters() -> None:
    long = "http://" + "e" * 100 + ".example"
    why = origin_refusal(LOCAL, {"origin": long, "host": "127.0.0.1:8000"})
    assert why == f"Origin {long[:60]!r} is not allowed: only {ALLOWED} may open this websocket"
    why = origin_refusal(LOCAL, {"origin": "null", "host": "127.0.0.1:8000"})
    assert why == f"Origin 'null' is not allowed: only {ALLOWED} may open this websocket"


def test_an_origin_on_the_default_port_passes_when_the_host_has_none() -> None:
    # Behind a proxy on port 80 or 443 the Host header has no port: the origin's default
    # port is the port the page was served from.
    web = Settings(host="127.0.0.1", port=8000, token="t", allowed_hosts=("lab.local",))
    assert origin_refusal(web, {"origin": "http://lab.local", "host": "lab.local"}) is None
    assert origin_refusal(web, {"origin": "https://lab.local", "host": "lab.local"}) is None
    assert origin_refusal(web, {"origin": "http://lab.local:80", "host": "lab.local"}) is None
    assert origin_refusal(web, {"origin": "http://lab.local", "host": ""}) is not None
    assert origin_refusal(web, {"origin": "http://lab.local"}) is not None  # bind port only
    assert origin_refusal(web, {"origin": "http://lab.local:8000"}) is None
    # An IPv6 Host ends in "]": it names no port, so the bind port and the default ones
    assert origin_refusal(LOCAL, {"origin": "http://[::1]", "host": "[::1]"}) is None
    assert origin_refusal(LOCAL, {"origin": "http://[::1]:8000", "host": "[::1]"}) is None
    assert origin_refusal(LOCAL, {"origin": "http://[::1]:9000", "host": "[::1]"}) is not None


def test_an_origin_on_the_port_of_the_host_header_passes() -> None:
    same = {"origin": "http://localhost:9000", "host": "localhost:9000"}
    assert origin_refusal(LOCAL, same) is None
    assert (
        origin_refusal(LOCAL, {"origin": "http://localhost:9000", "host": "localhost:9001"})
        is not None
    )


def test_the_public_origin_passes_on_its_own_scheme_and_port() -> None:
    # The Host a proxy forwards ("x:9") gives no other port that the origin could match.
    s = Settings(host="127.0.0.1", port=8000, token="t", public_url="https://lab.example:8443/x")
    assert origin_refusal(s, {"origin": "https://lab.example:8443", "host": "x:9"}) is None
    assert origin_refusal(s, {"origin": "https://lab.example", "host": "x:9"}) is not None
    assert origin_refusal(s, {"origin": "http://lab.example:8443", "host": "x:9"}) is not None
    assert origin_refusal(s, {"origin": "https://lab.other:8443", "host": "x:9"}) is not None
    default = Settings(token="t", public_url="http://lab.example")
    assert origin_refusal(default, {"origin": "http://lab.example:80", "host": "x:9"}) is None
    assert origin_refusal(default, {"origin": "http://lab.example:81", "host": "x:9"}) is not None


def test_a_websocket_from_a_foreign_origin_gets_an_error_and_1008(app: App) -> None:
    trial = app.create()
    with app.ws(trial, headers={"origin": "http://evil.example"}) as ws:
        msg = ws.receive_json()
        assert msg["type"] == "error" and msg["message"].startswith("Origin 'http://evil")
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 1008 and "not allowed" in closed.value.reason
    with app.ws(trial, headers={"origin": "http://127.0.0.1:8000"}) as ws:
        assert ws.receive_json()["type"] == "hello"


def test_an_origin_that_is_no_web_page_is_refused_whatever_its_host() -> None:
    for origin in ("ftp://127.0.0.1:8000", "ws://127.0.0.1:8000", "http://:8000"):
        why = origin_refusal(LOCAL, {"origin": origin, "host": "127.0.0.1:8000"})
        assert why == f"Origin {origin!r} is not allowed: only {ALLOWED} may open this websocket"
    long = "chrome-extension://" + "a" * 80
    why = origin_refusal(LOCAL, {"origin": long, "host": "127.0.0.1:8000"})
    assert why == f"Origin {long[:60]!r} is not allowed: only {ALLOWED} may open this websocket"


def test_an_ipv6_host_header_gives_its_port() -> None:
    head = {"origin": "http://[::1]:9000", "host": "[::1]:9000"}
    assert origin_refusal(LOCAL, head) is None


def test_a_host_header_that_is_a_bare_number_is_no_crash() -> None:
    assert origin_refusal(LOCAL, {"origin": "http://evil.example", "host": "8080"}) is not None
