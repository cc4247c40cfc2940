"""Delays of messages: T(sigma) of each delay model and each message's jitter J, as drawn
for a chunk of ticks of a link schedule (server/links.py).

In: a LinkSpec (per lane: the model, its parameters, the rows of steps and traces) and the
send times of a chunk. Out: T(sigma) + J per message and lane (s), for the schedule to turn
into arrival offsets. The equations are docs/model.md, "Link models": steps and traces are
a zero-order hold of their rows, the random walk a Gaussian walk folded into its bounds and
linear between knots, the jitter a normal truncated at JITTER_SPAN standard deviations.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from server.scenario import Scenario

if TYPE_CHECKING:  # the spec holds what these draw from; server.links imports this module
    from server.links import LinkSpec

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Jitter is truncated at +-JITTER_SPAN standard deviations (so every delay is bounded).
JITTER_SPAN = 4.0
#: Knots per block of the random walk's increments.
WALK_BLOCK = 256
#: Child streams of a schedule's seed (spawn key (part, chunk or block)) for the delays;
#: server/losses.py's take the next ones.
DELAY_PART, WALK_PART, WALK_TOTALS_PART, JITTER_PART = 0, 1, 2, 3


def stream(seed: np.random.SeedSequence, part: int, index: int) -> np.random.Generator:
    """The child stream (part, index) of a schedule's seed: spawn key (*seed's, part,
    index), so that each part of each chunk (or block) draws on its own."""
    child = np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, part, index))
    return np.random.Generator(np.random.PCG64(child))


def edge_tables(
    s: Scenario, edges: Sequence[tuple[int, int]], models: Sequence[str]
) -> list[FloatArray]:
    """Each edge's rows [t, T] (shape (R, 2)) for the steps and trace models; edges that
    share rows share one array (a trace for every edge is stored once)."""
    c = s.channel
    empty = np.zeros((0, 2))
    out = [empty] * len(edges)
    steps: Any = c.delay_steps or []
    per_edge_steps = bool(steps) and isinstance(steps[0], list)
    shared_steps = np.array(steps, dtype=np.float64).reshape(-1, 2) if not per_edge_steps else None
    trace: Any = c.trace if isinstance(c.trace, list) else []
    shared_trace: FloatArray | None = None
    traced: dict[int, list[tuple[float, float]]] = {}
    if trace and len(trace[0]) == 2:
        shared_trace = np.array(trace, dtype=np.float64).reshape(-1, 2)
    else:
        index = {(min(a, b), max(a, b)): e for e, (a, b) in enumerate(edges)}
        for row in trace:
            i, j = parse_edge(str(row[1]))
            traced.setdefault(index[(min(i, j), max(i, j))], []).append((row[0], row[2]))
    for e, model in enumerate(models):
        if model == "steps":
            out[e] = (
                shared_steps
                if shared_steps is not None
                else np.array(steps[e], dtype=np.float64).reshape(-1, 2)
            )
        elif model == "trace":
            out[e] = (
                shared_trace
                if shared_trace is not None
                else np.array(traced.get(e, []), dtype=np.float64).reshape(-1, 2)
            )
    return out


def parse_edge(name: str) -> tuple[int, int]:
    """``"2-5"`` -> (2, 5); ValueError if it is not two 1-based ids joined by '-'."""
    left, sep, right = name.strip().partition("-")
    if not sep or not left.strip().isdigit() or not right.strip().isdigit():
        raise ValueError(f"an edge is written 'i-j' with 1-based robot ids, got {name!r}")
    return int(left), int(right)


def truncated_normal(rng: np.random.Generator, shape: tuple[int, int]) -> FloatArray:
    """Standard normal draws truncated at +-JITTER_SPAN: the few outside are drawn again
    (about 6 in 100,000), from the same stream, so a chunk's draws are still its own."""
    z = rng.standard_normal(shape)
    redraw(rng, z, np.flatnonzero(np.abs(z) > JITTER_SPAN))
    return z


