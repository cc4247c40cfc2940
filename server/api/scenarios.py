"""``/api/scenarios``: list, get, create, replace, delete and validate scenario files.

Bodies are a scenario document, as JSON (``Content-Type: application/json``) or as the TOML
of a scenario file (``Content-Type: application/toml``). A scenario that does not validate is
422 with one ``{"field", "value", "message"}`` per problem; a shipped scenario is read-only
(403 on replace or delete).
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Request, Response, status

from server.api.auth import Experimenter
from server.api.deps import ServerDep
from server.api.documents import agree_with_url, name_of_new, read_document
from server.errors import NotFound
from server.library import check_name
from server.scenario import Scenario, ScenarioError

router = APIRouter(prefix="/api/scenarios", tags=["scenarios"], dependencies=[Experimenter])

_EXAMPLE = {
    "name": "fast-ring",
    "description": "Six robots on a ring, kinematic, strong coupling: arrives in seconds.",
    "graph": {"a": 2.0, "b": 1.0},
    "channel": {"kind": "scattering", "delay": 0.5},
    "sim": {"dt": 0.01, "duration": 30.0, "plant": "kinematic"},
}
_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "A scenario document: the tables of a scenario file, as JSON or TOML. "
        "Every field has a default (the paper's experiment).",
        "content": {
            "application/json": {
                "schema": {"type": "object"},
                "examples": {"fast-ring": {"summary": "a quick ring", "value": _EXAMPLE}},
            },
            "application/toml": {
                "schema": {"type": "string"},
                "example": 'name = "fast-ring"\n[sim]\nplant = "kinematic"\nduration = 30.0\n',
            },
        },
    }
}


async def _document(request: Request) -> dict[str, Any]:
    """The request body as a scenario document (a dict), JSON or TOML."""
    return await read_document(request, "scenario", ScenarioError)


async def _parse(data: dict[str, Any], source: str) -> Scenario:
    """``Scenario.parse`` in a worker thread: a large network's checks take a while, and the
    event loop sends every running trial's frames meanwhile."""
    return await asyncio.to_thread(Scenario.parse, data, source)


def _view(name: str, read_only: bool, scenario: Scenario) -> dict[str, Any]:
    return {
        "name": name,
        "read_only": read_only,
        "description": scenario.description,
        "scenario": scenario.model_dump(mode="json", exclude_none=True),
        "toml": scenario.to_toml(),
    }


@router.get("", summary="List scenarios")
def list_scenarios(server: ServerDep) -> list[dict[str, Any]]:
    """Every scenario by name, shipped (read-only) and user ones."""
    out = []
    for e in server.library.entries():
        try:
            desc = server.library.load(e.name).description
            valid = True
        except ScenarioError:
            desc, valid = "", False
        out.append({"name": e.name, "read_only": e.read_only, "description": desc, "valid": valid})
    return out


@router.get("/{name}", summary="Get a scenario")
def get_scenario(name: str, server: ServerDep) -> dict[str, Any]:
    """The scenario with every default spelled out, as JSON and as TOML."""
    entry = server.library.find(name)
    if entry is None:
        raise NotFound(f"no scenario named {name!r}")
    return _view(name, entry.read_only, server.library.load(name))


@router.post(
    "", status_code=status.HTTP_201_CREATED, summary="Create a scenario", openapi_extra=_BODY
)
async def create_scenario(request: Request, server: ServerDep) -> dict[str, Any]:
    """Store a new user scenario under its ``name``. 409 if the name is taken."""
    data = await _document(request)
    name = name_of_new(data, "scenario", ScenarioError)
    check_name(name)
    scenario = await _parse(data, name)
    server.library.save(name, scenario, replace=False)
    return _view(name, False, scenario)


@router.put(
    "/{name}",
    summary="Create or replace a user scenario",
    openapi_extra=_BODY,
    responses={200: {"description": "replaced"}, 201: {"description": "created"}},
)
async def replace_scenario(
    name: str, request: Request, response: Response, server: ServerDep
) -> dict[str, Any]:
    """Store the scenario under ``name`` (its ``name`` field, if any, must agree): 200 when
    it replaced one, 201 when new, 403 for a shipped one."""
    data = await _document(request)
    check_name(name)
    agree_with_url(data, name, ScenarioError)
    scenario = await _parse(data, name)
    replaced = server.library.save(name, scenario, replace=True)
    response.status_code = 200 if replaced else 201
    return _view(name, False, scenario)


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT, summary="Delete a scenario")
def delete_scenario(name: str, server: ServerDep) -> Response:
    """Delete a user scenario; 403 for a shipped one."""
    try:
        server.library.delete(name)
    except KeyError:
        raise NotFound(f"no scenario named {name!r}") from None
    return Response(status_code=204)


@router.post("/validate", summary="Validate a scenario", openapi_extra=_BODY)
async def validate_scenario(request: Request) -> dict[str, Any]:
    """Check a scenario without storing it: 200 with the resolved scenario, or 422 listing
    every problem."""
    data = await _document(request)
    scenario = await _parse(data, "body")
    return {
        "valid": True,
        "scenario": scenario.resolved().model_dump(mode="json", exclude_none=True),
    }
