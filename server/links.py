"""Link schedules: when each message sent over a link arrives, if it arrives at all.

A *lane* is one direction of one link: for the inter-robot channel, lane h is half-edge h
(the message half-edge h *receives*; edge h % E, docs/model.md "Robots, ids and the graph"),
so a channel has L = 2E lanes; the participant's display and command links have one each.
In: a validated scenario (:class:`LinkSpec` reads its ``[channel]`` or ``[display]`` link
keys), the tick period h and a seed. Out, per tick k (:meth:`Schedule.emit`): for the message
each lane sends at k, its arrival offset in ticks (>= 1, or LOST, or UNSENT) and its arrival
time within the arrival tick (s, for ordering). The equations are docs/model.md, "Link
models"; this module draws them.

Draws come in chunks of CHUNK ticks x L lanes, each chunk from its own child streams of the
seed (one for the delay model, one for the jitter, one for the losses), so that a chunk's
draws depend only on the seed and the chunk's index: what ``emit(k)`` gives depends on k
alone, not on when the schedule was built or how it was called. The two things that carry
over from chunk to chunk (the random walk's position, the loss chain's state) are built so
that any chunk can be reached without drawing the ones before it (see
``server.delays.Walk`` and ``server.losses.Losses``). The delay models' own draws (T and J)
are server/delays.py's, the losses server/losses.py's.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from server import arrivalkernel, delays
from server.delays import DELAY_PART, JITTER_PART, Walk, edge_tables, table_groups, truncated_normal
from server.delays import JITTER_SPAN as JITTER_SPAN
from server.delays import parse_edge as parse_edge
from server.losses import LOST as LOST
from server.losses import Losses
from server.scenario import Channel, DelayModel, Display, Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The arrival offset of a message not sent (``send_every``); it takes precedence over LOST.
UNSENT = 0
#: Most ticks per chunk of draws (fewer for many lanes: chunk_ticks).
CHUNK = 1024
#: Most numbers per chunk array (chunk_ticks): 1024 ticks up to 2048 lanes (n = 1000 on a
#: ring), fewer beyond, so that a chunk's arrays stay within a few tens of MB.
CHUNK_VALUES = 2**21
#: From this many numbers a chunk array on (2 MB), a schedule makes the arrays its second
#: chunk is written into when it is built, their pages written (``Schedule._prefaulted``):
#: fresh arrays of that size cost their page faults when first written, some 30 to 80 ms
#: at n = 1000, which a running trial would take as one overlong tick at its second chunk.
PREFAULT_VALUES = 2**18
#: The seed streams of the links (docs/model.md, "Seeds"): SeedSequence([sim.seed, id]).
STREAMS = {"channel": 110_001, "display": 110_002, "commands": 110_003}
Stream = Literal["channel", "display", "commands"]

# Child streams of a schedule's seed, spawn key (part, chunk): the delays' parts are
# server/delays.py's, 0 to 3, the losses' server/losses.py's, 4 and 5.


def seed(scenario: Scenario, stream: Stream) -> np.random.SeedSequence:
    """The seed of one link stream of a scenario: ``SeedSequence([sim.seed, STREAMS[stream]])``
    (the operator model's noise keeps its own, ``default_rng(sim.seed)``)."""
    return np.random.SeedSequence([scenario.sim.seed, STREAMS[stream]])


def active(channel: Channel) -> bool:
    """Whether the link layer runs on a channel: a delay model other than constant, jitter,
    loss, send_every > 1, scaling or tdpa on any edge. (``policy`` alone does not: with one
    message a tick, each on time, there is nothing for it to act on.)"""

    def listed(value: Any) -> list[Any]:
        return list(value) if isinstance(value, list) else [value]

    return (
        any(m != "constant" for m in listed(channel.delay_model))
        or any(j > 0 for j in listed(channel.jitter))
        or any(p > 0 for p in listed(channel.loss))
        or any(s > 1 for s in listed(channel.send_every))
        or any(listed(channel.scaling))
        or any(listed(channel.tdpa))
    )


def human_active(display: Display) -> bool:
    """Whether the participant's display or command link delays or loses anything."""
    return any(
        v > 0
        for v in (
            display.delay,
            display.jitter,
            display.loss,
            display.command_delay,
            display.command_jitter,
            display.command_loss,
        )
    )


@dataclass(frozen=True, eq=False)
class LinkSpec:
    """The parameters of L lanes; every array has shape (L,), times in s.

    ``table[l]`` holds lane l's rows [t, T] (shape (R, 2), t increasing) for the ``steps``
    and ``trace`` models, both a zero-order hold of their rows; it is empty for the others.
    ``delay_min``, ``delay_max`` and ``delay_walk`` are ``delay``, ``delay`` and 0 on lanes
    that do not use them.
    """

    dt: float
    model: tuple[DelayModel, ...]
    delay: FloatArray
    delay_min: FloatArray
    delay_max: FloatArray
    delay_walk: FloatArray
    delay_period: FloatArray
    table: tuple[FloatArray, ...]
    jitter: FloatArray
    loss: FloatArray
    loss_burst: FloatArray
    send_every: IntArray

    @property
    def lanes(self) -> int:
        """L, the number of lanes."""
        return len(self.model)

    @property
    def longest(self) -> FloatArray:
        """The largest delay T(sigma) each lane can draw before jitter (s), shape (L,)."""
        top = self.delay.copy()
        for lane, (model, rows) in enumerate(zip(self.model, self.table, strict=True)):
            if model in ("uniform", "random-walk"):
                top[lane] = self.delay_max[lane]
            elif model in ("steps", "trace") and len(rows):
                top[lane] = max(top[lane], float(rows[:, 1].max()))
        return top

    @property
    def max_ticks(self) -> int:
        """The largest arrival offset any message can get, in ticks (>= 1)."""
        if not self.lanes:
            return 1
        top = (self.longest + JITTER_SPAN * self.jitter) / self.dt
        return max(1, int(np.rint(top).max()))

    @classmethod
    def for_channel(cls, s: Scenario) -> LinkSpec:
        """The inter-robot channel: L = 2E, lane h = half-edge h (edge h % E)."""
        c = s.channel
        edges = s.edge_list()
        delay = s.per_edge(c.delay)
        lo = s.per_edge(c.delay_min) if c.delay_min is not None else delay
        hi = s.per_edge(c.delay_max) if c.delay_max is not None else delay
        models: list[DelayModel] = s.edge_values(c.delay_model)
        walk = (
            s.per_edge(c.delay_walk)
            if c.delay_walk is not None
            else [(b - a) / 4 for a, b in zip(lo, hi, strict=True)]
        )
        tables = edge_tables(s, edges, models)
        used = [m in ("uniform", "random-walk") for m in models]
        lo = [a if u else d for a, d, u in zip(lo, delay, used, strict=True)]
        hi = [b if u else d for b, d, u in zip(hi, delay, used, strict=True)]
        walk = [w if m == "random-walk" else 0.0 for w, m in zip(walk, models, strict=True)]

        def lanes(values: Sequence[float]) -> FloatArray:
            return np.array(list(values) * 2, dtype=np.float64)

        return cls(
            dt=s.sim.dt,
            model=tuple(models) * 2,
            delay=lanes(delay),
            delay_min=lanes(lo),
            delay_max=lanes(hi),
            delay_walk=lanes(walk),
            delay_period=lanes(s.per_edge(c.delay_period)),
            table=tuple(tables) * 2,
            jitter=lanes(s.per_edge(c.jitter)),
            loss=lanes(s.per_edge(c.loss)),
            loss_burst=lanes(s.per_edge(c.loss_burst)),
            send_every=np.array([int(v) for v in s.edge_values(c.send_every)] * 2, np.int64),
        )

    @classmethod
    def for_display(cls, s: Scenario) -> LinkSpec:
        """The frames the participant sees: one lane."""
        d = s.display
        return cls._human(s.sim.dt, d.delay, d.jitter, d.loss)

    @classmethod
    def for_commands(cls, s: Scenario) -> LinkSpec:
        """The participant's commands on their way to the robots: one lane."""
        d = s.display
        return cls._human(s.sim.dt, d.command_delay, d.command_jitter, d.command_loss)

    @classmethod
    def _human(cls, dt: float, delay: float, jitter: float, loss: float) -> LinkSpec:
        one = np.array([delay], dtype=np.float64)
        return cls(
            dt=dt,
            model=("constant",),
            delay=one,
            delay_min=one.copy(),
            delay_max=one.copy(),
            delay_walk=np.zeros(1),
            delay_period=np.ones(1),
            table=(np.zeros((0, 2)),),
            jitter=np.array([jitter], dtype=np.float64),
            loss=np.array([loss], dtype=np.float64),
            loss_burst=np.ones(1),
            send_every=np.ones(1, dtype=np.int64),
        )


def chunk_ticks(lanes: int) -> int:
    """Ticks per chunk of draws for L lanes: CHUNK, or fewer for very many lanes, so that a
    chunk's arrays hold at most CHUNK_VALUES numbers each (a power of two >= 16)."""
    fit = max(1, CHUNK_VALUES // max(1, lanes))
    return int(min(CHUNK, max(16, 2 ** (fit.bit_length() - 1))))


class Schedule:
    """When each lane's message sent at tick k arrives; seeded, reproducible.

    Parameters
    ----------
    spec : LinkSpec
        The lanes.
    dt : float
        Tick period h (s); must be the spec's.
    seed : SeedSequence
        The stream (:func:`seed`); the same seed gives the same schedule.
    start : int
        The first tick that will be asked for (a live change builds a schedule from the
        current tick; what it gives for tick k is what a schedule from 0 gives).
    """

    def __init__(
        self, spec: LinkSpec, dt: float, seed: np.random.SeedSequence, start: int = 0
    ) -> None:
        if dt != spec.dt:
            raise ValueError(f"dt: expected the spec's tick period {spec.dt}, got {dt}")
        if start < 0:
            raise ValueError(f"start: expected a tick >= 0, got {start}")
        self.spec = spec
        self.dt = float(dt)
        self.chunk = chunk_ticks(spec.lanes)
        # the chunk's arithmetic: the environment's kernel (the same numbers either way)
        self.kernel = arrivalkernel.resolve(lanes=spec.lanes)
        self._offsets_loop = arrivalkernel.loop("arrival_offsets", self.kernel)
        self._affine_loop = arrivalkernel.loop("affine_arrivals", self.kernel)
        self._seed = seed
        s = spec
        uniform = np.array([m == "uniform" for m in s.model], dtype=bool)
        self._uniform_any = bool(uniform.any())
        self._uniform = delays.select_lanes(uniform)
        self._every_uniform = self._uniform_any and isinstance(self._uniform, slice)
        self._tables = table_groups(s)
        self._walk = Walk(spec, seed, arrivalkernel.loop("walk_lerp", self.kernel))
        self._jitter = bool((s.jitter > 0).any())
        # whether some lane keeps its nominal delay (the others' are all drawn or looked up)
        self._nominal = "constant" in s.model
        self._static = not (self._uniform_any or self._tables or self._walk.groups or self._jitter)
        self._top = math.nextafter(self.dt, 0.0)  # within-tick times stay below h
        base = s.delay / self.dt
        offsets = np.maximum(1.0, np.rint(base))
        self._base_offsets = offsets.astype(np.int64)
        self._base_within = np.clip((base - offsets + 0.5) * self.dt, 0.0, self._top)
        # Lanes grouped by send_every > 1: (every, lanes), to mark whole rows unsent.
        self._sending = [
            (int(e), delays.select_lanes(s.send_every == e))
            for e in np.unique(s.send_every)
            if e > 1
        ]
        self._losses = Losses(spec, seed, self.chunk, arrivalkernel.loop("loss_chain", self.kernel))
        self._index = -1
        self._offsets: IntArray = np.zeros((0, spec.lanes), dtype=np.int64)
        self._within: FloatArray = np.zeros((0, spec.lanes))
        #: the chunk before's arrays, to be written again (``_spare``)
        self._older: tuple[Any, Any] = (None, None)
        self._load(start // self.chunk)
        if self.chunk * spec.lanes >= PREFAULT_VALUES:
            self._older = self._prefaulted()

    def emit(self, k: int) -> tuple[IntArray, FloatArray]:
        """For the messages sent at tick k: arrival offsets in ticks, shape (L,), int64: >= 1,
        or LOST, or UNSENT; and each message's arrival time within its arrival tick, shape
        (L,), in [0, h) s (of two messages arriving in the same tick, the later arrived
        last). Read-only views; called once a tick with k increasing, but any k >= 0 gives
        the same answer whenever it is asked."""
        if k < 0:
            raise ValueError(f"k: expected a tick >= 0, got {k}")
        c = k // self.chunk
        if c != self._index:
            self._load(c)
        i = k - c * self.chunk
        return self._offsets[i], self._within[i]

    def block(self, k0: int, count: int) -> tuple[IntArray, FloatArray]:
        """``emit`` of ticks k0 .. k0 + count - 1 at once: arrival offsets and times, shape
        (count, L) each (read-only views of the chunk when it holds them all, else new
        arrays)."""
        if k0 < 0 or count < 1:
            raise ValueError(f"k0, count: expected a tick >= 0 and >= 1 ticks, got {k0}, {count}")
        c, at = divmod(k0, self.chunk)
        if at + count <= self.chunk:  # one chunk: its rows, not a copy
            if c != self._index:
                self._load(c)
            return self._offsets[at : at + count], self._within[at : at + count]
        off = np.empty((count, self.spec.lanes), dtype=np.int64)
        within = np.empty((count, self.spec.lanes))
        i = 0
        while i < count:
            c = (k0 + i) // self.chunk
            if c != self._index:
                self._load(c)
            at = k0 + i - c * self.chunk
            n = min(count - i, self.chunk - at)
            off[i : i + n] = self._offsets[at : at + n]
            within[i : i + n] = self._within[at : at + n]
            i += n
        return off, within

    # -- one chunk -------------------------------------------------------------------------

    def _rng(self, part: int, index: int) -> np.random.Generator:
        return delays.stream(self._seed, part, index)

    def _ticks(self, c: int) -> IntArray:
        """The ticks of chunk c, shape (C, 1)."""
        k0 = c * self.chunk
        return np.arange(k0, k0 + self.chunk, dtype=np.int64)[:, None]

    def _prefaulted(self) -> tuple[IntArray, FloatArray | None]:
        """Arrays for the next chunk (``_spare``'s), every page written now: the offsets,
        and the times within the tick unless they are a broadcast row (static). Where the
        chunk's path makes arrays of its own (numpy's), these are dropped unused."""
        shape = (self.chunk, self.spec.lanes)
        offsets = np.full(shape, 0, dtype=np.int64)
        return offsets, None if self._static else np.full(shape, 0.0)

    def _spare(self, a: Any, held_elsewhere: bool) -> Any:
        """``a``, an array of the chunk before the last, writable again to hold the next
        chunk's, unless something else holds it (``held_elsewhere``: a view of its rows holds
        it as its base, so while one lives it is not written), else None. A receiver holds
        its block's rows of the last chunk while the next loads, seldom older ones. New
        pages of a chunk's arrays (32 MB at n = 1000) cost their faults, at times tens of ms;
        these cost twice the chunk arrays' memory."""
        if held_elsewhere or a is None or a.base is not None:
            return None
        if a.shape != (self.chunk, self.spec.lanes):
            return None
        a.flags.writeable = True
        return a

    def _load(self, c: int) -> None:
        shape = (self.chunk, self.spec.lanes)
        within: FloatArray
        older, self._older = self._older, (None, None)
        # counted here, alone (a call's arguments, a wrapper's, would count too): 2
        # references are ``older``'s and getrefcount's argument, more a view's or a caller's
        held = sys.getrefcount(older[0]) > 2, sys.getrefcount(older[1]) > 2
        spare = self._spare(older[0], held[0]), self._spare(older[1], held[1])
        if self._static:
            offsets = spare[0] if spare[0] is not None else np.empty(shape, dtype=np.int64)
            offsets[...] = self._base_offsets
            within = np.broadcast_to(self._base_within, shape)
        else:
            offsets, within = self._arrivals(c, *spare)
        if self._losses.lossy:
            self._losses.mark(c, offsets)
        ks = self._ticks(c)[:, 0]
        for every, lanes in self._sending:  # unsent comes last: it takes precedence
            rows = np.flatnonzero(ks % every != 0)
            if isinstance(lanes, slice):
                offsets[rows] = UNSENT
            else:
                offsets[np.ix_(rows, lanes)] = UNSENT
        offsets.flags.writeable = False
        if within.flags.writeable:
            within.flags.writeable = False
        self._older = (self._offsets, self._within)
        self._index, self._offsets, self._within = c, offsets, within

    def _arrivals(
        self, c: int, offsets: IntArray | None = None, within: FloatArray | None = None
    ) -> tuple[IntArray, FloatArray]:
        """Chunk c's arrival offsets and times within the tick (server/delays.py,
        ``arrivals_of``) of T(sigma) + J, shape (C, L) each: new arrays, or ``offsets`` and
        ``within`` written again where the compiled loops write them."""
        s, shape = self.spec, (self.chunk, self.spec.lanes)
        fused, dt, top = self._affine_loop, self.dt, self._top
        if fused is not None and self._every_uniform and not self._jitter:
            # lo + (hi - lo) u, as numpy's in place below, and its arrivals in one pass, u
            # drawn by the loop (the same Generator's draws, in the same order)
            return delays.affine_arrivals(
                self._rng(DELAY_PART, c),
                False,
                shape,
                s.delay_max - s.delay_min,
                s.delay_min[None, :],
                dt,
                top,
                fused,
                (offsets, within),
            )
        if not self._jitter:  # the delays become the times within the tick, in place
            delay = self._delay_model(c, within)
            assert delay is not None  # else the schedule is static
            return delays.arrivals_of(delay, dt, top, self._offsets_loop, offsets)
        # (with the jitter the delays are the loop's shift, read again after it: new ones)
        delay = self._delay_model(c)
        rng = self._rng(JITTER_PART, c)
        if fused is not None:  # T + jitter z (drawn by the loop), truncated, into arrivals
            shift = s.delay[None, :] if delay is None else delay
            return delays.affine_arrivals(
                rng, True, shape, s.jitter, shift, dt, top, fused, (offsets, within)
            )
        z = truncated_normal(rng, shape)
        z *= s.jitter
        if delay is None:  # constant delays plus the jitter: T + J summed in z
            z += s.delay
            return delays.arrivals_of(z, dt, top)
        delay += z
        return delays.arrivals_of(delay, dt, top)

    def _delay_model(self, c: int, out: FloatArray | None = None) -> FloatArray | None:
        """T(sigma) of every message of chunk c (s), shape (C, L), a new array (or ``out``
        written again, where not drawn into one); None if every lane's is its nominal
        delay."""
        s, shape = self.spec, (self.chunk, self.spec.lanes)
        sigma = self._ticks(c)[:, 0].astype(np.float64) * self.dt
        cols = self._uniform
        # Fresh chunk-sized arrays cost their pages (tens of MB at n = 1000): the draws are
        # turned into delays in place where every lane's delay is theirs alone.
        delay: FloatArray | None = None
        if self._uniform_any:
            u = self._rng(DELAY_PART, c).random(shape)
            lo, hi = s.delay_min[cols], s.delay_max[cols]
            if self._every_uniform:  # lo + (hi - lo) u, in place (the same products and sums)
                np.multiply(u, hi - lo, out=u)
                delay = np.add(u, lo, out=u)
            else:
                delay = np.empty(shape) if out is None else out
                if self._nominal:
                    delay[...] = s.delay
                delay[:, cols] = lo + (hi - lo) * u[:, cols]
        elif not (self._tables or self._walk.groups):
            return None
        if delay is None:
            delay = np.empty(shape) if out is None else out
            if self._nominal:  # else each lane's is written below
                delay[...] = s.delay
        for rows, nominal, lanes in self._tables:
            at = np.searchsorted(rows[:, 0], sigma, side="right") - 1
            col = np.where(at >= 0, rows[np.maximum(at, 0), 1], nominal)
            # every lane's the same rows: a broadcast, not a scatter of C x L cells
            delay[:, slice(None) if len(lanes) == s.lanes else lanes] = col[:, None]
        self._walk.fill(delay, sigma)
        return delay
