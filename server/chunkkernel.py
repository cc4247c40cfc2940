"""Compiled loops for a link schedule's chunk (optional: the ``numba`` extra), which
server/arrivalkernel.py loads with the receiver's (``loops``, ``loop``): the arrival offsets
and times within the tick of a chunk's delays, the jitter and uniform draws turned into
arrivals in one pass, the random walk's interpolation and the loss chain, each one pass over
the chunk's (C ticks x L lanes) cells instead of some numpy passes (docs/links.md, "Speed").

numpy's code in server/delays.py and server/losses.py is the reference, and these loops give
**the same bits**: the same Generator draws in the same order (numba's port of numpy's
algorithms on the same bit generator, checked by ``draws_agree`` when the loops load), the
same operations in the same order (no fast-math). tests/test_chunkkernel.py compares both.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def draw_rows(rng: Any, normal: bool, out: Any) -> None:
    """``out`` (C, L) drawn row by row from ``rng`` as the DRAWING loops draw: standard
    normal when ``normal``, else uniform on [0, 1)."""
    for i in range(out.shape[0]):
        out[i] = rng.standard_normal(out.shape[1]) if normal else rng.random(out.shape[1])


def draws_agree(draw: Callable[..., Any], seed: int = 2026, rows: int = 100) -> bool:
    """Whether ``draw`` (``draw_rows``, compiled) gives numpy's own numbers: (rows, 2000)
    normals (some 50 through the ziggurat's tail at 100 rows), then as many uniforms, from
    one Generator against another of the same seed, and the same state after. The DRAWING
    loops call numba's port of numpy's Generator methods, which keeps today's numbers only
    while the two agree to the bit (a numba or numpy release could part them)."""
    ours, theirs = (np.random.Generator(np.random.PCG64(seed)) for _ in range(2))
    for normal in (True, False):
        got = np.empty((rows, 2000))
        draw(ours, normal, got)
        want = theirs.standard_normal(got.shape) if normal else theirs.random(got.shape)
        if got.tobytes() != want.tobytes():
            return False
    return bool(ours.random() == theirs.random())


def arrival_offsets(delay: Any, dt: float, top: float, offsets: Any) -> None:
    """A chunk's arrivals (server/links.py, ``Schedule._arrivals``) from its delays ``delay``
    (C, L), s: the arrival offset max(1, rint(T / h)) ticks into ``offsets`` (C, L), and
    the arrival time within the arrival tick, (T / h - offset + 1/2) h clipped to [0, top],
    into ``delay`` (in place)."""
    rows, cols = delay.shape
    for i in range(rows):
        for j in range(cols):
            x = delay[i, j] / dt
            r = max(np.rint(x), 1.0)
            offsets[i, j] = np.int64(r)
            w = ((x - r) + 0.5) * dt
            delay[i, j] = min(max(w, 0.0), top)


def affine_arrivals(
    rng: Any,
    normal: bool,
    scale: Any,
    shift: Any,
    dt: float,
    top: float,
    span: float,
    offsets: Any,
    within: Any,
) -> Any:
    """``arrival_offsets`` of the delays a * scale + shift, the draws ``a`` (C, L) drawn
    here from ``rng`` (server/delays.py, ``affine_arrivals``): standard normal when
    ``normal`` (the jitter's z), else uniform on [0, 1) (the uniform's u), row by row, the
    same numbers in the same order as ``rng.standard_normal((C, L))`` (or ``random``)
    gives. ``scale`` (L,), ``shift`` (C, L), or (1, L) for every row. Writes the offsets
    into ``offsets`` (C, L) and the times within the tick into ``within`` (C, L). Returns
    the flat indices (C order) where abs(a) > span: jitter draws to draw again, their
    cells written with what is to be replaced."""
    rows, cols = within.shape
    every_row = shift.shape[0] > 1
    # room for every cell, of which only the few written are touched (a growing array,
    # reassigned in the loop, would cost its reference counts at every step)
    bad = np.empty(rows * cols, dtype=np.int64)
    n = 0
    for i in range(rows):
        r = i if every_row else 0
        # Compiled, the Generator's draws run here, not in numpy's fill (about 3x faster for
        # the normals: the same algorithm on the same bit generator), and the row stays in
        # cache: no (C, L) array of draws.
        a = rng.standard_normal(cols) if normal else rng.random(cols)
        # the row's test first (a count, without a branch: about 1 row in 8 has one at
        # 2000 lanes), so that the loop below has none
        out = 0
        if span < np.inf:
            for j in range(cols):
                out += abs(a[j]) > span
        if out:
            for j in range(cols):
                if abs(a[j]) > span:
                    bad[n] = i * cols + j
                    n += 1
        # no branch and no aliasing (the row is its own array): LLVM vectorizes it
        for j in range(cols):
            x = (a[j] * scale[j] + shift[r, j]) / dt
            k = max(np.rint(x), 1.0)
            offsets[i, j] = np.int64(k)
            w = ((x - k) + 0.5) * dt
            within[i, j] = min(max(w, 0.0), top)
    return bad[:n].copy()


def walk_lerp(value: Any, at: Any, frac: Any, cols: Any, delay: Any) -> None:
    """The random walk's T(sigma) between its knots (server/delays.py, ``Walk.fill``, its
    numpy code the reference): ``delay[i, cols[c]]`` (C, L) = (1 - frac[i]) value[at[i], c]
    + frac[i] value[at[i] + 1, c], ``value`` the knots' delays (M, Lc), ``at`` and ``frac``
    (C,) each send time's knot before it and the fraction of the period since."""
    every = len(cols) == delay.shape[1]  # cols are then 0 .. L - 1: no scatter
    for i in range(len(at)):
        f, g, a = frac[i], 1.0 - frac[i], at[i]
        if every:
            for c in range(len(cols)):
                delay[i, c] = g * value[a, c] + f * value[a + 1, c]
        else:
            for c in range(len(cols)):
                delay[i, cols[c]] = g * value[a, c] + f * value[a + 1, c]


