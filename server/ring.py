"""What a receiver keeps of the messages sent on its lanes (docs/model.md, "Receiving over
a link"): the ring of messages by send tick, each message's energy and the energy its sender
had emitted on the lane up to it (E_sent), with the held slot and the zero wave.

What flows in: each tick's messages, H lanes in V's row order (``_file``); what flows out:
the pools that server/receiver.py gathers from with server/arrivals.py's indices (a message
at pool row (slot * H + h) * CELL_ROWS + p, an energy at slot * H + h), and the energy in
flight and lost (``flight``, ``dissipated``, before the paper's 1/m, in m^2 as ``S_ch`` is).
E_sent is summed when it is read (``_sum_esent``), not every tick, unless the controller
reads it every tick (``_es_tick``).

The message pool is slot-major (a tick's filing writes one run of memory), each (slot, lane)
cell its message's two parts side by side: under random delays every lane reads another
slot, and a lane's message is then one cache line, not two (docs/links.md, "Round 21").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

try:  # numpy's einsum without its Python wrapper (called twice a tick)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - another numpy layout
    _einsum = np.einsum

from server.arrivals import CELL_ROWS, Slots, accumulate_rows

FloatArray = NDArray[np.float64]

#: A sum without numpy's Python wrapper (called a few times a tick).
_SUM = np.add.reduce
#: From this many lanes on, a wave's energy is summed by four elementwise passes, not by
#: einsum, whose loop is slower per lane (docs/links.md, "Speed").
WIDE = 192
#: Floats in a cache line.
_LINE = 8


def _zeros_aligned(shape: tuple[int, ...]) -> FloatArray:
    """Zeros of ``shape`` starting on a cache line (64 bytes), so that no cell of the pool
    straddles two."""
    n = int(np.prod(shape))
    raw = np.zeros(n + _LINE)
    at = (-raw.ctypes.data % (_LINE * 8)) // 8
    out: FloatArray = raw[at : at + n].reshape(shape)
    return out


class Ring:
    """The messages of H lanes by send tick, and their energies.

    Parameters
    ----------
    lanes : int
        H.
    depth : int
        At least the largest arrival offset of any message (ticks).
    dt : float
        Tick period h (s).
    offset : array with shape (H, 2, 2)
        c_h, each lane's rest wave (the zero of its energy): e(m) = (h/2)|m - c_h|^2.
    energetic : bool
        Whether messages are waves with an energy (``scattering``); else states.
    k : int
        The tick of the next message filed.
    block : int
        Ticks planned at once (the ring reaches back a block beyond ``depth``).
    """

    def __init__(
        self,
        lanes: int,
        depth: int,
        dt: float,
        offset: FloatArray,
        energetic: bool,
        k: int,
        block: int,
    ) -> None:
        h = lanes
        if offset.shape != (h, 2, 2):
            raise ValueError(f"offset: expected shape ({h}, 2, 2), got {offset.shape}")
        self.dt = float(dt)
        self.energetic = energetic
        self._h = h
        self._lane = np.arange(h)
        self._c_rows = np.ascontiguousarray(np.asarray(offset, np.float64).transpose(1, 0, 2))
        self._half = 0.5 * self.dt
        self._half_a = np.array(self._half)
        self._es_done = k  # E_sent is summed for the messages sent before this tick
        self._k = k
        self._block = block
        self.depth = 0
        self._slots = Slots(1, h)
        self._pool: FloatArray = np.zeros((3, h, CELL_ROWS, 2))
        self._epool: FloatArray = np.zeros((3, h))
        self._espool: FloatArray = np.zeros((3, h))
        self._alloc(max(int(depth), 1))
        self._esent = np.zeros(h)  # E_sent so far: what the next message adds to
        self._esent0 = np.zeros(h)  # E_sent of the messages preloaded
        self.flight = 0.0
        self.dissipated = 0.0
        self._tmp = np.zeros((2, h, 2))
        self._tmp_flat = self._tmp.reshape(2 * h, 2)
        self._c_flat = self._c_rows.reshape(2 * h, 2)
        self._sq = np.zeros((2, h, 2)) if h >= WIDE else None
        self._es_tick = False  # whether E_sent is kept every tick (the controller reads it)
        # tickjit's file_tick, for the wide path's copy and energies (the same bits)
        self._file_loop: Callable[..., Any] | None = None

    def _alloc(self, depth: int) -> None:
        """Pools for ``depth`` (the largest arrival offset), keeping what they hold: every
        message sent in the last ring's span moves to its slot in the new ring."""
        self._sum_esent()
        h = self._h
        # what a block can reach back to, and more, as a power of two
        ring = 1 << (depth + self._block + 1).bit_length()
        slots = Slots(ring, h)
        pool = _zeros_aligned((ring + 2, h, CELL_ROWS, 2))  # (slot, lane, part, x/y)
        epool = np.zeros((ring + 2, h))
        espool = np.zeros((ring + 2, h))
        pool[slots.zero] = self._c_rows.transpose(1, 0, 2)
        if self.depth:
            old = self._slots
            sig = np.arange(self._k - old.ring, self._k)
            pool[sig % ring] = self._pool[sig % old.ring]
            epool[sig % ring] = self._epool[sig % old.ring]
            espool[sig % ring] = self._espool[sig % old.ring]
            pool[slots.held] = self._pool[old.held]
            epool[slots.held] = self._epool[old.held]
            espool[slots.held] = self._espool[old.held]
        self.depth, self._slots, self._mask = depth, slots, slots.mask
        self._pool, self._epool, self._espool = pool, epool, espool
        self._pool_rows = pool.reshape(-1, 2)
        # each slot's cells as file_tick writes them (H CELL_ROWS, 2), and as V's (2, H, 2)
        self._cells = [pool[i].reshape(h * CELL_ROWS, 2) for i in range(ring)]
        self._slot_msgs = [pool[i].transpose(1, 0, 2) for i in range(ring)]
        self._e_rows = [epool[i] for i in range(ring)]
        self._epool_flat = epool.reshape(-1)
        self._espool_flat = espool.reshape(-1)

    def _energy(self, m: FloatArray) -> FloatArray:
        """e(m) = (h/2)|m - c|^2 per lane of messages shape (..., H, 2, 2); 0 for states."""
        if not self.energetic:
            return np.zeros(m.shape[:-2])
        d = m - self._c_rows.transpose(1, 0, 2)
        out: FloatArray = self._half * (d * d).sum(axis=(-2, -1))
        return out

    def _file(self, msgs: FloatArray, all_ok: bool, ok: FloatArray) -> None:
        """Keep this tick's messages (shape (2H, 2), V's row order) and their energies;
        ``ok``: which are sent and not lost (shape (H,), 0 or 1)."""
        k = self._k
        slot = k & self._mask
        if self._file_loop is not None and self.energetic:
            e = self._e_rows[slot]
            total = self._file_loop(msgs, self._cells[slot], self._c_flat, e, self._half)
            self._count(k, slot, e, all_ok, ok, total)
            return
        self._slot_msgs[slot][...] = msgs.reshape(self._tmp.shape)
        if self.energetic:
            np.subtract(msgs, self._c_flat, out=self._tmp_flat)
            d = self._tmp
            e = self._e_rows[slot]
            sq = self._sq
            if sq is None:
                _einsum("phc,phc,->h", d, d, self._half_a, out=e)
            else:  # (h/2) times the sum of a (2, 2) message's squares, in numpy's order
                np.multiply(d, d, out=sq)
                np.add(sq[0, :, 0], sq[0, :, 1], out=e)
                np.add(e, sq[1, :, 0], out=e)
                np.add(e, sq[1, :, 1], out=e)
                np.multiply(e, self._half, out=e)
            self._count(k, slot, e, all_ok, ok)
            return
        self._k = k + 1

    def _count(
        self, k: int, slot: int, e: FloatArray, all_ok: bool, ok: FloatArray, total: float = -1.0
    ) -> None:
        """Tick k's energies ``e`` (H,), in ring slot ``slot`` (their sum ``total`` when
        known, else -1): E_sent, in flight, lost."""
        if self._es_tick:  # the controller reads E_sent every tick; else summed later
            es = self._espool[slot]
            np.add(self._esent, e, out=es)
            self._esent = es
            self._es_done = k + 1
        if total < 0.0:
            total = float(_SUM(e))
        if all_ok:
            self.flight += total
        else:
            flying = float(e @ ok)
            self.flight += flying
            self.dissipated += total - flying  # lost and unsent waves
        self._k = k + 1

    def _sum_esent(self) -> None:
        """E_sent of every message sent since it was last summed (the ring's E_sent pool)."""
        a, k = self._es_done, self._k
        if k <= a or not self.energetic:
            return
        ring = self._slots.ring
        lo, hi = a % ring, (k - 1) % ring + 1
        if k - a <= ring and lo < hi:  # the slots in one run of the ring: summed in place
            run = self._espool[lo:hi]
            np.copyto(run, self._epool[lo:hi])
            run[0] += self._esent
            accumulate_rows(np.add, run, run)
            self._esent = run[-1].copy()
        else:
            slots = np.arange(a, k) % ring
            rows = np.vstack([self._esent[None, :], self._epool[slots]])
            cum = accumulate_rows(np.add, rows)[1:]
            self._espool[slots] = cum
            self._esent = cum[-1].copy()
        self._es_done = k

    @property
    def emitted(self) -> FloatArray:
        """Shape (H,): the energy each lane's sender emitted since the receiver was built."""
        self._sum_esent()
        out: FloatArray = self._esent - self._esent0
        return out
