"""How many trials one server may run at once: the admission rule and its measurement.

The limit comes from ``--max-trials`` (``HRN_MAX_TRIALS``) or, without it, from a start-up
self-measurement (:func:`measure`, off the event loop, before the server serves): the
seconds of CPU one tick of the shipped ``paper-delay`` scenario takes, and one frame's
encoding for each role. From them, per trial and per second of wall time:

- ``step = tick / dt``: what stepping it costs its worker (core-seconds per second);
- ``fanout = rate * (frame + CLIENTS * SEND_COST)``: what its frames cost the API process
  (one encoding per role per frame, one websocket send per client per frame).

With ``workers >= 1`` worker processes on ``cores`` cores, the limit is the largest K with

- ``K * fanout <= BUDGET`` (the API process is one interpreter: one core at most),
- ``K * step <= BUDGET * min(workers, cores)`` (each worker steps on one core),
- ``K * (fanout + step) <= BUDGET * cores`` (the whole machine);

with ``workers == 0`` (every trial steps in the API process, under one GIL, where the
runner threads must get the GIL within a fraction of a tick) ``K * (fanout + step) <=
INPROCESS_BUDGET``. Never below 1. docs/server.md ("Capacity") has the numbers.

A trial occupies a place while it is ``running`` or ``paused`` (a paused one may resume,
and resuming is never refused) or connecting to its robots (it is about to run). Starting
one more than the limit is refused with :class:`AtCapacity` (503) naming the number
running, the limit and where it came from; nothing running is touched.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from server.errors import Unavailable

#: Share of each core the trials may use; the rest is headroom (the recorder's writes, the
#: REST calls, other loads on the machine, the variance of a tick).
BUDGET = 0.6
#: The share of the one core (and GIL) in-process trials may use (``--workers 0``): lower,
#: since a runner thread waits for the GIL behind every socket write of the fan-out.
INPROCESS_BUDGET = 0.3
#: Websocket clients each trial is planned for: one participant and five observers.
CLIENTS = 6
#: CPU seconds of the API process per websocket message sent (the ASGI, websocket and
#: socket layers): not measured at start-up (a send needs a client), but calibrated with
#: benchmarks/bench_capacity.py, whose API process spent this per message at 20 trials
#: (docs/server.md, "Capacity").
SEND_COST = 80e-6
#: The console warns once this share of the limit is in use (``Capacity.warn_at``).
WARN_SHARE = 0.8
#: The shipped scenario the start-up measurement steps and encodes.
PROBE = Path(__file__).resolve().parents[1] / "scenarios" / "paper-delay.toml"
#: Ticks stepped (after ``PROBE_WARMUP``) in each of ``PROBE_ROUNDS`` timed rounds; frames
#: encoded likewise. The median round counts.
PROBE_TICKS = 40
PROBE_WARMUP = 20
PROBE_ROUNDS = 5

Source = Literal["measured", "--max-trials"]
Level = Literal["ok", "high", "full"]


@dataclass(frozen=True)
class Costs:
    """What one trial costs, measured (seconds of CPU unless said).

    tick : one simulation tick
    dt : the tick's period (trial seconds)
    frame : one frame encoded for each role (participant + observer)
    rate : frames a second (the display rate)
    """

    tick: float
    dt: float
    frame: float
    rate: float

    @property
    def step(self) -> float:
        """Core-seconds a second that stepping one trial takes."""
        return self.tick / self.dt

    @property
    def fanout(self) -> float:
        """Core-seconds a second of the API process that one trial's frames take."""
        return self.rate * (self.frame + CLIENTS * SEND_COST)

    def as_dict(self) -> dict[str, float]:
        return {
            "tick": self.tick,
            "dt": self.dt,
            "frame": self.frame,
            "rate": self.rate,
            "step": self.step,
            "fanout": self.fanout,
        }


def limit_for(costs: Costs, workers: int, cores: int) -> int:
    """The largest number of trials that fits (see the module docstring), at least 1."""
    if costs.step <= 0 or costs.fanout <= 0:
        raise ValueError(f"costs {costs}: expected a tick and a frame that take time")
    if workers <= 0:
        fits = INPROCESS_BUDGET / (costs.fanout + costs.step)
    else:
        cores = max(1, cores)
        fits = min(
            BUDGET / costs.fanout,
            BUDGET * min(workers, cores) / costs.step,
            BUDGET * cores / (costs.fanout + costs.step),
        )
    # 0.6 / 0.03 is 19.999999999999996 in floating point: that fits 20, not 19.
    return max(1, math.floor(fits + 1e-9))


