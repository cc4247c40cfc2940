"""REST against a real uvicorn server: scenarios, trials, live parameters, emergency stops,
and tokens refused on every experimenter endpoint."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.routing import APIRoute
from websockets.sync.client import connect

from server.api.app import create_app
from server.rows import RowLayout
from server.simulation import columns
from tests.servers import (
    FAST,
    TOKEN,
    Live,
    process_server,
    recv,
    settings,
    thread_server,
    trial_token,
)


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    with thread_server(tmp_path) as server:
        yield server


def fields(r: httpx.Response) -> set[str]:
    assert r.status_code == 422, r.text
    return {p["field"] for p in r.json()["detail"]}


# -- scenarios -------------------------------------------------------------------------------


def test_scenario_crud(live: Live) -> None:
    http = live.http
    names = {s["name"]: s for s in http.get("/api/scenarios").json()}
    assert names["fast"]["read_only"] is True
    mine = {**FAST, "name": "mine", "channel": {"delay": 0.2}}
    r = http.post("/api/scenarios", json=mine)
    assert r.status_code == 201 and r.json()["scenario"]["channel"]["delay"] == 0.2
    assert (live.tmp / "user" / "mine.toml").is_file()
    assert http.post("/api/scenarios", json=mine).status_code == 409
    got = http.get("/api/scenarios/mine").json()
    assert got["read_only"] is False and 'name = "mine"' in got["toml"]
    mine["channel"] = {"delay": 0.3}
    r = http.put("/api/scenarios/mine", json=mine)
    assert r.status_code == 200 and r.json()["scenario"]["channel"]["delay"] == 0.3
    r = http.put(
        "/api/scenarios/other",
        content='[sim]\nplant = "kinematic"\n',
        headers={"content-type": "application/toml"},
    )
    assert r.status_code == 201 and r.json()["name"] == "other"
    assert http.delete("/api/scenarios/mine").status_code == 204
    assert http.get("/api/scenarios/mine").status_code == 404
    assert http.delete("/api/scenarios/mine").status_code == 404


def test_shipped_scenarios_are_read_only(live: Live) -> None:
    http = live.http
    r = http.put("/api/scenarios/fast", json=FAST)
    assert r.status_code == 403 and "read-only" in r.json()["detail"]
    assert http.delete("/api/scenarios/fast").status_code == 403
    assert http.post("/api/scenarios", json=FAST).status_code == 409
    assert (live.tmp / "shipped" / "fast.toml").is_file()


def test_invalid_scenarios_are_422_with_field_value_and_message(live: Live) -> None:
    http = live.http
    bad = {"name": "bad", "channel": {"delay": -1}, "robots": {"count": 6, "colour": "red"}}
    r = http.post("/api/scenarios", json=bad)
    assert fields(r) == {"channel.delay", "robots.colour"}
    detail = {p["field"]: p for p in r.json()["detail"]}
    assert detail["channel.delay"]["value"] == -1 and ">=" in detail["channel.delay"]["message"]
    assert "allowed" in detail["robots.colour"]["message"]
    assert fields(http.post("/api/scenarios/validate", json={"graph": {"edges": [[1, 9]]}})) == {
        "graph.edges[0]"
    }
    ok = http.post("/api/scenarios/validate", json={"sim": {"plant": "kinematic"}})
    assert ok.status_code == 200 and ok.json()["scenario"]["graph"]["edges"][0] == [1, 2]
    assert fields(http.post("/api/scenarios", json={**FAST, "name": "no spaces"})) == {"name"}
    assert fields(
        http.post("/api/scenarios", content="x = [", headers={"content-type": "application/toml"})
    ) == {"body"}
    assert fields(http.put("/api/scenarios/a", json={"name": "b"})) == {"name"}


# -- trials ----------------------------------------------------------------------------------


def test_create_answers_201_with_a_participant_link(live: Live) -> None:
    r = live.http.post(
        "/api/trials",
        json={
            "scenario": "fast",
            "participant": "p01",
            "condition": "delay",
            "overrides": {"channel.delay": 1.0},
        },
    )
    assert r.status_code == 201
    body = r.json()
    assert body["state"] == "created" and body["params"]["channel.delay"] == 1.0
    assert body["participant_url"].startswith(live.base + "/?trial=" + body["id"])
    assert "token=" in body["participant_url"] and trial_token(body) != TOKEN
    inline = live.create(scenario={**FAST, "name": "inline-one"})
    assert inline["scenario"] == "inline-one"


def test_create_refuses_bad_input_naming_the_field(live: Live) -> None:
    post = live.http.post
    assert fields(
        post("/api/trials", json={"scenario": "fast", "overrides": {"channel.delay": -2}})
    ) == {"channel.delay"}
    assert fields(post("/api/trials", json={"scenario": "nope"})) == {"scenario"}
    assert fields(post("/api/trials", json={"scenario": "fast", "colour": 1})) == {"colour"}
    assert fields(post("/api/trials", json={"scenario": "fast", "operator": "magic"})) == {
        "operator.model"
    }


def test_lifecycle_and_conflicts(live: Live) -> None:
    trial = live.create()
    tid = trial["id"]
    r = live.http.post(f"/api/trials/{tid}/pause")
    assert r.status_code == 409 and "created" in r.json()["detail"]
    assert live.act(tid, "start")["state"] == "running"
    assert live.http.post(f"/api/trials/{tid}/start").status_code == 409
    time.sleep(0.3)
    paused = live.act(tid, "pause")
    assert paused["state"] == "paused"
    t = paused["t"]
    time.sleep(0.3)
    assert live.trial(tid)["t"] == t  # no time passes while paused
    assert live.act(tid, "resume")["state"] == "running"
    time.sleep(0.2)
    stopped = live.act(tid, "stop")
    assert stopped["state"] == "finished"
    view = live.wait_state(tid, "finished")
    assert view["ticks"] > t / 0.01 and view["metrics"]["samples"] == view["ticks"]
    assert live.http.post(f"/api/trials/{tid}/resume").status_code == 409
    kinds = [e["kind"] for e in live.events(tid)]
    assert kinds == ["created", "start", "pause", "resume", "stop", "finish"]
    csv = live.http.get(f"/api/trials/{tid}/samples.csv").text.splitlines()
    assert csv[0].split(",") == columns(RowLayout(6, ("D", "zshown", "uhsent")))  # a live trial's
    assert len(csv) - 1 == view["ticks"]
    summary = live.http.get(f"/api/trials/{tid}/summary.json").json()
    assert summary["ticks"] == view["ticks"] and summary["metrics"]["contacts"] is not None
    assert live.http.get("/api/trials/nope").status_code == 404


def test_a_trial_runs_to_its_duration(live: Live) -> None:
    trial = live.create(overrides={"sim.duration": 0.5})
    live.act(trial["id"], "start")
    view = live.wait_state(trial["id"], "finished", timeout=10)
    assert view["ticks"] == 50
    assert [e["kind"] for e in live.events(trial["id"])][-1] == "finish"


def test_list_filters(live: Live) -> None:
    a = live.create(participant="p01", condition="delay")
    b = live.create(participant="p01", condition="none")
    c = live.create(participant="p02", condition="delay")
    live.act(c["id"], "stop")

    def ids(**q: str) -> list[str]:
        return [t["id"] for t in live.http.get("/api/trials", params=q).json()]

    assert ids(participant="p01") == [a["id"], b["id"]]
    assert ids(condition="delay") == [a["id"], c["id"]]
    assert ids(state="finished") == [c["id"]]
    assert ids(state="created", condition="delay") == [a["id"]]
    assert fields(live.http.get("/api/trials", params={"state": "asleep"})) == {"state"}


def test_live_delay_and_gain_changes_are_recorded(live: Live) -> None:
    trial = live.create(operator="proportional:gain=1.0")
    tid = trial["id"]
    live.act(tid, "start")
    time.sleep(0.3)
    r = live.http.post(
        f"/api/trials/{tid}/params", json={"channel.delay": 0.5, "operator.gain": 2.5}
    )
    assert r.status_code == 200, r.text
    applied = {a["field"]: a for a in r.json()["applied"]}
    assert applied["channel.delay"]["previous"] == 0.1
    assert applied["operator.gain"]["previous"] == 1.0 and applied["operator.gain"]["t"] > 0.2
    view = live.trial(tid)
    assert view["params"]["channel.delay"] == 0.5 and view["params"]["operator.gain"] == 2.5
    params = [e for e in live.events(tid) if e["kind"] == "param"]
    assert [(e["field"], e["value"]) for e in params] == [
        ("channel.delay", 0.5),
        ("operator.gain", 2.5),
    ]
    assert all(e["t"] > 0.2 for e in params)
    bad = live.http.post(
        f"/api/trials/{tid}/params",
        json={"channel.delay": [1, 2], "operator.gain": 0, "graph.a": 3},
    )
    assert fields(bad) == {"channel.delay", "operator.gain", "graph.a"}
    live.act(tid, "stop")


def test_emergency_stop_zeroes_every_robot_at_once(live: Live) -> None:
    one = live.create(operator="proportional:gain=3")
    two = live.create(operator="proportional:gain=3")
    for t in (one, two):
        live.act(t["id"], "start")
    time.sleep(0.4)
    r = live.http.post(f"/api/trials/{one['id']}/estop")
    assert r.status_code == 200 and r.json()["state"] == "paused"
    assert r.json()["pause_reason"] == "estop"
    ticks = live.trial(one["id"])["ticks"]
    time.sleep(0.3)
    assert live.trial(one["id"])["ticks"] == ticks  # nothing moves any more
    r = live.http.post("/api/estop")
    assert r.status_code == 200 and sorted(r.json()["stopped"]) == sorted([one["id"], two["id"]])
    assert live.trial(two["id"])["state"] == "paused"
    for t in (one, two):
        assert "estop" in [e["kind"] for e in live.events(t["id"])]
        live.act(t["id"], "stop")
    # After the stop, the last stored rows are the last ticks: the bodies never moved again.
    rows = live.http.get(f"/api/trials/{one['id']}/samples.csv").text.splitlines()
    assert len(rows) - 1 == ticks


# -- access ----------------------------------------------------------------------------------


def _walk(routes: list[Any]) -> Iterator[APIRoute]:
    for route in routes:
        if isinstance(route, APIRoute):
            yield route
        # FastAPI >= 0.16x keeps an included router as one entry wrapping the original.
        inner = getattr(route, "original_router", None)
        if inner is not None:
            yield from _walk(inner.routes)


def _experimenter_routes() -> list[tuple[str, str]]:
    app = create_app(settings(Path("/nonexistent"), 1))
    out = []
    for route in _walk(app.routes):
        if route.path.startswith("/api"):
            for method in sorted(route.methods):
                out.append((method, route.path))
    return out


#: The REST API's routes as docs/server.md describes them: the contract. A route added or
#: lost must change this list (and the docs) on purpose.
API_ROUTES = {
    ("POST", "/api/estop"),
    ("GET", "/api/scenarios"),
    ("POST", "/api/scenarios"),
    ("POST", "/api/scenarios/validate"),
    ("GET", "/api/scenarios/{name}"),
    ("PUT", "/api/scenarios/{name}"),
    ("DELETE", "/api/scenarios/{name}"),
    ("GET", "/api/studies"),
    ("POST", "/api/studies"),
    ("POST", "/api/studies/validate"),
    ("GET", "/api/studies/{name}"),
    ("PUT", "/api/studies/{name}"),
    ("DELETE", "/api/studies/{name}"),
    ("POST", "/api/studies/{name}/sessions"),
    ("GET", "/api/studies/{name}/trials.csv"),
    ("GET", "/api/studies/{name}/dataset.zip"),
    ("GET", "/api/studies/{name}/report"),
    ("GET", "/api/sessions"),
    ("GET", "/api/sessions/{session}"),
    ("POST", "/api/sessions/{session}/steps/{index}"),
    ("POST", "/api/sessions/{session}/abandon"),
    ("GET", "/api/trials"),
    ("POST", "/api/trials"),
    ("GET", "/api/trials/{trial}"),
    ("GET", "/api/trials/{trial}/commands"),
    ("GET", "/api/trials/{trial}/compare/{other}.png"),
    ("POST", "/api/trials/{trial}/estop"),
    ("GET", "/api/trials/{trial}/events"),
    ("GET", "/api/trials/{trial}/figures"),
    ("GET", "/api/trials/{trial}/figures/{name}.png"),
    ("POST", "/api/trials/{trial}/params"),
    ("POST", "/api/trials/{trial}/pause"),
    ("POST", "/api/trials/{trial}/resume"),
    ("GET", "/api/trials/{trial}/samples.csv"),
    ("POST", "/api/trials/{trial}/start"),
    ("POST", "/api/trials/{trial}/stop"),
    ("GET", "/api/trials/{trial}/summary.json"),
    ("GET", "/api/trials/{trial}/operator.json"),
    ("GET", "/api/load"),
    ("GET", "/api/workers"),
    ("GET", "/api/sweeps"),
    ("POST", "/api/sweeps"),
    ("GET", "/api/sweeps/{sweep_id}"),
    ("GET", "/api/sweeps/{sweep_id}/results.csv"),
    ("GET", "/api/sweeps/{sweep_id}/map.png"),
}


def test_every_api_route_is_found_and_documented() -> None:
    routes = _experimenter_routes()
    assert len(routes) == len(set(routes))
    assert set(routes) == API_ROUTES  # the app serves exactly the contract
    app = create_app(settings(Path("/nonexistent"), 1))
    documented = {
        (m.upper(), path)
        for path, ops in app.openapi()["paths"].items()
        for m in ops
        if path.startswith("/api")
    }
    assert documented == API_ROUTES  # and its OpenAPI document lists each of them


def test_no_token_and_a_participant_token_are_refused_everywhere(live: Live) -> None:
    trial = live.create()
    participant = trial_token(trial)
    observer = trial["observer_url"].split("token=")[1]
    checked: set[tuple[str, str]] = set()
    with httpx.Client(base_url=live.base, timeout=10) as anon:
        for method, path in _experimenter_routes():
            url = path.replace("{trial}", trial["id"]).replace("{name}", "fast")
            kw: dict[str, Any] = {"json": {}} if method in ("POST", "PUT") else {}
            none = anon.request(method, url, **kw)
            assert none.status_code == 401, (method, url, none.text)
            assert none.headers["www-authenticate"] == "Bearer"
            for tok in (participant, observer, "wrong"):
                r = anon.request(method, url, headers={"Authorization": f"Bearer {tok}"}, **kw)
                assert r.status_code == 403, (method, url, r.text)
            checked.add((method, path))
    assert checked == API_ROUTES  # every route of the contract was tried
    assert live.trial(trial["id"])["state"] == "created"  # nothing was done by anyone
    assert live.http.get("/openapi.json").status_code == 200


# -- hostile input (issue 8: repros 4, 5, 6) -------------------------------------------------


def test_a_trial_over_an_allocation_budget_is_422_naming_field_and_limit(live: Live) -> None:
    # Repro 4: these overrides once tried to allocate 349 TiB; the client got a reset.
    r = live.http.post(
        "/api/trials",
        json={"scenario": "fast", "overrides": {"sim.dt": 1e-6, "channel.delay": 1e6}},
    )
    assert "channel.delay" in fields(r)
    detail = {p["field"]: p for p in r.json()["detail"]}
    assert "MAX_DELAY_SLOTS" in detail["channel.delay"]["message"]
    assert detail["channel.delay"]["value"] == 1e6
    r = live.http.post(
        "/api/trials", json={"scenario": "fast", "overrides": {"operator.vmax": 1e308}}
    )
    assert fields(r) == {"operator.vmax"} and "MAX_SPEED" in r.json()["detail"][0]["message"]
    assert live.http.get("/api/trials").json() == []
    live.create()  # the server goes on


def test_scenario_names_are_matched_in_full_and_without_case(live: Live) -> None:
    # Repro 5: "fast\n" was stored beside the shipped "fast"; "FAST" too.
    http = live.http
    assert fields(http.post("/api/scenarios", json={**FAST, "name": "fast\n"})) == {"name"}
    for r in (
        http.post("/api/scenarios", json={**FAST, "name": "FAST"}),
        http.put("/api/scenarios/Fast", json={**FAST, "name": "Fast"}),
    ):
        assert r.status_code == 409, r.text
        assert "'fast'" in r.json()["detail"] and "case" in r.json()["detail"]
    assert http.get("/api/scenarios/fast%0A").status_code == 404
    assert [s["name"] for s in http.get("/api/scenarios").json()] == ["fast"]
    assert not (live.tmp / "user").exists()


def _nested_json(depth: int) -> str:
    return '{"sim": ' + "[" * depth + "]" * depth + "}"


def _unknown_field_deep(depth: int) -> str:
    return '{"sim": ' + '{"x": ' * depth + "1" + "}" * depth + "}"


def test_deeply_nested_bodies_are_413_on_every_route_that_takes_one(live: Live) -> None:
    # Repro 6: 20,000 nested arrays, or an unknown field 1,000 deep, reset the connection.
    toml = {"content-type": "application/toml"}
    json = {"content-type": "application/json"}
    trial = live.create()
    deep_toml = "x = " + "[" * 20_000 + "]" * 20_000
    cases = [
        ("POST", "/api/scenarios/validate", deep_toml, toml),
        ("POST", "/api/scenarios/validate", _nested_json(20_000), json),
        ("POST", "/api/scenarios/validate", _unknown_field_deep(1_000), json),
        ("POST", "/api/scenarios", _unknown_field_deep(1_000), json),
        ("PUT", "/api/scenarios/deep", deep_toml, toml),
        (
            "POST",
            "/api/trials",
            '{"scenario": "fast", "overrides": ' + _nested_json(5000) + "}",
            json,
        ),
        ("POST", f"/api/trials/{trial['id']}/params", _unknown_field_deep(1_000), json),
    ]
    for method, path, body, headers in cases:
        r = live.http.request(method, path, content=body, headers=headers)
        assert r.status_code == 413, (method, path, r.status_code, r.text[:200])
        assert "MAX_BODY_DEPTH = 32" in r.json()["detail"], r.text
    assert live.trial(trial["id"])["state"] == "created"


def test_a_scenario_a_few_levels_deep_with_brackets_in_its_strings_passes(live: Live) -> None:
    doc = {
        **FAST,
        "description": "[" * 100 + "{" * 100 + ' " # ',
        "obstacles": [{"kind": "polygon", "points": [[0.2, 0.2], [0.4, 0.2], [0.3, 0.4]]}],
    }
    r = live.http.post("/api/scenarios/validate", json=doc)
    assert r.status_code == 200, r.text
    text = (
        'description = """'
        + "[[[[{{{{ # '\n" * 20
        + '"""\nname = \'[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[\'\n'
        + "[sim] # [[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[\nplant = 'kinematic'\n"
    )
    r = live.http.post(
        "/api/scenarios/validate", content=text, headers={"content-type": "application/toml"}
    )
    assert r.status_code == 200, r.text
    assert r.json()["scenario"]["sim"]["plant"] == "kinematic"


