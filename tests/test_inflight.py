"""The messages in flight by arrival block (server/inflight.py): each leaves once, at its
arrival block's take, in the order it was filed; a block taken whole is views of its row,
which nothing overwrites before the next take; the store grows without losing a message."""

from __future__ import annotations

import numpy as np
import pytest

from server.arrivals import Messages
from server.inflight import SCRATCH_ROW, InFlight
from tests.test_batchkernel import needs_numba


def msgs(sig: list[int], lane: list[int], at: list[int], fr: list[float] | None = None) -> Messages:
    n = len(sig)
    return Messages(
        np.array(sig, dtype=np.int64),
        np.array(lane, dtype=np.int64),
        np.array(at, dtype=np.int64),
        np.zeros(n) if fr is None else np.array(fr),
    )


def rows(m: Messages) -> list[tuple[int, int, int, float]]:
    return list(zip(m.sig.tolist(), m.lane.tolist(), m.at.tolist(), m.fr.tolist(), strict=True))


def test_messages_in_flight_leave_once_by_arrival_tick() -> None:
    fl = InFlight(4)  # blocks of 4 ticks
    at = np.array([9, 2, 5, 3, 6, 12, 4])
    n = len(at)
    fl.add(Messages(np.arange(n), np.arange(n) % 2, at, np.zeros(n)))
    got = fl.take(2, 3)  # ticks 2, 3, 4: across blocks 0 and 1
    assert sorted(zip(got.at.tolist(), got.sig.tolist(), strict=True)) == [(2, 1), (3, 3), (4, 6)]
    assert fl.take(2, 3).sig.tolist() == []
    rest = fl.all()
    assert sorted(zip(rest.at.tolist(), rest.sig.tolist(), strict=True)) == [
        (5, 2),
        (6, 4),
        (9, 0),
        (12, 5),
    ]
    assert fl.all().sig.tolist() == []
    fl.add(Messages(np.array([20]), np.array([1]), np.array([21]), np.array([0.5])))
    assert fl.take(20, 4).at.tolist() == [21]


def test_a_block_keeps_the_order_its_messages_were_filed_in() -> None:
    """Each add's messages after those already in their block, stably: a send block's, then
    the next's (the order the plan's sums of what arrived unused depend on)."""
    fl = InFlight(4)
    fl.add(msgs([0, 0, 1], [1, 0, 1], [9, 5, 8], [0.1, 0.2, 0.3]))
    fl.add(msgs([4, 4], [0, 1], [10, 6], [0.4, 0.5]))
    fl.add_sorted(msgs([5], [2], [11], [0.6]), 2, np.array([1]))
    assert rows(fl.take(4, 4)) == [(0, 0, 5, 0.2), (4, 1, 6, 0.5)]
    assert rows(fl.take(8, 4)) == [(0, 1, 9, 0.1), (1, 1, 8, 0.3), (4, 0, 10, 0.4), (5, 2, 11, 0.6)]
    assert rows(fl.take(12, 4)) == []


def test_a_block_taken_whole_stays_as_it_was_until_the_next_take() -> None:
    """The views a take hands out (a plan's messages) are not written by the adds that come
    before the next take, though they ask for rows; that take frees the row for others."""
    fl = InFlight(2)
    fl.add(msgs([0, 0], [0, 1], [2, 3]))
    got = fl.take(2, 2)
    assert got.sig.base is not None  # a view of the store, not a copy
    want = rows(got)
    for k in range(1, 6):  # more blocks than rows: each add asks for a new one
        fl.add(msgs([k, k, k], [0, 1, 2], [2 * k + 2, 2 * k + 3, 2 * k + 40]))
        assert rows(got) == want, k
    assert fl._pinned != SCRATCH_ROW
    after = fl.take(4, 2)
    assert rows(after) == [(1, 0, 4, 0.0), (1, 1, 5, 0.0)]
    fl.add(msgs([9], [2], [80]))  # may take the first block's row again
    assert rows(fl.take(80, 2)) == [(9, 2, 80, 0.0)]


def test_a_freed_row_holds_nothing_of_its_last_block() -> None:
    fl = InFlight(4)
    fl.add(msgs([0, 0, 0], [0, 1, 2], [4, 5, 6]))
    assert len(fl.take(4, 4).sig) == 3
    fl.add(msgs([3], [1], [9]))
    fl.take(0, 4)  # frees the first block's row
    fl.add(msgs([7], [0], [13]))
    assert rows(fl.take(8, 4)) == [(3, 1, 9, 0.0)]
    assert rows(fl.take(12, 4)) == [(7, 0, 13, 0.0)]


