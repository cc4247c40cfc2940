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
and its energy) and the zero slot (c, energy 0). A message is 2 rows of V's layout (q and xi
parts), lane h of part p at row (slot * 2 + p) * H + h; an energy at slot * H + h.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.lanes import EMPTY

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Slots:
    """The pools' layout: ``ring`` slots of messages by send tick, then the held slot and the
    zero slot; H lanes."""

    ring: int
    lanes: int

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
        return Messages(
            np.concatenate([self.sig, other.sig]),
            np.concatenate([self.lane, other.lane]),
            np.concatenate([self.at, other.at]),
            np.concatenate([self.fr, other.fr]),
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
class Plan:
    """The block of ticks k0 .. k0 + P - 1, arrays of shape (P, ...) indexed by tick.

    rows : (P, 2H) pool rows of each lane's message, unscaled (V's message rows' order).
    fresh : (P, H) whether the lane used a fresh candidate.
    cand : (P, H) the candidate's send tick (EMPTY when none arrived).
    gap : (P, H) sigma_k - sigma_{k-1} - 1 of a fresh candidate after the last used (ticks;
        what a scaled wave may be paid for above f = 1), 0 elsewhere.
    sigma_used : (P, H) the send tick of the last message used, after each tick.
    dropped : (P, H) messages that arrived and were not used (extras, stale candidates).
    planned : (P, H) energy pool index of what each lane gives before the reservoir and the
        controller: its fresh candidate, its last message again on a made repeat, else zero.
    used, prev : (P, H) energy pool index of the fresh candidate (else zero), and of the last
        message used before the tick (what a repeat gives again).
    newest_sig, newest : (P, H) the send tick of the newest message received so far, and its
        index in the pool of E_sent (the held slot there: the lane's ``seen`` at the block's
        start, when nothing newer came in the block).
    energy : per tick, (indices into the energy pool, weights shape (K, 2)): the tick's
        change of the energy in flight and of D is energies[indices] @ weights.
    waste : per tick, (energy pool indices, lane) of what arrived unused on a passive-hold
        lane (into its reservoir).
    messages : what arrives in the block.
    live : whether a passive-hold reservoir may hold energy in the block (its repeats then
        follow the reservoir; else they give c).
    """

    k0: int
    rows: IntArray
    fresh: BoolArray
    cand: IntArray
    gap: FloatArray
    sigma_used: IntArray
    dropped: IntArray
    planned: IntArray
    used: IntArray
    prev: IntArray
    newest_sig: IntArray
    newest: IntArray
    energy: list[tuple[IntArray, FloatArray]]
    waste: list[tuple[IntArray, IntArray]]
    messages: Messages
    live: bool

    @property
    def ticks(self) -> int:
        return len(self.fresh)


def plan(
    k0: int,
    ticks: int,
    msgs: Messages,
    kinds: LaneKinds,
    sigma_used: IntArray,
    newest: IntArray,
    slots: Slots,
    live: bool,
) -> Plan:
    """The plan of ticks k0 .. k0 + ticks - 1 for ``msgs``, every message arriving in them.

    ``sigma_used`` and ``newest`` (shape (H,)): each lane's send tick of the last message
    used and of the newest one received, before k0 (EMPTY for none). ``live``: whether a
    passive-hold reservoir holds energy now (else the plan's ``live`` says whether one gets
    some in the block).
    """
    h, p, r = slots.lanes, ticks, slots.ring
    lane_ix = np.arange(h)
    t = msgs.at - k0
    cell = t * h + msgs.lane
    size = p * h
    scal_m = kinds.scaling[msgs.lane]
    # The candidate: the newest sent with scaling, else the last to arrive (the later
    # sent on a tie).
    key = np.where(scal_m, 0.0, msgs.fr)
    best = np.full(size, -np.inf)
    np.maximum.at(best, cell, key)
    top = key == best[cell]
    cand_f = np.full(size, EMPTY, dtype=np.int64)
    np.maximum.at(cand_f, cell[top], msgs.sig[top])
    is_cand = top & (msgs.sig == cand_f[cell])
    newest_f = np.full(size, EMPTY, dtype=np.int64)
    np.maximum.at(newest_f, cell, msgs.sig)
    count = np.bincount(cell, minlength=size).reshape(p, h)
    cand = cand_f.reshape(p, h)
    has = cand != EMPTY

    # Fresh: any candidate, or with scaling one newer than every one used before.
    running = np.maximum.accumulate(np.vstack([sigma_used[None, :], cand]), axis=0)
    before = running[:-1]
    fresh = has & (~kinds.scaling | (cand > before))
    used_m = is_cand & fresh.reshape(-1)[cell]
    ph_m = kinds.ph[msgs.lane]
    wmask = ~used_m & ph_m
    live = live or bool(wmask.any())

    rows_ix = np.where(fresh, np.arange(p)[:, None], -1)
    last = np.maximum.accumulate(rows_ix, axis=0)
    su = np.where(last >= 0, np.take_along_axis(cand, np.maximum(last, 0), axis=0), sigma_used)
    # the last message used before each tick (at a fresh tick, the one before it)
    last_before = np.vstack([np.full((1, h), -1), last[:-1]])
    prev_sig = np.take_along_axis(cand, np.maximum(last_before, 0), axis=0)
    prev_slot = np.where(last_before >= 0, prev_sig % r, slots.held)
    cand_slot = cand % r
    not_fresh = ~fresh
    repeats = kinds.repeat | kinds.ph_repeat if live else kinds.repeat
    slot = np.where(fresh, cand_slot, np.where(not_fresh & repeats, prev_slot, slots.zero))
    rows = ((slot[:, None, :] * 2 + np.array([[0], [1]])) * h + lane_ix).reshape(p, 2 * h)
    made = not_fresh & kinds.made
    used = np.where(fresh, cand_slot, slots.zero) * h + lane_ix
    prev = prev_slot * h + lane_ix
    planned = np.where(made, prev, used)
    gap = np.where(fresh & kinds.scaling, cand - before - 1, 0).astype(np.float64)
    newest_run = np.maximum.accumulate(
        np.vstack([newest[None, :], newest_f.reshape(p, h)]), axis=0
    )[1:]
    newest_ix = np.where(newest_run > newest, newest_run % r, slots.held) * h + lane_ix

    # Energies by tick: every arrival leaves the flight; what is not used goes to D (or to
    # a passive-hold reservoir); a made repeat takes its energy out of D.
    eix = (msgs.sig % r) * h + msgs.lane
    mt, ml = np.nonzero(made)
    n = len(t)
    weights = np.zeros((n + len(mt), 2))
    weights[:n, 0] = -1.0
    weights[:n, 1] = ~used_m & ~ph_m
    weights[n:, 1] = -1.0
    energy = _by_tick(np.concatenate([t, mt]), p, np.concatenate([eix, prev[mt, ml]]), weights)
    waste = _by_tick(t[wmask], p, eix[wmask], msgs.lane[wmask])
    return Plan(
        k0,
        rows,
        fresh,
        cand,
        gap,
        su,
        count - fresh,
        planned,
        used,
        prev,
        newest_run,
        newest_ix,
        energy,
        waste,
        msgs,
        live,
    )


def _by_tick(
    tick: IntArray, ticks: int, index: IntArray, values: NDArray[Any]
) -> list[tuple[IntArray, NDArray[Any]]]:
    """(index, values) split by tick, ticks 0 .. ticks - 1, each in its original order."""
    if ticks == 1:
        return [(index, values)]
    order = np.argsort(tick.astype(np.int32), kind="stable")
    cuts = np.cumsum(np.bincount(tick, minlength=ticks))[:-1]
    return list(zip(np.split(index[order], cuts), np.split(values[order], cuts), strict=True))
