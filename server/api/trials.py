"""``/api/trials``: create, run and read trials; live parameter changes; emergency stops."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Query, Request, Response, status
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from server import degraded, export
from server.api.auth import Experimenter
from server.api.deps import Server, ServerDep
from server.drivers.session import DriverUnavailable, describe
from server.errors import Conflict, NotFound, Unavailable
from server.params import link_values
from server.protocol import State
from server.recorder import COMMANDS_OFFSET_MAX, COMMANDS_PAGE_MAX, TrialRecord
from server.remote import ProcessRunner
from server.scenario import Driver as DriverTable
from server.scenario import Problem, Scenario, ScenarioError, apply_overrides
from server.summary import summary_of
from server.trial import LiveTrial

router = APIRouter(prefix="/api", tags=["trials"], dependencies=[Experimenter])


class TrialCreate(BaseModel):
    """A new trial."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "scenario": "paper-delay",
                    "participant": "p01",
                    "condition": "delay",
                    "overrides": {"channel.delay": 1.0},
                },
                {
                    "scenario": {"sim": {"plant": "kinematic", "duration": 20}},
                    "operator": "proportional:gain=0.5",
                    "autostart": False,
                },
            ]
        },
    )

    scenario: str | dict[str, Any]
    """A scenario name (GET /api/scenarios), or a whole scenario document inline."""
    overrides: dict[str, Any] = {}
    """Dotted fields to set, e.g. {"channel.delay": 1.0}."""
    participant: str | None = Field(default=None, max_length=200)
    condition: str | None = Field(default=None, max_length=200)
    operator: str | None = None
    """An operator model that drives the trial instead of a participant, e.g.
    "proportional:gain=0.5" (as hrn run --operator)."""
    autostart: bool = False
    """Start when the participant first connects."""


_PARAMS_EXAMPLE = {"channel.delay": 1.0, "operator.gain": 0.8}
_LINKS_EXAMPLE = {"channel.loss": 0.2, "channel.loss_burst": 3, "channel.policy": "hold"}


def _view(server: Server, rec: TrialRecord, live: LiveTrial | None, base: str) -> dict[str, Any]:
    """A trial as the API shows it."""
    view: dict[str, Any] = {
        "id": rec.id,
        "scenario": rec.scenario_name,
        "participant": rec.participant,
        "condition": rec.condition,
        "operator": rec.operator,
        "overrides": rec.overrides,
        "created": rec.created,
        "duration": rec.scenario["sim"]["duration"],
        "dt": rec.scenario["sim"]["dt"],
        "participant_url": f"{base}?trial={rec.id}&token={rec.token}",
        "observer_url": (
            f"{base}experimenter?trial={rec.id}&role=observer&token={rec.observer_token}"
        ),
        "websocket": f"/ws/trials/{rec.id}",
    }
    if live is not None:
        timing = live.timing()
        view.update(
            state=live.state,
            started=live.started,
            ended=live.ended,
            t=live.runner.t,
            ticks=live.ticks,
            control=live.control,
            pause_reason=live.pause_reason,
            participant_connected=live.participant is not None,
            driver=live.robots_view(),
            clients=len(live.broadcaster.clients),
            timing={**timing, **_placed(live)},
            # Judged once the trial has ended; its timing says how it goes so far.
            degraded=timing["degraded"] if live.state in ("finished", "interrupted") else None,
            metrics=live.metrics_now,
            params={
                **link_values(live.current),
                "channel.delay": _plain(live.edge_delays()),
                "operator.gain": live.gain,
                "operator.vmax": live.vmax,
            },
        )
    else:
        metrics = None
        if rec.summary is not None:
            import json

            metrics = json.loads(rec.summary)["metrics"]
        view.update(
            state=rec.state,
            started=rec.started,
            ended=rec.ended,
            t=rec.ticks * rec.scenario["sim"]["dt"],
            ticks=rec.ticks,
            control=None,
            pause_reason=None,
            participant_connected=False,
            driver=_stored_driver(rec),
            clients=0,
            timing=rec.timing,
            degraded=(
                degraded.of_record(rec.timing) if rec.state in ("finished", "interrupted") else None
            ),
            metrics=metrics,
            params=None,
        )
    return view


def _placed(live: LiveTrial) -> dict[str, int | None]:
    """Where a live trial steps: its worker's index and pid (None: in the API process)."""
    runner = live.runner
    if isinstance(runner, ProcessRunner):
        return {"worker": runner.worker, "worker_pid": runner.worker_pid}
    return {"worker": None, "worker_pid": None}


