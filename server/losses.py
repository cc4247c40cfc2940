"""The losses of a link schedule's chunks (server/links.py): which messages of a chunk of
ticks x lanes are lost, drawn from the chunk's own child streams of the schedule's seed.

docs/model.md, "Link models": each lane is a two-state chain (good, bad: lost), P(good->bad)
= a, P(bad->good) = b; Bernoulli lanes are the chain with a + b = 1, each message's own
draw. A chain steps once a message (on the lane's sent ticks). The state at the tick before
a chunk is found without the chunks before it (``Losses._into``), so any chunk can be drawn
first. By numpy (the reference) or by chunkkernel's compiled ``loss_chain`` (the same
draws and states).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from server import delays

if TYPE_CHECKING:  # the spec holds the lanes' parameters; server.links imports this module
    from server.links import LinkSpec

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: The arrival offset of a lost message.
LOST = -1
#: Child streams of a schedule's seed, spawn key (part, chunk): after server/delays.py's.
LOSS_PART, LOSS_START_PART = 4, 5


class Losses:
    """The lost messages of a schedule's chunks of ``chunk`` ticks (``mark``).

    Parameters
    ----------
    spec : LinkSpec
        The lanes (their loss, loss_burst and send_every).
    seed : SeedSequence
        The schedule's seed.
    chunk : int
        Ticks per chunk.
    loop : callable or None
        chunkkernel's compiled ``loss_chain``, or None for numpy.
    """

    def __init__(
        self,
        spec: LinkSpec,
        seed: np.random.SeedSequence,
        chunk: int,
        loop: Callable[..., Any] | None = None,
    ) -> None:
        s = spec
        self.lanes, self.chunk, self._seed, self._loop = s.lanes, chunk, seed, loop
        self._send_every = s.send_every
        # The loss chain (docs/model.md): P(good->bad) = a, P(bad->good) = b; Bernoulli
        # lanes are the chain with a + b = 1. Each step draws the state afresh, with
        # P(bad) = rho, with probability `refresh`; otherwise it keeps the state (lam >= 0)
        # or flips it (lam < 0).
        burst = s.loss_burst > 1
        b = np.where(burst, 1.0 / s.loss_burst, 1.0 - s.loss)
        a = np.where(burst, s.loss / ((1.0 - s.loss) * s.loss_burst), s.loss)
        lam = 1.0 - a - b
        self._rho = np.where(lam >= 0, a / (a + b), (1.0 - b) / (1.0 + lam))
        #: Whether any lane loses anything.
        self.lossy = bool((s.loss > 0).any())
        chain = (s.loss > 0) & burst
        self._chained = bool(chain.any())
        cols = self._chain_cols = delays.select_lanes(chain)
        self._refresh = (1.0 - np.abs(lam))[cols]
        self._flip = (lam < 0)[cols]
        self._flips = bool(self._flip.any())
        self._every = s.send_every[cols]
        self._every_one = bool((self._every == 1).all())
        self._stationary = (a / (a + b))[cols]
        # the compiled loop's (L,) arrays: which lanes are chains, and their refresh rule
        self._chain_lanes = chain
        self._refresh_all = 1.0 - np.abs(lam)
        self._flip_all = lam < 0
        self._end: BoolArray | None = None  # the chain lanes' states at the last chunk's end
        self._index = -1  # the last chunk marked

    def mark(self, c: int, offsets: IntArray) -> None:
        """Chunk c's lost messages set to LOST in ``offsets`` (C, L)."""
        if self._loop is not None:
            self._mark_by_loop(c, offsets)
        else:
            np.copyto(offsets, LOST, where=self._lost(c))
        self._index = c

    def _rng(self, part: int, index: int) -> np.random.Generator:
        return delays.stream(self._seed, part, index)

    def _ticks(self, c: int) -> IntArray:
        """The ticks of chunk c, shape (C, 1)."""
        k0 = c * self.chunk
        return np.arange(k0, k0 + self.chunk, dtype=np.int64)[:, None]

    def _lost(self, c: int) -> BoolArray:
        """Which messages of chunk c are lost, shape (C, L) (unsent ones included)."""
        fresh_u, refresh_u = self._draws(c)
        lost: BoolArray = fresh_u < self._rho  # the Bernoulli lanes, and every fresh state
        if self._chained:
            assert refresh_u is not None
            carry = self._end if c == self._index + 1 else None
            if carry is None:
                carry = self._into(c)
            cols = self._chain_cols
            state = self._chain(c, refresh_u[:, cols], lost[:, cols], carry)
            lost[:, cols] = state
            self._end = state[-1].copy()
        return lost

    def _mark_by_loop(self, c: int, offsets: IntArray) -> None:
        """``_lost`` by the compiled loop (chunkkernel's ``loss_chain``): chunk c's lost
        messages marked LOST in ``offsets`` (C, L), the same draws (the loop draws them, as
        ``_draws`` does) and states."""
        carry = np.zeros(self.lanes, dtype=bool)
        if self._chained:
            before = self._end if c == self._index + 1 else None
            carry[self._chain_cols] = self._into(c) if before is None else before
        assert self._loop is not None
        end = self._loop(
            self._rng(LOSS_PART, c),
            self._rho,
            self._chain_lanes,
            self._refresh_all,
            self._send_every,
            self._flip_all,
            carry,
            c * self.chunk,
            self._chained,
            self._every_one,
            offsets,
            LOST,
        )
        if self._chained:
            self._end = end[self._chain_cols]

    def _draws(self, c: int) -> tuple[FloatArray, FloatArray | None]:
        """Chunk c's uniforms for the losses, shape (C, L): the fresh states first, then
        (only if some lane is a chain) whether each step draws afresh."""
        shape = (self.chunk, self.lanes)
        rng = self._rng(LOSS_PART, c)
        fresh = rng.random(shape)
        return fresh, rng.random(shape) if self._chained else None

    def _refreshes(self, c: int, refresh_u: FloatArray) -> BoolArray:
        """Where chunk c's chain lanes draw afresh, shape (C, Lc): only on sent ticks (the
        chain steps once a message)."""
        refresh: BoolArray = refresh_u < self._refresh
        if not self._every_one:
            refresh &= self._ticks(c) % self._every == 0
        return refresh

    def _flipped(self, state: BoolArray, ks: IntArray, since: IntArray) -> BoolArray:
        """``state`` flipped once a message sent after tick ``since`` up to tick ``ks``, on
        the lanes that flip (lam < 0)."""
        if not self._flips:
            return state
        steps = ks - since if self._every_one else ks // self._every - since // self._every
        out: BoolArray = state ^ (self._flip & (steps % 2 == 1))
        return out

    def _chain(
        self, c: int, refresh_u: FloatArray, fresh: BoolArray, carry: BoolArray
    ) -> BoolArray:
        """The chain lanes' states at each tick of chunk c (True = bad), shape (C, Lc), given
        their fresh states and their states at the tick before the chunk."""
        k0 = c * self.chunk
        refresh = self._refreshes(c, refresh_u)
        rows = np.arange(self.chunk)[:, None]
        last = np.maximum.accumulate(np.where(refresh, rows, -1), axis=0)
        drawn = last >= 0
        base = np.where(drawn, np.take_along_axis(fresh, np.maximum(last, 0), axis=0), carry)
        return self._flipped(base, self._ticks(c), k0 + np.where(drawn, last, -1))

    def _into(self, c: int) -> BoolArray:
        """The chain lanes' states at tick c * C - 1 without the chunks before it: each is
        set by its last fresh draw, found by looking back chunk by chunk (almost always in
        chunk c - 1), and the flips since; before tick 0, a stationary draw."""
        cols = self._chain_cols
        every = self._every
        end = np.array(c * self.chunk - 1)
        start = self._rng(LOSS_START_PART, 0).random(self.lanes)[cols] < self._stationary
        state = self._flipped(start, end, np.array(-1))
        open_ = np.ones(len(start), dtype=bool)
        for b in range(c - 1, -1, -1):
            k0 = b * self.chunk
            # Lanes that send nothing in chunk b cannot be settled by it.
            sends = (k0 + self.chunk - 1) // every - (k0 - 1) // every > 0
            if not (open_ & sends).any():
                continue
            fresh_u, refresh_u = self._draws(b)
            assert refresh_u is not None
            refresh = self._refreshes(b, refresh_u[:, cols])
            hit = refresh.any(axis=0) & open_
            if hit.any():
                last = self.chunk - 1 - np.argmax(refresh[::-1], axis=0)
                fresh = np.take_along_axis(fresh_u[:, cols], last[None, :], axis=0)[0]
                fresh = fresh < self._rho[cols]
                state = np.where(hit, self._flipped(fresh, end, k0 + last), state)
                open_ &= ~hit
            if not open_.any():
                break
        return state
