"""The application in the test process (tests/apps.py): the one mapping of errors to HTTP,
the 422 bodies of requests FastAPI refuses, the OpenAPI document's error bodies and codes,
the pages, the lifespan, and the emergency halt of real robots."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI

from server.api.app import _jsonable, create_app, halt_robots_soon
from tests.apps import in_process
from tests.disks import small_disk
from tests.servers import settings


def test_a_request_fastapi_refuses_is_422_naming_each_field(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        r = app.http.post("/api/trials", json={"scenario": "fast", "autostart": "sometimes"})
        assert r.status_code == 422
        assert r.json() == {
            "detail": [
                {
                    "field": "autostart",
                    "value": "sometimes",
                    "message": "Input should be a valid boolean, unable to interpret input",
                }
            ]
        }
        r = app.http.get("/api/trials/x/commands", params={"limit": "many"})
        (problem,) = r.json()["detail"]
        assert (problem["field"], problem["value"]) == ("limit", "many")
        r = app.http.post("/api/trials", json=[1, 2])  # the whole body is wrong: "body"
        (problem,) = r.json()["detail"]
        assert problem["field"] == "body" and problem["value"] == [1, 2]
        r = app.http.post("/api/trials", json={"scenario": {"a": [[[[[[[[[[1]]]]]]]]]]}, "x": 1})
        (problem,) = r.json()["detail"]
        assert problem["field"] == "x" and problem["message"] == "Extra inputs are not permitted"


def test_a_body_that_is_no_json_is_422_saying_so(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        headers = {"content-type": "application/json"}
        r = app.http.post("/api/trials", content=b'{"scenario": ', headers=headers)
        assert r.status_code == 422
        (problem,) = r.json()["detail"]
        assert problem["message"] == "JSON decode error", problem  # "field": where it stopped
        r = app.http.post("/api/trials/x/params", content=b"\xff", headers=headers)  # no UTF-8
        assert r.status_code == 422
        (problem,) = r.json()["detail"]
        assert problem["field"] == "body" and problem["value"] is None
        assert problem["message"].startswith("expected JSON: "), problem


def test_other_http_errors_keep_their_status(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        r = app.http.get("/api/nothing-here")
        assert (r.status_code, r.json()) == (404, {"detail": "Not Found"})
        r = app.http.delete("/api/trials")
        assert (r.status_code, r.json()) == (405, {"detail": "Method Not Allowed"})


def test_a_value_in_an_error_body_is_json_whatever_arrived() -> None:
    assert [_jsonable(v, 8) for v in (None, True, 3, "s", 1.5)] == [None, True, 3, "s", 1.5]
    assert [_jsonable(v, 8) for v in (math.nan, math.inf, -math.inf)] == ["nan", "inf", "-inf"]
    assert _jsonable((1, [2.0, {"k": (3,)}]), 8) == [1, [2.0, {"k": [3]}]]
    assert _jsonable({1: "one"}, 8) == {"1": "one"}
    assert _jsonable([[1], {"a": 1}, 2], 1) == ["...", "...", 2]
    assert _jsonable([1], 0) == "..." and _jsonable(5, 0) == 5
    assert _jsonable([[1]], 2) == [[1]] and _jsonable({"a": {"b": 1}}, 2) == {"a": {"b": 1}}
    assert _jsonable({"a": {"b": 1}}, 1) == {"a": "..."}
    assert _jsonable(b"raw", 8) == "b'raw'"
    assert _jsonable(object.__new__(_Long), 8) == "x" * 200


class _Long:
    def __repr__(self) -> str:
        return "x" * 300


# -- the OpenAPI document --------------------------------------------------------------------


def _doc() -> dict[str, Any]:
    """The OpenAPI document, built in the test (mutation testing sees only what a test's
    own body runs, not its fixtures)."""
    document: dict[str, Any] = create_app(settings(Path("/nonexistent"), 1)).openapi()
    return document


def _codes(doc: dict[str, Any], path: str, method: str) -> dict[str, str]:
    responses = doc["paths"][path][method]["responses"]
    return {code: r["description"] for code, r in responses.items()}


AUTH = {
    "401": "No experimenter token (no `Authorization: Bearer`).",
    "403": "A token that is not the experimenter's (a participant's, an observer's, a wrong "
    "one); or a shipped scenario that is read-only.",
    "422": "Input that breaks a rule (HTTP 422).",
}
MUTATES = {
    "409": "A request that the current state does not allow (HTTP 409).",
    "503": "Something the request needs cannot be had now: robots, a read-only store (HTTP 503).",
    "507": "The database cannot store more: the disk (or its quota) is full (HTTP 507).",
}
NOT_FOUND = {"404": "No such trial, scenario or figure (HTTP 404)."}
BODY = {
    "413": "A body, a nesting or an allocation over a named limit (HTTP 413). The limits: "
    "MAX_BODY_BYTES, MAX_BODY_DEPTH."
}


def test_the_routes_a_session_link_opens_declare_the_session_tokens_refusals() -> None:
    doc = _doc()
    session = {
        "401": "No token: neither the session link's (`?token=` or `Authorization: Bearer`) "
        "nor the experimenter's.",
        "403": "A token that opens neither this session nor the experimenter's routes.",
    }
    for path, method in (
        ("/api/sessions/{session}", "get"),
        ("/api/sessions/{session}/steps/{index}", "post"),
    ):
        codes = _codes(doc, path, method)
        assert {c: codes[c] for c in ("401", "403")} == session, path
    # The experimenter's own session routes keep the experimenter token's.
    for path, method in (("/api/sessions", "get"), ("/api/sessions/{session}/abandon", "post")):
        codes = _codes(doc, path, method)
        assert {c: codes[c] for c in ("401", "403")} == {c: AUTH[c] for c in ("401", "403")}


def test_each_operation_declares_every_status_it_can_answer() -> None:
    doc = _doc()
    assert _codes(doc, "/api/trials", "get") == {"200": "Successful Response", **AUTH}
    assert _codes(doc, "/api/trials", "post") == {
        "201": "Successful Response",
        **AUTH,
        **BODY,
        **MUTATES,
    }
    assert _codes(doc, "/api/trials/{trial}", "get") == {
        "200": "Successful Response",
        **AUTH,
        **NOT_FOUND,
    }
    assert _codes(doc, "/api/scenarios/{name}", "delete") == {
        "204": "Successful Response",
        **AUTH,
        **NOT_FOUND,
        **MUTATES,
    }
    assert _codes(doc, "/api/trials/{trial}/start", "post") == {
        "200": "Successful Response",
        **AUTH,
        **NOT_FOUND,
        **MUTATES,
        "503": MUTATES["503"] + " Or the server is at capacity: starting this trial would go "
        "over the limit (--max-trials or measured); the body has running, limit and source.",
    }
    # a route's own description of a status is kept
    assert _codes(doc, "/api/trials/{trial}/figures/{name}.png", "get") == {
        "200": "a PNG image",
        **AUTH,
        "404": "no such trial or figure",
        "409": "the trial has no samples yet",
    }
    assert _codes(doc, "/api/scenarios/{name}", "put") == {
        "200": "replaced",
        "201": "created",
        **AUTH,
        **NOT_FOUND,
        **BODY,
        **MUTATES,
    }


#: The routes that start a trial (503 at capacity has more fields: ``server.capacity``).
STARTS = {"/api/trials/{trial}/start", "/api/sessions/{session}/steps/{index}"}


def test_every_error_body_is_problems_for_422_and_error_for_the_rest() -> None:
    doc = _doc()
    for path, ops in doc["paths"].items():
        for op in ops.values():
            for code, r in op["responses"].items():
                if code.startswith("2"):
                    continue
                ref = r["content"]["application/json"]["schema"]["$ref"]
                expected = "Problems" if code == "422" else "Error"
                if code == "503" and path in STARTS:  # at capacity: running, limit, source
                    expected = "Unavailable"
                assert ref == f"#/components/schemas/{expected}", (path, code)
    schemas = doc["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "ValidationError" not in schemas
    assert schemas["Problem"]["required"] == ["field", "value", "message"]
    assert schemas["Problems"]["properties"]["detail"]["items"] == {
        "$ref": "#/components/schemas/Problem"
    }
    assert schemas["Error"]["properties"]["detail"]["type"] == "string"
    assert doc["info"] == {
        "title": "hrn-testbed",
        "version": "1",
        "description": doc["info"]["description"],
    }
    assert "MAX_BODY_BYTES" in doc["info"]["description"]


def test_the_document_is_built_once_and_served(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        fastapi: FastAPI = app.http.app  # type: ignore[assignment]
        first = fastapi.openapi()
        assert fastapi.openapi() is first
        r = app.http.get("/openapi.json")
        assert r.json() == first
        # the pages, the websocket and /web are not in it: only the REST API
        assert all(p.startswith("/api/") for p in first["paths"]), sorted(first["paths"])
        assert "/api/trials" in first["paths"]


# -- pages, the lifespan, the halt -----------------------------------------------------------


def test_the_pages_are_served_when_installed(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        for path, title in (("/", "participant page"), ("/experimenter", "experimenter page")):
            r = app.http.get(path)
            assert r.status_code == 404 and r.headers["content-type"].startswith("text/html")
            assert f"<title>{title}</title>" in r.text and "is not installed yet" in r.text
        assert r.text.endswith("The REST API is at <a href='/docs'>/docs</a>.</p>")
        web = app.tmp / "web"
        web.mkdir()
        (web / "participant.html").write_text("<!doctype html><title>P</title>", encoding="utf-8")
        (web / "experimenter.html").write_text("<!doctype html><title>E</title>", encoding="utf-8")
        (web / "app.js").write_text("export {};\n", encoding="utf-8")
        r = app.http.get("/")
        assert r.status_code == 200 and r.text.endswith("<title>P</title>")
        assert r.headers["content-type"].startswith("text/html")
        assert app.http.get("/experimenter").text.endswith("<title>E</title>")
        r = app.http.get("/web/app.js")
        assert r.status_code == 200 and r.text == "export {};\n"
        assert app.http.get("/web/none.js").status_code == 404


def test_a_server_that_stops_ends_its_running_trials_as_interrupted(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        running = app.create(overrides={"sim.duration": 60})["id"]
        app.act(running, "start")
        idle = app.create()["id"]
        # It has stepped before the server stops (on a loaded machine its first tick can
        # come after the stop).
        end = time.monotonic() + 10
        while app.trial(running)["ticks"] == 0 and time.monotonic() < end:
            time.sleep(0.01)
    with in_process(tmp_path) as again:
        assert again.trial(running)["state"] == "interrupted"
        assert again.trial(idle)["state"] == "created"
        assert again.server.recorder.sample_count(running) > 0


def test_a_database_that_cannot_be_written_is_said_at_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with small_disk(tmp_path) as disk:
        with in_process(disk.path) as app:
            app.create()
        disk.fill()
        capsys.readouterr()
        with in_process(disk.path) as app:
            why = app.server.recorder.read_only
            assert why is not None
            assert capsys.readouterr().out == (
                f"hrn serve: READ-ONLY: {why}\n  reads are served; creating or starting a "
                "trial answers 503 until the database can be written (tried every second)\n"
            )
            assert len(app.http.get("/api/trials").json()) == 1
            assert app.http.post("/api/trials", json={"scenario": "fast"}).status_code == 503
        disk.free()


def test_halt_robots_soon_reaches_the_trials_of_a_running_app(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        halted: list[str] = []
        trials = app.server.trials
        trials.halt_robots_threadsafe = lambda reason="": halted.append(reason)  # type: ignore[method-assign]
        halt_robots_soon(app.http.app)  # type: ignore[arg-type]
        assert halted == [""]
    halt_robots_soon(create_app(settings(tmp_path / "other", 1)))  # not started: nothing


def test_a_body_the_edge_refuses_gets_the_one_error_body(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        deep = "[" * 40 + "]" * 40
        r = app.http.post(
            "/api/scenarios/validate", content=deep, headers={"content-type": "application/json"}
        )
        assert r.status_code == 413
        assert r.json() == {
            "detail": "the request body nests arrays or tables deeper than MAX_BODY_DEPTH = 32 "
            "levels (a scenario needs 5)"
        }
        assert r.headers["x-frame-options"] == "DENY"  # the headers wrap even a refusal
