"""The receiving end of every lane of a channel under the link layer (docs/model.md,
"Receiving over a link").

A *lane* is one direction of one edge: lane h carries the messages that half-edge h receives
(H = 2E lanes, half-edges as ``server.network`` numbers them). Each message sent on a lane is
kept in a ring under the tick it was sent (server/ring.py, which the receiver extends: the
messages and their energies); ``Schedule.emit`` says when it arrives, or that it
is lost or not sent. At each tick the receiver gives what it feeds into the coupling: the
fresh *candidate* of the tick, or what its policy gives when there is none, scaled
(``scaling``), and damped by the passivity controller (``tdpa``). Every joule is accounted
for: what is in flight, what the reservoirs hold, what was given out and what the link
removed (``D``).

What each lane uses at each tick depends on when messages arrive, not on what they carry:
server/arrivals.py plans a block of ticks at once (``block_ticks`` when the receiver reads the
schedule itself, one tick when the arrivals come with ``send``), and a tick is then a gather
from the ring and a few energy sums. Only the passive-hold reservoirs and the controller need
per-tick arithmetic on the energies, on their own lanes. Counters, the energy given out and
the observers are summed from the plan when they are read.

Arrays: a message is shape (2, 2) (rows: q and xi parts; columns: x, y); lane-major arrays
(H, 2, 2) in ``receive``/``send``, V's row order (2H, 2) (part-major) in ``receive_rows``/
``send_rows``. A lane's scalars shape (H,). Energies are before the paper's 1/m, in m^2 as
``S_ch`` is.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server import arrivalkernel, arrivals, tickkernel
from server.arrivals import LaneKinds, Messages, Plan
from server.blocksums import BlockSums
from server.inflight import InFlight
from server.lanes import (
    EMPTY,
    HOLD,
    LOST,
    PASSIVE_HOLD,
    UNSENT,
    Emitter,
    LaneRules,
)
from server.passivity import Passivity
from server.ring import WIDE, Ring

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Most ticks planned at once when the receiver reads the schedule itself (fewer for many
#: lanes: ``block_ticks``), and the fewest.
BLOCK = 1024
BLOCK_MIN = 4
#: Most lanes x ticks in a block's plan arrays.
BLOCK_VALUES = 2**15


def block_ticks(lanes: int) -> int:
    """Ticks a block plans for ``lanes`` lanes: BLOCK, fewer for many lanes (a power of two
    >= BLOCK_MIN), so that a plan's arrays hold at most BLOCK_VALUES numbers each."""
    fit = max(1, BLOCK_VALUES // max(1, lanes))
    return int(min(BLOCK, max(BLOCK_MIN, 2 ** (fit.bit_length() - 1))))


class Receiver(Ring):
    """The receiving half of H lanes, fed one tick at a time: ``receive`` then ``send``.

    Parameters
    ----------
    rules : LaneRules
    depth, dt, offset, energetic, k
        As ``Ring``'s (states, not waves, are held when missing, with no energy kept; k is
        the tick of the next ``receive``).
    schedule : Emitter, optional
        When given, the receiver reads each tick's arrival offsets from it, BLOCK ticks
        ahead, and ``send``/``send_rows`` take the messages alone; else ``send`` takes them.
    block : int, optional
        Ticks planned at once with a schedule (default ``block_ticks(H)``).
    kernel : str, optional
        ``numpy`` or ``numba`` for the block's plan and sums (server/arrivalkernel.py,
        ``resolve``: the same bits either way); ``kernel`` says which it took.

    Attributes (lane arrays, shape (H,))
    ------------------------------------
    emitted, given : cumulative energies emitted by the sender (every wave, sent or not)
        and given out by the receiver, since the receiver was built.
    observer, observer_min : W_h now and its minimum: E_sent(newest received) - given.
    reservoir : R_h (passive-hold lanes).
    sent, lost, dropped, held, actions : counts. sigma_used : send tick of the last used.
    flight : float, energy in flight; dissipated : float, D.
    """

    def __init__(
        self,
        rules: LaneRules,
        depth: int,
        dt: float,
        offset: FloatArray,
        energetic: bool,
        k: int,
        schedule: Emitter | None = None,
        block: int = 0,
        kernel: str | None = None,
    ) -> None:
        h = rules.lanes
        self.kernel = arrivalkernel.resolve(kernel, h)
        self._block_sums = BlockSums(h, arrivalkernel.loop("block_sums", self.kernel))
        self._by_block = arrivalkernel.loop("by_block", self.kernel)
        self._planner = arrivalkernel.Planner().plan if self.kernel == "numba" else arrivals.plan
        compiled = tickkernel.loops() if self.kernel == "numba" else None
        self._sends_of = (
            (compiled["sends_blocks"], compiled["sends_file"]) if compiled is not None else None
        )
        self._sync_loop = tickkernel.loop("sync_block", self.kernel) or tickkernel.sync_numpy
        self._schedule = schedule
        self._block_set = int(block) or block_ticks(h)
        block_now = self._block_set if schedule is not None else 1
        super().__init__(h, depth, dt, offset, energetic, k, block_now)
        if h >= WIDE:  # the wide energies (numpy's order) by one loop
            self._file_loop = tickkernel.loop("file_tick", self.kernel)
        self._tick = tickkernel.loop("receive_tick", self.kernel) or tickkernel.receive_numpy
        self._buf = np.zeros(h)  # receive_tick's scratch
        # the energies each tick of the block gave (receive_tick's), for the block's sums
        self._gave: FloatArray = np.zeros((0, h))
        self._su = np.full(h, EMPTY, dtype=np.int64)
        self._newest = np.full(h, EMPTY, dtype=np.int64)
        self._given = np.zeros(h)
        self._seen = np.zeros(h)
        self._observer = np.zeros(h)
        self._observer_min = np.zeros(h)
        self._res = np.zeros(h)
        self._sent = np.zeros(h, dtype=np.int64)
        self._lost = np.zeros(h, dtype=np.int64)
        self._dropped = np.zeros(h, dtype=np.int64)
        self._held = np.zeros(h, dtype=np.int64)
        self.actions = np.zeros(h, dtype=np.int64)
        self._rsum = 0.0
        self._out_tmp = np.zeros((2 * h, 2))
        # (tick, lane) of every message of a block of P ticks, flat (P H,): a block's grid
        self._grid: IntArray = np.zeros((2, 0), dtype=np.int64)
        self._flight = InFlight(self._block, self._by_block)
        self._plan: Plan | None = None
        self._ri = self._si = self._ci = self._cs = 0  # ticks of the block received, sent, summed
        self._rows_off: IntArray = np.zeros((0, h), dtype=np.int64)
        self._ok: FloatArray = np.zeros((0, h))
        self._all_ok: list[bool] = []
        self._ph: BoolArray = np.zeros(h, dtype=np.bool_)
        self._eager = self._ahead = False
        self._free = 0
        self.set_rules(rules)

    # -- set-up ------------------------------------------------------------------------------

    def set_rules(self, rules: LaneRules, depth: int = 0) -> None:
        """New rules (a live change), with at least ``depth`` ring slots; what is in flight
        stays. A lane that leaves ``passive-hold`` gives its reservoir to D."""
        if rules.lanes != self._h:
            raise ValueError(f"rules: expected {self._h} lanes, got {rules.lanes}")
        self._rewind()
        if depth > self.depth:
            self._alloc(depth)
        res = self.reservoir
        ph = rules.policy == PASSIVE_HOLD
        if not self.energetic:
            ph = np.zeros(self._h, dtype=np.bool_)
        left = ~ph & self._ph
        self.dissipated += float(res[left].sum())
        res[left] = 0.0
        self.rules = rules
        self._ph = ph
        scal = rules.scaling.copy()
        hold = (rules.policy == HOLD) & ~scal
        every = np.ones(self._h, dtype=np.bool_)
        none = ~every
        if self.energetic:
            self._kinds = LaneKinds(scal, hold, hold, ph, ph & ~scal)
        else:
            self._kinds = LaneKinds(scal, every, none, none, none)
        tdpa = rules.tdpa & self.energetic
        self._tdpa_any = bool(tdpa.any())
        self._res = res
        self._rsum = float(res.sum())
        ahead = tickkernel.loop("controller_ahead", self.kernel)
        self._pas = Passivity(ph, tdpa, res, self._c_rows, self.actions, ahead)

    def preload(self, msgs: FloatArray, count: IntArray) -> None:
        """Put messages in flight as if sent before now: message i (0 = the oldest) of lane
        h arrives at tick k + i and was sent at k + i - count_h, for i < count_h.

        ``msgs`` shape (S, H, 2, 2), ``count`` shape (H,) with count <= S <= depth.
        Their energies count as emitted before now: in flight, and in each message's E_sent,
        but not in ``emitted`` (which counts from now, for the identity of docs/model.md).
        """
        s = msgs.shape[0]
        if s > self.depth or bool((count > s).any()):
            raise ValueError(f"preload: {s} messages for a ring of {self.depth}")
        self._rewind()
        k, lane, slots = self._k, self._lane, self._slots
        i = np.arange(s)[:, None]
        live = i < count[None, :]
        e = self._energy(msgs) * live  # (S, H)
        cum = np.cumsum(e, axis=0)
        si, li = np.nonzero(live)
        sig = k + si - count[li]
        slot = sig % slots.ring
        self._pool[slot, li] = msgs[si, li]
        self._epool[slot, li] = e[si, li]
        self._espool[slot, li] = cum[si, li] + self._esent[li]
        self._flight.add(Messages(sig, li, k + si, np.zeros(len(si))))
        last = cum[np.maximum(count - 1, 0), lane]
        self._esent = np.where(count > 0, last, 0.0) + self._esent
        self._esent0 = self._esent.copy()
        self.flight += float(e.sum())
        first = count > 0
        self._su = np.where(first, k - count - 1, self._su)
        self._pool[slots.held, first] = msgs[0, first]
        self._epool[slots.held, first] = e[0, first]

    def set_schedule(self, schedule: Emitter) -> None:
        """Read the arrivals of the messages sent from now on from ``schedule`` (a live
        change); what is in flight keeps its arrival tick."""
        self._rewind()
        self._schedule = schedule
        if self._block != self._block_set:
            self._block = self._block_set
            self._alloc(self.depth)
            flying = self._flight.all()
            self._flight = InFlight(self._block, self._by_block)
            self._flight.add(flying)

    # -- blocks ------------------------------------------------------------------------------

    def _rewind(self) -> None:
        """Sum up the ticks done and drop the rest of the plan (between ticks): what has
        not arrived goes back in flight, and what the schedule gave for ticks not yet sent
        is forgotten (it is read again, from the schedule then in force)."""
        pl = self._plan
        if pl is None:
            return
        self._sync()
        k = self._k
        if k < pl.k0 + pl.ticks:  # in the middle of the block (a live change)
            back = pl.messages.where(pl.messages.at >= k)
            flying = self._flight.all() + back
            self._flight = InFlight(self._block, self._by_block)
            self._flight.add(flying.where(flying.sig < k) if self._schedule else flying)
        self._plan = None

    def _next_block(self) -> None:
        """Plan the ticks from now (``block_ticks`` of them with a schedule, else this one)."""
        self._rewind()
        k0, p = self._k, self._block
        if self._schedule is not None:
            p = self._read_block(self._schedule, k0, p)
        msgs = self._flight.take(k0, p)
        live = bool((self._res[self._ph] != 0).any())
        pl = self._planner(
            k0, p, msgs, self._kinds, self._su, self._newest, self._slots, live, self._tdpa_any
        )
        self._plan = pl
        if len(self._gave) < pl.ticks:
            self._gave = np.zeros((pl.ticks, self._h))
        self._ri = self._si = self._ci = self._cs = 0
        self._eager = pl.special is not None
        # the controller alone (no reservoir may hold energy): test ticks ahead, run the
        # tick's arithmetic only where it acts; else every tick, with E_sent kept each tick
        self._ahead = self._eager and not pl.live
        self._free = 0  # block ticks before this are done by Passivity.ahead
        self._es_tick = self._eager and not self._ahead
        if self._eager:
            self._sum_esent()
            self._pas.start(pl, self._given, self._seen)

    def _read_block(self, schedule: Emitter, k0: int, p: int) -> int:
        """Puts the messages sent at ticks k0 .. k0 + p - 1 in flight; the ticks it read."""
        h = self._h
        off, fr = arrivals.read(schedule, k0, p, h)
        p = len(off)
        if self._sends_of is not None:  # the same messages, flags and filing, by two loops
            self._ok, all_ok = self._flight.add_sends(off, fr, k0, *self._sends_of)
            self._all_ok = all_ok.tolist()
            self._rows_off = off
            return p
        msgs, self._ok, self._all_ok, self._grid = tickkernel.sends_numpy(off, fr, k0, self._grid)
        self._flight.add(msgs)
        self._rows_off = off
        return p

    # -- the tick ------------------------------------------------------------------------------

    def receive_rows(self, out: FloatArray) -> None:
        """Write each lane's message for this tick into ``out``, shape (2H, 2) in V's row
        order (row c * H + h: part c of lane h), and account for everything that arrived."""
        pl = self._plan
        if pl is None or self._ri == pl.ticks:
            self._next_block()
            pl = self._plan
            assert pl is not None
        i = self._ri
        if not self.energetic:
            self._pool_rows.take(pl.rows[i], 0, out, "clip")
        else:
            ef, a, b = self._epool_flat, pl.cuts[i], pl.cuts[i + 1]
            if len(self._buf) < b - a:
                self._buf = np.zeros(b - a)
            # the gather, and the energy given (before the reservoirs and the controller):
            # the fresh waves and the made repeats; what arrived unused goes to D or to a
            # reservoir (tickkernel's receive_tick, or receive_numpy: the same bits)
            given, made, to_d, to_r = self._tick(
                self._pool_rows,
                pl.rows[i],
                out,
                ef,
                pl.planned[i],
                pl.made_ix[i],
                pl.made[i],
                pl.waste_ix[a:b],
                pl.waste_ph[a:b],
                pl.live,
                self._buf,
                self._gave[i],
            )
            to_d -= to_r
            self.flight -= given - made + to_d + to_r
            self.dissipated += to_d - made
            if self._eager and i >= self._free:
                pas = self._pas
                if self._ahead:
                    self._sum_esent()
                    self._free = pas.ahead(pl, i, ef, self._espool_flat)
                if i >= self._free:
                    out3 = out.reshape(2, self._h, 2)
                    self.dissipated += pas.tick(pl, i, a, b, ef, self._espool_flat, out3)
                    self._free = i + 1
                    if pl.live:
                        self._rsum = pas.rsum
        self._ri = i + 1

    def receive(self, out: FloatArray) -> None:
        """``receive_rows`` into ``out`` of shape (H, 2, 2), lane-major."""
        self.receive_rows(self._out_tmp)
        out[:] = self._out_tmp.reshape(2, self._h, 2).transpose(1, 0, 2)

    def send_rows(self, msgs: FloatArray) -> None:
        """File the messages emitted this tick, shape (2H, 2) in V's row order, the
        arrivals read from the schedule; then the next tick begins."""
        if self._schedule is None:
            raise ValueError("send_rows: the receiver has no schedule; use send with offsets")
        i = self._si
        self._file(msgs, self._all_ok[i], self._ok[i])
        self._si = i + 1

    def send(
        self,
        msgs: FloatArray,
        offsets: IntArray | None = None,
        arrival: FloatArray | None = None,
    ) -> None:
        """File the messages emitted this tick, shape (H, 2, 2), with ``Schedule.emit``'s
        arrival offsets (ticks, or LOST, UNSENT) and arrival times within their tick (s),
        or with none when the receiver reads its schedule; then the next tick begins."""
        if self._schedule is not None:
            if offsets is not None:
                raise ValueError("send: the receiver reads its schedule; give no offsets")
            self.send_rows(msgs.transpose(1, 0, 2).reshape(2 * self._h, 2))
            return
        if offsets is None or arrival is None:
            raise ValueError("send: expected the arrival offsets and times of this tick")
        k = self._k
        self._sent += offsets != UNSENT
        self._lost += offsets == LOST
        ok = offsets >= 1
        lanes = self._lane[ok]
        sig = np.full(len(lanes), k, dtype=np.int64)
        self._flight.add(Messages(sig, lanes, k + offsets[ok], arrival[ok]))
        rows = msgs.transpose(1, 0, 2).reshape(2 * self._h, 2)
        self._file(rows, bool(ok.all()), ok.astype(np.float64))
        self._si += 1

    # -- what was summed up ----------------------------------------------------------------

    def _sync(self) -> None:
        """Sum the counters, the energy given and the observers over the block's ticks done
        since the last sum: ``BlockSums``, then (the sums read the held slot) tickkernel's
        ``sync_block`` (or ``sync_numpy``): the counters and the held slot's copies."""
        self._sum_esent()
        pl = self._plan
        if pl is None:
            return
        a, b = self._ci, self._ri
        cs, si = (self._cs, self._si) if self._schedule is not None else (0, 0)
        if b > a and self.energetic:
            pas = self._pas
            own = (pas.lanes, pas.given[a + 1 : b + 1]) if self._eager else None
            self._given, self._seen, self._observer = self._block_sums.run(
                pl.planned[a:b],
                pl.newest[a:b],
                self._epool_flat,
                self._espool_flat,
                self._given,
                self._observer_min,
                own,
                self._gave[a:b],
            )
            self._espool[self._slots.held] = self._seen
            if self._eager:
                self._res[pas.lanes] = pas.res
        at = max(b - 1, 0)
        su, newest = self._sync_loop(
            self._rows_off[cs:si],
            self._sent,
            self._lost,
            pl.fresh,
            a,
            b,
            self._held,
            pl.waste_lane[pl.cuts[a] : pl.cuts[b]] if b > a else pl.waste_lane[:0],
            self._dropped,
            pl.last[at],
            pl.cand,
            pl.sigma_used0,
            pl.newest_sig[at],
            self._pool_rows,
            self._epool_flat,
            self._slots.mask,
            self._slots.held,
        )
        if self._schedule is not None:
            self._cs = si
        if b > a:
            self._su, self._newest, self._ci = su, newest, b

    @property
    def given(self) -> FloatArray:
        self._sync()
        return self._given.copy()

    @property
    def observer(self) -> FloatArray:
        self._sync()
        return self._observer.copy()

    @property
    def observer_min(self) -> FloatArray:
        self._sync()
        return self._observer_min.copy()

    @property
    def reservoir(self) -> FloatArray:
        self._sync()
        return self._res.copy()

    @property
    def sigma_used(self) -> IntArray:
        self._sync()
        return self._su.copy()

    @property
    def sent(self) -> IntArray:
        """Shape (H,): messages sent on each lane (lost or not)."""
        self._sync()
        return self._sent.copy()

    @property
    def lost(self) -> IntArray:
        self._sync()
        return self._lost.copy()

    @property
    def dropped(self) -> IntArray:
        self._sync()
        return self._dropped.copy()

    @property
    def held(self) -> IntArray:
        self._sync()
        return self._held.copy()

    @property
    def stored(self) -> float:
        """What the channel stores: in flight plus the reservoirs (before 1/m)."""
        return self.flight + self._rsum
