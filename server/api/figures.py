"""``/api/trials/{id}/figures``: the paper's figures of a trial, as PNG (``server.figures``),
with the operator's analysis (``server.identify``): the figure ``operator`` and
``/api/trials/{id}/operator.json``.

Drawn from the trial's stored samples and its summary: a finished trial's figures are drawn
once and kept (a few, least recently used first out); a live trial's are drawn from the rows
stored so far on every request. Drawing runs in a worker thread, one figure at a time, so
the event loop (and every running trial's frames) never waits for matplotlib.
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections import OrderedDict
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Response
from starlette.requests import HTTPConnection

from server import figures
from server.api.auth import Experimenter
from server.api.deps import Server, ServerDep
from server.errors import Conflict, NotFound
from server.recorder import TrialRecord
from server.summary import summary_of

router = APIRouter(prefix="/api", tags=["figures"], dependencies=[Experimenter])

#: The operator analysis' figure, beside ``figures.FIGURES`` (not drawn by ``hrn plot``:
#: ``hrn analyze`` writes it).
OPERATOR = "operator"
#: The models the analysis fits (``server.fitting.MODELS``).
ModelQuery = Annotated[
    Literal["proportional", "precision"],
    Query(description="the operator model fitted (server.identify)"),
]

#: Finished trials' PNGs kept in memory.
CACHE_SIZE = 64

_PNG: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/png": {}}, "description": "a PNG image"},
    404: {"description": "no such trial or figure"},
    409: {"description": "the trial has no samples yet"},
}


class Renderer:
    """Draws figures one at a time and keeps finished trials' PNGs."""

    def __init__(self, size: int = CACHE_SIZE) -> None:
        self._lock = threading.Lock()
        self._cache: OrderedDict[tuple[str, ...], bytes] = OrderedDict()
        self._size = size

    def get(self, key: tuple[str, ...] | None, draw: Any) -> bytes:
        """The PNG for ``key`` (None: never cached), drawn by ``draw()`` when missing."""
        with self._lock:
            if key is not None and key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
            data: bytes = draw()
            if key is not None:
                self._cache[key] = data
                while len(self._cache) > self._size:
                    self._cache.popitem(last=False)
            return data


def get_renderer(conn: HTTPConnection) -> Renderer:
    """The app's renderer (made on first use; kept on ``app.state``, never a module global)."""
    state = conn.app.state
    renderer: Renderer | None = getattr(state, "figure_renderer", None)
    if renderer is None:
        renderer = state.figure_renderer = Renderer()
    return renderer


RendererDep = Annotated[Renderer, Depends(get_renderer)]


def _record(server: Server, trial: str) -> TrialRecord:
    live = server.trials.live(trial)
    rec = live.record if live is not None else server.recorder.trial(trial)
    if rec is None:
        raise NotFound(f"no trial with id {trial!r}")
    return rec


def _finished(server: Server, rec: TrialRecord) -> bool:
    return server.trials.live(rec.id) is None and rec.summary is not None


def load_trial(server: Server, rec: TrialRecord) -> figures.Recorded:
    """A stored trial as ``server.figures`` draws it (its rows so far and its summary)."""
    layout = rec.layout
    chunks = list(server.recorder.sample_chunks(rec.id, layout))
    if not chunks:
        raise Conflict(f"trial {rec.id} has no samples yet: start it first")
    rows = np.concatenate(chunks)
    summary = json.loads(summary_of(server.recorder, rec))
    label = figures.trial_label(rec.scenario_name, rec.participant, rec.condition, rec.id)
    try:
        return figures.Recorded(rows, summary, label, layout.columns())
    except figures.FigureError as exc:
        raise Conflict(str(exc)) from None


def _png(data: bytes, filename: str) -> Response:
    return Response(
        data,
        media_type="image/png",
        headers={
            "Content-Disposition": f'inline; filename="{filename}"',
            "Cache-Control": "no-store",
        },
    )


@router.get("/trials/{trial}/figures", summary="A trial's figures")
def list_figures(trial: str, server: ServerDep) -> list[dict[str, str]]:
    """The names of the figures of a trial and where each is."""
    _record(server, trial)
    return [
        {"name": name, "url": f"/api/trials/{trial}/figures/{name}.png"}
        for name in (*figures.FIGURES, OPERATOR)
    ]


@router.get(
    "/trials/{trial}/figures/{name}.png",
    summary="One of a trial's figures",
    response_class=Response,
    responses=_PNG,
)
async def figure(
    trial: str,
    name: str,
    server: ServerDep,
    renderer: RendererDep,
    model: ModelQuery = "proportional",
) -> Response:
    """``trajectories`` (q_i and z in the plane, start circles, end crosses, q_r), ``positions``
    (x(t) and y(t)), ``input`` (u_h(t)), ``energy`` (S - S(0) against W) or ``operator``
    (the operator's G(jw), its fit (``model``), the passive band, the running supply)."""
    names = (*figures.FIGURES, OPERATOR)
    if name not in names:
        raise NotFound(f"no figure named {name!r}; there are {', '.join(names)}")
    rec = _record(server, trial)
    which = (trial, name, model) if name == OPERATOR else (trial, name)
    key = which if _finished(server, rec) else None

    def draw() -> bytes:
        if name == OPERATOR:
            from server.figures.identified import operator

            return figures.png(operator(load_trial(server, rec), model))
        return figures.png(figures.FIGURES[name](load_trial(server, rec)))

    data = await asyncio.to_thread(renderer.get, key, draw)
    return _png(data, f"{trial}-{name}.png")


@router.get(
    "/trials/{trial}/compare/{other}.png",
    summary="Two trials compared",
    response_class=Response,
    responses=_PNG,
)
async def compare(trial: str, other: str, server: ServerDep, renderer: RendererDep) -> Response:
    """Both trials overlaid: z's trajectories, the largest robot error and u_h over time with
    each arrival marked, and a table of arrival time, input variation and reversals."""
    a, b = _record(server, trial), _record(server, other)
    key = ("compare", trial, other) if _finished(server, a) and _finished(server, b) else None

    def draw() -> bytes:
        return figures.png(figures.comparison(load_trial(server, a), load_trial(server, b)))

    data = await asyncio.to_thread(renderer.get, key, draw)
    return _png(data, f"{trial}-vs-{other}.png")


@router.get(
    "/trials/{trial}/operator.json",
    summary="The operator of a trial, measured",
    response_class=Response,
    responses={
        200: {"content": {"application/json": {}}, "description": "as hrn analyze writes"},
        404: {"description": "no such trial"},
        409: {"description": "the trial has no samples yet"},
    },
)
async def operator_json(
    trial: str, server: ServerDep, renderer: RendererDep, model: ModelQuery = "proportional"
) -> Response:
    """The ``operator.json`` that ``hrn analyze`` writes: G(jw) from e to u_h, the ``model``
    fitted, the passivity indices, per axis and pooled, and why it cannot conclude when it
    cannot; of a live trial, from the samples stored so far."""
    from server.analyze import of_trial
    from server.analyze import operator_json as text

    rec = _record(server, trial)
    key = ("operator.json", trial, model) if _finished(server, rec) else None

    def measure() -> bytes:
        return text(of_trial(load_trial(server, rec), model)).encode()

    data = await asyncio.to_thread(renderer.get, key, measure)
    return Response(
        data,
        media_type="application/json",
        headers={
            "Content-Disposition": f'inline; filename="{trial}-operator.json"',
            "Cache-Control": "no-store",
        },
    )
