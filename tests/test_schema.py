"""Schemathesis against a real ``hrn serve`` on loopback: every /api operation, bounded
(``MAX_EXAMPLES`` a operation), with the experimenter token; no answer may be a 5xx, and
every answer's status, content type and body must be the ones the OpenAPI document
declares (issue 8, 11: the document describes the real error bodies and codes)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck
from hypothesis import settings as hypothesis_settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from server.api.app import create_app
from tests.servers import TOKEN, Live, Process, process_server, settings

#: Examples per operation: 50 x 23 operations, each with a path parameter sent twice (as
#: generated, then naming the real trial or scenario): about 2,000 requests, 40 s on 2 cores.
MAX_EXAMPLES = 50
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Live, Process, str]]:
    """The server, and a trial of the shipped "fast" for the generated requests to meet."""
    with process_server(tmp_path_factory.mktemp("schema")) as (live, proc):
        yield live, proc, live.create()["id"]


def _document() -> dict[str, Any]:
    """The document the server serves (built by the same app; checked to be the served one
    below), loaded at import so that pytest can make one test per operation."""
    doc: dict[str, Any] = create_app(settings(Path("/nonexistent"), 1)).openapi()
    return doc


@schemathesis.serializer("application/toml")
def _toml_body(ctx: Any, value: Any) -> dict[str, Any]:
    """A TOML body as the text generated (any string: the server must answer 4xx to
    what is not TOML, surrogates included)."""
    return {"data": str(value).encode("utf-8", "surrogatepass")}


schema = schemathesis.openapi.from_dict(_document()).include(path_regex="^/api/")


@schema.parametrize()
@hypothesis_settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_every_operation_answers_as_documented(
    case: Any, served: tuple[Live, Process, str]
) -> None:
    live, proc, trial = served
    kw: dict[str, Any] = {
        "base_url": live.base,
        "headers": {"Authorization": f"Bearer {TOKEN}"},
        "checks": CHECKS,
        "timeout": 30,
    }
    case.call_and_validate(**kw)
    # The same request on things that exist: the generator cannot guess a trial's id.
    params = case.path_parameters or {}
    real = {"trial": trial, "other": trial, "name": "fast"}
    if set(params) & set(real):
        case.path_parameters = {**params, **{k: v for k, v in real.items() if k in params}}
        case.call_and_validate(**kw)
    assert proc.proc.poll() is None, proc.output()[-2000:]


def test_the_document_declares_the_real_error_bodies(
    served: tuple[Live, Process, str],
) -> None:
    live, _, _ = served
    doc = live.http.get("/openapi.json").json()
    assert doc == _document()  # what the generator read is what the server serves
    schemas = doc["components"]["schemas"]
    assert "HTTPValidationError" not in schemas
    assert schemas["Problem"]["required"] == ["field", "value", "message"]
    create = doc["paths"]["/api/trials"]["post"]["responses"]
    assert create["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/Problems")
    for code in ("401", "403", "413", "409", "503", "507"):
        assert create[code]["content"]["application/json"]["schema"]["$ref"].endswith("/Error")
    start = doc["paths"]["/api/trials/{trial}/start"]["post"]["responses"]
    assert {"404", "409", "503"} <= set(start)
    # What a real 422 looks like is what the document says.
    r = live.http.post("/api/trials", json={"scenario": "fast", "overrides": {"sim.dt": -1}})
    assert r.status_code == 422
    assert set(r.json()) == {"detail"}
    assert all(set(p) == {"field", "value", "message"} for p in r.json()["detail"])
