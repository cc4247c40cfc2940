"""The FastAPI application: ``create_app(settings)``.

Routes: REST under ``/api`` (every call needs the experimenter token), the trial websocket
at ``/ws/trials/{id}``, OpenAPI at ``/docs``, and the web pages: ``/`` serves
``web/participant.html``, ``/experimenter`` serves ``web/experimenter.html`` and ``/web/...``
any file of ``web/`` (ES modules, styles), each when present.

The lifespan opens the trial database (marking trials a previous process left running as
``interrupted``, and settling the study sessions they belong to), makes the worker pool of
``settings.worker_count()`` processes (none for 0: trials step in this process; the pool
starts at the first trial created), and, on shutdown, stops a running sweep's process,
zeroes real robots, ends running trials as ``interrupted`` after committing their samples,
then closes the pool.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.api import (
    datasets,
    figures,
    load,
    scenarios,
    sessions,
    stream,
    studies,
    sweeps,
    trials,
)
from server.api.deps import Server, Settings, scenario_resolver
from server.api.edge import BodyLimits, SecurityHeaders
from server.api.priority import Priority, Urgent
from server.capacity import Capacity
from server.collector import Collector
from server.errors import (
    Conflict,
    HrnError,
    Invalid,
    NotFound,
    StorageFull,
    TooLarge,
    Unavailable,
)
from server.fanout import Fanout
from server.library import Library
from server.recorder import Recorder
from server.registry import Trials
from server.sessions import Sessions
from server.studylib import SHIPPED_STUDIES, StudyLibrary
from server.workers import WorkerPool

log = logging.getLogger(__name__)

_DESCRIPTION = """
The live server of hrn-testbed: a person steers a network of mobile robots through
inter-robot communication delays.

Every `/api` call needs the experimenter token (printed by `hrn serve` at start, or
`HRN_TOKEN`) as `Authorization: Bearer TOKEN`. A participant joins through the
`participant_url` of their trial; its token opens only that trial's websocket
(`/ws/trials/{id}?role=participant&token=...`).

