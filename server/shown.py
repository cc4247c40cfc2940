"""What the participant is shown: the recent sample rows, so that a display link delays the
participant's frames by what it says.

With a display link (``[display] delay``, ``jitter``, ``loss``), the participant sees at tick k
the state of an earlier tick, ``Simulation.shown_tick``. The runner writes every tick's row
into a :class:`ShownRing`; the broadcaster builds the participant's frame from the row of the
shown tick (its t, z, u_h and, when ``display.robots`` is on, its robots), so that what the
page draws is late by the display link's delay, to the tick.

The ring holds the ticks of the link's longest delay plus ``MARGIN`` s (the broadcaster reads
a row a few milliseconds after it is due; the margin keeps it from being overwritten
meanwhile) and at most ``MAX_VALUES`` floats. A shown tick older than the ring (a delay longer
than the ring holds, a burst of lost frames, the link switched on live) is not in it:
``get`` says so with None, and the frame falls back to the newest row's ``zshown`` columns
(see ``server.broadcast``).

Written by the runner's thread, read by the event loop's without a lock: each slot carries
the tick it holds, cleared while the row is written, and a reader checks it before and after
copying the row (a sequence lock), so a row being overwritten is never taken for the tick
asked for.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from server import links
from server.humanlinks import display_active

if TYPE_CHECKING:
    from server.scenario import Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Seconds of rows kept beyond the display link's longest delay.
MARGIN = 1.0
#: Most floats a ring holds (16 MB): a long delay at a small dt with many robots is cut to
#: this, and older shown ticks fall back to the newest row's zshown.
MAX_VALUES = 2_000_000
#: The tag of a slot that holds no row (being written, or never).
EMPTY = -1


class ShownRing:
    """The newest rows of a trial, by tick.

    Parameters
    ----------
    width : int
        Floats per row (``RowLayout.width``).
    lag : int
        The longest delay of the display link, in ticks (``LinkSpec.max_ticks``; 0 without).
    dt : float
        Tick period (s), for the margin.
    """

    def __init__(self, width: int, lag: int, dt: float) -> None:
        if width < 1 or lag < 0 or not dt > 0:
            raise ValueError(
                f"a shown ring needs width >= 1, lag >= 0 ticks and dt > 0 s, got width = "
                f"{width}, lag = {lag}, dt = {dt}"
            )
        self.width = width
        self.depth = max(1, min(lag + math.ceil(MARGIN / dt) + 1, MAX_VALUES // width))
        self._rows: FloatArray = np.zeros((self.depth, width))
        self._ticks: IntArray = np.full(self.depth, EMPTY, dtype=np.int64)

    def put(self, k: int, row: FloatArray) -> None:
        """The row of tick k (runner thread), ticks in increasing order."""
        slot = k % self.depth
        self._ticks[slot] = EMPTY
        self._rows[slot] = row
        self._ticks[slot] = k

    def get(self, k: int) -> FloatArray | None:
        """A copy of tick k's row, or None when the ring does not hold it (any thread)."""
        if k < 0:
            return None
        slot = k % self.depth
        if self._ticks[slot] != k:
            return None
        row: FloatArray = self._rows[slot].copy()
        if self._ticks[slot] != k:  # overwritten while copying
            return None
        return row

    def resized(self, lag: int, dt: float) -> ShownRing:
        """A ring for a new longest delay with the rows of this one that fit (between two
        ticks: the runner's lock held)."""
        new = ShownRing(self.width, lag, dt)
        held = self._ticks[self._ticks != EMPTY]
        for k in np.sort(held)[-new.depth :].tolist():
            new.put(k, self._rows[k % self.depth])
        return new


def shown_ring(
    s: Scenario, width: int, dt: float, old: ShownRing | None = None
) -> ShownRing | None:
    """The ring of rows the participant's delayed frames come from, while ``s`` has a
    display link (None without one: the frames are the newest tick's, and the tick pays
    nothing); ``width`` floats a row, tick ``dt`` s. A ring kept across a live change keeps
    the rows that fit; one switched on live starts empty, and holds the shown tick's row
    from the next tick on (the display link starts by showing the current tick)."""
    if not display_active(s.display):
        return None
    lag = links.LinkSpec.for_display(s).max_ticks
    if old is None:
        return ShownRing(width, lag, dt)
    return old.resized(lag, dt)