def test_a_body_over_the_size_limit_is_413_naming_it(live: Live) -> None:
    big = '{"description": "' + "x" * (4 * 1024 * 1024) + '"}'
    r = live.http.post("/api/scenarios/validate", content=big)
    assert r.status_code == 413 and "MAX_BODY_BYTES = 4,194,304" in r.json()["detail"]

    def chunks() -> Any:  # no content-length: counted as it arrives
        yield b'{"description": "'
        for _ in range(80):
            yield b"x" * 65536
        yield b'"}'

    r = live.http.post(
        "/api/scenarios/validate", content=chunks(), headers={"content-type": "application/json"}
    )
    assert r.status_code == 413 and "MAX_BODY_BYTES" in r.json()["detail"]
    assert live.http.post("/api/scenarios/validate", json=FAST).status_code == 200


def test_figures_of_a_trial_with_mathtext_labels_are_200_png(live: Live) -> None:
    # Repro 7: a participant or condition label with $...$ broke every figure (500).
    trial = live.create(
        participant="$\\frac{$",
        condition="$x^$",
        operator="proportional",
        overrides={"sim.duration": 0.5},
    )
    tid = trial["id"]
    live.act(tid, "start")
    live.wait_state(tid, "finished")
    for name in ("trajectories", "positions", "input", "energy"):
        r = live.http.get(f"/api/trials/{tid}/figures/{name}.png")
        assert r.status_code == 200, (name, r.text[:300])
        assert r.headers["content-type"] == "image/png" and r.content[:4] == b"\x89PNG"
    r = live.http.get(f"/api/trials/{tid}/compare/{tid}.png")
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG", r.text[:300]


