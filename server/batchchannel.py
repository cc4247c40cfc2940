"""The channel of K variants at once: ``server.channel.Channel``'s tick, the variants on the
last (contiguous) axis of every array.

A variant's channel is a linear map per tick (server/channel.py), but one dense R x R
product per variant would cost far more than the few hundred flops a tick needs. So the map
is applied through its structure: each half-edge's 2x2 blocks (``channel.edge_blocks``),
one coefficient array of shape (H, 1, K) per block entry, times the state gathered by
owner and the messages received, summed into the robots by one small incidence product.

Arrays (K variants last, so that every operation runs along K):

- the state ``x``: (2, n, 2, K): part (0 = q, 1 = xi), robot, column (x, y), variant;
- messages: (2, H, 2, K): part, half-edge, column, variant; what half-edge h *receives*
  (a wave, or a neighbour's delayed state), or what it *emits* (filed under its partner);
- the delay lines (``server.batchlines.Lines``): each variant and each half-edge keeps its
  own line length; one plain ring of slices when every line has the same length.

Each variant's blocks, line lengths and history come from its scenario as
``server.variantchannel.VariantChannel``.

Under the link layer a variant's messages come from and go to its own
``server.receiver.Receiver`` (a per-variant Python call) instead of the ring; the
arithmetic stays batched. Energies are before the paper's 1/m, as ``Channel``'s.

With ``kernel="numba"`` the same tick runs as compiled loops (``server.batchkernel``: the
delay lines of differing lengths as its ``Rings``, the arithmetic in one call); the numpy
code here is the default and the reference.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

try:  # numpy's einsum without its Python wrapper (called a few times a tick)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - another numpy layout
    _einsum = np.einsum

from server import batchkernel
from server.batchlines import Lines
from server.network import Network
from server.receiver import Receiver
from server.variantchannel import VariantChannel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# Lines and VariantChannel live in their own modules (server/batchlines.py,
# server/variantchannel.py) and are re-exported here, where the batch has always found them.
__all__ = ["BatchChannel", "Lines", "VariantChannel"]


def _stack(values: Sequence[FloatArray]) -> FloatArray:
    """Per-variant arrays of shape (H, ...) as one array (..., H, 1, K): variants last."""
    a = np.stack(values, axis=-1)  # (H, 2, 2, K)
    return np.ascontiguousarray(np.moveaxis(a, 0, -2))[..., :, None, :]  # (2, 2, H, 1, K)


class BatchChannel:
    """The channels of K variants that share a graph, stepped by ``couple``.

    Parameters
    ----------
    network : Network
        The graph of the batch (its edges; each variant's gains are in ``variants``).
    variants : K VariantChannel
    x : array (2, n, 2, K)
        The state, which the caller updates in place between ticks.
    dt : float
    receivers : K Receivers or None
        Each variant's link layer (its own ``Receiver``), None where it is off.

    Attributes
    ----------
    mu : (2, n, 2, K): after ``couple``, mu^q (m/s) and h mu^xi of each robot.
    wave : (K,): S_ch before 1/m (``Channel.wave_energy``).
    """

    def __init__(
        self,
        network: Network,
        variants: Sequence[VariantChannel],
        x: FloatArray,
        q_r: FloatArray,
        dt: float,
        receivers: Sequence[Receiver | None],
        kernel: str = "numpy",
    ) -> None:
        n, e, kk = network.n, network.n_edges, len(variants)
        h = 2 * e
        self._h, self._k_count, self.dt = h, kk, float(dt)
        self.x = x
        self._owner = network.owner
        self._other = network.other
        self._partner = network.partner
        own = np.zeros((n, h))
        own[network.owner, np.arange(h)] = 1.0
        self._own = own
        # The gx blocks summed per robot: sum_h gx_h x_owner(h) = (sum over i's h) x_i.
        gx = _stack([v.gx for v in variants])  # (2, 2, H, 1, K)
        self._gxr = np.einsum("ih,rjhck->rjick", own, gx)  # (2, 2, n, 1, K)
        self._gs = _stack([v.gs for v in variants])
        self._mx = _stack([v.mx for v in variants])
        self._ms = _stack([v.ms for v in variants])
        self._p_terms = _terms(self._gs)
        self._gxr_terms = _terms(self._gxr)
        # mx acts on x_own (inputs 0, 1), ms on what was received (inputs 2, 3).
        mx_t, ms_t = _terms(self._mx), _terms(self._ms)
        self._m_terms = [mx_t[r] + [(2 + j, c) for j, c in ms_t[r]] for r in range(2)]
        linked = np.array([rx is not None for rx in receivers])
        self._receivers = [(k, rx) for k, rx in enumerate(receivers) if rx is not None]
        ticks = np.stack([v.ticks for v in variants], axis=-1)  # (H, K)
        ticks = np.where(linked[None, :], 0, ticks)  # linked variants do not use the ring
        self._depth = depth = int(ticks.max()) if ticks.size else 0
        line = ticks > 0
        # Rows that read the neighbour's state now: no line, not under the link layer.
        direct = ~line & ~linked[None, :]
        self._direct = direct[None, :, None, :] if bool(direct.any()) else None
        shape = (2, h, 2, kk)
        self._xo = np.zeros(shape)
        self._xother = np.zeros(shape)
        self.inc = np.zeros(shape)
        self.msg = np.zeros(shape)
        self._p = np.zeros(shape)
        self._t0 = np.zeros((h, 2, kk))
        self._t1 = np.zeros((h, 2, kk))
        self._r0 = np.zeros((n, 2, kk))
        self._r1 = np.zeros((n, 2, kk))
        self.mu = np.zeros((2, n, 2, kk))
        self._k = 0
        hist = np.stack([v.history for v in variants], axis=-1)  # (2, H, 2, K)
        # Each element's line length, by receiving element (0: no line; a linked variant
        # reads its receiver instead).
        d_el = np.broadcast_to(ticks[None, :, None, :], shape).reshape(-1)
        self._lines = Lines(d_el, hist.reshape(-1), shape) if depth else None
        # Read the messages in place from the ring's slot: one length for every line,
        # and nothing else fills them.
        self._in_place = bool(
            self._lines is not None
            and self._lines.uniform
            and self._direct is None
            and not self._receivers
        )
        self._recv = np.zeros(shape)  # what was emitted, filed under the receiving row
        # Energy: weights of what each element carries (rows with a line of a
        # scattering variant off the link layer), by receiving row and by emitting row.
        energetic = np.array([v.energetic for v in variants]) & ~linked
        self._energetic = bool(energetic.any())
        c_dir = np.stack([v.c_dir for v in variants], axis=-1) * energetic[None, :]  # (H, K)
        c_dir = np.where(line, c_dir, 0.0)
        weight = (line & energetic[None, :]).astype(np.float64)
        self._w_all = bool((weight == 1.0).all())
        self._w_recv = _flat(weight, shape)
        self._w_emit = _flat(weight[self._partner], shape)
        self._c_recv = np.ascontiguousarray(c_dir)  # (H, K)
        self._c_emit = np.ascontiguousarray(c_dir[self._partner])
        self._half_dt = 0.5 * self.dt
        #: sum_r d_r |c_dir,r|^2 per variant: the offsets' own energy per unit |q_r|^2.
        self._c_weight = (ticks * c_dir**2).sum(axis=0)
        self.q_r = np.array(q_r, dtype=np.float64)  # (2, K)
        # S_ch, and G = sum over waves in flight of c_dir * (q part), (2, K).
        seg = hist[0] - c_dir[:, None, :] * self.q_r[None, :, :]
        flight = (ticks[:, None, :] * (seg * seg)).sum(axis=(0, 1)) + (
            ticks[:, None, :] * hist[1] ** 2
        ).sum(axis=(0, 1))
        self.wave = np.where(energetic, 0.5 * self.dt * flight, 0.0)
        self._g = (ticks[:, None, :] * c_dir[:, None, :] * hist[0]).sum(axis=0)
        for k, rx in self._receivers:
            self.wave[k] = rx.stored
        self._buf_in = np.zeros((2 * h, 2))
        self._loops = batchkernel.loops() if batchkernel.check(kernel) == "numba" else None
        self._rings: batchkernel.Rings | None = None
        if self._loops is not None:
            self._compiled_arrays(weight)
            if self._lines is not None and not self._lines.uniform:
                self._rings = batchkernel.Rings(ticks, hist)
                self._lines = None

    def _compiled_arrays(self, weight: FloatArray) -> None:
        """The coefficients as the compiled loops take them, in few arrays (a compiled call
        costs about a microsecond for each array it is handed)."""
        kk, h = self._k_count, self._h
        blocks = [a[..., 0, :].reshape(4, h, kk) for a in (self._gs, self._mx, self._ms)]
        rows = [weight[self._partner], weight, self._c_emit, self._c_recv]
        coef = np.concatenate([*blocks, np.stack(rows)])  # (16, H, K)
        # Half-edges whose 16 x K coefficients are equal, bit for bit, share one row (every
        # half-edge of a graph with one gain and one delay): a tick then streams 16 x K
        # numbers instead of 16 x H x K, the same numbers, so the same bits.
        bits = np.ascontiguousarray(coef.transpose(1, 0, 2)).view(np.int64).reshape(h, -1)
        unique, row = np.unique(bits, axis=0, return_inverse=True)
        rows_of = unique.view(np.float64).reshape(-1, 16, kk).transpose(1, 0, 2)
        self._coef = np.ascontiguousarray(rows_of)
        self._edges = np.stack([self._owner, self._partner, row.reshape(h)]).astype(np.int64)
        self._gx4 = np.ascontiguousarray(self._gxr[..., 0, :])
        self._scratch = np.zeros((3, kk))
        # No rings (one length for all, or no lines): empty stand-ins of the same types.
        self._no_rings = (
            np.zeros(1),
            np.zeros((2, h, kk), dtype=np.int32),
            np.zeros((3, 0), dtype=np.int64),
            np.zeros((2, 0), dtype=np.int64),
        )

    @property
    def dissipated(self) -> FloatArray:
        """D per variant (before 1/m): 0 off the link layer."""
        out = np.zeros(self._k_count)
        for k, rx in self._receivers:
            out[k] = rx.dissipated
        return out

    def couple(self) -> None:
        """One tick of every variant's channel at the state ``x`` (mu into ``mu``)."""
        if self._loops is not None:
            self._couple_compiled(self._loops)
            return
        x, msg, h = self.x, self.msg, self._h
        np.take(x, self._owner, axis=1, out=self._xo)
        lines = self._lines
        if self._in_place:
            assert lines is not None
            inc = lines.slot()
        else:
            inc = self.inc
            if lines is not None:
                lines.read(inc.reshape(-1))
        self._arrive_elsewhere(inc)
        # p by half-edge from what arrived, summed into the robots; then gx x per robot.
        p, t0, mu = self._p, self._t0, self.mu
        for r in range(2):
            _apply(self._p_terms[r], (inc[0], inc[1]), p[r], t0)
        cols = 2 * self._k_count
        np.matmul(self._own, p.reshape(2, h, cols), out=mu.reshape(2, mu.shape[1], cols))
        for r in range(2):
            _accumulate(self._gxr_terms[r], (x[0], x[1]), mu[r], self._r0)
        # What each half-edge emits (mx x_own + ms incoming).
        xo = self._xo
        for r in range(2):
            _apply(self._m_terms[r], (xo[0], xo[1], inc[0], inc[1]), msg[r], t0)
        if self._energetic:
            self._count_energy(inc)
        if self._in_place:
            assert lines is not None
            np.take(msg, self._partner, axis=1, out=inc)  # the slot just read
            lines.advance()
        elif lines is not None:
            np.take(msg, self._partner, axis=1, out=self._recv)
            lines.write(self._recv.reshape(-1))
        for k, rx in self._receivers:
            rx.send_rows(msg[..., k][:, self._partner].reshape(2 * h, 2))
            self.wave[k] = rx.stored
        self._k += 1

    def _arrive_elsewhere(self, inc: FloatArray) -> None:
        """What does not come from the delay lines into ``inc`` (2, h, 2, K): the direct
        rows' partner states, and each link-layer variant's received waves."""
        if self._direct is not None:
            np.take(self.x, self._other, axis=1, out=self._xother)
            np.copyto(inc, self._xother, where=self._direct)
        for k, rx in self._receivers:
            rx.receive_rows(self._buf_in)
            inc[..., k] = self._buf_in.reshape(2, self._h, 2)

    def _couple_compiled(self, loops: dict[str, Callable[..., Any]]) -> None:
        """``couple`` by the compiled loops (server/batchkernel.py): the same steps, in one
        call when the rings give every message (no direct rows, no link layer)."""
        x, msg, h, lines, rings = self.x, self.msg, self._h, self._lines, self._rings
        fill = self._direct is not None or bool(self._receivers)
        read, write = False, 0
        if self._in_place:  # one length for all, nothing else fills them
            assert lines is not None
            inc, write = lines.slot(), 2
        else:
            inc = self.inc
            if rings is not None:
                read, write = not fill, 1
                if fill:
                    rings.read(inc, loops)
            elif lines is not None:
                lines.read(inc.reshape(-1))
        self._arrive_elsewhere(inc)
        store, at, blocks, cursor = (
            self._no_rings
            if rings is None
            else (rings.store, rings.lines, rings.blocks, rings.cursor)
        )
        loops["channel"](
            x,
            inc,
            store,
            at,
            blocks,
            cursor,
            self._edges,
            self._coef,
            self._gx4,
            self.mu,
            msg,
            self.q_r,
            self.wave,
            self._g,
            self._scratch,
            self._half_dt,
            self._energetic,
            read,
            write,
        )
        if self._in_place:
            assert lines is not None
            lines.advance()
        elif rings is None and lines is not None:
            lines.write_from(msg, self._edges[1], loops)
        for k, rx in self._receivers:
            rx.send_rows(msg[..., k][:, self._partner].reshape(2 * h, 2))
            self.wave[k] = rx.stored
        self._k += 1

    def _count_energy(self, inc: FloatArray) -> None:
        """S_ch += (h/2) (|emitted - c|^2 - |received - c|^2) over the lines, with
        c = c_dir q_r, and G, the sum of the waves in flight against c_dir (for
        ``move_reference``), += emitted - received."""
        msg, kk = self.msg, self._k_count
        flat_m, flat_i = msg.reshape(-1, kk), inc.reshape(-1, kk)
        if self._w_all:
            e = _einsum("ek,ek->k", flat_m, flat_m)
            e -= _einsum("ek,ek->k", flat_i, flat_i)
        else:
            e = _einsum("ek,ek,ek->k", flat_m, flat_m, self._w_emit)
            e -= _einsum("ek,ek,ek->k", flat_i, flat_i, self._w_recv)
        dg = _einsum("hk,hck->ck", self._c_emit, msg[0])
        dg -= _einsum("hk,hck->ck", self._c_recv, inc[0])
        q_r = self.q_r
        e -= 2.0 * (dg[0] * q_r[0] + dg[1] * q_r[1])
        e *= self._half_dt
        self.wave += e
        self._g += dg

    def move_reference(self, q_r: FloatArray) -> FloatArray:
        """Measure S_ch against new references q_r (2, K) from now on
        (``Channel.move_reference`` per variant); returns each variant's change of S_ch
        (before 1/m), 0 under the link layer and without waves."""
        old = self.q_r
        dq = q_r - old
        cross = self._g[0] * dq[0] + self._g[1] * dq[1]
        change = -2.0 * cross + self._c_weight * (
            q_r[0] * q_r[0] + q_r[1] * q_r[1] - old[0] * old[0] - old[1] * old[1]
        )
        delta: FloatArray = 0.5 * self.dt * change
        self.wave += delta
        self.q_r = np.array(q_r, dtype=np.float64)
        return delta


def _flat(weights: FloatArray, shape: tuple[int, ...]) -> FloatArray:
    """Weights by (half-edge, variant), shape (H, K), spread over the message elements
    (2, H, 2, K) and flattened to (2 * H * 2, K)."""
    out = np.broadcast_to(weights[None, :, None, :], shape)
    return np.ascontiguousarray(out).reshape(-1, shape[-1])


Term = tuple[int, FloatArray | None]


def _spread(c: FloatArray) -> tuple[int, ...]:
    """The shape (rows, 2, K) of coefficients (rows, 1, K) spread over the columns."""
    return (c.shape[0], 2, c.shape[2])


def _terms(blocks: FloatArray) -> list[list[Term]]:
    """For each output row r of 2x2 blocks (2, 2, ..., K), the inputs j it takes with
    their coefficients: None for a coefficient of 1 everywhere, no term for 0."""
    out: list[list[Term]] = []
    for r in range(2):
        row: list[Term] = []
        for j in range(2):
            # Spread over the columns x, y: numpy multiplies two arrays of one shape about
            # twice as fast as it broadcasts over a middle axis (docs/speed.md).
            c = np.ascontiguousarray(np.broadcast_to(blocks[r, j], _spread(blocks[r, j])))
            if not c.any():
                continue
            row.append((j, None if bool((c == 1.0).all()) else c))
        out.append(row)
    return out


def _apply(
    terms: list[Term], inputs: tuple[FloatArray, ...], out: FloatArray, tmp: FloatArray
) -> None:
    """out = sum of coefficient * input over ``terms`` (input index j into ``inputs``)."""
    if not terms:
        out[...] = 0.0
        return
    first = True
    for j, c in terms:
        src = inputs[j]
        if first:
            if c is None:
                np.copyto(out, src)
            else:
                np.multiply(c, src, out=out)
            first = False
        elif c is None:
            np.add(out, src, out=out)
        else:
            np.multiply(c, src, out=tmp)
            np.add(out, tmp, out=out)


def _accumulate(
    terms: list[Term], inputs: tuple[FloatArray, ...], out: FloatArray, tmp: FloatArray
) -> None:
    """out += sum of coefficient * input over ``terms``."""
    for j, c in terms:
        if c is None:
            np.add(out, inputs[j], out=out)
        else:
            np.multiply(c, inputs[j], out=tmp)
            np.add(out, tmp, out=out)