def _stored_driver(rec: TrialRecord) -> dict[str, Any] | None:
    """The ``[driver]`` of a trial that is not live: kind, mode, address, no health."""
    table = rec.scenario.get("driver")
    if not table:
        return None
    d = DriverTable.model_validate(table)
    return {"kind": d.kind, "mode": d.mode, "address": describe(d), "health": None}


def _plain(arr: Any) -> float | list[float]:
    vals = [float(v) for v in arr]
    return vals[0] if vals and all(v == vals[0] for v in vals) else vals


def _base(request: Request) -> str:
    """Where links point: ``--public-url``, else an allowed ``Host``, else the bind address."""
    server: Server = request.app.state.server
    return server.settings.link_base(request.url.scheme, request.headers.get("host"))


def _record(server: Server, trial: str) -> TrialRecord:
    live = server.trials.live(trial)
    if live is not None:
        return live.record
    rec = server.recorder.trial(trial)
    if rec is None:
        raise NotFound(f"no trial with id {trial!r}")
    return rec


def _live(server: Server, trial: str) -> LiveTrial:
    live = server.trials.live(trial)
    if live is None:
        rec = server.recorder.trial(trial)
        if rec is None:
            raise NotFound(f"no trial with id {trial!r}")
        raise Conflict(f"trial {trial} is {rec.state}: it cannot run any more")
    return live


def _resolve(server: Server, body: TrialCreate) -> tuple[Scenario, str]:
    if isinstance(body.scenario, str):
        name = body.scenario
        try:
            entry, data = server.library.raw(name)
        except KeyError:
            names = ", ".join(e.name for e in server.library.entries()) or "none"
            raise ScenarioError(
                "scenario",
                [Problem("scenario", name, f"no scenario of that name; available: {names}")],
            ) from None
        source = str(entry.path)
    else:
        data, source = body.scenario, "scenario"
        name = str(data.get("name", "inline"))
    return Scenario.parse(apply_overrides(data, body.overrides), source=source), name


@router.post("/trials", status_code=status.HTTP_201_CREATED, summary="Create a trial")
async def create_trial(body: TrialCreate, request: Request, server: ServerDep) -> dict[str, Any]:
    """A trial of a scenario (by name or inline) with overrides, for a participant and a
    condition. The answer's ``participant_url`` is the link to give the participant: it
    carries the trial's participant token as ``token=...``."""
    scenario, name = _resolve(server, body)
    live = await server.trials.create(
        scenario,
        name,
        body.overrides,
        body.participant,
        body.condition,
        body.operator,
        body.autostart,
    )
    await asyncio.to_thread(server.recorder.flush)
    return _view(server, live.record, live, _base(request))


@router.get("/trials", summary="List trials")
def list_trials(
    request: Request,
    server: ServerDep,
    participant: Annotated[str | None, Query(description="exact participant id")] = None,
    condition: Annotated[str | None, Query(description="exact condition label")] = None,
    state: Annotated[State | None, Query(description="trial state")] = None,
) -> list[dict[str, Any]]:
    """Trials, oldest first. A live trial's state is its current one."""
    out = []
    live_by_id = {t.id: t for t in server.trials.all_live()}
    for rec in server.recorder.trials(participant, condition):
        live = live_by_id.get(rec.id)
        view = _view(server, rec, live, _base(request))
        if state is None or view["state"] == state:
            out.append(view)
    return out


@router.get("/trials/{trial}", summary="Get a trial")
async def get_trial(trial: str, request: Request, server: ServerDep) -> dict[str, Any]:
    """State, time, timing of the real-time loop (ticks, overruns, lateness), metrics."""
    rec = _record(server, trial)
    return _view(server, rec, server.trials.live(trial), _base(request))


Action = Literal["start", "pause", "resume", "stop"]


async def _act(server: Server, trial: str, action: Action, request: Request) -> dict[str, Any]:
    live = _live(server, trial)
    # An urgent request (pause, stop) is set aside while it waits for a worker or a thread.
    away = server.priority.away
    if action == "start":
        try:
            await live.begin()
        except DriverUnavailable as exc:
            raise Unavailable(f"cannot start trial {trial}: {exc}") from None
    elif action == "pause":
        await away(request, live.pause())
    elif action == "resume":
        await live.resume()
    else:
        await away(request, live.controls.settled())  # their events before the stop's
        await away(request, asyncio.to_thread(live.stop))
    await away(request, asyncio.to_thread(server.recorder.flush))
    return _view(server, live.record, live, _base(request))