# -- links, origins and headers (issue 8, 11) ------------------------------------------------


def test_links_ignore_a_host_header_that_is_not_allowed(live: Live) -> None:
    r = live.http.post("/api/trials", json={"scenario": "fast"}, headers={"Host": "evil.example"})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["participant_url"].startswith(f"{live.base}/?trial={body['id']}&token=")
    assert body["observer_url"].startswith(f"{live.base}/experimenter?trial={body['id']}")
    port = live.base.rsplit(":", 1)[1]
    r = live.http.get(f"/api/trials/{body['id']}", headers={"Host": f"localhost:{port}"})
    assert r.json()["participant_url"].startswith(f"http://localhost:{port}/?trial=")


def test_links_use_the_public_url_and_allowed_hosts(tmp_path: Path) -> None:
    with thread_server(tmp_path / "a", public_url="https://lab.example/hrn") as live:
        for host in (None, "evil.example", "127.0.0.1"):
            headers = {"Host": host} if host else {}
            r = live.http.post("/api/trials", json={"scenario": "fast"}, headers=headers)
            assert r.json()["participant_url"].startswith("https://lab.example/hrn/?trial="), host
    with thread_server(tmp_path / "b", allowed_hosts=("lab.local",)) as live:
        r = live.http.post(
            "/api/trials", json={"scenario": "fast"}, headers={"Host": "lab.local:8443"}
        )
        assert r.json()["participant_url"].startswith("http://lab.local:8443/?trial=")
        r = live.http.post(
            "/api/trials", json={"scenario": "fast"}, headers={"Host": "other.local"}
        )
        assert r.json()["participant_url"].startswith(live.base + "/?trial=")


