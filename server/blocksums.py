"""A receiver's sums over the ticks of a block (server/receiver.py, ``Receiver._sync``):
the energy each lane gave after each tick and its observer, E_sent(newest received) - given,
with the observer's minimum. By numpy (the reference) or by the compiled loop of
server/arrivalkernel.py, to the same bits: each lane's energies are added in tick order.

Arrays: the plan's pool indices (m, H) for block ticks a .. b - 1; the pools flat (energy
and E_sent, as server/ring.py keeps them); a lane's scalars (H,); energies before the
paper's 1/m, in m^2.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.arrivals import accumulate_rows

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class BlockSums:
    """The sums of H lanes, with ``loop`` (arrivalkernel's ``block_sums``) or numpy."""

    def __init__(self, lanes: int, loop: Callable[..., Any] | None) -> None:
        self._h = lanes
        self._loop = loop
        self._sums: FloatArray = np.zeros((2, 0, lanes))  # numpy's, kept from block to block
        self._no_lanes: IntArray = np.zeros(0, dtype=np.int64)

    def run(
        self,
        planned: IntArray,
        newest: IntArray,
        energy: FloatArray,
        esent: FloatArray,
        given: FloatArray,
        observer_min: FloatArray,
        special: tuple[IntArray, FloatArray] | None,
        gave: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """From ``given`` before the ticks: (given, seen, observer) after the last, shape
        (H,) each, ``observer_min`` lowered in place. ``planned`` and ``newest`` (m, H)
        index ``energy`` and ``esent``; ``special``: the lanes (S,) whose given is their own
        (server/passivity.py) and that given after each tick (m, S). ``gave`` (m, H): the
        energies at ``planned`` as the ticks read them (receive_tick's), if kept: the loop
        reads them in order, not again at random (numpy takes its own)."""
        if self._loop is not None:
            lanes, own = special or (self._no_lanes, np.zeros((len(planned), 0)))
            at_planned = energy.take(planned) if gave is None else gave
            out: tuple[FloatArray, FloatArray, FloatArray] = self._loop(
                at_planned, newest, esent, given, observer_min, lanes, own
            )
            return out
        m = len(planned)
        if self._sums.shape[1] < m + 1:
            self._sums = np.zeros((2, m + 1, self._h))
        # row 0 what was given before the block, then given after each tick (kept arrays:
        # no fresh pages a block)
        run, seen = self._sums[0, : m + 1], self._sums[1, :m]
        run[0] = given
        energy.take(planned, 0, run[1:], "clip")
        accumulate_rows(np.add, run, run)
        after = run[1:]
        if special is not None:  # the special lanes' own sums (the reservoirs, the controller)
            after[:, special[0]] = special[1]
        esent.take(newest, 0, seen, "clip")
        given_now, seen_now = after[-1].copy(), seen[-1].copy()
        obs = np.subtract(seen, after, out=seen)
        np.minimum(observer_min, obs.min(axis=0), out=observer_min)
        return given_now, seen_now, obs[-1].copy()
