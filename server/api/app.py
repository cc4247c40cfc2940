"""The FastAPI application: ``create_app(settings)``.

Routes: REST under ``/api`` (every call needs the experimenter token), the trial websocket
at ``/ws/trials/{id}``, OpenAPI at ``/docs``, and the web pages: ``/`` serves
``web/participant.html``, ``/experimenter`` serves ``web/experimenter.html`` and ``/web/...``
any file of ``web/`` (ES modules, styles), each when present.

The lifespan opens the trial database (marking trials a previous process left running as
``interrupted``) and, on shutdown, zeroes real robots, then ends running trials as
``interrupted`` after committing their samples.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from server.api import figures, scenarios, stream, trials
from server.api.deps import Server, Settings
from server.errors import HrnError
from server.library import Library
from server.recorder import Recorder
from server.registry import Trials

_DESCRIPTION = """
The live server of hrn-testbed: a person steers a network of mobile robots through
inter-robot communication delays.

Every `/api` call needs the experimenter token (printed by `hrn serve` at start, or
`HRN_TOKEN`) as `Authorization: Bearer TOKEN`. A participant joins through the
`participant_url` of their trial; its token opens only that trial's websocket
(`/ws/trials/{id}?role=participant&token=...`). Invalid input is 422 with one
`{"field", "value", "message"}` per problem.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application for ``settings`` (default: from the environment)."""
    settings = settings or Settings.from_env()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        recorder = Recorder(settings.db)
        server = Server(
            settings=settings,
            recorder=recorder,
            trials=Trials(recorder),
            library=Library(settings.shipped, settings.scenarios),
        )
        app.state.server = server
        try:
            yield
        finally:
            await server.trials.shutdown()
            recorder.close()

    app = FastAPI(
        title="hrn-testbed",
        version="1",
        description=_DESCRIPTION,
        lifespan=lifespan,
    )
    app.include_router(scenarios.router)
    app.include_router(trials.router)
    app.include_router(stream.router)
    app.include_router(figures.router)
    _errors(app)
    _pages(app, settings)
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
                    "value": _jsonable(err.get("input")),
                    "message": str(err.get("msg", "invalid")),
                }
            )
        return JSONResponse(status_code=422, content={"detail": detail})

    @app.exception_handler(HrnError)
    async def hrn_error(request: Request, exc: HrnError) -> Response:
        return JSONResponse(status_code=exc.status, content={"detail": exc.detail()})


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


def _jsonable(value: Any) -> Any:
    """A value for a JSON error body: as is when JSON can hold it, else its repr."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else str(value)
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return repr(value)
