"""Compiled loops for a receiver's bookkeeping around the plan (optional: the ``numba``
extra), each one call where the numpy path (the reference) makes some ten to twenty passes
over a block's (ticks x lanes) arrays or a tick's lanes (docs/links.md, "Speed"):

- server/tickjit.py's ``sends_blocks`` and ``sends_file``: a block's sends from the
  schedule's arrival offsets, counted by arrival block and written into ``InFlight``'s
  store in the stable order by arrival block that ``InFlight.add`` files them in
  (``sends_numpy`` here the reference);
- ``sync_block``: ``Receiver._sync``'s counters (sent, lost, held, dropped), the lanes'
  last used and newest send ticks, and the held slot's copies, in one pass;
- server/tickjit.py's ``receive_tick`` (``receive_numpy`` here the reference): a tick's
  gather of each lane's message and its energy sums; and ``file_tick``: ``Ring._file``'s
  copy of a tick's messages into the ring, their energies (h/2)|m - c|^2 and their sum, for
  the wide receivers (H >= ``ring.WIDE``) whose numpy path adds the four squares
  elementwise, in that order; ``csr_product``: the channel's sparse B times V (scipy's
  ``csr_matvecs`` the reference, in its order).

**The same bits** as numpy's: integer work and copies, and the energies' products and sums
in numpy's order (no fast-math: no reassociation, no fused multiply-adds), sums over lanes
in numpy's pairwise order (server/tickjit.py). tests/test_tickkernel.py and
tests/test_arrivalkernel.py compare both paths. A receiver takes these loops when it takes
server/arrivalkernel.py's (``arrivalkernel.resolve``).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.arrivalkernel import KERNEL_ENV, prefetch
from server.arrivals import CELL_ROWS, Messages
from server.batchkernel import import_numba
from server.passivity import rows_of

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: A sum without numpy's Python wrapper (the receiver's, server/receiver.py).
_SUM = np.add.reduce
#: ``Schedule.emit``'s offsets of a message not sent and of a lost one (server/links.py);
#: repeated here as plain ints for the compiled loop (tests/test_tickkernel.py checks them).
UNSENT_OFFSET = 0
LOST_OFFSET = -1


@cache
def loops() -> dict[str, Callable[..., Any]]:
    """The compiled loops by name, compiled on first use (cached on disk by numba)."""
    numba = import_numba(f"{KERNEL_ENV}=numba", "numpy")
    jit = numba.njit(cache=True, fastmath=False, boundscheck=False)
    from server import tickjit  # numba's own module-level loops: they call each other

    jitted: dict[str, Callable[..., Any]] = {
        "receive_tick": tickjit.receive_tick,
        "file_tick": tickjit.file_tick,
        "csr_product": tickjit.csr_product,
        "sends_blocks": tickjit.sends_blocks,
        "sends_file": tickjit.sends_file,
    }
    return {name: jit(f) for name, f in _PYTHON.items()} | jitted


def loop(name: str, kernel: str) -> Callable[..., Any] | None:
    """The compiled loop ``name`` for ``kernel`` ``numba`` (a resolved one), None for numpy."""
    return loops()[name] if kernel == "numba" else None


def controller_ahead(
    energy: Any,
    esent: Any,
    planned: Any,
    newest: Any,
    tdpa: Any,
    every: bool,
    slack: float,
    given: Any,
    seen0: Any,
    i: int,
    end: int,
) -> Any:
    """``Passivity.ahead``'s test of block ticks i .. end - 1 (server/passivity.py, its
    numpy code the reference), one tick row at a time, stopping at the first where the
    controller acts (on a ``tdpa`` lane (S,), or on any when ``every``): the energy given
    after each tick done into ``given`` rows i + 1 .. (row i: before tick i), from
    ``energy`` at ``planned`` and the running maximum of ``esent`` at ``newest`` ((P, S)
    pool indices) from ``seen0`` (S,). Returns (ticks done, seen after them)."""
    s_n = len(seen0)
    seen = seen0.copy()
    row = np.empty(s_n)
    for r in range(end - i):
        t = i + r
        acts = False
        for ln in range(s_n):
            x = esent[newest[t, ln]]
            a = seen[ln]
            m = a if (a >= x or a != a) else x  # np.maximum, NaN and all
            row[ln] = m
            e = energy[planned[t, ln]]
            if (every or tdpa[ln]) and e > (m - given[t, ln]) + slack * m:
                acts = True
        if acts:
            return r, seen
        for ln in range(s_n):
            seen[ln] = row[ln]
            given[t + 1, ln] = given[t, ln] + energy[planned[t, ln]]
    return end - i, seen


def sends_numpy(
    off: IntArray, fr: FloatArray, k0: int, grid: IntArray
) -> tuple[Messages, FloatArray, list[bool], IntArray]:
    """A block's sends by numpy (the reference), for ``InFlight.add`` to file: the messages
    that fly, in (tick, lane) order; which fly (P, H) as 0.0 or 1.0; whether all of a
    tick's do; and ``grid``, the (tick, lane) of every cell (2, P H), kept from block to
    block (renewed when the block's size changes)."""
    p, h = off.shape
    ok: BoolArray = off >= 1
    flat = np.flatnonzero(ok)
    if len(flat) == p * h:  # nothing lost or unsent: the same grid every block
        if grid.shape[1] != p * h:
            grid = np.array(np.divmod(np.arange(p * h), h))
        si, li = grid
        all_ok = [True] * p
    else:
        si, li = np.divmod(flat, h)
        all_ok = rows_of(np.all(ok, axis=1))
    sig = k0 + si
    msgs = Messages(sig, li, sig + off.reshape(-1)[flat], fr.reshape(-1)[flat])
    return msgs, ok.astype(np.float64), all_ok, grid


def sync_block(
    off: Any,
    sent: Any,
    lost: Any,
    fresh: Any,
    a: int,
    b: int,
    held: Any,
    waste_lane: Any,
    dropped: Any,
    last_row: Any,
    cand: Any,
    sigma_used0: Any,
    newest_row: Any,
    pool_rows: Any,
    energy: Any,
    mask: int,
    held_slot: int,
) -> Any:
    """``Receiver._sync`` but for the energy sums: counts the sends ``off`` (m, H) into
    ``sent`` and ``lost``; for block ticks a .. b - 1 the ticks held (no fresh candidate in
    ``fresh`` (P, H)) into ``held`` and the unused arrivals ``waste_lane`` into ``dropped``
    (all (H,), in place); copies each lane's last used message (where it used one since
    tick a: ``last_row`` >= a) into the held slot of ``pool_rows`` (the pool's rows, flat,
    a lane's CELL_ROWS in a row) and its energy into ``energy`` (flat). Returns the lanes'
    last used send tick and newest received (H,) each, new arrays (the plan keeps the ones
    it was given)."""
    m, h = off.shape
    # tick by tick, branch-free (a lossy link's cells fly or not at random); by flat
    # indices in C order (by (row, column) ones the loops cost more)
    d_flat = np.ascontiguousarray(off).reshape(m * h)
    for i in range(m):
        for ln in range(h):
            d = d_flat[i * h + ln]
            sent[ln] += d != UNSENT_OFFSET
            lost[ln] += d == LOST_OFFSET
    su = np.empty(h, dtype=np.int64)
    newest = np.empty(h, dtype=np.int64)
    if b <= a:
        return su, newest
    f_flat = np.ascontiguousarray(fresh).reshape(fresh.size)
    for i in range(a, b):
        for ln in range(h):
            held[ln] += not f_flat[i * h + ln]
    for w in range(len(waste_lane)):
        dropped[waste_lane[w]] += 1
    for ln in range(h):
        lt = last_row[ln]
        su[ln] = cand[lt, ln] if lt >= 0 else sigma_used0[ln]
        newest[ln] = newest_row[ln]
        # the copies' sources are read at random: their lines asked for first
        slot = su[ln] & mask
        prefetch(pool_rows, (slot * h + ln) * CELL_ROWS * 2)
        prefetch(energy, slot * h + ln)
    for ln in range(h):
        lt = last_row[ln]
        if lt >= a:
            src = ((su[ln] & mask) * h + ln) * CELL_ROWS
            dst = (held_slot * h + ln) * CELL_ROWS
            for r in range(CELL_ROWS):  # the message's two parts
                pool_rows[dst + r, 0] = pool_rows[src + r, 0]
                pool_rows[dst + r, 1] = pool_rows[src + r, 1]
            energy[held_slot * h + ln] = energy[(su[ln] & mask) * h + ln]
    return su, newest


def sync_numpy(
    off: IntArray,
    sent: IntArray,
    lost: IntArray,
    fresh: BoolArray,
    a: int,
    b: int,
    held: IntArray,
    waste_lane: IntArray,
    dropped: IntArray,
    last_row: IntArray,
    cand: IntArray,
    sigma_used0: IntArray,
    newest_row: IntArray,
    pool_rows: FloatArray,
    energy: FloatArray,
    mask: int,
    held_slot: int,
) -> tuple[IntArray, IntArray]:
    """``sync_block`` by numpy: the reference."""
    h = len(sent)
    if len(off):
        sent += (off != UNSENT_OFFSET).sum(axis=0)
        lost += (off == LOST_OFFSET).sum(axis=0)
    if b <= a:
        return sigma_used0, newest_row
    held += b - a - fresh[a:b].sum(axis=0)
    if len(waste_lane):  # what arrived and was not used is what was dropped
        dropped += np.bincount(waste_lane, minlength=h)
    su = np.where(last_row >= 0, cand[np.maximum(last_row, 0), np.arange(h)], sigma_used0)
    got = np.flatnonzero(last_row >= a)
    if len(got):  # the held slot: each lane's last used message (pool rows, flat)
        src = ((su[got] & mask) * h + got) * CELL_ROWS
        dst = (held_slot * h + got) * CELL_ROWS
        for r in range(CELL_ROWS):  # the message's two parts
            pool_rows[dst + r] = pool_rows[src + r]
        energy[held_slot * h + got] = energy[(su[got] & mask) * h + got]
    return su, newest_row.copy()


def receive_numpy(
    pool_rows: FloatArray,
    rows: IntArray,
    out: FloatArray,
    energy: FloatArray,
    planned: IntArray,
    made_ix: IntArray,
    made: bool,
    waste_ix: IntArray,
    waste_ph: BoolArray,
    live: bool,
    buf: FloatArray,
    gave: FloatArray,
) -> tuple[float, float, float, float]:
    """server/tickjit.py's ``receive_tick`` by numpy: the reference (``buf`` unused)."""
    pool_rows.take(rows, 0, out, "clip")
    energy.take(planned, 0, gave, "clip")
    given = float(_SUM(gave))
    made_e = float(_SUM(energy.take(made_ix))) if made else 0.0
    wasted = to_r = 0.0
    if len(waste_ix):
        we = energy.take(waste_ix)
        wasted = float(_SUM(we))
        if live:
            to_r = float(_SUM(we[waste_ph]))
    return given, made_e, wasted, to_r


_PYTHON: dict[str, Callable[..., Any]] = {
    "controller_ahead": controller_ahead,
    "sync_block": sync_block,
}