@router.post("/trials/{trial}/start", summary="Start a trial")
async def start_trial(trial: str, request: Request, server: ServerDep) -> dict[str, Any]:
    """created -> running. 409 from any other state, or while another trial drives the
    same robots. On real robots (a ``[driver]`` table) the server connects first and waits
    at most 5 s for the driver to be healthy: 503 naming the driver, its address and why
    if it is not; in ``closed`` mode the measured poses become the initial positions."""
    return await _act(server, trial, "start", request)


@router.post("/trials/{trial}/pause", summary="Pause a trial")
async def pause_trial(trial: str, request: Request, server: ServerDep) -> dict[str, Any]:
    """running -> paused: no more ticks until resumed; real robots get zero at once."""
    return await _act(server, trial, "pause", request)


@router.post("/trials/{trial}/resume", summary="Resume a trial")
async def resume_trial(trial: str, request: Request, server: ServerDep) -> dict[str, Any]:
    """paused -> running."""
    return await _act(server, trial, "resume", request)


@router.post("/trials/{trial}/stop", summary="Stop a trial")
async def stop_trial(trial: str, request: Request, server: ServerDep) -> dict[str, Any]:
    """created, running or paused -> finished, with the samples so far and its summary."""
    return await _act(server, trial, "stop", request)


@router.post("/trials/{trial}/params", summary="Change live parameters")
async def set_params(
    trial: str,
    server: ServerDep,
    changes: Annotated[
        dict[str, Any],
        Body(
            openapi_examples={
                "delay and gain": {"value": _PARAMS_EXAMPLE},
                "a lossy link": {"value": _LINKS_EXAMPLE},
            }
        ),
    ],
) -> dict[str, Any]:
    """Change now every link key of ``[channel]`` (``delay`` and ``delay_model``,
    ``delay_min``, ``delay_max``, ``delay_walk``, ``delay_period``, ``delay_steps``,
    ``trace`` as inline rows, ``jitter``, ``loss``, ``loss_burst``, ``send_every``,
    ``policy``, ``scaling``, ``tdpa``: one value or one per edge) and of ``[display]``
    (``delay``, ``jitter``, ``loss``, ``command_delay``, ``command_jitter``,
    ``command_loss``), ``operator.gain`` (1/s, the operator model's K) or ``operator.vmax``
    (m/s, the limit of commands and models), as dotted keys. The changed scenario is
    validated as a scenario file would be: a value the file refuses is a 422 with the
    file's message for each bad field, and nothing changes; a link whose lines would not be
    rebuilt between two ticks is a 422 naming ``MAX_LIVE_DELAY_SLOTS``. Each change is
    recorded as a ``param`` event at its trial time."""
    live = _live(server, trial)
    # Planned in a worker thread (validating a large scenario takes a while), applied here.
    planned = await asyncio.to_thread(live.plan_params, changes)
    applied = await live.set_params(planned)
    await asyncio.to_thread(server.recorder.flush)
    return {"id": trial, "applied": applied}


@router.post("/trials/{trial}/estop", summary="Emergency stop of a trial")
async def estop_trial(trial: str, request: Request, server: ServerDep) -> dict[str, Any]:
    """Every robot of the trial stops at once (no more ticks, every body's velocity zero,
    input zero); the trial is paused with reason ``estop``. First of the experimenter's
    routes (``server.api.priority``), and it waits for nothing: the ``estop`` event is
    stored by the writer within its commit period, not before the answer."""
    live = _live(server, trial)
    # The loop runs every trial's frames (this one's estop status first) while a worker
    # answers: the request is set aside meanwhile.
    await server.priority.away(request, live.estop())
    return _view(server, live.record, live, _base(request))


@router.post("/estop", summary="Emergency stop of every trial")
async def estop_all(request: Request, server: ServerDep) -> dict[str, Any]:
    """Emergency stop of every running or paused trial of this server, at once (waiting
    for nothing, as the estop of one trial): every trial's estop is sent before any is
    awaited. A trial whose worker died or did not answer is a 503 naming it and why, with
    the trials that did stop under ``stopped``."""
    landings: dict[str, asyncio.Future[float]] = {}
    for live in server.trials.all_live():
        if live.state in ("running", "paused"):
            with contextlib.suppress(Conflict):  # its end is being stored: it is stopping
                landings[live.id] = live.estop()
    results = await server.priority.away(
        request, asyncio.gather(*landings.values(), return_exceptions=True)
    )
    stopped = [
        i for i, r in zip(landings, results, strict=True) if not isinstance(r, BaseException)
    ]
    failed = [r for r in results if isinstance(r, BaseException)]
    if failed:
        raise EstopFailed(stopped, failed)
    return {"stopped": stopped}