def measure(probe: Path = PROBE, clock: Callable[[], float] = time.perf_counter) -> Costs:
    """Step ``probe`` and encode its frames now (about 0.1 s; call it off the event loop)."""
    import orjson

    from server.broadcast import Frames
    from server.runner import Latest
    from server.scenario import load
    from server.simulation import Simulation

    scenario = load(probe)
    sim = Simulation(scenario, live=True)
    try:
        row = sim.layout.empty(1)[0]
        for _ in range(PROBE_WARMUP):
            sim.step((0.01, 0.0), row)
        ticks = []
        for _ in range(PROBE_ROUNDS):
            t0 = clock()
            for _ in range(PROBE_TICKS):
                sim.step((0.01, 0.0), row)
            ticks.append((clock() - t0) / PROBE_TICKS)
        frames = Frames(scenario, sim.s0, sim.layout)
        latest = Latest(sim.k - 1, row, 0)
        numpy = orjson.OPT_SERIALIZE_NUMPY
        encodes = []
        for _ in range(PROBE_ROUNDS):
            t0 = clock()
            for _ in range(PROBE_TICKS):
                # As the broadcaster encodes them (Broadcaster._encoded).
                orjson.dumps(frames.participant(latest, 0.0), option=numpy).decode()
                orjson.dumps(frames.observer(latest, 0.0, None, 0), option=numpy).decode()
            encodes.append((clock() - t0) / PROBE_TICKS)
    finally:
        sim.plant.close()
    return Costs(_median(ticks), sim.dt, _median(encodes), scenario.display.rate)


def _median(values: list[float]) -> float:
    s = sorted(values)
    return s[len(s) // 2]


class AtCapacity(Unavailable):
    """The server is at capacity: starting one more trial would go over the limit (503,
    with ``running``, ``limit`` and ``source`` beside the detail)."""

    def __init__(self, trial: str, running: int, limit: int, source: Source) -> None:
        self.trial, self.running, self.limit, self.source = trial, running, limit, source
        where = (
            "--max-trials"
            if source == "--max-trials"
            else "measured at start-up; --max-trials sets it"
        )
        plural = "trial" if running == 1 else "trials"
        super().__init__(
            f"cannot start trial {trial}: the server is at capacity: {running} {plural} "
            f"running or paused, the limit is {limit} ({where}); stop one, or try again "
            "when one has ended"
        )

    def extra(self) -> dict[str, Any]:
        return {"running": self.running, "limit": self.limit, "source": self.source}


@dataclass(frozen=True)
class Capacity:
    """The limit of one server, where it came from, and what it was derived from."""

    limit: int
    source: Source
    workers: int
    """Worker processes (0: in-process)."""
    cores: int
    costs: Costs | None = None
    """The measurement (None when ``--max-trials`` gave the limit)."""

    def __post_init__(self) -> None:
        if self.limit < 1:
            raise ValueError(f"capacity limit {self.limit}: expected at least 1 trial")

    @classmethod
    def of(
        cls,
        max_trials: int | None,
        workers: int,
        cores: int,
        measured: Callable[[], Costs] = measure,
    ) -> Capacity:
        """``max_trials`` when given (nothing is measured), else measured now."""
        if max_trials is not None:
            return cls(max_trials, "--max-trials", workers, cores)
        costs = measured()
        return cls(limit_for(costs, workers, cores), "measured", workers, cores, costs)

    @property
    def warn_at(self) -> int:
        """The count from which the console warns: ``WARN_SHARE`` of the limit, at least 1."""
        return max(1, math.floor(WARN_SHARE * self.limit))

    def level(self, running: int) -> Level:
        """``full`` at the limit, ``high`` from ``warn_at``, else ``ok``."""
        if running >= self.limit:
            return "full"
        return "high" if running >= self.warn_at else "ok"

    def admit(self, trial: str, running: int) -> None:
        """Refuse (AtCapacity) to start ``trial`` while ``running`` others hold a place."""
        if running >= self.limit:
            raise AtCapacity(trial, running, self.limit, self.source)

    def view(self, running: int, counts: dict[str, int], clients: int) -> dict[str, Any]:
        """The load as ``GET /api/load`` shows it."""
        return {
            "running": running,
            "limit": self.limit,
            "source": self.source,
            "level": self.level(running),
            "warn_at": self.warn_at,
            "warn_share": WARN_SHARE,
            "workers": self.workers,
            "cores": self.cores,
            "states": counts,
            "clients": clients,
            "measured": None if self.costs is None else self.costs.as_dict(),
        }


def count(trials: Iterable[tuple[str, bool]]) -> dict[str, int]:
    """How many of ``(state, connecting)`` hold a place, by kind: ``running``, ``paused``
    (it may resume) and ``starting`` (connecting to its robots: about to run). The places
    held are the sum."""
    counts = {"running": 0, "paused": 0, "starting": 0}
    for state, connecting in trials:
        if state in ("running", "paused"):
            counts[state] += 1
        elif connecting:
            counts["starting"] += 1
    return counts
