"""``/api/sweeps``: run a sweep on the server (experimenter only), follow it, fetch its
``results.csv`` and its map.

``POST /api/sweeps`` takes a sweep document (docs/sweeps.md; JSON, or TOML by its content
type) whose ``scenario`` is a scenario of the server's library, validates it and every run
(422 naming the key and value, or the run), and answers 202 with ``{"id", "runs",
"state"}``; the sweep runs on the local engine in a child process
(:mod:`server.sweepjobs`), so the event loop and every live trial's ticks go on. One sweep
runs at a time (409 naming MAX_RUNNING_SWEEPS), on SWEEP_WORKERS processes, of at most
MAX_SWEEP_RUNS runs. Each sweep's folder is under the server's sweeps folder (``HRN_SWEEPS``;
by default ``sweeps/`` beside the database).
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request, Response, status
from starlette.requests import HTTPConnection

from server.api.auth import Experimenter
from server.api.deps import Server, ServerDep
from server.api.documents import read_document
from server.api.figures import RendererDep
from server.errors import Conflict
from server.figures import sweepmap
from server.figures.recorded import FigureError
from server.problems import Problem
from server.sweepjobs import SweepJobs, check_size

router = APIRouter(prefix="/api/sweeps", tags=["sweeps"], dependencies=[Experimenter])

#: The measure a map shows unless ``measure`` says otherwise.
DEFAULT_MEASURE = "arrival_time"

_EXAMPLE = {
    "scenario": "paper-delay",
    "operator": "proportional:gain=0.5,vmax=0.2",
    "fixed": {"sim.plant": "kinematic", "sim.duration": 200},
    "grid": {"channel.kind": ["delayed", "scattering"], "channel.delay": [0.1, 0.5, 1.0]},
}
_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "A sweep document (the keys of a sweep file; docs/sweeps.md), its "
        "scenario a name in the server's library.",
        "content": {
            "application/json": {
                "schema": {"type": "object"},
                "examples": {"delays": {"summary": "two schemes, three delays", "value": _EXAMPLE}},
            },
            "application/toml": {"schema": {"type": "string"}},
        },
    }
}


def get_jobs(conn: HTTPConnection) -> SweepJobs:
    """The app's sweeps (made on first use, kept on ``app.state``; the lifespan stops them)."""
    state = conn.app.state
    jobs: SweepJobs | None = getattr(state, "sweeps", None)
    if jobs is None:
        server: Server = state.server
        jobs = state.sweeps = SweepJobs(server.settings.sweeps_folder())
    return jobs


JobsDep = Annotated[SweepJobs, Depends(get_jobs)]
SweepId = Annotated[str, "a sweep's id, 12 hex digits"]


def _base(server: Server, name: object) -> Path:
    """The folder of the library's scenario ``name``; 422 naming ``scenario`` otherwise."""
    from server.sweep import SweepError

    entry = server.library.find(name) if isinstance(name, str) else None
    if entry is None:
        names = ", ".join(e.name for e in server.library.entries()) or "none"
        raise SweepError(
            "sweep",
            [Problem("scenario", name, f"a scenario of the server's library: one of {names}")],
        )
    return entry.path.parent


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    summary="Run a sweep",
    openapi_extra=_BODY,
    responses={409: {"description": "a sweep is running (MAX_RUNNING_SWEEPS)"}},
)
async def start_sweep(request: Request, server: ServerDep, jobs: JobsDep) -> dict[str, Any]:
    """Validate the sweep and every run, then start it in the background; ``{"id", "runs",
    "state": "running"}``. Its progress: ``GET /api/sweeps/{id}``."""
    from server.sweep import SweepError, sweep_of

    data = await read_document(request, "sweep", SweepError)
    jobs.refuse_if_busy()  # before the work of validating every run
    base = _base(server, data.get("scenario"))

    def validate() -> Any:
        sweep = sweep_of(data, "sweep", base)
        check_size(sweep)  # before building every run's scenario
        sweep.runs()  # every run's scenario, or a SweepError naming the run
        return sweep

    sweep = await asyncio.to_thread(validate)
    started = await asyncio.to_thread(jobs.start, sweep, base)
    return {"id": started.id, "runs": started.total, "state": started.state}


