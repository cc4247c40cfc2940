"""Counts in fixed-width bins (server/histogram.py): the quantile rule, the open last bin."""

from __future__ import annotations

import gc
import math
import random

import pytest

from server.histogram import Histogram, quantile


def by_rank(counts: list[int], p: float, width: float) -> float:
    """The quantile from the values themselves: the upper edge of the bin of the
    ceil(p n)-th smallest (the smallest for p = 0)."""
    values = sorted(b for b, n in enumerate(counts) for _ in range(n))
    if not values:
        return 0.0
    rank = max(1, math.ceil(p * len(values)))
    return (values[rank - 1] + 1) * width if rank <= len(values) else len(counts) * width


def test_the_quantile_is_the_upper_edge_of_the_bin_that_holds_it() -> None:
    counts = [0, 3, 0, 0, 1]  # three values in bin 1, one in bin 4
    assert quantile(counts, 4, 0.5, 1e-3) == 2e-3
    assert quantile(counts, 4, 0.75, 1e-3) == 2e-3  # exactly reached in bin 1
    assert quantile(counts, 4, 0.76, 1e-3) == 5e-3
    assert quantile(counts, 4, 1.0, 1e-3) == 5e-3
    assert quantile(counts, 4, 0.0, 1e-3) == 2e-3  # the first bin that holds a value
    assert quantile(counts, 0, 0.5, 1e-3) == 0.0  # nothing counted
    assert quantile(counts, 4, 1.5, 1e-3) == 5e-3  # past every value: the last edge


def test_the_quantile_is_that_of_the_ranked_values() -> None:
    rng = random.Random(14)
    for _ in range(300):
        counts = [rng.choice((0, 0, 0, 1, 2, 7)) for _ in range(rng.randint(1, 40))]
        total = sum(counts)
        for p in (0.0, 0.01, 0.5, 0.99, 1.0, 1.2, rng.random()):
            assert quantile(counts, total, p, 1e-5) == by_rank(counts, p, 1e-5), (counts, p)


def test_values_go_in_their_bins_and_the_last_is_open() -> None:
    h = Histogram(1e-3, 5)
    assert (h.total, h.largest, h.quantile(0.5)) == (0, 0.0, None)
    for x in (0.0, 0.9e-3, 1e-3, 4.2e-3, 7.0):
        h.add(x)
    assert list(h.counts) == [2, 1, 0, 0, 2]  # 4.2 ms and 7 s both in the last, open bin
    assert (h.total, h.largest) == (5, 7.0)
    assert h.quantile(0.4) == 1e-3 and h.quantile(0.6) == 2e-3
    assert h.quantile(1.0) == 5e-3  # the last edge, however far beyond
    h.add(1e-4)
    assert h.largest == 7.0 and h.counts[0] == 3


@pytest.mark.parametrize(("width", "bins"), [(0.0, 5), (-1e-3, 5), (1e-3, 0)])
def test_a_histogram_needs_a_width_and_a_bin(width: float, bins: int) -> None:
    with pytest.raises(ValueError, match=f"width > 0 and bins >= 1, got {width}, {bins}"):
        Histogram(width, bins)


def test_one_bin_holds_everything() -> None:
    h = Histogram(1e-3, 1)
    h.add(0.5)
    assert list(h.counts) == [1] and h.quantile(0.5) == 1e-3


def test_the_garbage_collector_does_not_walk_the_counts() -> None:
    """A trial's frame latency histogram has 20,000 bins: as a list, every full collection
    of the API process visited each of them (most of its time with 20 trials)."""
    h = Histogram(1e-3, 20_000)
    h.add(0.0025)
    # What a collection visits in it (its traverse): no count, at most its type.
    assert len(gc.get_referents(h.counts)) <= 1
    assert h.counts[2] == 1 and len(h.counts) == 20_000 and sum(h.counts) == 1
