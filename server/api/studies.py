"""``/api/studies``: list, get, create, replace, delete and validate study files, as the
scenario routes do.

Bodies are a study document, as JSON (``Content-Type: application/json``) or as the TOML
of a study file (``Content-Type: application/toml``). A study that does not validate is
422 with one ``{"field", "value", "message"}`` per problem, each naming its field
(``conditions[1].scenario``, ``design.practice``...); a shipped study is read-only (403 on
replace or delete). Enrolling a participant is ``POST /api/studies/{name}/sessions``
(``server.api.sessions``).
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Request, Response, status

from server.api.auth import Experimenter
from server.api.deps import Server, ServerDep
from server.api.documents import agree_with_url, name_of_new, read_document
from server.errors import NotFound
from server.scenario import ScenarioError
from server.study import Study, StudyError

router = APIRouter(prefix="/api/studies", tags=["studies"], dependencies=[Experimenter])

_EXAMPLE = {
    "name": "quick-pilot",
    "title": "A two-condition pilot",
    "consent": "You will steer a group of simulated robots with the mouse.",
    "instructions": ["Drag to move the blue dot onto the red one."],
    "conditions": [
        {"name": "no-delay", "scenario": "paper-no-delay", "overrides": {"sim.duration": 60}},
        {"name": "delay", "scenario": "paper-delay", "overrides": {"sim.duration": 60}},
    ],
    "design": {"order": "latin-square", "practice": "no-delay", "seed": 1},
    "questionnaires": [{"after": "trial", "nasa_tlx": True}],
}
_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "A study document: the fields of a study file, as JSON or TOML.",
        "content": {
            "application/json": {
                "schema": {"type": "object"},
                "examples": {"pilot": {"summary": "a two-condition pilot", "value": _EXAMPLE}},
            },
            "application/toml": {
                "schema": {"type": "string"},
                "example": 'name = "quick-pilot"\ntitle = "A pilot"\nconsent = "..."\n'
                '[[conditions]]\nname = "a"\nscenario = "paper-no-delay"\n',
            },
        },
    }
}


async def _document(request: Request) -> dict[str, Any]:
    """The request body as a study document (a dict), JSON or TOML."""
    return await read_document(request, "study", StudyError)


async def _parse(server: Server, data: dict[str, Any], source: str) -> Study:
    """``load_study`` in a worker thread (each condition's scenario is validated)."""
    return await asyncio.to_thread(server.studies.parse, data, source)


def _view(name: str, read_only: bool, study: Study) -> dict[str, Any]:
    return {
        "name": name,
        "read_only": read_only,
        "title": study.title,
        "description": study.description,
        "conditions": [c.name for c in study.conditions],
        "study": study.model_dump(mode="json"),
        "toml": study.to_toml(),
    }


@router.get("", summary="List studies")
def list_studies(server: ServerDep) -> list[dict[str, Any]]:
    """Every study by name, shipped (read-only) and user ones; one that does not validate
    (a scenario it names is gone) is listed with ``valid: false``."""
    out = []
    for e in server.studies.entries():
        try:
            study = server.studies.load(e.name)
        except (ScenarioError, NotFound, KeyError):
            out.append(
                {
                    "name": e.name,
                    "read_only": e.read_only,
                    "title": "",
                    "conditions": [],
                    "valid": False,
                }
            )
            continue
        out.append(
            {
                "name": e.name,
                "read_only": e.read_only,
                "title": study.title,
                "conditions": [c.name for c in study.conditions],
                "valid": True,
            }
        )
    return out


@router.get("/{name}", summary="Get a study")
def get_study(name: str, server: ServerDep) -> dict[str, Any]:
    """The study with every default spelled out, as JSON and as TOML."""
    entry = server.studies.find(name)
    if entry is None:
        raise NotFound(f"no study named {name!r}")
    return _view(name, entry.read_only, server.studies.load(name))


@router.post("", status_code=status.HTTP_201_CREATED, summary="Create a study", openapi_extra=_BODY)
async def create_study(request: Request, server: ServerDep) -> dict[str, Any]:
    """Store a new user study under its ``name``. 409 if the name is taken."""
    data = await _document(request)
    name = name_of_new(data, "study", StudyError)
    server.studies.check_name(name)
    study = await _parse(server, data, name)
    server.studies.save(name, study, replace=False)
    return _view(name, False, study)


@router.put(
    "/{name}",
    summary="Create or replace a user study",
    openapi_extra=_BODY,
    responses={200: {"description": "replaced"}, 201: {"description": "created"}},
)
async def replace_study(
    name: str, request: Request, response: Response, server: ServerDep
) -> dict[str, Any]:
    """Store the study under ``name`` (its ``name`` field, if any, must agree): 200 when it
    replaced one, 201 when new, 403 for a shipped one. Sessions enrolled before keep the
    study as it was at their enrolment."""
    data = await _document(request)
    server.studies.check_name(name)
    agree_with_url(data, name, StudyError)
    study = await _parse(server, data, name)
    replaced = server.studies.save(name, study, replace=True)
    response.status_code = 200 if replaced else 201
    return _view(name, False, study)


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT, summary="Delete a study")
def delete_study(name: str, server: ServerDep) -> Response:
    """Delete a user study; 403 for a shipped one. Its sessions and their data stay."""
    try:
        server.studies.delete(name)
    except KeyError:
        raise NotFound(f"no study named {name!r}") from None
    return Response(status_code=204)


@router.post("/validate", summary="Validate a study", openapi_extra=_BODY)
async def validate_study(request: Request, server: ServerDep) -> dict[str, Any]:
    """Check a study without storing it: 200 with the study as it would be stored, or 422
    listing every problem, each naming its field."""
    data = await _document(request)
    study = await _parse(server, data, "body")
    return {"valid": True, "problems": [], "study": study.model_dump(mode="json")}
