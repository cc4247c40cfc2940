"""The receiving end of every lane of a channel under the link layer (docs/model.md,
"Receiving over a link").

A *lane* is one direction of one edge: lane h carries the messages that half-edge h receives
(H = 2E lanes, half-edges as ``server.network`` numbers them). Each message sent on a lane is
filed in a ring under the tick it arrives (``Schedule.emit`` says when, or that it is lost or
not sent). At each tick the receiver picks what it feeds into the coupling: the fresh
*candidate* of the tick, or what its policy gives when there is none, scaled (``scaling``),
and damped by the passivity controller (``tdpa``). Every joule is accounted for: what is in
flight, what the reservoirs hold, what was given out and what the link removed (``D``).

Arrays are lane-major: a message is shape (2, 2) (rows: q and xi parts; columns: x, y), a
lane's scalars shape (H,). Energies are before the paper's 1/m, in m^2 as ``S_ch`` is.
No Python loop over lanes: every rule is a mask over all lanes at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from server.scenario import Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: The receiver policies, by code (``LaneRules.policy``).
POLICIES = ("zero", "hold", "passive-hold")
ZERO, HOLD, PASSIVE_HOLD = 0, 1, 2
#: Arrival offsets of ``Schedule.emit`` (server.links): a lost message, a message not sent.
LOST, UNSENT = -1, 0
#: The controller acts only when a wave would overdraw the observer by more than this share
#: of what the lane has received: the sender's and the receiver's running sums of the same
#: energies differ by rounding, and a lossless link must be left untouched.
TDPA_SLACK = 1e-12
#: The send tick of an empty ring slot (below any real send tick).
EMPTY = -(2**62)


class Emitter(Protocol):
    """What the receiver needs of ``server.links.Schedule``."""

    def emit(self, k: int) -> tuple[IntArray, FloatArray]: ...


@dataclass(frozen=True)
class LaneRules:
    """What each lane's receiver does, shape (H,) each.

    policy : int codes into ``POLICIES``; scaling, tdpa : bool.
    """

    policy: IntArray
    scaling: BoolArray
    tdpa: BoolArray

    @classmethod
    def for_edges(
        cls, policy: Sequence[str], scaling: Sequence[bool], tdpa: Sequence[bool]
    ) -> LaneRules:
        """Rules from one value per edge; both lanes of an edge get its value."""
        bad = [p for p in policy if p not in POLICIES]
        if bad:
            raise ValueError(f"channel.policy: expected one of {POLICIES}, got {bad[0]!r}")
        if not len(policy) == len(scaling) == len(tdpa):
            raise ValueError(
                "channel.policy/scaling/tdpa: expected one value per edge each, got "
                f"{len(policy)}, {len(scaling)}, {len(tdpa)}"
            )
        codes = np.array([POLICIES.index(p) for p in policy], dtype=np.int64)
        sc = np.array(scaling, dtype=np.bool_)
        td = np.array(tdpa, dtype=np.bool_)
        return cls(np.tile(codes, 2), np.tile(sc, 2), np.tile(td, 2))

    @classmethod
    def uniform(cls, lanes: int, policy: str, scaling: bool, tdpa: bool) -> LaneRules:
        """The same rules on every lane of ``lanes`` (two per edge)."""
        e = lanes // 2
        return cls.for_edges([policy] * e, [scaling] * e, [tdpa] * e)

    @property
    def lanes(self) -> int:
        return len(self.policy)


@dataclass(frozen=True)
class Links:
    """A channel's link layer: when messages arrive (``schedule``, whose offsets never
    exceed ``max_ticks``) and what each lane's receiver does (``rules``)."""

    schedule: Emitter
    max_ticks: int
    rules: LaneRules

    @classmethod
    def for_scenario(cls, s: Scenario, start: int = 0) -> Links:
        """The link layer of scenario ``s``'s channel, its schedule starting at tick
        ``start`` (a live change builds it from the current tick)."""
        from server import links

        spec = links.LinkSpec.for_channel(s)
        schedule = links.Schedule(spec, s.sim.dt, links.seed(s, "channel"), start=start)
        ch, e = s.channel, len(s.edge_list())

        def per_edge(value: object) -> list[Any]:
            return list(value) if isinstance(value, list) else [value] * e

        rules = LaneRules.for_edges(per_edge(ch.policy), per_edge(ch.scaling), per_edge(ch.tdpa))
        return cls(schedule, spec.max_ticks, rules)


