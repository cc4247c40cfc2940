"""The inter-robot channel: delay lines and the three couplings of docs/model.md.

Every coupling, whatever its kind, is one linear map per tick, and so is everything else in
the tick that is linear. Stack into one array ``V`` of shape (R, 2) (columns x and y, since
M acts on both axes alike), with H = 2E half-edges:

- rows ``0 .. n-1``: q_i; rows ``n .. 2n-1``: xi_i (the robot state x),
- rows ``2n + c*H + h``: component c (0 = q part, 1 = xi part) of the message that half-edge h
  receives this tick (a scattering wave, or a neighbour's delayed state),
- the last row: u_h.

Then ``B @ V`` gives, in the same layout: the velocity command mu_i^q + delta_i u_h of each
robot (rows 0 .. n-1), xi_i + h mu_i^xi (rows n .. 2n-1), the messages each half-edge
*emits* this tick filed under the half-edge that will receive them, and sum_i q_i (last row,
for the storage S_rob). ``B`` is assembled once (server/coupling.py) from each half-edge's
2x2 blocks (the closed-form solution of the scattering loop, docs/model.md); a tick is then
one matrix product plus copies in and out of the delay line, with no Python loop over robots
or edges. Small networks use a dense ``B``, large ones a sparse one.

Half-edges whose delay rounds to zero ticks take their neighbour's current state instead of a
message: ``direct`` (eq. uriorig), ``delayed`` with T = 0, and ``scattering`` with T = 0,
which is the direct scheme at half gain (both sides meet at r = (x_i + x_j)/2).

Under the link layer (``links`` given, or ``set_links``; docs/model.md, "Receiving over a
link") every half-edge has a line, and the message rows of V are filled each tick by
``server.receiver`` instead of the delay lines: the tick is the same matrix product, with the
receiver's rules before it and the filing of what was emitted after it. Without it, the code
below runs as it always did.
"""

from __future__ import annotations

import copy
import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from server.coupling import Kind, operator, product
from server.coupling import edge_blocks as edge_blocks
from server.lanes import Links, LinkState
from server.network import Network
from server.receiver import Receiver
from server.scenario import Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
History = Literal["steady", "zero"]

#: Above this many rows of V, B is kept sparse (a dense product costs O(rows^2)).
DENSE_LIMIT = 200  # a little above where sparse overtakes dense (docs/speed.md)


