"""What each lane of a receiver uses at each tick of a block, decided from the arrivals alone
(docs/model.md, "Receiving over a link").

Which message a lane feeds into the coupling at tick k (the fresh candidate, the last one
used again, or the zero wave c), which messages it drops and how many ticks it holds depend
only on when messages arrive, never on what they carry. So ``plan`` decides a block of P ticks
at once, vectorised over the block's messages, and the receiver's tick (server/receiver.py)
is a gather from its ring with these indices plus a few energy sums. Only the reservoir of
``passive-hold`` and the passivity controller depend on the energies; the plan gives the
receiver what it needs to do that arithmetic tick by tick on those lanes alone.

Indices are into the receiver's pools (``Slots``): the ring of messages by send tick
(slot sigma % R), then the held slot (each lane's last used message as of the block's start,
and its energy) and the zero slot (c, energy 0). A message is 2 rows of 2 floats (q and xi
parts) in its (slot, lane) cell of ``CELL_ROWS`` rows: lane h of part p at row
(slot * H + h) * CELL_ROWS + p; an energy at slot * H + h.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.lanes import EMPTY, Emitter

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Rows of 2 floats in each (slot, lane) cell of a receiver's message pool: the message's two
#: parts (q, xi) side by side, so that a lane's message is one cache line, not two
#: (server/ring.py). Compiled into the loops of arrivalkernel, tickkernel and tickjit, whose
#: disk cache does not see a change here: touch those files when changing it.
CELL_ROWS = 2
#: ``accumulate_rows`` goes row by row when the rows are at least this many times longer than
#: there are rows (numpy's accumulate along axis 0 runs an inner loop per column).
ROW_BY_ROW = 8


def accumulate_rows(
    ufunc: np.ufunc, a: NDArray[Any], out: NDArray[Any] | None = None
) -> NDArray[Any]:
    """``ufunc.accumulate(a, axis=0)`` (a running maximum or sum down the rows of a 2-D
    ``a``, each column in order), into ``out`` when given: the same numbers either way.
    Row by row for wide, short arrays (a block of many lanes), where numpy's own loop, one
    per column, costs several times more (docs/links.md, "Speed")."""
    rows, cols = a.shape
    if out is None:
        out = np.empty_like(a)
    if cols < ROW_BY_ROW * rows:
        ufunc.accumulate(a, axis=0, out=out)
        return out
    if rows:
        out[0] = a[0]
    for i in range(1, rows):
        ufunc(out[i - 1], a[i], out=out[i])
    return out


@dataclass(frozen=True)
class Slots:
    """The pools' layout: ``ring`` slots of messages by send tick (a power of two), then the
    held slot and the zero slot; H lanes."""

    ring: int
    lanes: int

    def __post_init__(self) -> None:
        if self.ring & (self.ring - 1):
            raise ValueError(f"ring: expected a power of two, got {self.ring}")

    @property
    def mask(self) -> int:
        """sigma & mask is sigma's ring slot (the ring is a power of two: no division)."""
        return self.ring - 1

    @property
    def held(self) -> int:
        return self.ring

    @property
    def zero(self) -> int:
        return self.ring + 1


@dataclass(frozen=True)
class Messages:
    """Messages in flight, shape (N,) each: send tick, lane, arrival tick, arrival time within
    the arrival tick (s)."""

    sig: IntArray
    lane: IntArray
    at: IntArray
    fr: FloatArray

    @classmethod
    def none(cls) -> Messages:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, z, z, np.zeros(0))

    def where(self, keep: BoolArray) -> Messages:
        return Messages(self.sig[keep], self.lane[keep], self.at[keep], self.fr[keep])

    def __add__(self, other: Messages) -> Messages:
        return Messages.joined([self, other])

    @classmethod
    def joined(cls, parts: list[Messages]) -> Messages:
        """The parts one after another, in arrays of their own (none: no messages)."""
        if not parts:
            return cls.none()
        return cls(
            np.concatenate([m.sig for m in parts]),
            np.concatenate([m.lane for m in parts]),
            np.concatenate([m.at for m in parts]),
            np.concatenate([m.fr for m in parts]),
        )


