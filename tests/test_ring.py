"""The ring of a receiver's messages (server/ring.py): each message's energy, E_sent summed
when read (in one run of the ring or across its end), what a lost message costs, and a ring
that grows keeping what it holds."""

from __future__ import annotations

import numpy as np
import pytest

from server.arrivals import CELL_ROWS
from server.ring import WIDE, Ring
from tests.test_batchkernel import needs_numba

DT = 0.01


def ring_of(lanes: int, depth: int = 5, block: int = 4) -> Ring:
    c = np.random.default_rng(1).standard_normal((lanes, 2, 2))
    return Ring(lanes, depth, DT, c, True, 0, block)


def filed(ring: Ring, slot: int) -> np.ndarray:
    """Slot ``slot``'s messages in V's row order (2H, 2), read at the pool rows a plan gives
    (server/arrivals.py: lane h's part p at (slot H + h) CELL_ROWS + p)."""
    base = (slot * ring._h + np.arange(ring._h)) * CELL_ROWS
    out: np.ndarray = ring._pool_rows[np.concatenate([base, base + 1])]
    return out


def energies(ring: Ring, rows: np.ndarray) -> np.ndarray:
    """(h/2)|m - c|^2 per lane, messages in V's row order (2H, 2)."""
    h = ring._h
    d = rows.reshape(2, h, 2) - ring._c_rows
    out: np.ndarray = 0.5 * DT * (d * d).sum(axis=(0, 2))
    return out


@pytest.mark.parametrize("lanes", [3, WIDE])
def test_each_message_keeps_its_energy_and_e_sent_sums_them(lanes: int) -> None:
    """Across more ticks than the ring holds (the sums then wrap the ring's end), E_sent of
    each slot is the running sum of the lane's energies, the flight their sum, and a lost
    message's energy goes to D."""
    ring = ring_of(lanes)
    rng = np.random.default_rng(2)
    total = np.zeros(lanes)
    flight = lost = 0.0
    for k in range(3 * ring._slots.ring + 5):
        rows = rng.standard_normal((2 * lanes, 2))
        ok = (rng.random(lanes) > 0.3).astype(np.float64)
        e = energies(ring, rows)
        ring._file(rows, bool(ok.all()), ok)
        slot = k & ring._slots.mask
        np.testing.assert_allclose(ring._epool[slot], e, rtol=1e-12, atol=0.0)
        assert np.array_equal(filed(ring, slot), rows)
        total += e
        flight += float(e @ ok)
        lost += float(e.sum() - e @ ok)
        if k % 7 == 3:  # read now and then, as a block's start does
            np.testing.assert_allclose(ring.emitted, total, rtol=1e-12)
            np.testing.assert_allclose(ring._espool[slot], total, rtol=1e-12)
    np.testing.assert_allclose(ring.emitted, total, rtol=1e-12)
    assert ring.flight == pytest.approx(flight, rel=1e-12)
    assert ring.dissipated == pytest.approx(lost, rel=1e-12)
    assert ring._k == 3 * ring._slots.ring + 5


def test_e_sent_summed_late_across_the_rings_end_is_each_slots_running_sum() -> None:
    """Messages filed over the ring's end and summed only then: every slot's E_sent is the
    sum up to its own message, in order."""
    ring = ring_of(4)
    r = ring._slots.ring
    rng = np.random.default_rng(3)
    for _ in range(r - 2):  # nearly round the ring, summed
        ring._file(rng.standard_normal((8, 2)), True, np.ones(4))
    before = ring.emitted.copy()
    es = []
    for _ in range(5):  # two before the end, three after: summed in two runs
        rows = rng.standard_normal((8, 2))
        ring._file(rows, True, np.ones(4))
        es.append(energies(ring, rows))
    ring._sum_esent()
    want = before + np.cumsum(es, axis=0)
    got = ring._espool[[(r - 2 + i) % r for i in range(5)]]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # a whole ring's worth at once, from a slot that is not the first: every slot once
    start = ring._k
    before = ring.emitted.copy()
    es = []
    for _ in range(r):
        rows = rng.standard_normal((8, 2))
        ring._file(rows, True, np.ones(4))
        es.append(energies(ring, rows))
    assert start % r != 0
    ring._sum_esent()
    got = ring._espool[[(start + i) % r for i in range(r)]]
    np.testing.assert_allclose(got, before + np.cumsum(es, axis=0), rtol=1e-12)