class Channel:
    """Couplings of a network through delay lines.

    Parameters
    ----------
    network : Network
    kind : "direct" | "delayed" | "scattering"
    delays : array with shape (E,)
        T of each edge (s); rounded to whole ticks.
    sigma : float
        Scattering impedance.
    history : "steady" | "zero"
        What the delay lines hold before t = 0 (docs/model.md, "Delays and history").
    dt : float
        Tick period h (s).
    x0 : array with shape (2n, 2)
        Initial robot state [q; xi] (m), to fill the ``steady`` history.
    q_r : array with shape (2,)
        Reference (m), for the wave storage S_ch.
    links : Links, optional
        The link layer (docs/model.md, "Receiving over a link"): when given, every edge has a
        line of at least one tick and each message goes through ``server.receiver``; when
        None, the constant delay lines below, exactly as without links.

    Attributes
    ----------
    wave_energy : float
        The channels' storage before the paper's 1/m factor: sum over edges of
        (h/2) sum over the waves in flight of |s+ - s_q|^2 + |s- + s_q|^2 (``scattering``),
        plus what the receivers' reservoirs hold.
    links_active : bool
        Whether the link layer runs (``links`` given, or ``set_links`` called).
    """

    # move_reference's sums of the slots' waves, and the tick they are good up to.
    _offset_sums: FloatArray | None
    _offset_tick: int

    def __init__(
        self,
        network: Network,
        kind: Kind,
        delays: FloatArray,
        sigma: float,
        history: History,
        dt: float,
        x0: FloatArray,
        q_r: FloatArray,
        links: Links | None = None,
    ) -> None:
        self.network = network
        self.kind: Kind = kind
        self.sigma = float(sigma)
        self.history: History = history
        self.dt = float(dt)
        self.q_r = np.asarray(q_r, dtype=np.float64)
        # The starting reference: a receiver's rest waves keep it when q_r moves.
        self._q_r0 = self.q_r.copy()
        n, e = network.n, network.n_edges
        self._h = 2 * e
        self._rows = 2 * n
        self._links = links
        self._rx: Receiver | None = None
        self.links_active = False
        self._build(np.asarray(delays, dtype=np.float64))
        self.state[:] = np.asarray(x0, dtype=np.float64)
        self._fill(self.state)
        if links is not None:
            count = self._ticks[: self._h].copy()  # the nominal delay, >= 1 tick
            rest = self._lanes(self._history_messages(self.state)[None])
            self._start_links(links, np.repeat(rest, int(count.max()), axis=0), count)

    # -- construction ----------------------------------------------------------------------

    def _build(self, delays: FloatArray) -> None:
        net, n, h = self.network, self.network.n, self._h
        if delays.shape != (net.n_edges,):
            raise ValueError(f"delays: expected shape ({net.n_edges},), got {delays.shape}")
        if not bool(np.isfinite(delays).all()) or bool((delays < 0).any()):
            raise ValueError(f"delays: expected finite values >= 0 (s), got {delays.tolist()}")
        ticks = np.rint(delays / self.dt).astype(np.int64)
        if self.kind == "direct":
            ticks[:] = 0
        self.edge_ticks: IntArray = ticks
        if self._links is not None:
            ticks = np.maximum(ticks, 1)  # under the link layer every edge has a line
        self._ticks = np.concatenate([ticks, ticks])  # per half-edge
        line_h = self._ticks > 0
        has_line = bool(line_h.any())
        rows = 2 * n + (2 * h if has_line else 0) + 1
        last = rows - 1
        self._v = np.zeros((rows, 2))
        self._out = np.zeros((rows, 2))
        self._msg_rows = slice(2 * n, last)
        # Views the simulation reads and writes every tick (renewed by every rebuild).
        self.q: FloatArray = self._v[:n]
        self.xi: FloatArray = self._v[n : 2 * n]
        self.flat: FloatArray = self._v[: 2 * n].reshape(-1)
        self.u_h: FloatArray = self._v[last]
        self.velocity: FloatArray = self._out[:n]
        self.xi_next: FloatArray = self._out[n : 2 * n]
        self.sum_q: FloatArray = self._out[last]

        self._op_dense, self._op_sparse = operator(
            net, self.kind, self.sigma, self.dt, line_h, rows, DENSE_LIMIT
        )
        self._apply = product(self._op_dense, self._op_sparse, self._h)
        partner = net.partner
        side_i = np.arange(h) < net.n_edges

        # Delay line: slot k % D holds the messages emitted at tick k, by receiver.
        self._depth = int(self._ticks.max()) if has_line else 0
        self._uniform = (
            has_line and bool((self._ticks[line_h] == self._depth).all()) and bool(line_h.all())
        )
        self._line = np.zeros((max(self._depth, 1), 2 * h, 2))
        self._slot_energy = np.zeros(max(self._depth, 1))
        # Energy offsets: the wave's emitter is side i (s+, offset +s_q) or side j (-s_q).
        s_q = np.zeros((2 * h, 2))
        # s_q per unit of q_r, shape (2H, 1): how the offsets follow a moving reference.
        self._c_dir = np.zeros((2 * h, 1))
        if self.kind == "scattering" and has_line:
            emitter_is_i = side_i[partner]  # the receiver's partner emitted it
            sign = np.where(emitter_is_i, 1.0, -1.0) * line_h
            self._c_dir[:h, 0] = sign * math.sqrt(self.sigma / 2)
            s_q[:] = self._c_dir * self.q_r[None, :]
        self._c = s_q
        self._ticks_rows = np.concatenate([self._ticks, self._ticks])
        # sum_r d_r |s_q,r|^2 / |q_r|^2: the offsets' own energy per unit |q_r|^2.
        self._c_weight = float((self._ticks_rows * self._c_dir[:, 0] ** 2).sum())
        self._forget_offsets()
        self._row_index = np.arange(2 * h)

    def _fill(self, x0: FloatArray) -> None:
        """Fill the delay lines with the history before t = 0 and set S_ch."""
        self._k = 0
        self._line[:] = 0.0
        if self._depth:
            self._line[:] = self._history_messages(x0)[None]
        self._forget_offsets()
        self._recount_energy()

    def _history_messages(self, x: FloatArray) -> FloatArray:
        """Messages of a channel at rest at state x (``steady``) or zeros, shape (2H, 2)."""
        net, n, h = self.network, self.network.n, self._h
        if self.history == "zero" or not self._depth:
            return np.zeros((2 * h, 2))
        emitter = net.owner[net.partner]  # receiver h hears from its partner's owner
        x_em = np.stack([x[emitter], x[n + emitter]])  # (2, H, 2): q and xi parts
        if self.kind == "scattering":
            # s+_ij = sigma x_i / sqrt(2 sigma) from side i, s-_ji = -sigma x_j / ... from j
            sign = np.where(net.partner < net.n_edges, 1.0, -1.0)[None, :, None]
            x_em = sign * self.sigma * x_em / math.sqrt(2 * self.sigma)
        return x_em.reshape(2 * h, 2) * self._line_mask_rows[:, None]

    @property
    def _line_mask_rows(self) -> NDArray[np.bool_]:
        return self._ticks_rows > 0

    def _recount_energy(self) -> None:
        """S_ch (before the 1/m factor) from the waves in flight, summed afresh, and each
        slot's |m|^2 - 2 c.m, which ``couple`` subtracts when the slot's waves leave."""
        self.wave_energy = 0.0
        if self.kind != "scattering" or not self._depth:
            return
        depth, c = self._depth, self._c
        flat, cf = self._line.reshape(depth, -1), c.reshape(-1)
        # One dot product a slot (as ``couple`` computes what enters), so the sums agree.
        self._slot_energy[:] = np.fromiter(
            (float(np.dot(m, m)) - 2.0 * float(np.dot(cf, m)) for m in flat), float, depth
        )
        # The message a receiver reads at tick k + s sits in slot (k + s - d) % D.
        d = self._ticks_rows[None, :]
        s = np.arange(depth)[:, None]
        seg = self._line[(self._k + s - d) % depth, self._row_index[None, :]] - c[None]
        seg[~(d > s)] = 0.0
        total = 0.0
        for v in (seg * seg).sum(axis=(1, 2)).tolist():
            total += v
        self.wave_energy = 0.5 * self.dt * total

    # -- the tick ----------------------------------------------------------------------------

    @property
    def state(self) -> FloatArray:
        """The robot state x = [q; xi], shape (2n, 2) (m); a view the simulation updates."""
        state: FloatArray = self._v[: self._rows]
        return state

    def couple(self) -> FloatArray:
        """Run one tick of the channel on the current ``state`` and ``u_h`` (m/s).

        Reads the messages arriving now, applies B, files the messages emitted now and
        updates ``wave_energy``. Returns B V, shape (R, 2), a view valid until the next call:
        rows 0 .. n-1 the velocity commands (m/s), rows n .. 2n-1 the next xi, the last row
        sum_i q_i of the current state (m).
        """
        v, out = self._v, self._out
        depth = self._depth
        if depth:
            rows = self._msg_rows
            slot = self._k % depth
            if self._uniform:
                v[rows] = self._line[slot]
            else:
                flat = self._line.reshape(-1, 2)
                idx = ((self._k - self._ticks_rows) % depth) * 2 * self._h + self._row_index
                v[rows] = flat[idx]
        self._apply(v, out)
        if depth:
            msg = out[rows]
            self._line[slot] = msg
            if self.kind == "scattering":
                c = self._c
                # |m - c|^2 summed; the |c|^2 terms of what enters and what leaves cancel.
                e_in = float(np.vdot(msg, msg)) - 2.0 * float(np.vdot(c, msg))
                if self._uniform:
                    e_out = float(self._slot_energy[slot])
                else:
                    inc = v[rows]
                    e_out = float(np.vdot(inc, inc)) - 2.0 * float(np.vdot(c, inc))
                self._slot_energy[slot] = e_in
                self.wave_energy += 0.5 * self.dt * (e_in - e_out)
        self._k += 1
        return out

    def move_reference(self, q_r: FloatArray) -> float:
        """Measure S_ch against a new reference q_r, shape (2,) (m), from now on (a moving
        reference, docs/model.md "A moving reference"): the offsets s_q of the waves' energy
        follow q_r; the waves themselves do not change. Returns how much that changes
        ``wave_energy`` at the waves in flight (before 1/m), which the simulation counts as
        supply from outside.

        Without waves (no line, or not ``scattering``) it only keeps q_r, for the lines a
        live ``retime`` may build, and returns 0. Under the link layer the receivers keep the
        starting offsets, since there they are also the rest waves a receiver gives (its
        dynamics): nothing changes, and 0.
        """
        if self._rx is not None:
            return 0.0
        nx, ny = float(q_r[0]), float(q_r[1])
        if self.kind != "scattering" or not self._depth:
            # No waves to measure now, but the lines a live retime builds take their
            # offsets from q_r: it must be the reference now, not the starting one.
            self.q_r = np.array((nx, ny))
            return 0.0
        ox, oy = float(self.q_r[0]), float(self.q_r[1])
        dq = np.array((nx - ox, ny - oy))
        depth, d, line = self._depth, self._ticks_rows, self._line
        if self._uniform:
            # Each slot's waves against the offset's change, (D,); all are in flight. The
            # slots' offset-weighted sums P (D, 2) are kept, each redone once rewritten.
            p, done, k = self._offset_sums, self._offset_tick, self._k
            if p is None or k - done >= depth:
                p = self._offset_sums = np.einsum("srj,r->sj", line, self._c_dir[:, 0])
            else:
                unit = self._c_dir[:, 0]
                for tick in range(done, k):
                    slot = tick % depth
                    p[slot] = unit @ line[slot]
            self._offset_tick = k
            per_slot = p @ dq
        else:
            per_row = np.einsum("srj,rj->sr", line, self._c_dir * dq[None, :])  # (D, 2H)
            per_slot = per_row.sum(axis=1)
            # Row r's waves in flight sit in slots (k + s - d_r) % D, s < d_r.
            slot_no = np.arange(depth)[:, None]
            flying = (slot_no - self._k + d[None, :]) % depth < d[None, :]
            per_slot_flying = float(per_row[flying].sum())
        cross = float(per_slot.sum()) if self._uniform else per_slot_flying
        # |m - c'|^2 - |m - c|^2 = -2 (c' - c).m + |c'|^2 - |c|^2 for each wave in flight, and
        # row r holds d_r of them with |c_r|^2 = c_dir_r^2 |q_r|^2.
        change = -2.0 * cross + self._c_weight * (nx * nx + ny * ny - ox * ox - oy * oy)
        # Each slot's |m|^2 - 2 c.m, which couple() subtracts when its waves leave.
        per_slot *= 2.0
        self._slot_energy -= per_slot
        self.q_r = new_q = np.array((nx, ny))  # its own array: q_r may be the caller's
        self._c = self._c_dir * new_q[None, :]
        delta = 0.5 * self.dt * change
        self.wave_energy += delta
        return delta

    def _forget_offsets(self) -> None:
        """Drop ``move_reference``'s sums of the slots (the lines were rebuilt or refilled)."""
        self._offset_sums = None
        self._offset_tick = 0

    # -- live changes ------------------------------------------------------------------------

    def retime(self, delays: FloatArray) -> None:
        """Change the edges' delays now (a live parameter change), shape (E,) (s).

        Each receiver keeps the messages already in flight to it, newest last: a shorter
        line drops the oldest, a longer one repeats the oldest as if the channel had held it,
        and an edge that had no delay starts from the ``steady``/``zero`` history at the
        current state. S_ch is then recounted from what is in flight.

        The new lines are built beside the old ones and swapped in whole at the end: if
        building them fails (a bad shape, no memory), the channel is as it was.
        Under the link layer a delay is the schedule's: use ``set_links``.
        """
        if self._rx is not None:
            raise ValueError("retime: the link layer is on; change the delay with set_links")
        new = copy.copy(self)  # shares the network; _build gives it arrays of its own
        new._build(np.asarray(delays, dtype=np.float64))
        x = self.state
        new.state[:] = x
        k = new._k = self._k
        old_line, old_depth, old_d = self._line, self._depth, self._ticks_rows[None, :]
        new_d = new._ticks_rows[None, :]
        rows = self._row_index[None, :]
        depth = new._depth
        if depth:
            s = np.arange(depth)[:, None]
            # Old in-flight message number i (0 = oldest, read next) was emitted at
            # k - old_d + i and sits in old slot (k - old_d + i) % old_depth.
            fresh = new._history_messages(x)[None]
            if old_depth:
                i = np.clip(s + old_d - new_d, 0, np.maximum(old_d - 1, 0))
                msg = old_line[(k - old_d + i) % old_depth, rows]
                msg = np.where((old_d > 0)[..., None], msg, fresh)
            else:
                msg = np.broadcast_to(fresh, (depth, *fresh.shape[1:]))
            # Each receiver's row of slots is a permutation: every (slot, row) written once.
            new._line[(k + s - new_d) % depth, rows] = np.where((new_d > s)[..., None], msg, 0.0)
        new._recount_energy()
        self.__dict__.update(new.__dict__)

    # -- the link layer (server/receiver.py) ---------------------------------------------------

    def _lanes(self, rows: FloatArray) -> FloatArray:
        """Messages in V's layout, shape (S, 2H, 2), as the receiver's lanes (S, H, 2, 2)."""
        s = rows.shape[0]
        lanes: FloatArray = rows.reshape(s, 2, self._h, 2).transpose(0, 2, 1, 3).copy()
        return lanes

    def _start_links(self, links: Links, msgs: FloatArray, count: IntArray) -> None:
        """Hand the messages in flight (``Receiver.preload``) to a new receiver and run
        every tick through it from now on."""
        h = self._h
        rx = Receiver(
            links.rules,
            max(links.max_ticks, int(count.max())),
            self.dt,
            # The rest waves at the starting q_r, also when it has moved since.
            self._lanes((self._c_dir * self._q_r0[None, :])[None])[0],
            self.kind == "scattering",
            self._k,
            links.schedule,
        )
        rx.preload(msgs, count)
        self._rx = rx
        self.links_active = True
        # V's message rows, in the receiver's row order (part-major, the module docstring)
        self._v_msg = self._v[self._msg_rows]
        self._out_msg = self._out[self._msg_rows]
        assert self._v_msg.shape == (2 * h, 2)
        self.wave_energy = rx.stored
        self.couple = self._couple_links  # type: ignore[method-assign]

    def _couple_links(self) -> FloatArray:
        """``couple`` under the link layer: the receivers give this tick's waves, B is
        applied, and the waves emitted now are filed by when they arrive."""
        rx, v, out = self._rx, self._v, self._out
        assert rx is not None
        rx.receive_rows(self._v_msg)
        self._apply(v, out)
        rx.send_rows(self._out_msg)
        self.wave_energy = rx.stored
        self._k += 1
        return out

    @property
    def dissipated(self) -> float:
        """D: the energy the links removed so far (before 1/m); 0 without the link layer."""
        return 0.0 if self._rx is None else self._rx.dissipated

    def link_state(self) -> LinkState:
        """Each edge's link counters, arrays of shape (E, 2) (column 0: what side i
        receives, column 1: what side j receives); zeros without the link layer."""
        return LinkState.of(self._rx, self.network.n_edges)

    def set_links(self, links: Links | Scenario) -> None:
        """Switch the link layer on, or change it, now (a live change); what is in flight
        stays: each message keeps its arrival tick, the schedule decides only for the
        messages sent from now on (build it with ``start`` = the current tick).

        Switching on turns each constant line into the receiver's ring (an edge that had no
        line gets one tick of the ``steady``/``zero`` history at the current state); the
        counters and D count from then. ``links``: the new link layer, or a scenario to
        build it from (``Links.for_scenario`` from the current tick).
        """
        if not isinstance(links, Links):
            links = Links.for_scenario(links, start=self._k)
        if self.kind == "direct":
            raise ValueError("set_links: a direct channel has no links (kind = 'direct')")
        if links.rules.lanes != self._h:
            raise ValueError(
                f"set_links: expected rules for {self._h} lanes, got {links.rules.lanes}"
            )
        if self._rx is not None:
            self._rx.set_rules(links.rules, links.max_ticks)
            self._rx.set_schedule(links.schedule)
            return
        old_line, old_depth = self._line, self._depth
        old_d = self._ticks_rows[None, :]
        new = copy.copy(self)
        new._links = links
        new._build(np.asarray(self.edge_ticks * self.dt, dtype=np.float64))
        x = self.state
        new.state[:] = x
        k = new._k = self._k
        count = np.maximum(self._ticks[: self._h], 1)
        s = np.arange(int(count.max()))[:, None]
        rows = self._row_index[None, :]
        msg = np.broadcast_to(new._history_messages(x)[None], (len(s), 2 * self._h, 2))
        if old_depth:
            flying = old_line[(k + s - old_d) % old_depth, rows]
            msg = np.where((old_d > s)[..., None], flying, msg)
        new._start_links(links, new._lanes(np.ascontiguousarray(msg)), count)
        self.__dict__.update(new.__dict__)
        self.couple = self._couple_links  # type: ignore[method-assign]
