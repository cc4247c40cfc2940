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
that any chunk can be reached without drawing the ones before it (see ``_Walk`` and
``_loss_into``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from server.scenario import Channel, DelayModel, Display, Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Jitter is truncated at +-JITTER_SPAN standard deviations (so every delay is bounded).
JITTER_SPAN = 4.0
#: The arrival offset of a lost message.
LOST = -1
#: The arrival offset of a message not sent (``send_every``); it takes precedence over LOST.
UNSENT = 0
#: Ticks per chunk of draws.
CHUNK = 1024
#: Knots per block of the random walk's increments.
WALK_BLOCK = 256
#: The seed streams of the links (docs/model.md, "Seeds"): SeedSequence([sim.seed, id]).
STREAMS = {"channel": 110_001, "display": 110_002, "commands": 110_003}
Stream = Literal["channel", "display", "commands"]

# Child streams of a schedule's seed: spawn key (part, chunk or block).
_DELAY, _WALK, _WALK_TOTALS, _JITTER, _LOSS, _LOSS_START = range(6)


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
        tables = _tables(s, edges, models)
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


def _tables(
    s: Scenario, edges: Sequence[tuple[int, int]], models: Sequence[str]
) -> list[FloatArray]:
    """Each edge's rows [t, T] (shape (R, 2)) for the steps and trace models."""
    c = s.channel
    out = [np.zeros((0, 2)) for _ in edges]
    steps = c.delay_steps or []
    per_edge_steps = bool(steps) and isinstance(steps[0], list)
    index = {(min(a, b), max(a, b)): e for e, (a, b) in enumerate(edges)}
    traced: list[list[tuple[float, float]]] = [[] for _ in edges]
    if isinstance(c.trace, list):
        for row in c.trace:
            if len(row) == 2:
                for each in traced:
                    each.append((float(row[0]), float(row[1])))
            else:
                i, j = parse_edge(str(row[1]))
                traced[index[(min(i, j), max(i, j))]].append((float(row[0]), float(row[2])))
    for e, model in enumerate(models):
        if model == "steps":
            rows: Any = steps[e] if per_edge_steps else steps
            out[e] = np.array(rows, dtype=np.float64).reshape(-1, 2)
        elif model == "trace":
            out[e] = np.array(traced[e], dtype=np.float64).reshape(-1, 2)
    return out


def parse_edge(name: str) -> tuple[int, int]:
    """``"2-5"`` -> (2, 5); ValueError if it is not two 1-based ids joined by '-'."""
    left, sep, right = name.strip().partition("-")
    if not sep or not left.strip().isdigit() or not right.strip().isdigit():
        raise ValueError(f"an edge is written 'i-j' with 1-based robot ids, got {name!r}")
    return int(left), int(right)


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
        self._seed = seed
        self._walk = _Walk(spec, seed)
        self._chunk = -1
        self._offsets: IntArray = np.zeros((0, spec.lanes), dtype=np.int64)
        self._within: FloatArray = np.zeros((0, spec.lanes))
        self._loss_end: BoolArray | None = None
        s = spec
        # The loss chain (docs/model.md): P(good->bad) = a, P(bad->good) = b; Bernoulli
        # lanes are the chain with a + b = 1. Each step either draws the state afresh, with
        # P(bad) = rho, or keeps it (lam >= 0) or flips it (lam < 0).
        burst = s.loss_burst > 1
        b = np.where(burst, 1.0 / s.loss_burst, 1.0 - s.loss)
        a = np.where(burst, s.loss / ((1.0 - s.loss) * s.loss_burst), s.loss)
        lam = 1.0 - a - b
        self._refresh = 1.0 - np.abs(lam)
        self._flip = lam < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            self._rho = np.where(lam >= 0, a / (a + b), (1.0 - b) / (1.0 + lam))
        self._stationary = np.where(a + b > 0, a / np.where(a + b > 0, a + b, 1.0), 0.0)
        self._lossy = bool((s.loss > 0).any())
        self._uniform = np.array([m == "uniform" for m in s.model])
        self._tables = _table_groups(s)
        self._load(start // CHUNK)

    def emit(self, k: int) -> tuple[IntArray, FloatArray]:
        """For the messages sent at tick k: arrival offsets in ticks, shape (L,), int64: >= 1,
        or LOST, or UNSENT; and each message's arrival time within its arrival tick, shape
        (L,), in [0, h) s (of two messages arriving in the same tick, the later arrived
        last). Read-only views; called once a tick with k increasing, but any k >= 0 gives
        the same answer whenever it is asked."""
        if k < 0:
            raise ValueError(f"k: expected a tick >= 0, got {k}")
        c = k // CHUNK
        if c != self._chunk:
            self._load(c)
        i = k - c * CHUNK
        return self._offsets[i], self._within[i]

    # -- one chunk -------------------------------------------------------------------------

    def _rng(self, part: int, index: int) -> np.random.Generator:
        s = self._seed
        child = np.random.SeedSequence(s.entropy, spawn_key=(*s.spawn_key, part, index))
        return np.random.Generator(np.random.PCG64(child))

    def _load(self, c: int) -> None:
        s, lanes = self.spec, self.spec.lanes
        k0 = c * CHUNK
        ks = np.arange(k0, k0 + CHUNK, dtype=np.int64)
        sigma = ks.astype(np.float64) * self.dt
        delay = np.broadcast_to(s.delay, (CHUNK, lanes)).copy()
        if self._uniform.any():
            u = self._rng(_DELAY, c).random((CHUNK, lanes))
            lo, hi = s.delay_min, s.delay_max
            delay[:, self._uniform] = (lo + (hi - lo) * u)[:, self._uniform]
        for rows, nominal, cols in self._tables:
            at = np.searchsorted(rows[:, 0], sigma, side="right") - 1
            col = np.where(at >= 0, rows[np.maximum(at, 0), 1], nominal)
            delay[:, cols] = col[:, None]
        self._walk.fill(delay, sigma)
        if (s.jitter > 0).any():
            delay += _truncated_normal(self._rng(_JITTER, c), (CHUNK, lanes)) * s.jitter
        ticks = delay / self.dt
        offsets = np.maximum(1, np.rint(ticks)).astype(np.int64)
        within = np.clip((ticks - offsets + 0.5) * self.dt, 0.0, math.nextafter(self.dt, 0.0))
        sent = ks[:, None] % s.send_every == 0
        if self._lossy:
            carry = self._loss_end if c == self._chunk + 1 else None
            if carry is None:
                carry = self._loss_into(c)
            lost = self._loss_chunk(c, carry)
            self._loss_end = lost[-1].copy()
            offsets[lost & sent] = LOST
        offsets[~sent] = UNSENT
        offsets.flags.writeable = False
        within.flags.writeable = False
        self._chunk, self._offsets, self._within = c, offsets, within

    # -- the loss chain --------------------------------------------------------------------

    def _loss_draws(self, c: int) -> tuple[BoolArray, BoolArray, IntArray]:
        """Chunk c's steps of the chain: where it draws afresh (only on sent ticks: the
        chain steps once a message), the fresh states (True = bad), and each tick's
        message count floor(k / send_every), all shape (CHUNK, L)."""
        lanes = self.spec.lanes
        rng = self._rng(_LOSS, c)
        u = rng.random((CHUNK, lanes))
        v = rng.random((CHUNK, lanes))
        ks = np.arange(c * CHUNK, (c + 1) * CHUNK, dtype=np.int64)[:, None]
        every = self.spec.send_every
        refresh = (u < self._refresh) & (ks % every == 0)
        return refresh, v < self._rho, ks // every

    def _loss_chunk(self, c: int, carry: BoolArray) -> BoolArray:
        """The chain's state at each tick of chunk c (True = bad), shape (CHUNK, L), given
        its state at the tick before the chunk."""
        refresh, fresh, count = self._loss_draws(c)
        rows = np.arange(CHUNK)[:, None]
        last = np.maximum.accumulate(np.where(refresh, rows, -1), axis=0)
        cols = np.arange(self.spec.lanes)
        base = np.where(last >= 0, fresh[np.maximum(last, 0), cols], carry)
        before = (c * CHUNK - 1) // self.spec.send_every
        steps = count - np.where(last >= 0, count[np.maximum(last, 0), cols], before)
        state: BoolArray = base ^ (self._flip & (steps % 2 == 1))
        return state

    def _loss_into(self, c: int) -> BoolArray:
        """The chain's state at tick c * CHUNK - 1 without the chunks before it: each lane's
        state is set by its last fresh draw, found by looking back chunk by chunk (almost
        always in chunk c - 1), and the flips since; before tick 0, a stationary draw."""
        lanes = self.spec.lanes
        every = self.spec.send_every
        end = c * CHUNK - 1
        start = self._rng(_LOSS_START, 0).random(lanes) < self._stationary
        state: BoolArray = start ^ (self._flip & ((end // every + 1) % 2 == 1))
        open_ = np.ones(lanes, dtype=bool)
        for b in range(c - 1, -1, -1):
            k0 = b * CHUNK
            # Lanes that send nothing in chunk b cannot be settled by it.
            sends = (k0 + CHUNK - 1) // every - (k0 - 1) // every > 0
            if not (open_ & sends).any():
                continue
            refresh, fresh, count = self._loss_draws(b)
            hit = refresh.any(axis=0) & open_
            if hit.any():
                last = CHUNK - 1 - np.argmax(refresh[::-1], axis=0)
                cols = np.arange(lanes)
                flips = (end // every - count[last, cols]) % 2 == 1
                state = np.where(hit, fresh[last, cols] ^ (self._flip & flips), state)
                open_ &= ~hit
            if not open_.any():
                break
        return state


def _truncated_normal(rng: np.random.Generator, shape: tuple[int, int]) -> FloatArray:
    """Standard normal draws truncated at +-JITTER_SPAN: the few outside are drawn again
    (about 6 in 100,000), from the same stream, so a chunk's draws are still its own."""
    z = rng.standard_normal(shape)
    out = np.abs(z) > JITTER_SPAN
    while out.any():
        z[out] = rng.standard_normal(int(out.sum()))
        out = np.abs(z) > JITTER_SPAN
    return z


def _table_groups(s: LinkSpec) -> list[tuple[FloatArray, float, IntArray]]:
    """The steps and trace lanes grouped by identical rows and nominal delay, so that a
    chunk looks each table up once: (rows, delay before the first row, lanes)."""
    groups: dict[tuple[bytes, float], list[int]] = {}
    rows_of: dict[tuple[bytes, float], FloatArray] = {}
    for lane, (model, rows) in enumerate(zip(s.model, s.table, strict=True)):
        if model in ("steps", "trace"):
            key = (rows.tobytes(), float(s.delay[lane]))
            groups.setdefault(key, []).append(lane)
            rows_of[key] = rows
    return [(rows_of[k], k[1], np.array(v, dtype=np.int64)) for k, v in groups.items()]


class _Walk:
    """The random-walk lanes' T(sigma) (docs/model.md): knots every delay_period, the knot
    values a Gaussian walk from ``delay`` folded into [delay_min, delay_max] (folding the
    free walk is a reflected walk), linear between knots.

    The free walk at knot j is delay + delay_walk * Z_j, Z a standard Gaussian walk. Its
    increments come in blocks of WALK_BLOCK knots; each block's sum is drawn first, from one
    stream for all blocks (so the walk's position at any block is a cumulative sum of
    cheap draws), and the increments inside a block are drawn from the block's own stream
    conditioned on that sum (a Gaussian bridge: eta - mean(eta) + sum / WALK_BLOCK).
    """

    def __init__(self, spec: LinkSpec, seed: np.random.SeedSequence) -> None:
        self.spec = spec
        self._seed = seed
        lanes = [i for i, m in enumerate(spec.model) if m == "random-walk"]
        periods = sorted({float(spec.delay_period[i]) for i in lanes})
        self._groups = [
            (p, np.array([i for i in lanes if spec.delay_period[i] == p], dtype=np.int64))
            for p in periods
        ]
        totals_seed = np.random.SeedSequence(
            seed.entropy, spawn_key=(*seed.spawn_key, _WALK_TOTALS)
        )
        self._totals_rng = np.random.Generator(np.random.PCG64(totals_seed))
        # Z at the start of each block drawn so far, shape (blocks + 1, L).
        self._prefix = np.zeros((1, spec.lanes))
        self._blocks: dict[int, FloatArray] = {}

    def fill(self, delay: FloatArray, sigma: FloatArray) -> None:
        """Set the random-walk lanes of ``delay`` (shape (C, L), s) at send times sigma
        (shape (C,), s)."""
        s = self.spec
        for period, cols in self._groups:
            pos = sigma / period
            knot = np.floor(pos).astype(np.int64)
            frac = (pos - knot)[:, None]
            z0 = self._z(knot)[:, cols]
            z1 = self._z(knot + 1)[:, cols]
            lo, hi = s.delay_min[cols], s.delay_max[cols]
            base, step = s.delay[cols], s.delay_walk[cols]
            t0 = _fold(base + step * z0, lo, hi)
            t1 = _fold(base + step * z1, lo, hi)
            delay[:, cols] = (1.0 - frac) * t0 + frac * t1

    def _z(self, knots: IntArray) -> FloatArray:
        """Z at the knots (shape (C,)), shape (C, L)."""
        out = np.empty((len(knots), self.spec.lanes))
        block = knots // WALK_BLOCK
        for b in np.unique(block):
            at = block == b
            out[at] = self._block(int(b))[knots[at] - b * WALK_BLOCK]
        return out

    def _block(self, b: int) -> FloatArray:
        """Z at the knots b * WALK_BLOCK ... (b + 1) * WALK_BLOCK, shape (WALK_BLOCK + 1, L)."""
        if b in self._blocks:
            return self._blocks[b]
        lanes = self.spec.lanes
        if len(self._prefix) <= b + 1:
            # Drawn and summed 64 blocks at a time, in order, from one stream: row r is the
            # same number however far the schedule has gone or how it got there.
            parts, last = [self._prefix], self._prefix[-1]
            while sum(len(p) for p in parts) <= b + 1:
                sums = self._totals_rng.standard_normal((64, lanes)) * math.sqrt(WALK_BLOCK)
                parts.append(last + np.cumsum(sums, axis=0))
                last = parts[-1][-1]
            self._prefix = np.vstack(parts)
        s = self._seed
        child = np.random.SeedSequence(s.entropy, spawn_key=(*s.spawn_key, _WALK, b))
        eta = np.random.Generator(np.random.PCG64(child)).standard_normal((WALK_BLOCK, lanes))
        total = self._prefix[b + 1] - self._prefix[b]
        steps = eta - eta.mean(axis=0) + total / WALK_BLOCK
        z = np.vstack([self._prefix[b], self._prefix[b] + np.cumsum(steps, axis=0)])
        if len(self._blocks) >= 4:
            self._blocks.pop(min(self._blocks))
        self._blocks[b] = z
        return z


def _fold(x: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """x folded into [lo, hi] by reflecting at both ends (lo where lo = hi)."""
    width = hi - lo
    safe = np.where(width > 0, width, 1.0)
    y = np.mod(x - lo, 2.0 * safe)
    folded = lo + np.where(y > safe, 2.0 * safe - y, y)
    return np.where(width > 0, folded, lo)