def test_a_ring_that_grows_keeps_every_message_and_its_sums() -> None:
    ring = ring_of(3, depth=2, block=2)
    rng = np.random.default_rng(4)
    sent = []
    for _ in range(ring._slots.ring):
        rows = rng.standard_normal((6, 2))
        ring._file(rows, True, np.ones(3))
        sent.append(rows)
    es = ring.emitted.copy()
    old_ring, old_held = ring._slots.ring, ring._slots.held
    energy, esent = ring._epool.copy(), ring._espool.copy()
    # the held slot: each lane's last used message, as a receiver keeps it
    ring._pool[old_held] = 7.0
    ring._epool[old_held] = energy[old_held] = 3.0
    ring._espool[old_held] = esent[old_held] = 5.0
    ring._alloc(40)
    new = ring._slots
    assert new.ring > old_ring and ring.depth == 40
    for k, rows in enumerate(sent):
        slot = k % new.ring
        assert np.array_equal(filed(ring, slot), rows)
        assert np.array_equal(ring._epool[slot], energy[k % old_ring])
        assert np.array_equal(ring._espool[slot], esent[k % old_ring])
    assert (ring._pool[new.held] == 7.0).all()
    assert (ring._epool[new.held] == 3.0).all() and (ring._espool[new.held] == 5.0).all()
    np.testing.assert_allclose(ring.emitted, es, rtol=0.0)
    assert np.array_equal(filed(ring, new.zero), ring._c_flat)
    # the flat views are the new pools'; a lane's cell (its message) is within a cache line
    assert np.shares_memory(ring._pool_rows, ring._pool)
    assert ring._pool.ctypes.data % 64 == 0 and ring._pool.flags.c_contiguous
    assert ring._epool_flat.shape == (ring._epool.size,)
    assert ring._espool_flat.shape == (ring._espool.size,)
    assert np.shares_memory(ring._espool_flat, ring._espool)


def test_states_have_no_energy_and_a_bad_offset_is_named() -> None:
    ring = Ring(2, 3, DT, np.zeros((2, 2, 2)), False, 0, 1)
    ring._file(np.ones((4, 2)), False, np.zeros(2))
    assert ring.flight == 0.0 and ring.dissipated == 0.0
    sent = [np.arange(4 * 2.0).reshape(4, 2) + k for k in range(1, 4)]
    for rows in sent:  # each tick's states in its own slot, the tick after the last
        ring._file(rows, True, np.ones(2))
    assert ring._k == 4
    for k, rows in enumerate(sent, start=1):
        assert np.array_equal(filed(ring, k & ring._slots.mask), rows)
    none = ring._energy(np.ones((5, 2, 2, 2)))
    assert none.shape == (5, 2) and not none.any()
    with pytest.raises(ValueError, match=r"offset: expected shape \(2, 2, 2\), got \(3, 2, 2\)"):
        Ring(2, 3, DT, np.zeros((3, 2, 2)), True, 0, 1)


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=needs_numba)])
def test_a_tick_whose_waves_all_fly_is_in_flight_whole_and_costs_nothing(compiled: bool) -> None:
    """Every wave of a tick sent and not lost: their sum (numpy's) goes into the flight, and
    D stays exactly 0 (no dot product with the flags, whose order is not the sum's)."""
    ring = ring_of(WIDE)
    if compiled:
        from server import tickkernel

        ring._file_loop = tickkernel.loops()["file_tick"]
    rng = np.random.default_rng(5)
    flight = 0.0
    for _ in range(40):
        rows = rng.standard_normal((2 * WIDE, 2)) * 10.0 ** rng.integers(-3, 3)
        ring._file(rows, True, np.ones(WIDE))
        flight += float(np.add.reduce(ring._e_rows[(ring._k - 1) & ring._slots.mask]))
    assert ring.dissipated == 0.0 and ring.flight == flight


@pytest.mark.parametrize("depth", [0, 1, 2])
def test_the_ring_is_as_deep_as_asked_and_at_least_one_tick(depth: int) -> None:
    """``depth`` is what a receiver may be preloaded with (docs/model.md: count <= S <=
    depth): a ring asked for 0 or 1 ticks holds 1, and a receiver on it refuses 2 messages
    in flight however large the power of two it keeps them in."""
    from server.receiver import LaneRules, Receiver

    assert ring_of(2, depth=depth).depth == max(depth, 1)
    rules = LaneRules.uniform(2, "zero", False, False)
    rx = Receiver(rules, depth, DT, np.zeros((2, 2, 2)), True, 0)
    too_many = max(depth, 1) + 1
    with pytest.raises(ValueError, match=rf"^preload: {too_many} messages for a ring of "):
        rx.preload(np.zeros((too_many, 2, 2, 2)), np.ones(2, dtype=np.int64))
    rx.preload(np.zeros((too_many - 1, 2, 2, 2)), np.ones(2, dtype=np.int64))
