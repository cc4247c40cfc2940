"""The messages a receiver has sent and not yet planned (server/receiver.py), kept by
arrival block: block b is the ticks b P .. b P + P - 1.

Each block's messages are one row of a store, in the order they were filed: a block's
sends, stably by arrival block, after those of the blocks sent before. Taking a block is
then a view of its row, not a copy of its pieces, and the compiled sends (server/tickjit.py's
``sends_blocks`` and ``sends_file``) write each message once, into its row (docs/links.md,
"Filed once, indexed flat"). Arrays as server/arrivals.py's ``Messages``: shape (N,) each.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.arrivals import Messages

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: The store's row that is no block's: the compiled sends' cells that do not fly all go to
#: its first column.
SCRATCH_ROW = 0


class InFlight:
    """The messages in flight by arrival block of ``ticks`` ticks.

    A block taken whole (``take``) is handed out as views of its row, which stays out of
    use until the next ``take`` or ``all``: a receiver plans a block, then ticks through it,
    then takes the next (the plan's ``messages`` are those views until then).

    by_block : the compiled stable order by block (server/arrivalkernel.py's ``by_block``),
        else numpy's.
    """

    def __init__(self, ticks: int, by_block: Callable[..., Any] | None = None) -> None:
        self.ticks = ticks
        self._order = by_block
        self._row_of: dict[int, int] = {}  # block -> its row
        self._free: list[int] = []
        self._fill = [0]  # messages in each row
        self._pinned = SCRATCH_ROW  # the row the last take handed out (none: the scratch)
        self._sig: IntArray = np.zeros((1, 1), dtype=np.int64)
        self._lane: IntArray = np.zeros((1, 1), dtype=np.int64)
        self._at: IntArray = np.zeros((1, 1), dtype=np.int64)
        self._fr: FloatArray = np.zeros((1, 1))
        self._blk: NDArray[np.int32] = np.zeros((0, 0), dtype=np.int32)

    @property
    def _cap(self) -> int:
        """Messages a row holds (the store's columns)."""
        return int(self._sig.shape[1])

    # -- filing ------------------------------------------------------------------------------

    def add(self, msgs: Messages) -> None:
        if not len(msgs.sig):
            return
        block = msgs.at // self.ticks
        lo, hi = int(block.min()), int(block.max())
        if lo == hi:
            self.add_sorted(msgs, lo, np.array([len(msgs.sig)]))
            return
        if self._order is not None:
            order, cuts = self._order(msgs.at, self.ticks, lo, hi - lo + 1)
        else:
            rel = block - lo
            order = np.argsort(rel.astype(np.int16 if hi - lo < 2**15 else np.int64), kind="stable")
            cuts = np.cumsum(np.bincount(rel, minlength=hi - lo + 1))
        s, ln, at, fr = msgs.sig[order], msgs.lane[order], msgs.at[order], msgs.fr[order]
        self.add_sorted(Messages(s, ln, at, fr), lo, cuts)

    def add_sorted(self, msgs: Messages, lo: int, ends: IntArray) -> None:
        """``add`` for messages already in its order: stably by arrival block from block
        ``lo`` on, block lo + b's ending at ``ends[b]``."""
        counts = np.diff(ends, prepend=0)
        rows, pos = self._room(lo, counts)
        start = 0
        for b, end in enumerate(ends.tolist()):
            if end > start:
                row, at = int(rows[b]), int(pos[b])
                stop = at + end - start
                self._sig[row, at:stop] = msgs.sig[start:end]
                self._lane[row, at:stop] = msgs.lane[start:end]
                self._at[row, at:stop] = msgs.at[start:end]
                self._fr[row, at:stop] = msgs.fr[start:end]
            start = end

    def add_sends(
        self,
        off: IntArray,
        fr: FloatArray,
        k0: int,
        count: Callable[..., Any],
        write: Callable[..., Any],
    ) -> tuple[FloatArray, BoolArray]:
        """A block's sends, from the schedule's arrival offsets ``off`` and times within the
        tick ``fr`` (P, H) of ticks k0 .., by the compiled loops (``count``: tickjit's
        ``sends_blocks``, ``write``: its ``sends_file``): the messages that fly, filed as
        ``add`` files ``tickkernel.sends_numpy``'s. Returns which fly (P, H) as 0.0 or 1.0,
        and whether all of a tick's do (P,)."""
        if self._blk.shape != off.shape:
            self._blk = np.empty(off.shape, dtype=np.int32)
        lo, counts = count(off, k0, self.ticks, self._blk)
        rows, pos = self._room(int(lo), counts)
        start = rows * self._cap + pos  # flat indices into the store
        flat = (a.reshape(-1) for a in (self._sig, self._lane, self._at, self._fr))
        ok, all_ok = write(off, fr, k0, self._blk, start, *flat)
        return ok, all_ok

    def _room(self, lo: int, counts: IntArray) -> tuple[IntArray, IntArray]:
        """Room for ``counts[b]`` more messages in block lo + b's row, for each b: each
        block's row and the column its first new message goes to, shape (B + 1,) each, the
        last the scratch cell (what does not fly)."""
        rows = np.zeros(len(counts) + 1, dtype=np.int64)
        pos = np.zeros(len(counts) + 1, dtype=np.int64)
        rows[-1] = SCRATCH_ROW
        fill = self._fill
        for b, c in enumerate(counts.tolist()):
            if not c:
                continue
            row = self._row_of.get(lo + b)
            if row is None:
                row = self._free.pop() if self._free else self._new_row()
                self._row_of[lo + b] = row
            f = fill[row]
            if f + c > self._cap:
                self._grow(f + c)
            rows[b], pos[b] = row, f
            fill[row] = f + c
        return rows, pos

    def _new_row(self) -> int:
        """A row more (the store copied into one row more)."""
        row = len(self._fill)
        self._fill.append(0)
        self._resize(row + 1, self._cap)
        return row

    def _grow(self, need: int) -> None:
        """Columns for at least ``need`` messages a row (a quarter more, or half the
        present capacity more: a few times while a trial's flight fills)."""
        self._resize(len(self._fill), max(need + need // 4, self._cap + self._cap // 2))

    def _resize(self, rows: int, cap: int) -> None:
        """The store as ``rows`` rows of ``cap`` columns, what it holds kept in place."""
        self._sig, self._lane, self._at, self._fr = (
            _enlarged(self._sig, rows, cap),
            _enlarged(self._lane, rows, cap),
            _enlarged(self._at, rows, cap),
            _enlarged(self._fr, rows, cap),
        )

    # -- taking ------------------------------------------------------------------------------

    def _release(self) -> None:
        if self._pinned != SCRATCH_ROW:
            self._fill[self._pinned] = 0
            self._free.append(self._pinned)
            self._pinned = SCRATCH_ROW

    def _row(self, row: int) -> Messages:
        n = self._fill[row]
        return Messages(
            self._sig[row, :n], self._lane[row, :n], self._at[row, :n], self._fr[row, :n]
        )

    def take(self, k0: int, ticks: int) -> Messages:
        """Every message arriving at ticks k0 .. k0 + ticks - 1 (they leave). One block's
        are views of its row, valid until the next ``take`` or ``all``."""
        self._release()
        rows = [
            row
            for b in range(k0 // self.ticks, (k0 + ticks - 1) // self.ticks + 1)
            if (row := self._row_of.pop(b, None)) is not None
        ]
        if not rows:
            return Messages.none()
        if len(rows) == 1:
            got = self._row(rows[0])
            self._pinned = rows[0]
        else:
            got = Messages.joined([self._row(r) for r in rows])  # (a copy: the rows are freed)
            for r in rows:
                self._fill[r] = 0
                self._free.append(r)
        if k0 % self.ticks == 0 and ticks % self.ticks == 0:  # whole blocks: all of them
            return got
        inside = got.at < k0 + ticks
        if bool(inside.all()):
            return got
        self.add(got.where(~inside))
        return got.where(inside)

    def all(self) -> Messages:
        """Every message (they leave), in arrays of their own."""
        self._release()
        parts = [self._row(self._row_of[b]) for b in sorted(self._row_of)]
        got = Messages.joined(parts)
        for row in self._row_of.values():
            self._fill[row] = 0
            self._free.append(row)
        self._row_of = {}
        return got


def _enlarged(a: NDArray[Any], rows: int, cap: int) -> NDArray[Any]:
    """``a`` (2-D) in the top left corner of zeros of shape (rows, cap)."""
    out = np.zeros((rows, cap), dtype=a.dtype)
    out[: a.shape[0], : a.shape[1]] = a
    return out
