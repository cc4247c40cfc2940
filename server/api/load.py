"""``GET /api/load``: how many trials hold a place on this server, and its limit."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter
from pydantic import BaseModel

from server.api.auth import Experimenter
from server.api.deps import ServerDep

router = APIRouter(prefix="/api", tags=["trials"], dependencies=[Experimenter])


class Places(BaseModel):
    """The trials that hold a place, by state."""

    running: int
    paused: int
    """Paused trials may resume (resuming is never refused), so they count."""
    starting: int
    """Connecting to their robots: about to run."""


class Measured(BaseModel):
    """The start-up measurement the limit was derived from (docs/server.md, "Capacity")."""

    tick: float
    """CPU seconds of one tick of the shipped paper-delay scenario."""
    dt: float
    """Its period (s)."""
    frame: float
    """CPU seconds of one frame's encoding for each role."""
    rate: float
    """Frames a second."""
    step: float
    """Core-seconds a second stepping one trial takes (tick / dt)."""
    fanout: float
    """Core-seconds a second of the API process one trial's frames take."""


class Load(BaseModel):
    """The server's load and its limit."""

    running: int
    """Trials holding a place: running, paused or starting (the sum of ``states``)."""
    limit: int
    """The most that may hold a place; starting one more answers 503."""
    source: Literal["measured", "--max-trials"]
    """Where the limit came from: the start-up measurement, or --max-trials
    (HRN_MAX_TRIALS)."""
    level: Literal["ok", "high", "full"]
    """``full`` at the limit, ``high`` from ``warn_at`` on, else ``ok``."""
    warn_at: int
    """The count from which the console warns (``warn_share`` of the limit, at least 1)."""
    warn_share: float
    workers: int
    """Worker processes that step the trials (0: in the server's own process)."""
    cores: int
    states: Places
    clients: int
    """Websocket clients of every live trial."""
    measured: Measured | None
    """None when --max-trials gave the limit."""


@router.get("/load", summary="The server's load", response_model=Load)
async def load(server: ServerDep) -> dict[str, Any]:
    """How many trials hold a place (running, paused, starting), the limit and where it came
    from (``measured`` at start-up or ``--max-trials``), the worker processes, and the level
    the experimenter console shows: ``high`` from ``warn_at`` (``warn_share`` of the limit)
    on, ``full`` at the limit."""
    return server.trials.load()
