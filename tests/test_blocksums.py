"""A receiver's sums over a block's ticks (server/blocksums.py), from their definitions
(docs/model.md, "Receiving over a link"): the energy each lane gave after each tick, its
observer E_sent(newest received) - given, and the observer's minimum; and the compiled loop,
when given one, is what runs (test_arrivalkernel compares it with numpy to the bit)."""

from __future__ import annotations

from typing import Any

import numpy as np

from server.blocksums import BlockSums


def by_hand(
    planned: np.ndarray,
    newest: np.ndarray,
    energy: np.ndarray,
    esent: np.ndarray,
    given: np.ndarray,
    low: np.ndarray,
    own: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tick by tick, lane by lane, each lane's energies added in tick order."""
    m, h = planned.shape
    g = given.copy()
    seen = obs = np.zeros(h)
    for i in range(m):
        for ln in range(h):
            g[ln] = g[ln] + energy[planned[i, ln]]
        if own is not None:
            g[own[0]] = own[1][i]
        seen = esent[newest[i]]
        obs = seen - g
        np.minimum(low, obs, out=low)
    return g, seen, obs


def test_the_sums_are_each_ticks_given_e_sent_seen_and_the_observers_minimum() -> None:
    rng = np.random.default_rng(3)
    h, pool = 4, 60
    sums = BlockSums(h, None)
    given, low = rng.random(h), np.full(h, 0.5)
    results = []
    for m, own_lanes in [(3, None), (7, [1, 3]), (2, [0]), (7, None)]:  # blocks of any length
        planned, newest = rng.integers(0, pool, (m, h)), rng.integers(0, pool, (m, h))
        energy, esent = rng.random(pool), rng.random(pool) * 3
        own = None
        if own_lanes is not None:
            own = (np.array(own_lanes), rng.random((m, len(own_lanes))) + 2.0)
        low_want = low.copy()
        want = by_hand(planned, newest, energy, esent, given, low_want, own)
        got = sums.run(planned, newest, energy, esent, given, low, own)
        for a, b in zip(got, want, strict=True):
            assert a.tobytes() == b.tobytes()
        assert low.tobytes() == low_want.tobytes()
        results.append((got, [x.copy() for x in got]))
        given = got[0]
    # what a block returned is its own: the next blocks' sums leave it as it was
    for got, kept in results:
        for a, b in zip(got, kept, strict=True):
            assert a.tobytes() == b.tobytes()


def test_a_loop_given_is_what_runs_on_the_energies_the_ticks_read() -> None:
    """With a loop (arrivalkernel's ``block_sums``), ``run`` is the loop's answer, handed the
    energies at ``planned`` (gathered once when the ticks' are not given, else those very
    rows, not gathered again) and no lanes of their own when none are special."""
    calls: list[tuple[Any, ...]] = []
    answer = (np.ones(2), np.ones(2), np.ones(2))

    def loop(*args: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        calls.append(args)
        return answer

    sums = BlockSums(2, loop)
    planned, newest = np.array([[0, 3], [2, 1]]), np.array([[1, 1], [0, 2]])
    energy, esent = np.array([0.5, 1.5, 2.5, 3.5]), np.array([4.0, 5.0, 6.0, 7.0])
    given, low = np.zeros(2), np.zeros(2)
    assert sums.run(planned, newest, energy, esent, given, low, None) is answer
    gave = energy[planned]
    assert sums.run(planned, newest, energy, esent, given, low, None, gave) is answer
    (first, second) = calls
    assert first[0].tolist() == [[0.5, 3.5], [2.5, 1.5]] and second[0] is gave
    for args in calls:
        assert args[1] is newest and args[2] is esent and args[3] is given and args[4] is low
        assert args[5].shape == (0,) and args[6].shape == (2, 0)