def redraw(rng: np.random.Generator, z: FloatArray, bad: IntArray) -> None:
    """The truncation of ``truncated_normal``: the draws of ``z`` (C-contiguous) at the
    flat indices ``bad`` (increasing: C order) drawn again from ``rng``, one number each in
    that order, and again for those still outside +-JITTER_SPAN, until none is."""
    flat = z.reshape(-1)
    while len(bad):
        flat[bad] = rng.standard_normal(len(bad))
        bad = bad[np.abs(flat[bad]) > JITTER_SPAN]


def affine_arrivals(
    rng: np.random.Generator,
    normal: bool,
    shape: tuple[int, int],
    scale: FloatArray,
    shift: FloatArray,
    dt: float,
    top: float,
    loop: Callable[..., Any],
    out: tuple[IntArray | None, FloatArray | None] = (None, None),
) -> tuple[IntArray, FloatArray]:
    """``arrivals_of`` the delays a * scale + shift in one pass, by ``loop``
    (server/chunkkernel.py's ``affine_arrivals``), ``a`` of ``shape`` (C, L) drawn by the
    loop from ``rng``: with ``normal``, ``rng.standard_normal(shape)`` truncated as by
    ``truncated_normal`` (the same draws: the loop names those outside the span, and their
    cells are done again here once they are drawn again), else ``rng.random(shape)``.
    ``scale`` (L,), ``shift`` (C, L) or (1, L) for every row. The same numbers as numpy's
    a * scale + shift and ``arrivals_of``. ``out``: (C, L) arrays to write the offsets and
    times into (each None: a new one)."""
    offsets = np.empty(shape, dtype=np.int64) if out[0] is None else out[0]
    within = np.empty(shape) if out[1] is None else out[1]
    span = JITTER_SPAN if normal else math.inf
    bad = loop(rng, normal, scale, shift, dt, top, span, offsets, within)
    if len(bad):
        redraw(rng, within, bad)
        lanes = shape[1]
        col = bad % lanes
        row = bad // lanes if len(shift) > 1 else np.zeros_like(bad)
        off, times = arrivals_of(
            (within.reshape(-1)[bad] * scale[col] + shift[row, col])[None, :], dt, top
        )
        offsets.reshape(-1)[bad] = off[0]
        within.reshape(-1)[bad] = times[0]
    return offsets, within


def table_groups(s: LinkSpec) -> list[tuple[FloatArray, float, IntArray]]:
    """The steps and trace lanes grouped by their rows (the same array) and nominal delay,
    so that a chunk looks each table up once: (rows, delay before the first row, lanes)."""
    groups: dict[tuple[int, float], list[int]] = {}
    rows_of: dict[tuple[int, float], FloatArray] = {}
    for lane, (model, rows) in enumerate(zip(s.model, s.table, strict=True)):
        if model in ("steps", "trace"):
            key = (id(rows), float(s.delay[lane]))
            groups.setdefault(key, []).append(lane)
            rows_of[key] = rows
    return [(rows_of[k], k[1], np.array(v, dtype=np.int64)) for k, v in groups.items()]


