"""Compiled loops for a receiver's block (optional: the ``numba`` extra): the plan of
server/arrivals.py, the block's sums of server/receiver.py and the filing of a block's
messages by arrival block (server/tickjit.py's ``by_block``, which shares its counting sort
with tickkernel's sends), each a loop or two over the block's messages and its (ticks x
lanes) cells instead of some tens of numpy passes (docs/links.md, "Speed"). It also loads
the schedule's chunk loops (server/chunkkernel.py), so that ``loops`` and ``loop`` are the
one place a compiled loop of the link layer is taken from.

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

import logging
import os
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server import chunkkernel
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
#: Pool indices up to this are int32 in the compiled plan (half the memory of int64).
IDX_MAX = 2**31 - 1
#: An empty cell's send tick from k0 in ``plan_cells``' int32 scratch (below any).
NONE = -(2**31)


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


def prefetch(a: Any, j: Any) -> None:
    """Asks for the cache line of ``a``'s j-th element (flat, C order) without waiting for
    it, so that the misses of reads at random overlap: in compiled loops LLVM's prefetch
    (server/tickjit.py overloads this function), in Python nothing."""


@cache
def loops() -> dict[str, Callable[..., Any]]:
    """The compiled loops by name, compiled on first use (cached on disk by numba)."""
    numba = import_numba(f"{KERNEL_ENV}=numba", "numpy")
    jit = numba.njit(cache=True, fastmath=False, boundscheck=False)
    from server import tickjit  # numba's own module-level loops: they call each other

    compiled = {name: jit(f) for name, f in _PYTHON.items()} | {"by_block": tickjit.by_block}
    if not chunkkernel.draws_agree(compiled["draw_rows"]):
        logging.getLogger(__name__).warning(
            "numba's Generator draws differ from numpy's here: the link schedule draws by "
            "numpy (the same numbers, slower)"
        )
        for name in chunkkernel.DRAWING:
            del compiled[name]
    return compiled


def loop(name: str, kernel: str) -> Callable[..., Any] | None:
    """The compiled loop ``name`` for ``kernel`` ``numba`` (a resolved one), None for numpy,
    and None for a loop of ``DRAWING`` where numba's draws are not numpy's."""
    if kernel != "numba":
        return None
    compiled = loops()
    return compiled.get(name) if name in chunkkernel.DRAWING else compiled[name]


def plan_cells(
    at: Any,
    lane: Any,
    sig: Any,
    fr: Any,
    k0: int,
    kinds: Any,
    sigma_used: Any,
    newest: Any,
    mask: int,
    held: int,
    zero: int,
    live: bool,
    tdpa: bool,
    special: bool,
    any_made: bool,
    scratch: Any,
    key: Any,
    sg: Any,
    ix: Any,
    rows: Any,
    flags: Any,
    gap: Any,
    made_any: Any,
    waste: Any,
    waste_ph: Any,
    cuts: Any,
    used_m: Any,
) -> Any:
    """The plan's arrays (server/arrivals.py, ``plan``) for messages arriving at ticks
    ``at`` (block tick 0 at ``k0``) on lanes ``lane``, sent at ``sig``, at ``fr`` within
    their tick, written in place into ``Planner``'s buffers (P ticks, H lanes):

    - ``kinds`` (5, H) bool: ``LaneKinds``' scaling, repeat, made, ph, ph_repeat;
    - ``scratch`` (P, H, 3) int32 and ``key`` (P, H): each cell's candidate and newest send
      tick from k0 (the messages in flight were sent within a ring of k0: ``Planner``
      checks that int32 holds the ring), the candidate's message, and its key; any on
      entry (the plan fills them first); ``used`` (N + 1,) bool scratch, False on entry
      and return;
    - ``sg`` (2, P, H) int64: cand, newest_sig; ``ix`` (6, P, H) (int32 or int64): planned,
      used, prev, made_ix, newest (the pool index of E_sent), last; ``rows`` (P, 2, H) the
      pool rows; ``flags`` (2, P, H) bool: fresh, ph_rep; ``gap`` (P, H); ``made_any`` (P,);
    - ``waste`` (3, N) (as ``ix``): what arrived unused, by tick (stable): its energy pool
      index and lane, then a scratch row; ``waste_ph`` (N,) whether its lane is
      passive-hold; tick i's at ``cuts[0, i]:cuts[0, i + 1]`` (``cuts`` (2, P + 1), its
      second row scratch).

    ``used`` is written only when ``special`` and ``any_made`` (else it is ``planned``),
    ``made_ix`` only when ``any_made`` (else nothing reads it), ``prev``, ``gap`` and
    ``ph_rep`` only when ``special`` (the plan can have special lanes: the controller, a
    live reservoir or a passive-hold lane; the plan's memory traffic is most of its cost).
    Returns (live as the plan's, how many arrived unused)."""
    n = len(at)
    p, h = key.shape
    scaling, repeat, made, ph, ph_repeat = kinds[0], kinds[1], kinds[2], kinds[3], kinds[4]
    # every (P, H) array by flat indices, cell c = i H + ln (C order): numba's (row, column)
    # indexing costs a stride product and a wraparound test an axis (docs/links.md)
    ph_ = p * h
    sc, ky, gp = scratch.reshape(3 * ph_), key.reshape(ph_), gap.reshape(ph_)
    cand, newest_sig = sg[0].reshape(ph_), sg[1].reshape(ph_)
    planned, used, prev = ix[0].reshape(ph_), ix[1].reshape(ph_), ix[2].reshape(ph_)
    made_ix, newest_ix, last = ix[3].reshape(ph_), ix[4].reshape(ph_), ix[5].reshape(ph_)
    fresh, ph_rep = flags[0].reshape(ph_), flags[1].reshape(ph_)
    rw = rows.reshape(2 * ph_)  # tick i's part r of lane ln at (2 i + r) H + ln
    own_used = special and any_made
    # Each cell's candidate (its send tick and key) and newest send tick, kept in the cell
    # so that a message reads no other message: the messages come in send order, the cells
    # at random. Branch-free (the comparisons are data-dependent): the key is the arrival
    # time, or 0 on scaling lanes (then the newest sent wins), the send tick breaks a tie
    # (a cell's send ticks are distinct: one message a lane and send tick).
    timed = np.empty(h)
    for ln in range(h):
        timed[ln] = 0.0 if scaling[ln] else 1.0
    # Empty cells first, in order: the scatter then finds the cells in the cache (filled
    # when the last block's plan read them, they had left it: a third of the plan's time)
    for c in range(ph_):
        sc[3 * c] = NONE
        sc[3 * c + 1] = NONE
        ky[c] = -1.0
    for m in range(n):
        ln = lane[m]
        c = (at[m] - k0) * h + ln
        s = sig[m] - k0
        c0, nf, w, kc = sc[3 * c], sc[3 * c + 1], sc[3 * c + 2], ky[c]
        k = fr[m] * timed[ln]
        beats = (k > kc) | ((k == kc) & (s > c0))
        sc[3 * c] = s if beats else c0
        sc[3 * c + 2] = m if beats else w
        sc[3 * c + 1] = max(nf, s)
        ky[c] = k if beats else kc
    # Tick by tick, each lane's state in (H,) rows: the largest send tick used or seen
    # before the tick, the newest received, the block tick of the last fresh candidate.
    before = sigma_used.copy()
    run = newest.copy()
    lst = np.full(h, -1, dtype=np.int64)
    used_n = 0  # fresh cells: messages used
    # (two loops: the newest apart, each loop of few arrays runs several times faster)
    for i in range(p):
        for ln in range(h):
            c = i * h + ln
            rel, w = sc[3 * c], sc[3 * c + 2]
            cv = (rel + k0) if rel != NONE else EMPTY
            b, lt = before[ln], lst[ln]  # (loads outside a select's arms)
            newer = cv > b  # EMPTY is below any send tick
            f = (cv != EMPTY) & (newer | (not scaling[ln]))
            if special:
                gp[c] = (cv - b - 1) if (newer & scaling[ln]) else 0
            before[ln] = cv if newer else b
            lt = i if f else lt
            lst[ln] = lt
            cand[c] = cv
            fresh[c] = f
            used_n += f
            used_m[w if f else n] = True  # (branch-free: index n is a spare)
            last[c] = lt
    for i in range(p):
        for ln in range(h):
            c = i * h + ln
            rel = sc[3 * c + 1]
            nf = (rel + k0) if rel != NONE else EMPTY
            r = max(run[ln], nf)
            run[ln] = r
            newest_sig[c] = r  # the running newest
            slot = (r & mask) if r > newest[ln] else held
            newest_ix[c] = slot * h + ln
    # What arrived unused: all but each fresh cell's candidate (branch-free: each message
    # goes to the list, which grows by the unused ones only); a passive-hold lane's makes
    # the plan live.
    nw = 0
    lit = 0
    ph_any = False
    for ln in range(h):
        ph_any = ph_any or ph[ln]
    for m in range(n if n > used_n else 0):  # none when each message was its cell's
        w = 1 - used_m[m]
        waste[2, nw] = m
        nw += w
        if ph_any:
            lit |= w & ph[lane[m]]
    for m in range(n):
        used_m[m] = False
    used_m[n] = False
    live = live or lit > 0
    repeats = np.empty(h, dtype=np.bool_)
    any_repeat = False
    for ln in range(h):
        repeats[ln] = repeat[ln] or (live and ph_repeat[ln])
        any_repeat = any_repeat or repeats[ln]
    need_prev = tdpa or live or any_repeat
    if not need_prev:  # no lane repeats (nor makes repeats): a fresh candidate, else c
        for i in range(p):
            for ln in range(h):
                c = i * h + ln
                cv, f = cand[c], fresh[c]
                slot = (cv & mask) if f else zero
                u = slot * h + ln
                base = (slot * h + ln) * CELL_ROWS
                rw[2 * i * h + ln] = base
                rw[(2 * i + 1) * h + ln] = base + 1
                planned[c] = u
                if special:
                    prev[c] = u
                    ph_rep[c] = ph_repeat[ln] & (not f)
            made_any[i] = False
    # Each lane's ring slot of the last used before the tick (what a repeat gives).
    last_slot = np.full(h, held, dtype=np.int64)
    for i in range(p if need_prev else 0):
        mk = False
        for ln in range(h):
            c = i * h + ln
            cv, f = cand[c], fresh[c]
            cand_slot = cv & mask
            prev_slot = last_slot[ln]
            rep = repeats[ln]
            slot = cand_slot if f else (prev_slot if rep else zero)
            u = (cand_slot if f else zero) * h + ln
            pv = prev_slot * h + ln
            last_slot[ln] = cand_slot if f else prev_slot
            base = (slot * h + ln) * CELL_ROWS
            rw[2 * i * h + ln] = base
            rw[(2 * i + 1) * h + ln] = base + 1
            is_made = made[ln] & (not f)
            mk |= is_made
            planned[c] = pv if is_made else u
            if own_used:
                used[c] = u
            if special:
                prev[c] = pv
                ph_rep[c] = ph_repeat[ln] & (not f)
            if any_made:
                made_ix[c] = pv if is_made else zero * h + ln
        made_any[i] = mk
    # ... by tick: a counting sort (of the unused alone: their count, not every
    # message's, waits on the last)
    for i in range(p + 1):
        cuts[0, i] = 0
    for j in range(nw):
        cuts[0, at[waste[2, j]] - k0 + 1] += 1
    for i in range(p):
        cuts[0, i + 1] += cuts[0, i]
        cuts[1, i] = cuts[0, i]
    for j in range(nw):
        m = waste[2, j]
        i, ln = at[m] - k0, lane[m]
        d = cuts[1, i]
        cuts[1, i] = d + 1
        waste[0, d] = (sig[m] & mask) * h + ln
        waste[1, d] = ln
        waste_ph[d] = ph[ln]
    return live, nw


def block_sums(
    gave: Any,
    newest: Any,
    esent: Any,
    given: Any,
    observer_min: Any,
    lanes: Any,
    lanes_given: Any,
) -> Any:
    """The receiver's sums over block ticks (``Receiver._sync``): from ``given`` (H,) the
    energy given after each tick (``gave`` (m, H), the energies at the plan's ``planned``
    as the ticks read them, summed in tick order;
    the ``lanes`` (S,) of server/passivity.py take their own, ``lanes_given`` (m, S)), the
    observer E_sent(newest) - given after each, its minimum into ``observer_min`` (H,).
    Returns (given, seen, observer) after the last tick, shape (H,) each."""
    m, h = gave.shape
    run = given.copy()
    special = np.full(h, -1, dtype=np.int64)
    for j in range(len(lanes)):
        special[lanes[j]] = j
    own = len(lanes) > 0
    # (flat indices in C order: by (row, column) ones the loop costs more)
    gv = np.ascontiguousarray(gave).reshape(m * h)
    nw = np.ascontiguousarray(newest).reshape(newest.size)
    # E_sent at the newest is read at random: each tick's lines asked for a tick ahead
    for ln in range(h if m else 0):
        prefetch(esent, nw[ln])
    for i in range(m):
        for ln in range(h if i + 1 < m else 0):
            prefetch(esent, nw[(i + 1) * h + ln])
        for ln in range(h):
            g = run[ln] + gv[i * h + ln]
            run[ln] = g
            if own and special[ln] >= 0:
                g = lanes_given[i, special[ln]]
            o = esent[nw[i * h + ln]] - g
            low = observer_min[ln]
            observer_min[ln] = o if o < low else low  # branch-free (the data decide)
    # after the last tick (none: as before the first)
    out = given.copy()
    seen = np.zeros(h)
    obs = np.zeros(h)
    for ln in range(h if m else 0):
        g = run[ln] if special[ln] < 0 else lanes_given[m - 1, special[ln]]
        s = esent[newest[m - 1, ln]]
        out[ln] = g
        seen[ln] = s
        obs[ln] = s - g
    return out, seen, obs


class Planner:
    """``arrivals.plan`` by the compiled loops, the same plan to the bit, into buffers kept
    from block to block (a receiver's: a plan's arrays are overwritten by the next plan's,
    so a receiver drops its plan before it asks for the next). Pool indices are int32 where
    every pool index fits (``IDX_MAX``), else int64."""

    def __init__(self) -> None:
        self._shape = (0, 0, 0)
        self._idx: type = np.int64
        self._kinds: LaneKinds | None = None
        self._kind_rows: NDArray[np.bool_] = np.zeros((5, 0), dtype=np.bool_)

    def _buffers(self, p: int, h: int, n: int, idx: type) -> None:
        """Buffers for at least ``p`` ticks, ``h`` lanes and ``n`` messages."""
        cap_p, cap_h, cap_n = self._shape
        if cap_h != h or cap_p < p or self._idx is not idx:
            cap_p, cap_n = p, 0
            self._idx = idx
            self._scratch = np.empty((p, h, 3), dtype=np.int32)  # filled by the plan
            self._key = np.empty((p, h))
            # (flat: the first 2 p H numbers are a C-contiguous (2, p, H) for any p <= P)
            self._sg = np.empty(2 * p * h, dtype=np.int64)
            self._ix: NDArray[Any] = np.empty(6 * p * h, dtype=idx)
            self._rows: NDArray[Any] = np.empty((p, 2, h), dtype=idx)
            self._flags = np.zeros(2 * p * h, dtype=np.bool_)
            self._gap = np.zeros((p, h))
            self._made_any = np.zeros(p, dtype=np.bool_)
            self._cuts = np.zeros((2, p + 1), dtype=np.int64)
        if cap_n < max(n, 1):
            cap_n = max(n, 1, cap_n + cap_n // 4)
            self._waste: NDArray[Any] = np.empty((3, cap_n), dtype=idx)
            self._waste_ph = np.empty(cap_n, dtype=np.bool_)
            self._used = np.zeros(cap_n + 1, dtype=np.bool_)
        self._shape = (cap_p, h, cap_n)

    def plan(self, *args: Any) -> Plan:
        """``arrivals.plan(k0, ticks, msgs, kinds, sigma_used, newest, slots, live,
        tdpa)``."""
        k0, p, msgs, kinds, sigma_used, newest, slots, live, tdpa = args
        h, mask = slots.lanes, slots.mask
        m: Messages = msgs
        if kinds is not self._kinds:  # the receiver's, until its rules change
            kd: LaneKinds = kinds
            self._kinds = kd
            self._kind_rows = np.array([kd.scaling, kd.repeat, kd.made, kd.ph, kd.ph_repeat])
            self._ph_any, self._made_any_lane = bool(kd.ph.any()), bool(kd.made.any())
        special = bool(tdpa or live or self._ph_any)
        any_made = self._made_any_lane
        wide = (slots.zero + 1) * 2 * h > IDX_MAX
        if slots.ring + p >= -NONE:  # the scratch's send ticks from k0 (int32)
            raise ValueError(f"plan: expected a ring and block within int32, got {slots}, {p}")
        self._buffers(p, h, len(m.sig), np.int64 if wide else np.int32)
        sg, ix = self._sg[: 2 * p * h].reshape(2, p, h), self._ix[: 6 * p * h].reshape(6, p, h)
        flags = self._flags[: 2 * p * h].reshape(2, p, h)
        gap, rows, cuts = self._gap[:p], self._rows[:p], self._cuts[:, : p + 1]
        made_any, waste, waste_ph = self._made_any[:p], self._waste, self._waste_ph
        live_now, nw = loops()["plan_cells"](
            m.at, m.lane, m.sig, m.fr, k0, self._kind_rows, sigma_used, newest, mask,
            slots.held, slots.zero, bool(live), bool(tdpa), special, any_made,
            self._scratch[:p], self._key[:p], sg, ix, rows, flags, gap, made_any, waste,
            waste_ph, cuts, self._used,
        )  # fmt: skip
        planned = ix[0]
        spec = None
        if tdpa or live_now:
            spec = Special(ix[1] if any_made else planned, ix[2], gap, flags[1])
        return Plan(
            k0,
            p,
            rows.reshape(p, 2 * h),
            flags[0],
            sg[0],
            ix[5],
            planned,
            made_any.tolist(),
            ix[3] if any_made else planned,  # read only at a tick with a made repeat
            sg[1],
            ix[4],
            waste[0, :nw],
            waste[1, :nw],
            waste_ph[:nw],
            cuts[0].tolist(),
            sigma_used,
            spec,
            m,
            bool(live_now),
        )


def plan(*args: Any) -> Plan:
    """``arrivals.plan(k0, ticks, msgs, kinds, sigma_used, newest, slots, live, tdpa)`` by
    the compiled loops: the same plan, to the bit, in arrays of its own."""
    return Planner().plan(*args)


_PYTHON: dict[str, Callable[..., Any]] = {
    **chunkkernel.LOOPS,
    "plan_cells": plan_cells,
    "block_sums": block_sums,
}
