"""The ring of recent rows a delayed participant frame is built from (server/shown.py)."""

from __future__ import annotations

import numpy as np
import pytest

from server.shown import EMPTY, MARGIN, MAX_VALUES, ShownRing


def row(k: int, width: int = 3) -> np.ndarray:
    return np.full(width, float(k))


def test_the_ring_holds_the_lag_plus_the_margin() -> None:
    ring = ShownRing(3, lag=50, dt=0.01)
    assert ring.depth == 50 + round(MARGIN / 0.01) + 1
    assert ShownRing(3, lag=0, dt=0.5).depth == 0 + 2 + 1


def test_a_tick_is_there_until_it_is_overwritten() -> None:
    ring = ShownRing(3, lag=2, dt=1.0)  # depth 2 + 1 + 1 = 4
    assert ring.depth == 4
    assert ring.get(0) is None  # nothing written yet
    for k in range(6):
        ring.put(k, row(k))
    assert ring.get(1) is None  # slot 1 holds tick 5 now
    for k in (2, 3, 4, 5):
        got = ring.get(k)
        assert got is not None and got.tolist() == [k, k, k]
    assert ring.get(6) is None and ring.get(-1) is None


def test_get_is_a_copy() -> None:
    ring = ShownRing(2, lag=1, dt=1.0)
    ring.put(0, row(0, 2))
    got = ring.get(0)
    assert got is not None
    got[:] = 9.0
    again = ring.get(0)
    assert again is not None and again.tolist() == [0.0, 0.0]


def test_a_row_being_written_is_never_taken_for_the_tick_asked() -> None:
    ring = ShownRing(2, lag=1, dt=1.0)
    ring.put(0, row(0, 2))
    ring._ticks[0] = EMPTY  # what put() does while it writes the row
    assert ring.get(0) is None


def test_the_ring_is_capped_in_floats() -> None:
    width = 1000
    ring = ShownRing(width, lag=10**6, dt=0.001)
    assert ring.depth == MAX_VALUES // width
    assert ShownRing(MAX_VALUES * 2, lag=5, dt=1.0).depth == 1


def test_resized_keeps_the_newest_rows_that_fit() -> None:
    ring = ShownRing(3, lag=6, dt=1.0)  # depth 8
    for k in range(10):
        ring.put(k, row(k))
    small = ring.resized(lag=1, dt=1.0)  # depth 3
    assert small.depth == 3
    assert [small.get(k) is not None for k in range(10)] == [False] * 7 + [True] * 3
    big = small.resized(lag=20, dt=1.0)
    assert [k for k in range(10) if big.get(k) is not None] == [7, 8, 9]
    got = big.get(8)
    assert got is not None and got.tolist() == [8, 8, 8]
    big.put(10, row(10))
    assert big.get(7) is not None  # nothing pushed out yet


@pytest.mark.parametrize(("width", "lag", "dt"), [(0, 1, 0.1), (2, -1, 0.1), (2, 1, 0.0)])
def test_a_bad_ring_says_what_it_needs(width: int, lag: int, dt: float) -> None:
    with pytest.raises(ValueError, match="width >= 1, lag >= 0 ticks and dt > 0 s"):
        ShownRing(width, lag, dt)


def test_a_ring_of_one_float_rows_and_no_lag_works() -> None:
    ring = ShownRing(1, lag=0, dt=1.0)
    ring.put(0, np.array([7.0]))
    got = ring.get(0)
    assert got is not None and got.tolist() == [7.0]