@router.get("", summary="List sweeps")
def list_sweeps(jobs: JobsDep) -> list[dict[str, Any]]:
    """Every sweep of the server, the newest first, each as ``GET /api/sweeps/{id}``."""
    return [s.as_dict() for s in jobs.all()]


@router.get("/{sweep_id}", summary="A sweep's progress")
def get_sweep(sweep_id: SweepId, jobs: JobsDep) -> dict[str, Any]:
    """``{"id", "state": "running|done|failed", "done", "total", "cached", "rate" (runs/s),
    "eta" (s, null before a rate), "error", "scenario", "keys" (the swept keys),
    "created"}``."""
    return jobs.status(sweep_id).as_dict()


def _finished(jobs: SweepJobs, sweep_id: str) -> Path:
    """The folder of a sweep that is done; Conflict while it runs or once it failed."""
    s = jobs.status(sweep_id)
    if s.state != "done":
        more = f": {s.error}" if s.error else f" ({s.done} of {s.total} runs)"
        raise Conflict(f"sweep {sweep_id} is {s.state}{more}; its results come when it is done")
    return jobs.path(sweep_id)


@router.get(
    "/{sweep_id}/results.csv",
    summary="A sweep's results",
    response_class=Response,
    responses={
        200: {"content": {"text/csv": {}}, "description": "one row per run (docs/sweeps.md)"},
        409: {"description": "the sweep is not done"},
    },
)
def results_csv(sweep_id: SweepId, jobs: JobsDep) -> Response:
    """``results.csv`` as ``hrn sweep`` writes it: the run, its hash, each swept key, every
    measure, the path it ran on and why."""
    path = _finished(jobs, sweep_id) / sweepmap.RESULTS_CSV
    return Response(
        path.read_bytes(),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="sweep-{sweep_id}.csv"'},
    )


@router.get(
    "/{sweep_id}/map.png",
    summary="A sweep's map",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "a PNG image"},
        409: {"description": "the sweep is not done"},
    },
)
async def map_png(
    sweep_id: SweepId,
    jobs: JobsDep,
    renderer: RendererDep,
    x: Annotated[str | None, Query(description="the key across (default: the first)")] = None,
    y: Annotated[
        str | None, Query(description="the key up (default: the second, if any; '' for lines)")
    ] = None,
    measure: Annotated[str, Query(description="a results.csv measure")] = DEFAULT_MEASURE,
    facet: Annotated[str | None, Query(description="one panel per value of this key")] = None,
) -> Response:
    """The map ``hrn plot`` draws: the median of ``measure`` per cell over the other swept
    keys, runs that never arrived and runs that broke passivity marked."""
    from server.sweep import SweepError

    folder = _finished(jobs, sweep_id)

    def draw() -> bytes:
        results = sweepmap.load(folder)
        keys = [k for k in results.keys if k != facet]
        across = x if x is not None else keys[0]
        up = y if y is not None else next((k for k in keys if k != across), None)
        try:
            return sweepmap.render(folder, across, up or None, measure, facet or None)
        except sweepmap.ChoiceError as exc:
            raise SweepError("map", [Problem(exc.option, exc.value, str(exc))]) from None
        except FigureError as exc:
            raise Conflict(str(exc)) from None

    key = ("sweep", sweep_id, str(x), str(y), measure, str(facet))
    data = await asyncio.to_thread(renderer.get, key, draw)
    return Response(
        data,
        media_type="image/png",
        headers={
            "Content-Disposition": f'inline; filename="sweep-{sweep_id}-{measure}.png"',
            "Cache-Control": "no-store",
        },
    )