def test_hrn_serve_public_url_and_allowed_host_options(tmp_path: Path) -> None:
    args = ["--public-url", "https://lab.example/hrn", "--allowed-host", "lab.local"]
    with process_server(tmp_path, args) as (live, proc):
        trial = live.create()
        assert trial["participant_url"].startswith("https://lab.example/hrn/?trial=")
        assert "https://lab.example/hrn/experimenter?token=" in proc.output()
        url = f"{live.ws_base}/ws/trials/{trial['id']}?role=observer&token={TOKEN}"
        for origin, allowed in (
            ("https://lab.example", True),
            (f"http://lab.local:{proc.port}", True),
            ("http://lab.local:1", False),
        ):
            with connect(url, origin=origin, open_timeout=10) as ws:
                assert (recv(ws)["type"] == "hello") is allowed, origin


def test_a_websocket_from_a_foreign_origin_is_refused_with_1008(live: Live) -> None:
    from websockets.exceptions import ConnectionClosed

    trial = live.create()
    url = f"{live.ws_base}/ws/trials/{trial['id']}?role=participant&token={trial_token(trial)}"
    for origin in (
        "http://evil.example",
        "null",
        f"http://127.0.0.1:{live.base.rsplit(':', 1)[1]}0",
    ):
        with connect(url, origin=origin, open_timeout=10) as ws:
            msg = recv(ws)
            assert msg["type"] == "error" and "Origin" in msg["message"], msg
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
            assert "not allowed" in closed.value.rcvd.reason
    # The server's own pages, and clients without an Origin (hrn operate), are let in.
    with connect(url, origin=live.base, open_timeout=10) as ws:
        assert recv(ws)["type"] == "hello"
    with live.ws(trial, role="observer") as ws:
        assert recv(ws)["type"] == "hello"


def test_answers_carry_the_security_headers(live: Live) -> None:
    (live.tmp / "web").mkdir(exist_ok=True)
    (live.tmp / "web" / "participant.html").write_text("<!doctype html><title>p</title>")
    page = live.http.get("/")
    assert page.status_code == 200
    api = live.http.get("/api/trials")
    for r in (page, api, live.http.get("/api/nope"), live.http.get("/docs")):
        assert r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["x-frame-options"] == "DENY"
        assert r.headers["referrer-policy"] == "no-referrer"
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert "unsafe-inline" not in csp
    assert api.headers["content-security-policy"].startswith("default-src 'none'")
