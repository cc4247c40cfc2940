"""Compiled loops for a receiver's block (optional: the ``numba`` extra): the plan of
server/arrivals.py, the block's sums of server/receiver.py and the filing of a block's
messages by arrival block (server/tickjit.py's ``by_block``, which shares its counting sort
with tickkernel's sends), each a loop or two over the block's messages and its (ticks x
lanes) cells instead of some tens of numpy passes (docs/links.md, "Speed").

The numpy path is the reference, and these loops give **the same bits**: the plan is integer
arithmetic and comparisons; the sums add each lane's energies in tick order, as
``accumulate_rows`` does, and take the same differences and minima (no fast-math, so no
reassociation or fused multiply-adds). tests/test_arrivalkernel.py compares both paths on
random link mixes.

Which path a receiver takes is resolved once, when it is built (``resolve``): numpy unless
``HRN_LINK_KERNEL=numba`` (``KERNEL_ENV``) asks for the compiled loops (large networks,
headless runs; without numba that is an error that says how to get it). Arrays as
server/arrivals.py's: messages shape (N,), cells (P, H) row-major, lanes (H,).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import cache
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from server.arrivals import CELL_ROWS, LaneKinds, Messages, Plan, Special
from server.batchkernel import KernelUnavailable, import_numba
from server.lanes import EMPTY

IntArray = NDArray[np.int64]

#: The kernels a receiver can take.
KERNELS = ("numpy", "numba")
#: The environment variable that chooses a receiver's kernel (unset: numpy, or numba from
#: AUTO_LANES lanes on).
KERNEL_ENV = "HRN_LINK_KERNEL"
#: From this many lanes on (n = 500 robots on a ring) a receiver takes the compiled loops
#: unless told otherwise, when numba is installed.
AUTO_LANES = 1000


def resolve(kernel: str | None = None, lanes: int = 0) -> str:
    """The kernel a receiver (or a schedule) of ``lanes`` lanes takes: ``kernel`` when
    given, else the environment's ``HRN_LINK_KERNEL``, else ``numba`` from AUTO_LANES lanes
    on when numba is installed, else ``numpy``. Not by default for fewer lanes: importing
    numba and loading the loops cost a receiver's build about 0.7 s and its first planned
    tick about 25 ms (cached on disk; seconds when compiling), an overrun in a live trial of
    a few robots; with many lanes a block's numpy passes cost more than that within
    seconds. ValueError for another name; KernelUnavailable when numba is asked for and
    missing."""
    told = kernel or os.environ.get(KERNEL_ENV)
    if not told and lanes >= AUTO_LANES:
        try:
            loops()
        except KernelUnavailable:
            return "numpy"
        return "numba"
    chosen = told or "numpy"
    if chosen not in KERNELS:
        where = "kernel" if kernel else KERNEL_ENV
        raise ValueError(f"{where}: expected one of {', '.join(KERNELS)}, got {chosen!r}")
    if chosen == "numba":
        loops()  # KernelUnavailable, saying how to get it, when numba is missing
    return chosen


@cache
def loops() -> dict[str, Callable[..., Any]]:
    """The compiled loops by name, compiled on first use (cached on disk by numba)."""
    numba = import_numba(f"{KERNEL_ENV}=numba", "numpy")
    jit = numba.njit(cache=True, fastmath=False, boundscheck=False)
    from server import tickjit  # numba's own module-level loops: they call each other

    return {name: jit(f) for name, f in _PYTHON.items()} | {"by_block": tickjit.by_block}


def loop(name: str, kernel: str) -> Callable[..., Any] | None:
    """The compiled loop ``name`` for ``kernel`` ``numba`` (a resolved one), None for numpy."""
    return loops()[name] if kernel == "numba" else None


def plan_cells(
    t: Any,
    lane: Any,
    sig: Any,
    fr: Any,
    p: int,
    h: int,
    scaling: Any,
    repeat: Any,
    made: Any,
    ph: Any,
    ph_repeat: Any,
    sigma_used: Any,
    newest: Any,
    mask: int,
    held: int,
    zero: int,
    live: bool,
    tdpa: bool,
) -> Any:
    """The plan's arrays (server/arrivals.py, ``plan``) for messages arriving at block
    ticks ``t`` on lanes ``lane``, sent at ``sig``, at ``fr`` within their tick.

    Returns the fields of ``Cells``: cells shape (P, H); ``rows`` (P, 2, H); ``made_any``
    (P,); ``waste`` the message indices that arrived unused, by tick (stable), tick i's at
    ``cuts[i]:cuts[i + 1]``; ``live`` as the plan's; ``prev``, ``gap`` and ``ph_rep`` (the
    special lanes' cells) shape (0, H) unless ``tdpa`` or ``live`` or a passive-hold lane
    (``ph``) can make the plan have special lanes, ``used`` too unless also no lane makes
    repeats (``made``: then it is the plan's made_ix), ``made_ix`` unless one does."""
    n = len(t)
    # Each cell's count, newest send tick, and candidate (its message, send tick, arrival
    # time), kept in the cell so that a message reads no other message: the messages come
    # in send order, the cells at random.
    count = np.zeros((p, h), dtype=np.int64)
    newest_f = np.full((p, h), EMPTY, dtype=np.int64)
    win = np.full((p, h), -1, dtype=np.int64)
    cand = np.full((p, h), EMPTY, dtype=np.int64)
    key = np.full((p, h), -1.0)  # below any arrival time: an empty cell's
    # branch-free (the comparisons are data-dependent): the key is the arrival time, or 0
    # on scaling lanes (then the newest sent wins), the send tick breaks a tie
    timed = np.empty(h)
    for ln in range(h):
        timed[ln] = 0.0 if scaling[ln] else 1.0
    for m in range(n):
        i, ln = t[m], lane[m]
        count[i, ln] += 1
        s = sig[m]
        newest_f[i, ln] = max(newest_f[i, ln], s)
        k = fr[m] * timed[ln]
        c, kc = cand[i, ln], key[i, ln]
        beats = (k > kc) | ((k == kc) & (s > c))
        win[i, ln] = m if beats else win[i, ln]
        cand[i, ln] = s if beats else c
        key[i, ln] = k if beats else kc
    # Tick by tick, each lane's state in (H,) rows: the largest send tick used or seen
    # before the tick, the newest received, the block tick of the last fresh candidate.
    newest_ix = np.empty((p, h), dtype=np.int64)
    fresh = np.zeros((p, h), dtype=np.bool_)
    # the special lanes' arrays (arrivals.Special) only where the plan can have them: the
    # controller, or a passive-hold lane (a reservoir may come to hold energy); else they
    # are left empty (the plan's memory traffic is most of its cost at many lanes)
    special = tdpa or live
    for ln in range(h):
        special = special or ph[ln]
    sp = p if special else 0
    gap = np.zeros((sp, h))
    last = np.empty((p, h), dtype=np.int64)
    used_m = np.zeros(n, dtype=np.bool_)
    before = sigma_used.copy()
    run = newest.copy()
    lst = np.full(h, -1, dtype=np.int64)
    for i in range(p):
        for ln in range(h):
            c = cand[i, ln]
            if c != EMPTY:
                if not scaling[ln]:
                    fresh[i, ln] = True
                elif c > before[ln]:
                    fresh[i, ln] = True
                    if special:
                        gap[i, ln] = c - before[ln] - 1
                if c > before[ln]:
                    before[ln] = c
                if fresh[i, ln]:
                    used_m[win[i, ln]] = True
                    lst[ln] = i
            last[i, ln] = lst[ln]
            nf = newest_f[i, ln]
            if nf > run[ln]:
                run[ln] = nf
            newest_f[i, ln] = run[ln]  # from here on the running newest
            slot = (run[ln] & mask) if run[ln] > newest[ln] else held
            newest_ix[i, ln] = slot * h + ln
    newest_sig = newest_f
    per_tick = np.zeros(p, dtype=np.int64)
    for m in range(n):
        if not used_m[m]:
            per_tick[t[m]] += 1
            if ph[lane[m]]:
                live = True
    repeats = np.zeros(h, dtype=np.bool_)
    any_repeat = False
    for ln in range(h):
        if repeat[ln] or (live and ph_repeat[ln]):
            repeats[ln] = True
            any_repeat = True
    need_prev = tdpa or live or any_repeat
    rows = np.empty((p, 2, h), dtype=np.int64)
    # ``plan`` takes ``used`` for made_ix where no lane makes repeats (as numpy's plan)
    any_made = False
    for ln in range(h):
        any_made = any_made or made[ln]
    keep_used = special or not any_made
    used = np.empty((p if keep_used else 0, h), dtype=np.int64)
    prev = np.empty((sp, h), dtype=np.int64)
    planned = np.empty((p, h), dtype=np.int64)
    made_ix = np.empty((p if any_made else 0, h), dtype=np.int64)
    made_any = np.zeros(p, dtype=np.bool_)
    ph_rep = np.zeros((sp, h), dtype=np.bool_)
    for i in range(p):
        for ln in range(h):
            f = fresh[i, ln]
            cand_slot = cand[i, ln] & mask
            if need_prev:
                lb = last[i - 1, ln] if i > 0 else -1  # the last used before the tick
                prev_slot = (cand[lb, ln] & mask) if lb >= 0 else held
                if f:
                    slot = cand_slot
                elif repeats[ln]:
                    slot = prev_slot
                else:
                    slot = zero
                u = (cand_slot if f else zero) * h + ln
                pv = prev_slot * h + ln
            else:
                slot = cand_slot if f else zero
                u = pv = slot * h + ln
            base = (slot * h + ln) * CELL_ROWS
            rows[i, 0, ln] = base
            rows[i, 1, ln] = base + 1
            if keep_used:
                used[i, ln] = u
            if special:
                prev[i, ln] = pv
                ph_rep[i, ln] = ph_repeat[ln] and not f
            is_made = made[ln] and not f
            if is_made:
                made_any[i] = True
            planned[i, ln] = pv if is_made else u
            if any_made:
                made_ix[i, ln] = pv if is_made else zero * h + ln
    cuts = np.zeros(p + 1, dtype=np.int64)
    for i in range(p):
        cuts[i + 1] = cuts[i] + per_tick[i]
    fill = cuts[:p].copy()
    waste = np.empty(cuts[p], dtype=np.int64)
    for m in range(n):
        if not used_m[m]:
            i = t[m]
            waste[fill[i]] = m
            fill[i] += 1
    out = (count, cand, newest_sig, newest_ix, fresh, last, rows, used, prev, planned)
    return (*out, made_ix, made_any, gap, ph_rep, waste, cuts, live)


def block_sums(
    planned: Any,
    newest: Any,
    energy: Any,
    esent: Any,
    given: Any,
    observer_min: Any,
    lanes: Any,
    lanes_given: Any,
) -> Any:
    """The receiver's sums over block ticks (``Receiver._sync``): from ``given`` (H,) the
    energy given after each tick (``energy`` at ``planned`` (m, H) summed in tick order;
    the ``lanes`` (S,) of server/passivity.py take their own, ``lanes_given`` (m, S)), the
    observer E_sent(newest) - given after each, its minimum into ``observer_min`` (H,).
    Returns (given, seen, observer) after the last tick, shape (H,) each."""
    m, h = planned.shape
    run = given.copy()
    out = given.copy()
    seen = np.zeros(h)
    obs = np.zeros(h)
    special = np.full(h, -1, dtype=np.int64)
    for j in range(len(lanes)):
        special[lanes[j]] = j
    for i in range(m):
        for ln in range(h):
            run[ln] = run[ln] + energy[planned[i, ln]]
            g = run[ln] if special[ln] < 0 else lanes_given[i, special[ln]]
            s = esent[newest[i, ln]]
            o = s - g
            if o < observer_min[ln]:
                observer_min[ln] = o
            out[ln] = g
            seen[ln] = s
            obs[ln] = o
    return out, seen, obs


class Cells(NamedTuple):
    """What ``plan_cells`` returns, by name."""

    counts: IntArray
    cand: IntArray
    newest_sig: IntArray
    newest_ix: IntArray
    fresh: NDArray[np.bool_]
    last: IntArray
    rows: IntArray
    used: IntArray
    prev: IntArray
    planned: IntArray
    made_ix: IntArray
    made_any: NDArray[np.bool_]
    gap: NDArray[np.float64]
    ph_rep: NDArray[np.bool_]
    waste: IntArray
    cuts: IntArray
    live: bool


def plan(*args: Any) -> Plan:
    """``arrivals.plan(k0, ticks, msgs, kinds, sigma_used, newest, slots, live, tdpa)`` by
    the compiled loops: the same plan, to the bit."""
    k0, p, msgs, kinds, sigma_used, newest, slots, live, tdpa = args
    h, mask = slots.lanes, slots.mask
    kd: LaneKinds = kinds
    m: Messages = msgs
    c = Cells(
        *loops()["plan_cells"](
            m.at - k0,
            m.lane,
            m.sig,
            m.fr,
            p,
            h,
            kd.scaling,
            kd.repeat,
            kd.made,
            kd.ph,
            kd.ph_repeat,
            sigma_used,
            newest,
            mask,
            slots.held,
            slots.zero,
            bool(live),
            bool(tdpa),
        )
    )
    # as numpy's plan: made_ix is read only at a tick with a made repeat
    made_ix = c.made_ix if kd.made.any() else c.used
    wlane = m.lane[c.waste]
    special = Special(c.used, c.prev, c.gap, c.ph_rep) if tdpa or c.live else None
    return Plan(
        k0,
        p,
        c.rows.reshape(p, 2 * h),
        c.fresh,
        c.cand,
        c.last,
        c.counts,
        c.planned,
        c.made_any.tolist(),
        made_ix,
        c.newest_sig,
        c.newest_ix,
        (m.sig[c.waste] & mask) * h + wlane,
        wlane,
        kd.ph[wlane],
        c.cuts.tolist(),
        sigma_used,
        special,
        m,
        bool(c.live),
    )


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
    a: Any,
    scale: Any,
    shift: Any,
    dt: float,
    top: float,
    span: float,
    offsets: Any,
) -> Any:
    """``arrival_offsets`` of the delays a * scale + shift in one pass (server/delays.py,
    ``affine_arrivals``): ``a`` (C, L) the draws (the jitter's z, or the uniform's u),
    ``scale`` (L,), ``shift`` (C, L), or (1, L) for every row. Writes the offsets into
    ``offsets`` (C, L) and the times within the tick into ``a`` (in place). Returns the flat
    indices (C order) where abs(a) > span: jitter draws to draw again, their cells written
    with what is to be replaced."""
    rows, cols = a.shape
    every_row = shift.shape[0] > 1
    # room for every cell, of which only the few written are touched (a growing array,
    # reassigned in the loop, would cost its reference counts at every step)
    bad = np.empty(rows * cols, dtype=np.int64)
    n = 0
    for i in range(rows):
        r = i if every_row else 0
        # the row's test first (a count, without a branch: about 1 row in 8 has one at
        # 2000 lanes), so that the loop below has none
        out = 0
        if span < np.inf:
            for j in range(cols):
                out += abs(a[i, j]) > span
        if out:
            for j in range(cols):
                if abs(a[i, j]) > span:
                    bad[n] = i * cols + j
                    n += 1
        for j in range(cols):
            x = (a[i, j] * scale[j] + shift[r, j]) / dt
            k = max(np.rint(x), 1.0)
            offsets[i, j] = np.int64(k)
            w = ((x - k) + 0.5) * dt
            a[i, j] = min(max(w, 0.0), top)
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
    fresh_u: Any,
    refresh_u: Any,
    rho: Any,
    chained: Any,
    thresh: Any,
    every: Any,
    flip: Any,
    carry: Any,
    k0: int,
    every_one: bool,
    offsets: Any,
    lost: int,
) -> Any:
    """The losses of a chunk (server/losses.py, ``Losses._lost`` and ``_chain``, its numpy
    code the reference) at ticks k0 .., marked ``lost`` (losses.LOST) in ``offsets`` (C, L):
    a lane's fresh state is bad where ``fresh_u`` < ``rho``; a ``chained`` lane's state is
    its fresh state at its last refresh (``refresh_u`` < ``thresh``, on a sent tick: one of
    ``every``), else ``carry``, flipped once a message since on ``flip`` lanes (chained
    ones); any other lane's is its fresh state. Arrays (L,) but the draws (C, L). Returns
    each lane's state at the chunk's last tick ((L,) bools: ``carry``'s where not chained).
    Row by row, branch-free but for the flips (their lanes' own pass)."""
    c, lanes = fresh_u.shape
    base = carry.copy()  # each chained lane's fresh state at its last refresh, or carried
    state = carry.copy()  # the flipping lanes' states
    last = np.full(lanes, -1, dtype=np.int64)  # the row of the last refresh, for the flips
    sent = chained.copy()  # whether a chained lane sends at the row's tick
    plain = np.empty(lanes, dtype=np.bool_)  # lanes marked in the first pass
    flips = chains = False
    for j in range(lanes):
        plain[j] = not (chained[j] and flip[j])
        flips = flips or not plain[j]
        chains = chains or chained[j]
    if not chains:  # Bernoulli lanes alone: each message's own draw
        for i in range(c):
            for j in range(lanes):
                offsets[i, j] = lost if fresh_u[i, j] < rho[j] else offsets[i, j]
        return state
    for i in range(c):
        k = k0 + i
        if not every_one:
            for j in range(lanes):
                sent[j] = chained[j] and k % every[j] == 0
        for j in range(lanes):
            b = fresh_u[i, j] < rho[j]
            hit = (refresh_u[i, j] < thresh[j]) & sent[j]
            base[j] = b if hit else base[j]
            bad = (base[j] if chained[j] else b) & plain[j]
            offsets[i, j] = lost if bad else offsets[i, j]
        if flips:
            for j in range(lanes):
                if not plain[j]:
                    if (refresh_u[i, j] < thresh[j]) & sent[j]:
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


_PYTHON: dict[str, Callable[..., Any]] = {
    "loss_chain": loss_chain,
    "arrival_offsets": arrival_offsets,
    "affine_arrivals": affine_arrivals,
    "walk_lerp": walk_lerp,
    "plan_cells": plan_cells,
    "block_sums": block_sums,
}