@dataclass(frozen=True)
class LaneKinds:
    """Which lanes do what, shape (H,) each: ``scaling``; ``repeat``, the lanes that give
    their last message again when nothing fresh came (hold without scaling; every lane for
    states); ``made``, the repeats whose energy is made (hold on waves); ``ph``, passive-hold
    lanes, whose unused arrivals go to their reservoir, not to D; ``ph_repeat``, the
    passive-hold lanes without scaling, which repeat (scaled by what their reservoir pays)
    when it may hold energy, and else give c (an empty reservoir pays nothing)."""

    scaling: BoolArray
    repeat: BoolArray
    made: BoolArray
    ph: BoolArray
    ph_repeat: BoolArray


@dataclass(frozen=True)
class Special:
    """What the passive-hold and controlled lanes need at each tick, shape (P, H) each:
    energy pool indices of the fresh candidate (else zero) and of the last message used
    before the tick (what a repeat gives again); the gap sigma_k - sigma_{k-1} - 1 of a
    fresh candidate after the last used (ticks), 0 elsewhere; where a passive-hold repeat
    is due."""

    used: IntArray
    prev: IntArray
    gap: FloatArray
    ph_repeat: BoolArray


@dataclass(frozen=True)
class Plan:
    """The block of ticks k0 .. k0 + P - 1, arrays of shape (P, ...) indexed by tick.

    rows : (P, 2H) pool rows of each lane's message, unscaled (V's message rows' order).
    fresh : (P, H) whether the lane used a fresh candidate.
    cand : (P, H) the candidate's send tick (EMPTY when none arrived).
    last : (P, H) the block tick of the last fresh candidate so far (-1: none in the block).
    planned : (P, H) energy pool index of what each lane gives before the reservoir and the
        controller: its fresh candidate, its last message again on a made repeat, else zero.
    made : per tick, whether a made repeat happens (then ``made_ix`` (P, H) indexes its
        energy, else zero).
    newest_sig, newest : (P, H) the send tick of the newest message received so far, and its
        index in the pool of E_sent (the held slot there: the lane's ``seen`` at the block's
        start, when nothing newer came in the block).
    waste_ix, waste_lane, waste_ph : what arrived unused, ordered by tick (energy pool index,
        lane, whether the lane is passive-hold: then it goes to the reservoir, else to D);
        tick i's are ``cuts[i]:cuts[i + 1]``.
    sigma_used0 : (H,) the lanes' sigma_used before k0.
    special : the arrays of the lanes whose energies need arithmetic, or None.
    messages : what arrives in the block.
    live : whether a passive-hold reservoir may hold energy in the block (its repeats then
        follow the reservoir; else they give c).
    count : (P, H) messages that arrived (derived when read: no tick reads it).

    Integer arrays are int64, or (the compiled plan, server/arrivalkernel.py) the pool
    indices and ``last`` int32 where they fit: the same numbers.
    """

    k0: int
    ticks: int
    rows: IntArray
    fresh: BoolArray
    cand: IntArray
    last: IntArray
    planned: IntArray
    made: list[bool]
    made_ix: IntArray
    newest_sig: IntArray
    newest: IntArray
    waste_ix: IntArray
    waste_lane: IntArray
    waste_ph: BoolArray
    cuts: list[int]
    sigma_used0: IntArray
    special: Special | None
    messages: Messages
    live: bool

    @property
    def count(self) -> IntArray:
        p, h = self.fresh.shape
        cell = (self.messages.at - self.k0) * h + self.messages.lane
        return np.bincount(cell, minlength=p * h).reshape(p, h)


