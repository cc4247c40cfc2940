"""``/api/scenarios`` in the test process (tests/apps.py): list, get, create, replace,
delete and validate, as JSON and as TOML, and the 422 bodies of what does not validate."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import anyio
import pytest
from starlette.requests import Request

from server.api.scenarios import _document
from server.scenario import Scenario, ScenarioError
from tests.apps import App, in_process
from tests.servers import FAST

TOML = {"content-type": "application/toml"}


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with in_process(tmp_path) as running:
        yield running


def _problems(r: Any) -> list[dict[str, Any]]:
    assert r.status_code == 422, r.text
    detail: list[dict[str, Any]] = r.json()["detail"]
    return detail


def test_the_list_names_each_scenario_with_its_description_and_validity(app: App) -> None:
    assert app.http.get("/api/scenarios").json() == [
        {"name": "fast", "read_only": True, "description": FAST["description"], "valid": True}
    ]
    user = app.tmp / "user"
    user.mkdir()
    (user / "broken.toml").write_text("[channel]\ndelay = -1\n", encoding="utf-8")
    listed = {s["name"]: s for s in app.http.get("/api/scenarios").json()}
    assert listed["broken"] == {
        "name": "broken",
        "read_only": False,
        "description": "",
        "valid": False,
    }
    assert listed["fast"]["valid"] is True


def test_a_scenario_comes_with_every_default_as_json_and_toml(app: App) -> None:
    r = app.http.get("/api/scenarios/fast")
    assert r.status_code == 200
    got = r.json()
    expected = Scenario.parse({**FAST})
    assert set(got) == {"name", "read_only", "description", "scenario", "toml"}
    assert (got["name"], got["read_only"]) == ("fast", True)
    assert got["description"] == FAST["description"]
    assert got["scenario"] == expected.model_dump(mode="json", exclude_none=True)
    assert got["toml"] == expected.to_toml()
    r = app.http.get("/api/scenarios/nope")
    assert r.status_code == 404 and r.json() == {"detail": "no scenario named 'nope'"}


def test_create_stores_a_new_scenario_and_answers_its_view(app: App) -> None:
    mine = {**FAST, "name": "mine", "channel": {"kind": "scattering", "delay": 0.2}}
    r = app.http.post("/api/scenarios", json=mine)
    assert r.status_code == 201
    view = r.json()
    assert (view["name"], view["read_only"]) == ("mine", False)
    assert view["scenario"]["channel"]["delay"] == 0.2
    assert (app.tmp / "user" / "mine.toml").read_text(encoding="utf-8") == view["toml"]
    assert app.http.get("/api/scenarios/mine").json() == view
    again = app.http.post("/api/scenarios", json=mine)
    assert again.status_code == 409 and "PUT /api/scenarios/mine" in again.json()["detail"]


@pytest.mark.parametrize("name", [None, 7])
def test_a_new_scenario_needs_a_name(app: App, name: Any) -> None:
    body = {k: v for k, v in FAST.items() if k != "name"}
    if name is not None:
        body["name"] = name
    assert _problems(app.http.post("/api/scenarios", json=body)) == [
        {"field": "name", "value": name, "message": "a new scenario needs a name"}
    ]


def test_put_creates_201_then_replaces_200(app: App) -> None:
    text = '[sim]\nplant = "kinematic"\nduration = 3.0\n'
    r = app.http.put("/api/scenarios/other", content=text, headers=TOML)
    assert r.status_code == 201 and r.json()["name"] == "other"
    assert r.json()["scenario"]["name"] == "other"  # the URL's name, when the body has none
    r = app.http.put("/api/scenarios/other", json={"name": "other", "sim": {"duration": 5.0}})
    assert r.status_code == 200 and r.json()["scenario"]["sim"]["duration"] == 5.0
    assert r.json()["read_only"] is False
    assert app.http.get("/api/scenarios/other").json()["scenario"]["sim"]["duration"] == 5.0


def test_put_refuses_a_body_whose_name_is_another(app: App) -> None:
    assert _problems(app.http.put("/api/scenarios/a", json={"name": "b"})) == [
        {"field": "name", "value": "b", "message": "must match the URL's name 'a'"}
    ]
    assert not (app.tmp / "user").exists()


def test_put_refuses_a_name_that_is_no_name(app: App) -> None:
    problems = _problems(app.http.put("/api/scenarios/no%20spaces", json={}))
    assert [p["field"] for p in problems] == ["name"] and problems[0]["value"] == "no spaces"


def test_a_shipped_scenario_is_read_only(app: App) -> None:
    r = app.http.put("/api/scenarios/fast", json=FAST)
    assert r.status_code == 403 and "read-only" in r.json()["detail"]
    r = app.http.delete("/api/scenarios/fast")
    assert r.status_code == 403 and "read-only" in r.json()["detail"]


def test_delete_removes_a_user_scenario_once(app: App) -> None:
    assert app.http.post("/api/scenarios", json={**FAST, "name": "mine"}).status_code == 201
    r = app.http.delete("/api/scenarios/mine")
    assert r.status_code == 204 and r.content == b""
    assert not (app.tmp / "user" / "mine.toml").exists()
    r = app.http.delete("/api/scenarios/mine")
    assert r.status_code == 404 and r.json() == {"detail": "no scenario named 'mine'"}


def test_validate_answers_the_resolved_scenario_and_stores_nothing(app: App) -> None:
    r = app.http.post("/api/scenarios/validate", json={"sim": {"plant": "kinematic"}})
    assert r.status_code == 200
    expected = Scenario.parse({"sim": {"plant": "kinematic"}}).resolved()
    assert r.json() == {
        "valid": True,
        "scenario": expected.model_dump(mode="json", exclude_none=True),
    }
    assert r.json()["scenario"]["graph"]["edges"][0] == [1, 2]  # resolved: the ring's edges
    assert not (app.tmp / "user").exists()


@pytest.mark.parametrize(
    "kind", ["application/toml", "text/toml", "text/plain", "application/toml; charset=utf-8"]
)
def test_a_body_may_be_the_toml_of_a_scenario_file(app: App, kind: str) -> None:
    text = 'name = "t"\n[sim]\nplant = "kinematic"\nduration = 2.5\n'
    r = app.http.post("/api/scenarios/validate", content=text, headers={"content-type": kind})
    assert r.status_code == 200, r.text
    assert r.json()["scenario"]["sim"]["duration"] == 2.5


def test_a_body_without_a_content_type_is_read_as_json(app: App) -> None:
    r = app.http.post("/api/scenarios/validate", content=b'{"sim": {"duration": 2.5}}')
    assert r.status_code == 200 and r.json()["scenario"]["sim"]["duration"] == 2.5
    (problem,) = _problems(app.http.post("/api/scenarios/validate", content=b"x = 1"))
    assert problem["message"].startswith("expected a scenario as JSON or TOML (application/json)")


@pytest.mark.parametrize(
    ("body", "kind", "start"),
    [
        (b"x = [", "application/toml", "expected a scenario as JSON or TOML (application/toml): "),
        (b"{", "application/json", "expected a scenario as JSON or TOML (application/json): "),
        (b"x = '\xff'", "text/toml", "expected a scenario as JSON or TOML (text/toml): "),
    ],
)
def test_a_body_that_does_not_parse_is_422_saying_what_was_expected(
    app: App, body: bytes, kind: str, start: str
) -> None:
    r = app.http.post("/api/scenarios/validate", content=body, headers={"content-type": kind})
    (problem,) = _problems(r)
    assert problem["field"] == "body" and problem["value"] is None
    assert problem["message"].startswith(start) and len(problem["message"]) > len(start)


@pytest.mark.parametrize(("body", "type_name"), [(b"[1, 2]", "list"), (b'"ring"', "str")])
def test_a_body_that_is_no_object_is_422_naming_what_it_is(
    app: App, body: bytes, type_name: str
) -> None:
    r = app.http.post("/api/scenarios", content=body, headers={"content-type": "application/json"})
    assert _problems(r) == [
        {"field": "body", "value": type_name, "message": "expected a JSON object (a scenario)"}
    ]


def test_invalid_scenarios_are_422_with_field_value_and_message(app: App) -> None:
    bad = {"name": "bad", "channel": {"delay": -1}}
    problems = _problems(app.http.post("/api/scenarios", json=bad))
    assert [(p["field"], p["value"]) for p in problems] == [("channel.delay", -1)]
    assert not (app.tmp / "user").exists()


def test_every_scenario_route_needs_the_experimenter_token(tmp_path: Path) -> None:
    with in_process(tmp_path, auth=False) as app:
        for method, path in [
            ("GET", "/api/scenarios"),
            ("GET", "/api/scenarios/fast"),
            ("POST", "/api/scenarios"),
            ("PUT", "/api/scenarios/x"),
            ("DELETE", "/api/scenarios/x"),
            ("POST", "/api/scenarios/validate"),
        ]:
            r = app.http.request(method, path, json=FAST)
            assert r.status_code == 401, (method, path)


def test_a_body_too_deep_for_the_parser_is_a_problem_not_a_crash() -> None:
    # BodyLimits refuses such a body before the route; this is the route's own guard.
    body = b"x = " + b"[" * 5000 + b"]" * 5000

    async def read() -> None:
        async def receive() -> dict[str, Any]:
            return {"type": "http.request", "body": body, "more_body": False}

        scope = {"type": "http", "headers": [(b"content-type", b"application/toml")]}
        await _document(Request(scope, receive))

    with pytest.raises(ScenarioError) as err:
        anyio.run(read)
    assert [(p.field, p.value, p.message) for p in err.value.problems] == [
        ("body", None, "nested too deeply to read as a scenario")
    ]
