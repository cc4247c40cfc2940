"""Counts in fixed-width bins and their quantiles: how the runner's tick lateness and the
broadcaster's frame latency are kept, at one list increment per value (no allocation), with
the quantiles taken only when asked.

A value x (s, >= 0) goes in bin ``min(int(x / width), bins - 1)``: the last bin is
open-ended. A quantile is the upper edge of the bin that holds it, so it is never below the
true value and at most one ``width`` above it (the last bin's edge for anything beyond).
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence


def quantile(counts: Sequence[int], total: int, p: float, width: float) -> float:
    """The p-quantile (0 <= p <= 1) of ``total`` values counted in ``counts``, bins of
    ``width``: the upper edge of the first bin that holds a value and where the running count
    reaches p * total; 0.0 when there is none."""
    if total == 0:
        return 0.0
    target = p * total
    seen = 0
    # Bin by bin, stopping at the quantile's: the values sit in the first bins of a trial that
    # kept time, so this reads a few of them, not all (a running sum of every bin costs
    # about 1 ms for 20,000).
    for b, count in enumerate(counts):
        seen += count
        if seen >= target and count:
            return (b + 1) * width
    return len(counts) * width


class Histogram:
    """Values (s) counted in ``bins`` bins of ``width`` s, the last open-ended; and the
    largest value seen.

    Parameters
    ----------
    width : float
        Bin width (s), > 0.
    bins : int
        Number of bins, >= 1.
    """

    __slots__ = ("_last", "counts", "largest", "total", "width")

    def __init__(self, width: float, bins: int) -> None:
        if not (width > 0 and bins >= 1):
            raise ValueError(f"a histogram needs width > 0 and bins >= 1, got {width}, {bins}")
        self.width = width
        # Machine integers, not a list: the garbage collector does not walk an array, and a
        # list of 20,000 counts per trial was most of a full collection's time in the API
        # process (docs/server.md, "Round 17").
        self.counts = array("q", bytes(8 * bins))
        self._last = bins - 1
        self.total = 0
        self.largest = 0.0

    def add(self, x: float) -> None:
        """Count one value x (s)."""
        b = int(x / self.width)
        if b > self._last:  # not min(): a builtin call costs a fifth of this method
            b = self._last
        self.counts[b] += 1
        self.total += 1
        if x > self.largest:
            self.largest = x

    def quantile(self, p: float) -> float | None:
        """The p-quantile (:func:`quantile`), None when nothing was counted."""
        total = self.total
        if total == 0:
            return None
        # Read in place while the event loop may count more: at worst a value off.
        return quantile(self.counts, total, p, self.width)