def plan(
    k0: int,
    ticks: int,
    msgs: Messages,
    kinds: LaneKinds,
    sigma_used: IntArray,
    newest: IntArray,
    slots: Slots,
    live: bool,
    tdpa: bool,
) -> Plan:
    """The plan of ticks k0 .. k0 + ticks - 1 for ``msgs``, every message arriving in them.

    ``sigma_used`` and ``newest`` (shape (H,)): each lane's send tick of the last message
    used and of the newest one received, before k0 (EMPTY for none). ``live``: whether a
    passive-hold reservoir holds energy now (the plan's ``live`` says too whether one gets
    some in the block); ``tdpa``: whether a lane is controlled (the plan then has
    ``special``, as it has when live).
    """
    h, p, r = slots.lanes, ticks, slots.mask
    lane_ix = np.arange(h)
    t = msgs.at - k0
    cell = t * h + msgs.lane
    size = p * h
    count_f = np.bincount(cell, minlength=size)
    if len(cell) == 0 or count_f.max() <= 1:  # one message a cell at most: it is the one
        cand_f = np.full(size, EMPTY, dtype=np.int64)
        cand_f[cell] = msgs.sig
        newest_f = cand_f
        is_cand = np.ones(len(cell), dtype=np.bool_)
    else:
        # a cell's message's sig, EMPTY for -1 (none): index -1 is the EMPTY appended
        sig_or_empty = np.append(msgs.sig, EMPTY)
        got = best_of_cells(cell, size, msgs.sig)
        newest_f = sig_or_empty[got]
        # The candidate: the newest sent with scaling, else the last to arrive (the later
        # sent on a tie).
        if not kinds.scaling.any():
            win = best_of_cells(cell, size, msgs.sig, msgs.fr)
        elif kinds.scaling.all():  # every key equal: the newest sent, as ``got``
            win = got
        else:
            key = np.where(kinds.scaling[msgs.lane], 0.0, msgs.fr)
            win = best_of_cells(cell, size, msgs.sig, key)
        cand_f = sig_or_empty[win]
        is_cand = win[cell] == np.arange(len(cell))
    cand = cand_f.reshape(p, h)
    has = cand != EMPTY

    # Fresh: any candidate, or with scaling one newer than every one used before.
    if kinds.scaling.any():
        running = np.maximum(accumulate_rows(np.maximum, cand), sigma_used)
        before = np.vstack([sigma_used[None, :], running[:-1]])
        fresh = has & (~kinds.scaling | (cand > before))
    else:
        fresh = has
    used_m = is_cand & fresh.reshape(-1)[cell]
    wmask = ~used_m
    ph_m = kinds.ph[msgs.lane]
    live = live or bool((wmask & ph_m).any())

    last = accumulate_rows(np.maximum, np.where(fresh, np.arange(p)[:, None], -1))
    cand_slot = cand & r
    not_fresh = ~fresh
    repeats = kinds.repeat | kinds.ph_repeat if live else kinds.repeat
    special_due = tdpa or live
    if special_due or bool(repeats.any()):
        # the last message used before each tick (at a fresh tick, the one before it)
        last_before = np.vstack([np.full((1, h), -1), last[:-1]])
        prev_sig = np.take_along_axis(cand, np.maximum(last_before, 0), axis=0)
        prev_slot = np.where(last_before >= 0, prev_sig & r, slots.held)
        slot = np.where(fresh, cand_slot, np.where(not_fresh & repeats, prev_slot, slots.zero))
        used = np.where(fresh, cand_slot, slots.zero) * h + lane_ix
        prev = prev_slot * h + lane_ix
    else:  # nothing repeats and nothing needs the last wave: a fresh candidate, else c
        slot = np.where(fresh, cand_slot, slots.zero)
        used = prev = slot * h + lane_ix
    base = (slot * h + lane_ix) * CELL_ROWS
    rows = np.empty((p, 2, h), dtype=np.int64)
    rows[:, 0] = base
    np.add(base, 1, out=rows[:, 1])
    if kinds.made.any():  # made repeats (``made`` is within ``repeat``: prev is there)
        made = not_fresh & kinds.made
        made_any = made.any(axis=1)
        planned = np.where(made, prev, used) if made_any.any() else used
        made_ix = np.where(made, prev, slots.zero * h + lane_ix)
    else:
        made_any = np.zeros(p, dtype=np.bool_)
        planned = made_ix = used  # made_ix is read only at a tick with a made repeat
    newest_run = np.maximum(accumulate_rows(np.maximum, newest_f.reshape(p, h)), newest)
    newest_ix = np.where(newest_run > newest, newest_run & r, slots.held) * h + lane_ix

    # What arrived unused, by tick (few: extras and stale candidates).
    wsel = np.flatnonzero(wmask)
    wt = t[wsel]
    order = np.argsort(wt.astype(np.int16 if p < 2**15 else np.int64), kind="stable")
    wsel = wsel[order]
    cuts = np.concatenate([[0], np.cumsum(np.bincount(wt, minlength=p))]).tolist()
    special = None
    if special_due:
        gap = np.zeros((p, h))
        if kinds.scaling.any():
            gap = np.where(fresh & kinds.scaling, cand - before - 1, 0).astype(np.float64)
        special = Special(used, prev, gap, not_fresh & kinds.ph_repeat)
    return Plan(
        k0,
        p,
        rows.reshape(p, 2 * h),
        fresh,
        cand,
        last,
        planned,
        made_any.tolist(),
        made_ix,
        newest_run,
        newest_ix,
        (msgs.sig[wsel] & r) * h + msgs.lane[wsel],
        msgs.lane[wsel],
        ph_m[wsel],
        cuts,
        sigma_used,
        special,
        msgs,
        live,
    )


