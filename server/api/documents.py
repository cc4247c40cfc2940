"""A request body as a document (a dict) that a scenario or a study route takes: JSON, or
TOML by its content type. One reader for both, so their bodies follow one rule."""

from __future__ import annotations

import tomllib
from typing import Any

import orjson
from fastapi import Request

from server.problems import Problem, ScenarioError

#: Content types read as TOML; any other body is read as JSON.
TOML_TYPES = ("application/toml", "text/toml", "text/plain")


async def read_document(request: Request, noun: str, error: type[ScenarioError]) -> dict[str, Any]:
    """The request body as a ``noun`` document, or ``error`` (422) naming ``body``."""
    body = await request.body()
    kind = request.headers.get("content-type", "application/json").split(";")[0].strip()
    try:
        if kind in TOML_TYPES:
            data: Any = tomllib.loads(body.decode("utf-8"))
        else:
            data = orjson.loads(body)
    except (orjson.JSONDecodeError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(
            "body", [Problem("body", None, f"expected a {noun} as JSON or TOML ({kind}): {exc}")]
        ) from None
    except RecursionError:  # api/edge.py refuses bodies deeper than MAX_BODY_DEPTH first
        raise error(
            "body", [Problem("body", None, f"nested too deeply to read as a {noun}")]
        ) from None
    if not isinstance(data, dict):
        raise error(
            "body", [Problem("body", type(data).__name__, f"expected a JSON object (a {noun})")]
        )
    return data


def name_of_new(data: dict[str, Any], noun: str, error: type[ScenarioError]) -> str:
    """The ``name`` a document to create gives itself, or ``error`` (422) naming ``name``."""
    name = data.get("name")
    if not isinstance(name, str):
        raise error("name", [Problem("name", name, f"a new {noun} needs a name")])
    return name


def agree_with_url(data: dict[str, Any], name: str, error: type[ScenarioError]) -> None:
    """Give a document without a ``name`` the URL's; ``error`` (422) if its own differs."""
    if data.setdefault("name", name) != name:
        raise error("name", [Problem("name", data["name"], f"must match the URL's name {name!r}")])
