"""Study sessions over REST: enrol a participant, walk the steps, list and abandon.

``POST /api/studies/{name}/sessions``, ``GET /api/sessions`` and ``POST
/api/sessions/{id}/abandon`` are the experimenter's; ``GET /api/sessions/{id}`` and ``POST
/api/sessions/{id}/steps/{index}`` also take the session link's token (``?token=`` or
``Authorization: Bearer``), which opens nothing else. Every read settles the session with
its trials first (``server.sessions``), so what it shows is current.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Request, status
from pydantic import BaseModel, ConfigDict, Field

from server.api.auth import Experimenter, SessionToken
from server.api.deps import Server, ServerDep
from server.errors import NotFound
from server.steps import SessionState, summary_view

router = APIRouter(prefix="/api", tags=["sessions"])


class Enrol(BaseModel):
    """A participant to enrol."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"participant": "p01"}]}
    )

    participant: str = Field(min_length=1, max_length=200)
    """The participant's label (free text, at most 200 characters), as trials carry it."""


def _base(request: Request) -> str:
    server: Server = request.app.state.server
    return server.settings.link_base(request.url.scheme, request.headers.get("host"))


@router.post(
    "/studies/{name}/sessions",
    status_code=status.HTTP_201_CREATED,
    summary="Enrol a participant in a study",
    dependencies=[Experimenter],
)
async def enrol(name: str, body: Enrol, request: Request, server: ServerDep) -> dict[str, Any]:
    """A new session of the study for the participant: ``order`` (the condition names in
    the order this participant gets them, repetitions included), the design's ``row``
    (the least-used row among the study's sessions that count: finished ones, and active
    ones within ``design.stale_after`` s) and ``session_url``, the link to give the
    participant (it carries the session's token). 409 when the participant has a session
    of this study that counts already."""
    if server.studies.find(name) is None:
        raise NotFound(f"no study named {name!r}")
    study = server.studies.load(name)
    session = await server.sessions.enrol(study, body.participant)
    return {
        "id": session.id,
        "study": session.study,
        "participant": session.participant,
        "number": session.number,
        "order": session.conditions,
        "row": session.row,
        "session_url": f"{_base(request)}?session={session.id}&token={session.token}",
        "token": session.token,
    }


@router.get("/sessions", summary="List sessions", dependencies=[Experimenter])
async def list_sessions(
    server: ServerDep,
    study: Annotated[str | None, Query(description="the study's name")] = None,
    state: Annotated[SessionState | None, Query(description="session state")] = None,
) -> list[dict[str, Any]]:
    """Sessions by study and enrolment number: who, which row and order, the current step
    and the progress."""
    out = []
    for sid in server.sessions.ids(study):
        session = await server.sessions.settle(sid)
        if state is None or session.state == state:
            out.append(summary_view(session))
    return out


@router.get("/sessions/{session}", summary="Get a session")
async def get_session(session: str, access: SessionToken, server: ServerDep) -> dict[str, Any]:
    """The session: ``state``, ``current`` (the current step), ``steps`` (each with its
    ``index``, ``kind``, ``state`` and what its page shows; a trial step with its latest
    ``trial``, and while current its ``participant_token`` and ``trial_state``) and
    ``progress`` (``{"trial": i, "trials": n}``). Takes the session token."""
    found = await server.sessions.settle(session)
    if access == "participant":
        server.sessions.touch(session)
    return server.sessions.view(found)


_STEP_EXAMPLES = {
    "consent": {"value": {"accept": True}},
    "decline": {"value": {"accept": False}},
    "instructions": {"value": {}},
    "questionnaire": {"value": {"answers": {"mental": 50, "physical": 20}}},
    "ready": {"value": {"ready": True}},
    "repeat": {"value": {"repeat": True}},
}


@router.post("/sessions/{session}/steps/{index}", summary="Complete a session's step")
async def post_step(
    session: str,
    index: int,
    access: SessionToken,
    server: ServerDep,
    body: Annotated[dict[str, Any], Body(openapi_examples=_STEP_EXAMPLES)],
) -> dict[str, Any]:
    """Complete the current step: consent ``{"accept": true}`` (``false`` declines: the
    session ends and nothing else is recorded; ``"scripted": true`` may ride along),
    instructions ``{}``, a questionnaire ``{"answers": {...}}`` (422 naming each item that
    does not fit), a trial ``{"ready": true}`` (starts it; 409 until the participant's
    websocket is connected) or, once interrupted, ``{"repeat": true}`` (a new attempt). A
    step that is not the current one is 409 naming the current step. Takes the session
    token. The answer is the session, as ``GET`` shows it."""
    found = await server.sessions.post(session, index, body)
    return server.sessions.view(found)


@router.post(
    "/sessions/{session}/abandon", summary="Abandon a session", dependencies=[Experimenter]
)
async def abandon(session: str, server: ServerDep) -> dict[str, Any]:
    """The session is ``abandoned``: it stops counting for balanced assignment, and its
    live trial, if any, is stopped. 409 unless the session is active."""
    found = await server.sessions.abandon(session)
    return server.sessions.view(found)