@pytest.mark.parametrize("seed", range(4))
def test_the_store_grows_without_losing_a_message(seed: int) -> None:
    """Rows and columns grow as blocks and their messages come (from one row of one
    column): every message leaves at its block's take, in the order filed."""
    rng = np.random.default_rng(seed)
    fl = InFlight(8)
    sent: list[tuple[int, int, int, float]] = []
    for k in range(0, 400, 8):
        n = int(rng.integers(0, 60 if seed % 2 else 600))
        at = k + 1 + rng.integers(0, 100, n)
        m = Messages(np.full(n, k), rng.integers(0, 50, n), at, rng.random(n))
        sent += rows(m)
        fl.add(m)
        got = fl.take(k, 8)
        want = [r for r in sent if k <= r[2] < k + 8]
        assert rows(got) == want, k
        sent = [r for r in sent if r[2] >= k + 8]
    assert rows(fl.all()) == sorted(sent, key=lambda r: r[2] // 8)


def test_all_hands_out_copies_in_block_order_and_empties_the_store() -> None:
    fl = InFlight(4)
    fl.add(msgs([0, 0, 1], [0, 1, 0], [13, 2, 6]))
    rest = fl.all()
    assert rest.sig.base is None and rows(rest) == [(0, 1, 2, 0.0), (1, 0, 6, 0.0), (0, 0, 13, 0.0)]
    fl.add(msgs([2], [3], [6]))  # the rows are free again: rest is not written
    assert rows(rest)[1] == (1, 0, 6, 0.0)
    assert rows(fl.all()) == [(2, 3, 6, 0.0)] and rows(fl.all()) == []


def test_a_take_within_a_block_keeps_the_rest_in_flight_in_order() -> None:
    """A take from the middle of a block (after a live change) gives what arrives in its
    ticks; the rest of the block stays, in order, before what is filed after."""
    fl = InFlight(4)
    fl.add(msgs([0, 0, 0, 1], [0, 1, 2, 0], [5, 6, 7, 6]))
    assert rows(fl.take(4, 3)) == [(0, 0, 5, 0.0), (0, 1, 6, 0.0), (1, 0, 6, 0.0)]
    fl.add(msgs([2], [1], [7]))
    assert rows(fl.take(7, 4)) == [(0, 2, 7, 0.0), (2, 1, 7, 0.0)]


def test_the_store_reuses_the_rows_it_frees() -> None:
    """Block after block, the rows taken come back: as many rows as blocks in flight at
    once (two here) and the scratch row, however long the trial."""
    fl = InFlight(4)
    for k in range(0, 400, 4):
        fl.add(msgs([k, k], [0, 1], [k + 1, k + 6]))
        assert len(fl.take(k, 4).sig) == (1 if k == 0 else 2)
    assert len(fl._fill) <= 4


def test_the_store_grows_by_a_quarter_more_than_asked_or_half_its_columns() -> None:
    fl = InFlight(4)
    fl.add(msgs(list(range(20)), [0] * 20, [8] * 20))
    assert fl._cap == 25  # 20 asked: a quarter more
    fl.add(msgs([30] * 5, list(range(1, 6)), [9] * 5))  # exactly full: no growth
    assert fl._cap == 25
    fl.add(msgs([31], [0], [10]))  # 26 asked: half the 25 more (a quarter of 26 is less)
    assert fl._cap == 37
    assert len(fl.take(8, 4).sig) == 26


def test_filing_by_block_takes_the_order_it_is_given() -> None:
    """Messages of several blocks are ordered by the compiled stable order when one is
    given (server/arrivalkernel.py's ``by_block``), by numpy's otherwise: the same order."""
    asked: list[int] = []

    def order(at: np.ndarray, ticks: int, lo: int, blocks: int) -> tuple[np.ndarray, np.ndarray]:
        asked.append(blocks)
        rel = at // ticks - lo
        return np.argsort(rel, kind="stable"), np.cumsum(np.bincount(rel, minlength=blocks))

    fast, slow = InFlight(4, order), InFlight(4)
    for fl in (fast, slow):
        fl.add(msgs([0, 0, 0], [0, 1, 2], [9, 2, 5]))
    assert asked == [3]
    for k0 in (0, 4, 8):
        assert rows(fast.take(k0, 4)) == rows(slow.take(k0, 4))


@needs_numba
def test_the_compiled_sends_never_write_a_blocks_row_for_what_does_not_fly() -> None:
    """What does not fly is written to the scratch row, which no block ever gets: not after
    takes that handed out no row, nor after rows were freed."""
    from server import links, tickkernel

    loops = tickkernel.loops()
    fl = InFlight(4)
    assert len(fl.take(0, 4).sig) == 0  # nothing pinned: nothing freed
    fl.add(msgs([0], [0], [5]))
    off = np.array([[links.LOST, 2], [links.UNSENT, links.LOST]], dtype=np.int64)
    for k0 in (3, 7):
        ok, _ = fl.add_sends(
            off, np.full((2, 2), 0.25), k0, loops["sends_blocks"], loops["sends_file"]
        )
        assert ok.tolist() == [[0.0, 1.0], [0.0, 0.0]]
    assert rows(fl.take(4, 4)) == [(0, 0, 5, 0.0), (3, 1, 5, 0.25)]
    assert rows(fl.take(8, 4)) == [(7, 1, 9, 0.25)]