Every error body is `{"detail": ...}`: for 422 (invalid input) a list with one
`{"field", "value", "message"}` per problem (schema `Problems`), for every other status a
sentence saying what was expected and what arrived (schema `Error`; a start refused because
the server is at capacity, 503, adds `running`, `limit` and `source`: schema `Unavailable`).
A request body over 4 MiB or nested deeper than 32 levels is 413 (`MAX_BODY_BYTES`,
`MAX_BODY_DEPTH`); a scenario that would allocate more than its budgets (`MAX_DELAY_SLOTS`,
`MAX_TICKS`...) is 422 naming the field and the limit.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application for ``settings`` (default: from the environment)."""
    settings = settings or Settings.from_env()
    priority = Priority()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        recorder = Recorder(settings.db)
        if recorder.read_only is not None:
            # One of hrn serve's start-up lines (the log has it too, from the writer).
            print(
                f"hrn serve: READ-ONLY: {recorder.read_only}\n"
                "  reads are served; creating or starting a trial answers 503 until the "
                "database can be written (tried every second)",
                flush=True,
            )
        library = Library(settings.shipped, settings.scenarios)
        # Before the server serves, off the event loop: the measurement steps a trial.
        capacity = await asyncio.to_thread(
            Capacity.of, settings.max_trials, settings.worker_count(), os.cpu_count() or 1
        )
        count = settings.worker_count()
        # Started at the first trial created, closed after the trials ended (finally).
        pool = WorkerPool(count) if count else None
        trials = Trials(recorder, capacity=capacity, pool=pool)
        log.info(
            "capacity: %d trials at once (%s; %d workers, %d cores)",
            capacity.limit,
            capacity.source,
            capacity.workers,
            capacity.cores,
        )
        resolve = scenario_resolver(library)
        server = Server(
            settings=settings,
            recorder=recorder,
            trials=trials,
            library=library,
            studies=StudyLibrary(SHIPPED_STUDIES, settings.studies, resolve),
            sessions=Sessions(recorder, trials, resolve),
            priority=priority,
            # Started at the first observer adopted, stopped after the trials ended.
            fanout=Fanout() if settings.fanout == "process" else None,
        )
        app.state.server = server
        # A session whose trial the previous process left running offers its repeat now.
        await server.sessions.resume()
        collecting = (
            asyncio.create_task(Collector().run(lambda: any(trials.places().values())))
            if settings.collector
            else None
        )
        try:
            yield
        finally:
            if collecting is not None:
                collecting.cancel()
            jobs = getattr(app.state, "sweeps", None)
            if jobs is not None:  # a running sweep's child process ends with the server
                await asyncio.to_thread(jobs.close)
            await server.sessions.close()
            await server.trials.shutdown()
            if server.fanout is not None:
                await server.fanout.aclose()
            if pool is not None:
                await asyncio.to_thread(pool.close)
            recorder.close()

    app = FastAPI(
        title="hrn-testbed",
        version="1",
        description=_DESCRIPTION,
        lifespan=lifespan,
    )
    app.include_router(scenarios.router)
    app.include_router(trials.router)
    app.include_router(load.router)
    app.include_router(stream.router)
    app.include_router(figures.router)
    app.include_router(studies.router)
    app.include_router(sessions.router)
    app.include_router(datasets.router)
    app.include_router(sweeps.router)
    _errors(app)
    _pages(app, settings)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    app.add_middleware(BodyLimits, render=error_response)
    app.add_middleware(SecurityHeaders)  # every answer has the headers
    # Outermost: an emergency stop holds the fan-out back from its first turn of the loop.
    app.add_middleware(Urgent, priority=priority)
    return app


def halt_robots_soon(app: FastAPI) -> None:
    """Zero every real robot of ``app``'s trials as soon as the event loop can (pausing
    their trials): safe to call from a signal handler or any thread."""
    server: Server | None = getattr(app.state, "server", None)
    if server is not None:
        server.trials.halt_robots_threadsafe()


def _errors(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def request_error(request: Request, exc: RequestValidationError) -> Response:
        detail = []
        for err in exc.errors():
            loc = [str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path")]
            detail.append(
                {
                    "field": ".".join(loc) or "body",
                    "value": _jsonable(err.get("input"), depth=8),
                    "message": str(err.get("msg", "invalid")),
                }
            )
        return JSONResponse(status_code=422, content={"detail": detail})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 400:  # FastAPI could not decode the body (not UTF-8 JSON)
            problem = {"field": "body", "value": None, "message": f"expected JSON: {exc.detail}"}
            return JSONResponse(status_code=422, content={"detail": [problem]})
        return await http_exception_handler(request, exc)

    @app.exception_handler(HrnError)
    async def hrn_error(request: Request, exc: HrnError) -> Response:
        return error_response(exc)


def error_response(exc: HrnError) -> Response:
    """The one mapping of the server's errors to HTTP: ``exc.status`` with
    ``{"detail": exc.detail()}`` and the error's ``extra()`` fields (also used by the
    middleware that refuses bodies). A 422's detail is always a list of ``{"field",
    "value", "message"}``, as the OpenAPI says."""
    detail = exc.detail()
    if exc.status == 422 and not isinstance(detail, list):
        detail = [{"field": "body", "value": None, "message": str(detail)}]
    return JSONResponse(
        status_code=exc.status,
        content={**exc.extra(), "detail": detail},
        headers=dict(exc.headers) or None,
    )


# -- the OpenAPI document: the error bodies and status codes the server really answers ------

_SCHEMAS: dict[str, Any] = {
    "Problem": {
        "type": "object",
        "required": ["field", "value", "message"],
        "properties": {
            "field": {"type": "string", "description": "dotted path, e.g. channel.delay"},
            "value": {"description": "what arrived (any JSON value, null when absent)"},
            "message": {"type": "string", "description": "what is allowed"},
        },
    },
    "Problems": {
        "type": "object",
        "required": ["detail"],
        "properties": {
            "detail": {"type": "array", "items": {"$ref": "#/components/schemas/Problem"}}
        },
        "description": "Invalid input: one problem per field.",
    },
    "Error": {
        "type": "object",
        "required": ["detail"],
        "properties": {"detail": {"type": "string", "description": "what went wrong and why"}},
    },
    "Unavailable": {
        "type": "object",
        "required": ["detail"],
        "properties": {
            "detail": {"type": "string", "description": "what went wrong and why"},
            "running": {
                "type": "integer",
                "description": "at capacity: the trials running or paused (GET /api/load)",
            },
            "limit": {"type": "integer", "description": "at capacity: the limit"},
            "source": {
                "type": "string",
                "enum": ["measured", "--max-trials"],
                "description": "at capacity: where the limit came from",
            },
        },
        "description": "Unavailable now; when the server is at capacity (a trial would start "
        "beyond the limit), with running, limit and source.",
    },
}


def _described(cls: type[HrnError]) -> str:
    return (cls.__doc__ or "").strip().splitlines()[0]


#: Every status an /api operation may answer besides its success, and when.
_AUTH = {
    "401": "No experimenter token (no `Authorization: Bearer`).",
    "403": "A token that is not the experimenter's (a participant's, an observer's, a wrong "
    "one); or a shipped scenario that is read-only.",
}
#: The routes a session's link opens (``auth.require_session``), and their statuses.
_SESSION_ROUTES = frozenset({"/api/sessions/{session}", "/api/sessions/{session}/steps/{index}"})
#: The routes that may start a trial, so answer 503 at capacity (``server.capacity``).
_START_ROUTES = frozenset({"/api/trials/{trial}/start", "/api/sessions/{session}/steps/{index}"})
_AT_CAPACITY = (
    " Or the server is at capacity: starting this trial would go over the limit "
    "(--max-trials or measured); the body has running, limit and source."
)
_SESSION_AUTH = {
    "401": "No token: neither the session link's (`?token=` or `Authorization: Bearer`) nor "
    "the experimenter's.",
    "403": "A token that opens neither this session nor the experimenter's routes.",
}


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document, with the real error bodies (``Problems`` for 422, ``Error`` for
    the rest) and every status of ``server.errors`` that an operation can answer."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    doc = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes
    )
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    schemas.pop("HTTPValidationError", None)
    schemas.pop("ValidationError", None)
    schemas.update(_SCHEMAS)
    for path, ops in doc["paths"].items():
        if not path.startswith("/api"):
            continue
        for method, op in ops.items():
            codes: dict[str, str] = dict(_SESSION_AUTH if path in _SESSION_ROUTES else _AUTH)
            codes["422"] = _described(Invalid)
            if "{" in path:
                codes["404"] = _described(NotFound)
            if "requestBody" in op:
                codes["413"] = _described(TooLarge) + " The limits: MAX_BODY_BYTES, MAX_BODY_DEPTH."
            # A figure, or the operator measured, needs samples: 409 before there are any
            # (a sweep's results.csv and map: before it is done).
            if method in ("post", "put", "delete") or path.endswith(
                (".png", "/operator.json", "/results.csv")
            ):
                codes["409"] = _described(Conflict)
            starts = method == "post" and path in _START_ROUTES
            if method in ("post", "put", "delete"):
                codes["503"] = _described(Unavailable) + (_AT_CAPACITY if starts else "")
                codes["507"] = _described(StorageFull)
            responses = op.setdefault("responses", {})
            for code, text in codes.items():
                ref = "Problems" if code == "422" else "Error"
                if code == "503" and starts:
                    ref = "Unavailable"
                given = responses.get(code, {})
                responses[code] = {
                    "description": (
                        text
                        if given.get("description") in (None, "Validation Error")
                        else given["description"]
                    ),
                    "content": {
                        "application/json": {"schema": {"$ref": f"#/components/schemas/{ref}"}}
                    },
                }
    app.openapi_schema = doc
    return doc


def _pages(app: FastAPI, settings: Settings) -> None:
    web = settings.web

    def page(name: str, title: str) -> Any:
        async def serve() -> Response:
            path = web / name
            if path.is_file():
                return FileResponse(path, media_type="text/html")
            return HTMLResponse(
                f"<!doctype html><title>{title}</title><p>{title}: {path} is not installed "
                "yet. The REST API is at <a href='/docs'>/docs</a>.</p>",
                status_code=404,
            )

        return serve

    app.add_api_route(
        "/", page("participant.html", "participant page"), include_in_schema=False, methods=["GET"]
    )
    app.add_api_route(
        "/experimenter",
        page("experimenter.html", "experimenter page"),
        include_in_schema=False,
        methods=["GET"],
    )
    app.mount("/web", StaticFiles(directory=web, check_dir=False), name="web")


def _jsonable(value: Any, depth: int) -> Any:
    """A value for a JSON error body: as is when JSON can hold it, else its repr; what is
    nested deeper than ``depth`` becomes ``"..."``."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else str(value)
    if isinstance(value, list | tuple | dict) and depth <= 0:
        return "..."
    if isinstance(value, list | tuple):
        return [_jsonable(v, depth - 1) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v, depth - 1) for k, v in value.items()}
    return repr(value)[:200]