class Walk:
    """The random-walk lanes' T(sigma) (docs/model.md): knots every delay_period, the knot
    values a Gaussian walk from ``delay`` folded into [delay_min, delay_max] (folding the
    free walk is a reflected walk), linear between knots.

    The free walk at knot j is delay + delay_walk * Z_j, Z a standard Gaussian walk. Its
    increments come in blocks of WALK_BLOCK knots; each block's sum is drawn first, from one
    stream for all blocks (so the walk's position at any block is a cumulative sum of
    cheap draws), and the increments inside a block are drawn from the block's own stream
    conditioned on that sum (a Gaussian bridge: eta - mean(eta) + sum / WALK_BLOCK).
    """

    def __init__(
        self,
        spec: LinkSpec,
        seed: np.random.SeedSequence,
        lerp: Callable[..., Any] | None = None,
    ) -> None:
        self.spec = spec
        self._lerp = lerp  # server/chunkkernel.py's walk_lerp, or None for numpy
        self._seed = seed
        lanes = [i for i, m in enumerate(spec.model) if m == "random-walk"]
        periods = sorted({float(spec.delay_period[i]) for i in lanes})
        self.groups = [
            (p, np.array([i for i in lanes if spec.delay_period[i] == p], dtype=np.int64))
            for p in periods
        ]
        totals_seed = np.random.SeedSequence(
            seed.entropy, spawn_key=(*seed.spawn_key, WALK_TOTALS_PART)
        )
        self._totals_rng = np.random.Generator(np.random.PCG64(totals_seed))
        # Z at the start of each block drawn so far, shape (blocks + 1, L).
        self._prefix = np.zeros((1, spec.lanes))
        self._blocks: dict[int, FloatArray] = {}

    def fill(self, delay: FloatArray, sigma: FloatArray) -> None:
        """Set the random-walk lanes of ``delay`` (shape (C, L), s) at send times sigma
        (shape (C,), s, increasing)."""
        s = self.spec
        for period, cols in self.groups:
            pos = sigma / period
            knot = np.floor(pos).astype(np.int64)
            frac = (pos - knot)[:, None]
            first = int(knot[0])
            knots = np.arange(first, int(knot[-1]) + 2, dtype=np.int64)
            z = self._z(knots)[:, cols]
            lo, hi = s.delay_min[cols], s.delay_max[cols]
            value = fold(s.delay[cols] + s.delay_walk[cols] * z, lo, hi)
            at = knot - first
            if self._lerp is not None:  # the same products and sums, in one pass
                # (C order: the fancy index above leaves it F, and the loop then does not
                # vectorize)
                self._lerp(np.ascontiguousarray(value), at, frac[:, 0], cols, delay)
            else:
                delay[:, cols] = (1.0 - frac) * value[at] + frac * value[at + 1]

    def _z(self, knots: IntArray) -> FloatArray:
        """Z at the knots (shape (M,)), shape (M, L)."""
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
        eta = stream(self._seed, WALK_PART, b).standard_normal((WALK_BLOCK, lanes))
        total = self._prefix[b + 1] - self._prefix[b]
        steps = eta - eta.mean(axis=0) + total / WALK_BLOCK
        z = np.vstack([self._prefix[b], self._prefix[b] + np.cumsum(steps, axis=0)])
        if len(self._blocks) >= 4:
            self._blocks.pop(min(self._blocks))
        self._blocks[b] = z
        return z


def fold(x: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """x folded into [lo, hi] by reflecting at both ends (lo where lo = hi)."""
    width = hi - lo
    safe = np.where(width > 0, width, 1.0)
    y = np.mod(x - lo, 2.0 * safe)
    folded = lo + np.where(y > safe, 2.0 * safe - y, y)
    return np.where(width > 0, folded, lo)


def arrivals_of(
    delay: FloatArray,
    dt: float,
    top: float,
    loop: Callable[..., Any] | None = None,
    offsets: IntArray | None = None,
) -> tuple[IntArray, FloatArray]:
    """A chunk's arrivals from its delays T + J (shape (C, L), s; the array is used up):
    the arrival offsets max(1, rint((T + J) / h)) ticks, and the arrival times within the
    arrival tick, ((T + J) / h - offset + 1/2) h clipped to [0, top]. By ``loop``
    (server/chunkkernel.py's ``arrival_offsets``, one pass, the same numbers; into
    ``offsets`` when given) or numpy."""
    if loop is not None:
        if offsets is None:
            offsets = np.empty(delay.shape, dtype=np.int64)
        loop(delay, dt, top, offsets)
        return offsets, delay
    np.divide(delay, dt, out=delay)
    rounded = np.rint(delay)
    np.maximum(rounded, 1.0, out=rounded)
    offsets = rounded.astype(np.int64)
    delay -= rounded
    delay += 0.5
    delay *= dt
    return offsets, np.clip(delay, 0.0, top, out=delay)


def select_lanes(mask: NDArray[np.bool_]) -> slice | IntArray:
    """The lanes where ``mask`` holds: all of them as a slice (a view, no copy), else their
    indices."""
    if bool(mask.all()):
        return slice(None)
    return np.flatnonzero(mask)