def loss_chain(
    rng: Any,
    rho: Any,
    chained: Any,
    thresh: Any,
    every: Any,
    flip: Any,
    carry: Any,
    k0: int,
    chains: bool,
    every_one: bool,
    offsets: Any,
    lost: int,
) -> Any:
    """The losses of a chunk (server/losses.py, ``Losses._lost`` and ``_chain``, its numpy
    code the reference) at ticks k0 .., marked ``lost`` (losses.LOST) in ``offsets`` (C, L),
    drawn here from ``rng`` as ``Losses._draws`` draws them: (C, L) uniforms ``fresh_u``,
    then, when ``chains``, (C, L) ``refresh_u``, the same numbers in the same order (row by
    row: no (C, L) arrays of draws). A lane's fresh state is bad where ``fresh_u`` <
    ``rho``; a ``chained`` lane's state is its fresh state at its last refresh (``refresh_u``
    < ``thresh``, on a sent tick: one of ``every``), else ``carry``, flipped once a message
    since on ``flip`` lanes (chained ones); any other lane's is its fresh state. Arrays (L,).
    Returns each lane's state at the chunk's last tick ((L,) bools: ``carry``'s where not
    chained). Row by row, branch-free but for the flips (their lanes' own pass)."""
    c, lanes = offsets.shape
    base = carry.copy()  # each chained lane's fresh state at its last refresh, or carried
    state = carry.copy()  # the flipping lanes' states
    last = np.full(lanes, -1, dtype=np.int64)  # the row of the last refresh, for the flips
    sent = chained.copy()  # whether a chained lane sends at the row's tick
    plain = np.empty(lanes, dtype=np.bool_)  # lanes marked in the first pass
    flips = False
    for j in range(lanes):
        plain[j] = not (chained[j] and flip[j])
        flips = flips or not plain[j]
    if not chains:  # Bernoulli lanes alone: each message's own draw
        for i in range(c):
            u = rng.random(lanes)
            for j in range(lanes):
                offsets[i, j] = lost if u[j] < rho[j] else offsets[i, j]
        return state
    fresh = np.empty((c, lanes), dtype=np.bool_)  # the fresh states: the first C x L draws
    for i in range(c):
        u = rng.random(lanes)
        for j in range(lanes):
            fresh[i, j] = u[j] < rho[j]
    # each lane's tick modulo its send_every (a count, not a division a cell)
    phase = np.empty(lanes, dtype=np.int64)
    for j in range(lanes):
        phase[j] = k0 % every[j]
    for i in range(c):
        k = k0 + i
        refresh_u = rng.random(lanes)  # whether each step draws afresh: the next C x L
        if not every_one:
            for j in range(lanes):
                ph = phase[j]
                sent[j] = chained[j] & (ph == 0)
                ph += 1
                phase[j] = 0 if ph == every[j] else ph
        for j in range(lanes):
            b = fresh[i, j]
            hit = (refresh_u[j] < thresh[j]) & sent[j]
            base[j] = b if hit else base[j]
            bad = (base[j] if chained[j] else b) & plain[j]
            offsets[i, j] = lost if bad else offsets[i, j]
        if flips:
            for j in range(lanes):
                if not plain[j]:
                    if (refresh_u[j] < thresh[j]) & sent[j]:
                        last[j] = i
                    since = k0 + last[j]
                    steps = (k - since) if every_one else (k // every[j] - since // every[j])
                    state[j] = base[j] ^ (steps % 2 == 1)
                    if state[j]:
                        offsets[i, j] = lost
    for j in range(lanes):
        if plain[j]:
            state[j] = base[j]
    return state


#: The loops that draw on the schedule's Generator themselves (numba's own standard_normal
#: and random): taken only while ``draws_agree`` (checked once, when the loops load).
DRAWING = ("affine_arrivals", "loss_chain")

#: The chunk's loops by name, as Python (arrivalkernel.loops compiles them).
LOOPS: dict[str, Callable[..., Any]] = {
    "draw_rows": draw_rows,
    "loss_chain": loss_chain,
    "arrival_offsets": arrival_offsets,
    "affine_arrivals": affine_arrivals,
    "walk_lerp": walk_lerp,
}