class EstopFailed(Unavailable):
    """Some trials of an emergency stop of all did not stop (HTTP 503): each one's reason,
    and the trials that did under ``stopped``."""

    def __init__(self, stopped: list[str], failed: list[BaseException]) -> None:
        super().__init__("; ".join(str(e) for e in failed))
        self.stopped = stopped

    def extra(self) -> dict[str, Any]:
        return {"stopped": self.stopped}


@router.get("/workers", summary="The worker processes")
def list_workers(server: ServerDep) -> dict[str, Any]:
    """The worker processes that step the simulated trials (``hrn serve --workers N``):
    each one's index, pid (null until the pool starts, at the first trial created),
    whether it is alive and the ids of the trials it steps; ``size`` 0 when every trial
    steps in the API process (``--workers 0``); ``restarts``: workers replaced after they
    died."""
    pool = server.trials.pool
    if pool is None:
        return {"size": 0, "restarts": 0, "workers": []}
    return {"size": pool.size, "restarts": pool.restarts, "workers": pool.describe()}


@router.get("/trials/{trial}/events", summary="A trial's events")
def trial_events(trial: str, server: ServerDep) -> list[dict[str, Any]]:
    """Start, pause, parameter changes, disconnects, emergency stops..., in order, each
    with its trial time ``t`` (s) and wall clock ``wall`` (s since the epoch)."""
    _record(server, trial)
    server.recorder.flush()  # what happened before this request is in the answer
    return server.recorder.events(trial)


@router.get("/trials/{trial}/commands", summary="A trial's received commands, a page at a time")
def trial_commands(
    trial: str,
    server: ServerDep,
    response: Response,
    request: Request,
    offset: Annotated[
        int,
        Query(
            ge=0,
            le=COMMANDS_OFFSET_MAX,
            description="rows to skip (0-based; at most "
            f"COMMANDS_OFFSET_MAX = {COMMANDS_OFFSET_MAX})",
        ),
    ] = 0,
    limit: Annotated[
        int,
        Query(
            ge=1,
            le=COMMANDS_PAGE_MAX,
            description=f"most rows in the page (at most COMMANDS_PAGE_MAX = {COMMANDS_PAGE_MAX})",
        ),
    ] = COMMANDS_PAGE_MAX,
) -> list[dict[str, Any]]:
    """The participant commands received, in order, from the ``offset``-th, at most
    ``limit`` (``COMMANDS_PAGE_MAX``) a page: receive time, trial time, seq, as sent, as
    accepted, and status (ok, clamped, ignored). A full page has a ``Link: <...>;
    rel="next"`` header to the next one. Commands dropped by the rate limit are counted in
    the trial's ``rate-limited`` events (``dropped`` per report), not listed here."""
    _record(server, trial)
    server.recorder.flush()
    rows = server.recorder.commands(trial, offset, limit)
    if len(rows) == limit:
        nxt = request.url.include_query_params(offset=offset + limit, limit=limit)
        response.headers["Link"] = f'<{nxt}>; rel="next"'
    return rows


@router.get(
    "/trials/{trial}/samples.csv",
    summary="A trial's samples as CSV",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}, "description": "the columns of hrn run"}},
)
def trial_samples(trial: str, server: ServerDep) -> StreamingResponse:
    """One row a tick, the columns of ``hrn run``'s samples.csv; of a live trial, the rows
    stored so far (at most a fraction of a second behind)."""
    rec = _record(server, trial)

    def lines() -> Iterator[str]:
        layout = rec.layout
        yield export.csv_header(layout)
        for chunk in server.recorder.sample_chunks(trial, layout):
            yield export.csv_rows(chunk)

    return StreamingResponse(
        lines(),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{trial}-samples.csv"'},
    )


@router.get(
    "/trials/{trial}/summary.json",
    summary="A trial's summary as JSON",
    response_class=Response,
    responses={200: {"content": {"application/json": {}}, "description": "as hrn run writes"}},
)
def trial_summary(trial: str, server: ServerDep) -> Response:
    """The summary.json that ``hrn run`` writes (resolved scenario, operator, metrics): the
    one written at the end for a finished trial, else measured now from the stored samples
    (with ``contacts`` null)."""
    rec = server.recorder.trial(trial)
    if rec is None:
        raise NotFound(f"no trial with id {trial!r}")
    return Response(
        summary_of(server.recorder, rec),
        media_type="application/json",
        headers={"Content-Disposition": f'attachment; filename="{trial}-summary.json"'},
    )
