"""The delay lines of the numpy batch channel: each tick's messages in, the messages sent
d ticks ago out, every element with its own length d (server/batchchannel.py's numpy path;
the compiled kernel keeps its lines as ``server.batchkernel.Rings``).

Messages are flat: element e of the (2, H, 2, K) messages of a tick (part, half-edge,
column, variant), by receiving row.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["Lines"]


class Lines:
    """The delay lines of every message element: element e (of the flat (2, H, 2, K)
    messages, by receiving row) has a line of d_e ticks, a ring of d_e slots read and
    then rewritten at slot t % d_e, so each variant and row keeps its own length.

    The elements of one length share one block of the store, slot-major, so that a tick
    reads and writes each block's slot as one run of memory (one gather and one scatter
    for the whole batch, each element's index moved a slot a tick). Elements without a
    line (d = 0) get a line of one slot nobody reads. When every element has the same
    length the store is a plain ring of slices.

    Parameters
    ----------
    ticks : (S,) int: d_e.
    history : (S,): what each line holds before t = 0 (every slot).
    """

    def __init__(self, ticks: IntArray, history: FloatArray, shape: tuple[int, ...]) -> None:
        d = np.maximum(ticks, 1)
        size = len(d)
        self._t = 0
        #: Whether every line has the same length (then ``slot`` and ``advance``).
        self.uniform = bool((d == d[0]).all())
        if self.uniform:
            self._depth = int(d[0])
            self._ring = np.empty((self._depth, *shape))
            self._ring[:] = history.reshape(shape)[None]
            return
        values, group, count = np.unique(d, return_inverse=True, return_counts=True)
        order = np.argsort(group, kind="stable")
        rank = np.empty(size, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(count)[:-1]])
        rank[order] = np.arange(size) - np.repeat(starts, count)
        block = values * count
        offset = np.concatenate([[0], np.cumsum(block)[:-1]])
        self._store = np.empty(int(block.sum()))
        for g in range(len(values)):
            members = order[starts[g] : starts[g] + count[g]]
            lo, hi = int(offset[g]), int(offset[g] + block[g])
            self._store[lo:hi].reshape(int(values[g]), int(count[g]))[:] = history[members]
        self._idx = (offset[group] + rank).astype(np.int64)
        self._step = count[group].astype(np.int64)
        self._end = (offset + block)[group].astype(np.int64)
        self._span = block[group].astype(np.int64)
        self._wrap = np.zeros(size, dtype=np.bool_)

    def slot(self) -> FloatArray:
        """Uniform lines: the ring's slot of this tick, the messages sent D ticks ago
        (a view, shape ``shape``), to be overwritten with this tick's (then ``advance``)."""
        out: FloatArray = self._ring[self._t % self._depth]
        return out

    def advance(self) -> None:
        """The next tick (after the slot was rewritten)."""
        self._t += 1

    def read(self, out: FloatArray) -> None:
        """What every line gives at this tick (the message sent d_e ticks ago), into
        ``out`` (S,)."""
        if self.uniform:
            np.copyto(out, self.slot().reshape(-1))
        else:
            self._store.take(self._idx, out=out, mode="clip")

    def write_from(
        self, msg: FloatArray, partner: IntArray, loops: dict[str, Callable[..., Any]]
    ) -> None:
        """Uniform lines: ``write(msg[:, partner].reshape(-1))`` by the compiled ``loops``
        (what each half-edge emitted, (2, H, 2, K), filed under the half-edge that receives
        it); then the next tick. Other lines are ``batchkernel.Rings`` under the kernel."""
        assert self.uniform
        loops["ring_write"](self.slot(), msg, partner)
        self._t += 1

    def write(self, msgs: FloatArray) -> None:
        """File this tick's messages (S,), by receiving element; then the next tick."""
        if self.uniform:
            np.copyto(self.slot().reshape(-1), msgs)
        else:
            idx = self._idx
            self._store[idx] = msgs
            np.add(idx, self._step, out=idx)
            np.greater_equal(idx, self._end, out=self._wrap)
            np.subtract(idx, self._span, out=idx, where=self._wrap)
        self._t += 1
