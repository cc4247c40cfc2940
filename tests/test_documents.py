"""server/api/documents.py: the one reader of scenario and study bodies, called directly
(the deep-body guard sits behind api/edge.py's MAX_BODY_DEPTH over HTTP)."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from starlette.requests import Request

from server.api.documents import read_document
from server.problems import ScenarioError
from server.study import StudyError


def _request(body: bytes, content_type: str | None) -> Request:
    headers = [] if content_type is None else [(b"content-type", content_type.encode())]

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": body, "more_body": False}

    return Request({"type": "http", "method": "POST", "headers": headers}, receive)


def _read(body: bytes, content_type: str | None, error: type[ScenarioError] = ScenarioError) -> Any:
    return asyncio.run(read_document(_request(body, content_type), "scenario", error))


@pytest.mark.parametrize(
    ("body", "content_type"),
    [
        (b'{"sim": {"duration": 5}}', None),  # JSON without a content type
        (b'{"sim": {"duration": 5}}', "application/json; charset=utf-8"),
        (b"[sim]\nduration = 5\n", "application/toml"),
        (b"[sim]\nduration = 5\n", "text/toml"),
        (b"[sim]\nduration = 5\n", "text/plain; charset=utf-8"),
    ],
)
def test_json_or_toml_by_content_type(body: bytes, content_type: str | None) -> None:
    assert _read(body, content_type) == {"sim": {"duration": 5}}


def test_what_is_no_document_names_the_body_and_what_was_expected() -> None:
    with pytest.raises(ScenarioError) as bad:
        _read(b"[sim]\nduration = 5\n", "application/json")
    (p,) = bad.value.problems
    assert p.field == "body" and p.message.startswith(
        "expected a scenario as JSON or TOML (application/json): "
    )
    assert str(bad.value).startswith("body: 1 problem(s)")  # what a log or the CLI shows
    with pytest.raises(ScenarioError) as bad:
        _read(b"\xff", "text/toml")
    assert "(text/toml)" in bad.value.problems[0].message
    with pytest.raises(ScenarioError) as bad:
        _read(b"not json", None)  # no content type: read as JSON, and said so
    assert "JSON or TOML (application/json): " in bad.value.problems[0].message
    with pytest.raises(ScenarioError) as bad:
        _read(b"[1, 2]", None)
    (p,) = bad.value.problems
    assert (p.field, p.value, p.message) == ("body", "list", "expected a JSON object (a scenario)")
    assert bad.value.source == "body"


def test_a_study_route_gets_its_own_error_and_noun() -> None:
    with pytest.raises(StudyError) as bad:
        asyncio.run(read_document(_request(b'"x"', None), "study", StudyError))
    assert bad.value.problems[0].message == "expected a JSON object (a study)"


def test_a_body_too_deep_for_the_parser_is_a_422_not_a_crash() -> None:
    deep = b"x = " + b"[" * 100_000 + b"]" * 100_000  # tomllib recurses per level
    with pytest.raises(ScenarioError) as bad:
        _read(deep, "application/toml")
    (p,) = bad.value.problems
    assert (p.field, p.value, p.message) == (
        "body",
        None,
        "nested too deeply to read as a scenario",
    )
    assert bad.value.source == "body"


def test_a_new_document_names_itself_and_a_url_name_must_agree() -> None:
    from server.api.documents import agree_with_url, name_of_new

    assert name_of_new({"name": "ring"}, "scenario", ScenarioError) == "ring"
    for data in ({}, {"name": 3}):
        with pytest.raises(StudyError) as bad:
            name_of_new(data, "study", StudyError)
        (p,) = bad.value.problems
        assert (p.field, p.value, p.message) == (
            "name",
            data.get("name"),
            "a new study needs a name",
        )
        assert bad.value.source == "name"
    data: dict[str, Any] = {}
    agree_with_url(data, "ring", ScenarioError)
    assert data == {"name": "ring"}  # the URL's name, given to a document without one
    agree_with_url(data, "ring", ScenarioError)
    with pytest.raises(ScenarioError) as bad:
        agree_with_url({"name": "other"}, "ring", ScenarioError)
    (p,) = bad.value.problems
    assert (p.field, p.value, p.message) == ("name", "other", "must match the URL's name 'ring'")
    assert bad.value.source == "name"