class Receiver:
    """The receiving half of H lanes, fed one tick at a time: ``receive`` then ``send``.

    Parameters
    ----------
    rules : LaneRules
    depth : int
        Ring slots: at least the largest arrival offset of any message (ticks).
    dt : float
        Tick period h (s).
    offset : array with shape (H, 2, 2)
        c_h, each lane's rest wave (the zero of its energy): e(m) = (h/2)|m - c_h|^2.
    energetic : bool
        Whether messages are waves with an energy (``scattering``); else states
        (``delayed``), which are held when missing, with no energy kept.
    k : int
        The tick of the next ``receive``.

    Attributes (lane arrays, shape (H,))
    ------------------------------------
    emitted, given : cumulative energies emitted by the sender (every wave, sent or not)
        and given out by the receiver, since the receiver was built.
    observer, observer_min : W_h now and its minimum: E_sent(newest received) - given.
    reservoir : R_h (passive-hold lanes).
    sent, lost, dropped, held, actions : counts.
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
    ) -> None:
        h = rules.lanes
        if offset.shape != (h, 2, 2):
            raise ValueError(f"offset: expected shape ({h}, 2, 2), got {offset.shape}")
        self.dt = float(dt)
        self.energetic = energetic
        self._c = np.asarray(offset, dtype=np.float64)
        self._half = 0.5 * self.dt
        self._k = k
        self._lane = np.arange(h)
        self._zeros = np.zeros(h)
        self.depth = 0
        self._msg: FloatArray = np.zeros((0, h, 2, 2))
        self._sig: IntArray = np.zeros((0, h), dtype=np.int64)
        self._xn: IntArray = np.zeros((0, h), dtype=np.int64)
        self._fl: FloatArray = np.zeros((4, 0, h))
        self._dirty: BoolArray = np.zeros(0, dtype=np.bool_)
        self._alloc(max(int(depth), 1))
        self.sigma_used = np.full(h, EMPTY, dtype=np.int64)
        self.m_prev = self._c.copy()
        self.e_prev = np.zeros(h)
        self.esent = np.zeros(h)  # what the next message carries: E_sent so far
        self.seen = np.zeros(h)  # E_sent of the newest message received
        self._esent0 = np.zeros(h)  # E_sent of the messages preloaded
        self.given = np.zeros(h)
        self.reservoir = np.zeros(h)
        self.observer = np.zeros(h)
        self.observer_min = np.zeros(h)
        self._sent = np.zeros(h, dtype=np.int64)
        self._sent_all = 0  # ticks on which every lane sent (counted once, not per lane)
        self._at = np.zeros(h, dtype=np.int64)
        self.lost = np.zeros(h, dtype=np.int64)
        self.dropped = np.zeros(h, dtype=np.int64)
        self.held = np.zeros(h, dtype=np.int64)
        self.actions = np.zeros(h, dtype=np.int64)
        self.flight = 0.0
        self.dissipated = 0.0
        self._ph: BoolArray = np.zeros(h, dtype=np.bool_)
        self.set_rules(rules)

    # -- set-up ------------------------------------------------------------------------------

    def _alloc(self, depth: int) -> None:
        """A ring of ``depth`` slots, keeping what is filed in the current one (a resize)."""
        h = len(self._lane)
        msg = np.zeros((depth, h, 2, 2))
        sig = np.full((depth, h), EMPTY, dtype=np.int64)
        extra_n = np.zeros((depth, h), dtype=np.int64)
        # per field, slot and lane: the candidate's arrival time, its energy; the extras'
        # energy; the newest E_sent that arrived
        fl = np.zeros((4, depth, h))
        dirty = np.zeros(depth, dtype=np.bool_)  # a slot with extras filed
        if self.depth:
            # Every message in flight arrives within the old depth: move each to its tick.
            ticks = self._k + np.arange(self.depth)
            old, new = ticks % self.depth, ticks % depth
            msg[new], sig[new], extra_n[new], fl[:, new], dirty[new] = (
                self._msg[old],
                self._sig[old],
                self._xn[old],
                self._fl[:, old],
                self._dirty[old],
            )
        self.depth = depth
        self._msg, self._sig, self._xn, self._fl = msg, sig, extra_n, fl
        self._dirty = dirty
        # Flat views, for filing by slot * H + lane (1-d indexing is the cheap kind).
        self._msg_f = msg.reshape(-1, 2, 2)
        self._sig_f = sig.reshape(-1)
        self._xn_f = extra_n.reshape(-1)
        self._frac_f, self._e_f, self._xe_f, self._es_f = (f.reshape(-1) for f in fl)

    def set_rules(self, rules: LaneRules, depth: int = 0) -> None:
        """New rules (a live change), with at least ``depth`` ring slots; what is in flight
        stays. A lane that leaves ``passive-hold`` gives its reservoir to D."""
        if rules.lanes != len(self._lane):
            raise ValueError(f"rules: expected {len(self._lane)} lanes, got {rules.lanes}")
        if depth > self.depth:
            self._alloc(depth)
        ph = rules.policy == PASSIVE_HOLD
        left = ~ph & self._ph
        self.dissipated += float(self.reservoir[left].sum())
        self.reservoir[left] = 0.0
        self.rules = rules
        self._ph = ph
        self._scal = rules.scaling.copy()
        self._tdpa = rules.tdpa.copy()
        self._hold = rules.policy == HOLD
        # With scaling a repeat has f = 0: no policy repeats.
        self._repeat = (self._hold | ph) & ~self._scal
        self._amp = ph & self._scal
        self._plain = not bool(self._amp.any() or self._tdpa.any())
        self._keep_prev = bool(self._repeat.any()) or not self.energetic
        self._any = (
            bool(self._scal.any()),
            bool(self._repeat.any()),
            bool((self._hold & ~self._scal).any()),
            bool((ph & ~self._scal).any()),
            bool(self._amp.any()),
            bool(self._tdpa.any()),
            bool(ph.any()),
        )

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
        k, lane = self._k, self._lane
        i = np.arange(s)[:, None]
        live = i < count[None, :]
        e = self._energy(msgs) * live  # (S, H)
        cum = np.cumsum(e, axis=0)
        slot = (k + i) % self.depth
        si, li = np.nonzero(live)
        at = slot[si, 0]
        self._msg[at, li] = msgs[si, li]
        self._sig[at, li] = k + si - count[li]
        self._fl[1, at, li] = e[si, li]
        self._fl[3, at, li] = cum[si, li]
        self.esent = np.where(count > 0, cum[np.maximum(count - 1, 0), lane], 0.0) + self.esent
        self._esent0 = self.esent.copy()
        self.flight += float(e.sum())
        first = count > 0
        self.sigma_used = np.where(first, k - count - 1, self.sigma_used)
        self.m_prev[first] = msgs[0, first]
        self.e_prev[first] = e[0, first]

    def _energy(self, m: FloatArray) -> FloatArray:
        """e(m) = (h/2)|m - c|^2 per lane of messages shape (..., H, 2, 2); 0 for states."""
        if not self.energetic:
            return np.zeros(m.shape[:-2])
        d = m - self._c
        out: FloatArray = self._half * (d * d).sum(axis=(-2, -1))
        return out

    @property
    def emitted(self) -> FloatArray:
        """Shape (H,): the energy each lane's sender emitted since the receiver was built."""
        out: FloatArray = self.esent - self._esent0
        return out

    @property
    def sent(self) -> IntArray:
        """Shape (H,): messages sent on each lane (lost or not)."""
        out: IntArray = self._sent + self._sent_all
        return out

    @property
    def stored(self) -> float:
        """What the channel stores: in flight plus the reservoirs (before 1/m)."""
        return self.flight + float(self.reservoir.sum())

    # -- the tick ------------------------------------------------------------------------------

    def receive(self, out: FloatArray) -> None:
        """Write each lane's wave for this tick into ``out``, shape (H, 2, 2) (a view of
        the channel's V), and account for everything that arrived now."""
        s = self._k % self.depth
        any_scal, any_repeat, any_hold, any_phrep, any_amp, any_tdpa, any_ph = self._any
        sig = self._sig[s]
        occ = sig != EMPTY
        fresh = occ & (~self._scal | (sig > self.sigma_used)) if any_scal else occ
        cand = self._msg[s]
        fl = self._fl[:, s]
        if self._plain and not self._dirty[s]:
            # The common ticks, in fewer steps: one fresh wave on every lane, or none at all
            # on lanes that then give c (what the general rules below give in these cases).
            if fresh.all():
                self._all_fresh(out, sig, cand, fl)
                return
            if self.energetic and not any_repeat and not occ.any():
                out[:] = self._c
                self.held += 1
                return
        not_fresh = ~fresh
        self.held += not_fresh
        self.dropped += self._xn[s] + (occ & not_fresh)
        if not self.energetic:
            base = np.where(fresh[:, None, None], cand, self.m_prev)
            out[:] = base
        else:
            c = self._c
            e_c = fl[1]
            arrived = e_c + fl[2]
            used = np.where(fresh, e_c, 0.0)
            waste = arrived - used
            np.maximum(self.seen, fl[3], out=self.seen)
            self.flight -= float(arrived.sum())
            res = self.reservoir
            if any_ph:
                res += np.where(self._ph, waste, 0.0)
                self.dissipated += float(np.where(self._ph, 0.0, waste).sum())
            else:
                self.dissipated += float(waste.sum())
            fresh3 = fresh[:, None, None]
            base = np.where(fresh3, cand, c)
            g2 = np.ones(len(sig))
            plan = used
            if any_amp:
                amp = fresh & self._amp
                # f^2 = sigma_k - sigma_{k-1} in ticks; above 1 only what the reservoir pays
                need = np.where(amp, (sig - self.sigma_used - 1).astype(np.float64) * e_c, 0.0)
                pay = np.minimum(need, res)
                res -= pay
                g2 = np.where(pay > 0, 1.0 + pay / np.where(e_c > 0, e_c, 1.0), 1.0)
                plan = plan + pay
            if any_repeat:
                rep = not_fresh & self._repeat
                base = np.where(rep[:, None, None], self.m_prev, base)
                e_prev = self.e_prev
                if any_hold:
                    hold = rep & self._hold
                    made = np.where(hold, e_prev, 0.0)
                    plan = plan + made  # a hold gives energy that was never in flight
                    self.dissipated -= float(made.sum())
                if any_phrep:
                    ph = rep & self._ph
                    # all of the last wave if the reservoir holds it, else all it holds
                    give = np.where(ph, np.minimum(e_prev, res), 0.0)
                    a2 = np.where(e_prev > 0, give / np.where(e_prev > 0, e_prev, 1.0), 1.0)
                    res -= give
                    plan = plan + give
                    g2 = np.where(ph, a2, g2)
            if any_tdpa:
                avail = self.seen - self.given
                act = self._tdpa & (plan > avail + TDPA_SLACK * self.seen)
                if act.any():
                    b2 = np.where(act, np.maximum(avail, 0.0) / np.where(act, plan, 1.0), 1.0)
                    self.dissipated += float(((1.0 - b2) * plan).sum())
                    plan = b2 * plan
                    g2 = g2 * b2
                    self.actions += act
            self.given += plan
            np.subtract(self.seen, self.given, out=self.observer)
            np.minimum(self.observer_min, self.observer, out=self.observer_min)
            # u = c + f (m - c); exactly m where f = 1, so an untouched link changes nothing.
            scaled = g2 != 1.0
            if scaled.any():
                f = np.sqrt(g2)[:, None, None]
                base = np.where(scaled[:, None, None], c + f * (base - c), base)
            out[:] = base
            self.e_prev = np.where(fresh, e_c, self.e_prev)
        self.m_prev = np.where(fresh[:, None, None], cand, self.m_prev)
        self.sigma_used = np.where(fresh, sig, self.sigma_used)
        sig.fill(EMPTY)
        fl.fill(0.0)
        self._xn[s].fill(0)
        self._dirty[s] = False

    def _all_fresh(self, out: FloatArray, sig: IntArray, cand: FloatArray, fl: FloatArray) -> None:
        """``receive`` when every lane got exactly one fresh wave, used as it came."""
        out[:] = cand
        if self.energetic:
            e_c = fl[1]
            np.maximum(self.seen, fl[3], out=self.seen)
            self.flight -= float(e_c.sum())
            self.given += e_c
            np.subtract(self.seen, self.given, out=self.observer)
            np.minimum(self.observer_min, self.observer, out=self.observer_min)
            if self._keep_prev:
                self.e_prev[:] = e_c
        if self._keep_prev:
            self.m_prev[:] = cand
        self.sigma_used[:] = sig
        sig.fill(EMPTY)
        fl.fill(0.0)

    def send(self, msgs: FloatArray, offsets: IntArray, arrival: FloatArray) -> None:
        """File the messages emitted this tick, shape (H, 2, 2), with ``Schedule.emit``'s
        arrival offsets (ticks, or LOST, UNSENT) and arrival times within their tick (s);
        then the next tick begins."""
        k = self._k
        if self.energetic:
            d = msgs - self._c
            e = self._half * np.einsum("hij,hij->h", d, d)
        else:
            e = self._zeros
        self.esent += e
        if offsets.min() >= 1:  # every message sent, none lost
            self._sent_all += 1
            lanes, off, e_ok, fr = self._lane, offsets, e, arrival
        else:
            self._sent += offsets != UNSENT
            self.lost += offsets == LOST
            ok = offsets >= 1
            lanes = self._lane[ok]
            off, e_ok, fr = offsets[ok], e[ok], arrival[ok]
            self.dissipated += float(e.sum() - e_ok.sum())  # lost and unsent waves
        self.flight += float(e_ok.sum())
        # Offsets never exceed the ring (``Links.max_ticks`` <= depth): not checked here.
        if len(lanes) == len(self._lane):
            at = self._at
            np.add(off, k, out=at)
            np.remainder(at, self.depth, out=at)
            at *= len(lanes)
            at += lanes
        else:
            at = (k + off) % self.depth * len(self._lane) + lanes
        filed = self._sig_f[at]
        if filed.max(initial=EMPTY) > EMPTY:
            taken = filed != EMPTY
            # The candidate: the newest sent with scaling, else the one that arrived last
            # (a later arrival time; the later sent on a tie). The other becomes an extra.
            wins = ~taken | self._scal[lanes] | (fr >= self._frac_f[at])
            lose = np.where(wins, self._e_f[at], e_ok)
            self._xe_f[at] += np.where(taken, lose, 0.0)
            self._xn_f[at] += taken
            self._dirty[at[taken] // len(self._lane)] = True
            # the newest E_sent that arrives in the slot is this one's (E_sent only grows)
            self._es_f[at] = self.esent[lanes]
            at, lanes, e_ok, fr = at[wins], lanes[wins], e_ok[wins], fr[wins]
        else:
            self._es_f[at] = self.esent[lanes]
        self._msg_f[at] = msgs[lanes]
        self._sig_f[at] = k
        self._frac_f[at] = fr
        self._e_f[at] = e_ok
        self._k = k + 1


@dataclass(frozen=True)
class LinkState:
    """Each edge's link counters now (``Channel.link_state``), shape (E, 2) each: column 0
    the direction side i receives (from j), column 1 the one side j receives. Energies in
    m^2 before the paper's 1/m."""

    observer: FloatArray
    """W_h: E_sent of the newest wave received minus the energy given out."""
    observer_min: FloatArray
    emitted: FloatArray
    """Energy of every wave the sender emitted (sent or not), since the layer started."""
    given: FloatArray
    """Energy the receiver gave out since the layer started, the waves in flight then (the
    history) included: they count in each message's E_sent, not in ``emitted``, so that
    S_ch[k] m - S_ch[0] m = sum(emitted) - sum(given) - D."""
    reservoir: FloatArray
    sent: IntArray
    lost: IntArray
    dropped: IntArray
    held: IntArray
    actions: IntArray
    """How often the passivity controller damped a wave."""

    @classmethod
    def of(cls, rx: Receiver | None, edges: int) -> LinkState:
        """The counters of a receiver of 2 * ``edges`` lanes, or zeros for None."""
        if rx is None:
            z, zi = np.zeros((edges, 2)), np.zeros((edges, 2), dtype=np.int64)
            return cls(z, z, z, z, z, zi, zi, zi, zi, zi)

        def cols(a: NDArray[Any]) -> NDArray[Any]:
            return a.reshape(2, edges).T.copy()

        return cls(
            cols(rx.observer),
            cols(rx.observer_min),
            cols(rx.emitted),
            cols(rx.given),
            cols(rx.reservoir),
            cols(rx.sent),
            cols(rx.lost),
            cols(rx.dropped),
            cols(rx.held),
            cols(rx.actions),
        )