def best_of_cells(
    cell: IntArray, size: int, sig: IntArray, key: FloatArray | None = None
) -> IntArray:
    """Shape (size,): the index of each cell's message with the largest ``key``, the largest
    ``sig`` on a tie (no key: the largest ``sig``), -1 for a cell that got none; ``cell``,
    ``sig``, ``key`` shape (N,), the sigs of one cell distinct.

    One scatter gives each cell one of its messages; the messages that beat their cell's are
    scattered again, until none does: each round the cells' winners get strictly better, so
    a cell of c messages takes at most c rounds, and the few crowded cells alone run long.
    Several times cheaper than numpy's ``maximum.at`` (docs/links.md, "Speed")."""
    win = np.full(size, -1, dtype=np.int64)
    every = np.arange(len(cell))
    win[cell] = every
    # the first round's contenders: the messages that lost the first scatter (a winner
    # never beats itself)
    todo = np.flatnonzero(win[cell] != every)
    while len(todo):
        w = win[cell[todo]]
        s_new, s_old = sig[todo], sig[w]
        if key is None:
            beats = s_new > s_old
        else:
            k_new, k_old = key[todo], key[w]
            beats = (k_new > k_old) | ((k_new == k_old) & (s_new > s_old))
        todo = todo[beats]
        win[cell[todo]] = todo
    return win


def read(schedule: Emitter, k0: int, ticks: int, lanes: int) -> tuple[IntArray, FloatArray]:
    """The schedule's arrivals for the messages sent at ticks k0 .. k0 + ticks - 1, shape
    (ticks, lanes) each (``Schedule.block`` when it has one, else ``emit`` tick by tick; a
    schedule of given rows that ends gives fewer ticks, at least one)."""
    block = getattr(schedule, "block", None)
    if block is not None:
        got: tuple[IntArray, FloatArray] = block(k0, ticks)
        return got
    off = np.empty((ticks, lanes), dtype=np.int64)
    fr = np.empty((ticks, lanes))
    for i in range(ticks):
        try:
            off[i], fr[i] = schedule.emit(k0 + i)
        except IndexError:  # rows that end (tests): plan fewer ticks
            if i == 0:
                raise
            return off[:i], fr[:i]
    return off, fr
