"""The receiver's compiled bookkeeping (server/tickkernel.py) against the numpy path, the
reference: the same counters, copies, energies and filing order to the bit, on random
inputs; and whole trials with every link feature on at 800 lanes, both ways.

The comparisons need numba (the ``numba`` extra, which the test extras install): without
it they skip, saying so.
"""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from server import arrivalkernel, arrivals, links, tickkernel
from server.arrivals import CELL_ROWS
from server.inflight import InFlight
from server.lanes import EMPTY
from server.passivity import Passivity
from server.ring import WIDE, Ring
from server.scenario import Scenario
from tests.test_arrivalkernel import trial
from tests.test_batchkernel import HAVE_NUMBA, needs_numba


def test_the_loops_offsets_are_the_schedules() -> None:
    assert (tickkernel.UNSENT_OFFSET, tickkernel.LOST_OFFSET) == (links.UNSENT, links.LOST)


def random_offsets(rng: np.random.Generator, p: int, h: int) -> np.ndarray:
    """A block's arrival offsets: most fly (1 to 80 ticks), some lost, some not sent."""
    off = rng.integers(1, 80, (p, h))
    off[rng.random((p, h)) < 0.2] = links.LOST
    off[rng.random((p, h)) < 0.1] = links.UNSENT
    return off.astype(np.int64)


def sync_inputs(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    h, p, ring = int(rng.integers(1, 40)), int(rng.integers(1, 20)), 128
    a = int(rng.integers(0, p))
    b = int(rng.integers(a, p + 1)) if rng.random() < 0.9 else a
    cand = np.where(rng.random((p, h)) < 0.3, EMPTY, rng.integers(0, 5000, (p, h)))
    last = np.maximum.accumulate(np.where(rng.random((p, h)) < 0.3, np.arange(p)[:, None], -1))
    return {
        "off": random_offsets(rng, int(rng.integers(0, p + 1)), h),
        "sent": rng.integers(0, 9, h),
        "lost": rng.integers(0, 9, h),
        "fresh": rng.random((p, h)) < 0.6,
        "a": a,
        "b": b,
        "held": rng.integers(0, 9, h),
        "waste_lane": rng.integers(0, h, int(rng.integers(0, 3 * h))),
        "dropped": rng.integers(0, 9, h),
        "last_row": last[max(b - 1, 0)].astype(np.int64),
        "cand": cand.astype(np.int64),
        "sigma_used0": rng.integers(-5, 5000, h),
        "newest_row": rng.integers(-5, 5000, h),
        "pool_rows": rng.standard_normal(((ring + 2) * 2 * h, 2)),
        "energy": rng.random((ring + 2) * h),
        "mask": ring - 1,
        "held_slot": ring,
    }


@needs_numba
@pytest.mark.parametrize("seed", range(40))
def test_the_compiled_sync_is_numpys(seed: int) -> None:
    want, got = sync_inputs(seed), sync_inputs(seed)
    r_want = tickkernel.sync_numpy(**want)
    r_got = tickkernel.loops()["sync_block"](**got)
    for name, x in want.items():  # every array changed in place alike
        y = got[name]
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), (seed, name)
    if want["b"] > want["a"]:
        for x, y in zip(r_want, r_got, strict=True):
            assert x.tobytes() == y.tobytes(), seed


def test_the_numpy_sync_counts_holds_drops_and_copies_the_last_used() -> None:
    """sync_numpy's rules on a hand-made block of 2 lanes (the reference the loop must
    match): lane 0 used send tick 9 at block tick 1, lane 1 nothing in the block."""
    h, ring = 2, 16
    pool = np.arange((ring + 2) * 2 * h * 2, dtype=np.float64).reshape(-1, 2)
    energy = np.arange((ring + 2) * h, dtype=np.float64)
    sent, lost, held, dropped = (np.zeros(h, dtype=np.int64) for _ in range(4))
    off = np.array([[links.LOST, 3], [links.UNSENT, 2]], dtype=np.int64)
    cand = np.array([[EMPTY, EMPTY], [9, EMPTY], [EMPTY, EMPTY]], dtype=np.int64)
    fresh = cand != EMPTY
    su, newest = tickkernel.sync_numpy(
        off, sent, lost, fresh, 0, 3, held, np.array([1, 1, 0]), dropped,
        np.array([1, -1]), cand, np.array([4, 5]), np.array([9, 7]),
        pool, energy, ring - 1, ring,
    )  # fmt: skip
    assert sent.tolist() == [1, 2] and lost.tolist() == [1, 0]
    assert held.tolist() == [2, 3] and dropped.tolist() == [1, 2]
    assert su.tolist() == [9, 5] and newest.tolist() == [9, 7]
    # lane l's part p of slot s at pool row (s H + l) CELL_ROWS + p (server/arrivals.py)
    src, dst = 9 * h * CELL_ROWS, ring * h * CELL_ROWS
    assert pool[dst].tolist() == pool[src].tolist()
    assert pool[dst + 1].tolist() == pool[src + 1].tolist()
    assert energy[ring * h] == energy[9 * h]
    lane1 = dst + CELL_ROWS  # lane 1 kept its own
    assert pool[lane1].tolist() != pool[src + CELL_ROWS].tolist()
    assert pool[lane1 + 1].tolist() == [2.0 * (lane1 + 1), 2.0 * (lane1 + 1) + 1]
    assert energy[ring * h + 1] == ring * h + 1


@needs_numba
def test_the_numba_kernel_takes_each_compiled_loop_and_numpy_none() -> None:
    compiled = tickkernel.loops()
    for name, f in compiled.items():
        assert tickkernel.loop(name, "numba") is f, name
        assert tickkernel.loop(name, "numpy") is None, name


def controlled_block(seed: int, compiled: bool) -> tuple[list[int], list[bytes]]:
    """A block of controlled lanes (beside passive-hold ones without the controller, at
    random) driven as ``Receiver.receive_rows`` drives it: ``Passivity.ahead`` from each
    tick not yet done, ``tick`` where it stops; with tickkernel's ``controller_ahead``
    (``compiled``) or numpy's test. The pools: random (seed % 3 == 0), nothing received
    (1: no energy given, none seen), or a lossless link of large waves (2: each tick's
    E_sent is what was given before it plus the wave's energy, the receiver's own sum).
    Returns the ticks ``tick`` ran, and the energies given after each tick, the actions,
    the waves and what was damped."""
    rng = np.random.default_rng(seed)
    h, p, mode = int(rng.integers(1, 12)), int(rng.integers(1, 40)), seed % 3
    tdpa = rng.random(h) < float(rng.choice([0.5, 1.0]))
    tdpa[int(rng.integers(h))] = True
    ph = ~tdpa & (rng.random(h) < 0.7)
    seen0 = rng.uniform(0.0, 10.0, h)
    given0 = seen0 * rng.random(h)  # never more than was seen (the controller keeps it so)
    if mode == 0:  # random pools; ticks whose waves were sent at random too
        n = 64
        energy = rng.uniform(0.0, 1.0, n)
        energy[rng.random(n) < 0.2] = 0.0
        esent = rng.uniform(0.0, 12.0, n)
        planned, newest = rng.integers(0, n, (p, h)), rng.integers(0, n, (p, h))
        sig = np.maximum.accumulate(rng.integers(-5, p, (p, h)), axis=0)
    else:  # message (t, lane) at pool index t H + lane, every wave sent
        energy = np.zeros(p * h) if mode == 1 else rng.uniform(0.0, 1e3, p * h)
        esent = np.zeros(p * h)
        given0 = seen0 = np.zeros(h) if mode == 1 else rng.uniform(1e4, 1e5, h)
        run = given0.copy()
        for t in range(p):
            run = run + energy[t * h : (t + 1) * h]
            esent[t * h : (t + 1) * h] = run
        planned = newest = np.arange(p * h).reshape(p, h)
        sig = np.full((p, h), -1)
    zeros = np.zeros((p, h), dtype=np.int64)
    special = arrivals.Special(zeros, zeros, np.zeros((p, h)), np.zeros((p, h), dtype=bool))
    pl: Any = SimpleNamespace(
        k0=0, ticks=p, planned=planned, newest=newest, newest_sig=sig, live=False,
        waste_lane=np.zeros(0, dtype=np.int64), special=special,
    )  # fmt: skip
    actions = np.zeros(h, dtype=np.int64)
    loop = tickkernel.loops()["controller_ahead"] if compiled else None
    c = rng.standard_normal((2, h, 2))
    pas = Passivity(ph, tdpa, np.zeros(h), c, actions, loop)
    pas.start(pl, given0, seen0)
    waves = rng.standard_normal((p, 2, h, 2))
    ticked, got, free = [], [], 0
    for i in range(p):
        if i >= free:
            free = pas.ahead(pl, i, energy, esent)
        if i >= free:
            out = waves[i].copy()
            got.append(np.array(pas.tick(pl, i, 0, 0, energy, esent, out)).tobytes())
            got.append(out.tobytes())
            ticked.append(i)
            free = i + 1
    return ticked, [pas.given.tobytes(), actions.tobytes(), *got]


@needs_numba
@pytest.mark.parametrize("seed", range(36))
def test_the_compiled_controller_test_ahead_is_numpys(seed: int) -> None:
    """``controller_ahead`` against numpy's ``Passivity.ahead``: the same ticks passed, the
    same energies given after each, the same seen (the running maximum of E_sent, which
    the next ticks' tests read), so the same ticks left to ``tick`` and what it does
    there; on controlled lanes alone and beside lanes without the controller. The
    controller acts where a wave's energy exceeds what the observer has to give (plus
    the slack): never where nothing was received (0 is not above 0), nor on a lossless
    link, where the difference is rounding, inside the slack."""
    fast, slow = controlled_block(seed, True), controlled_block(seed, False)
    assert fast == slow, seed
    if seed % 3:
        assert fast[0] == [], seed


def numpy_sends(off: np.ndarray, fr: np.ndarray, k0: int, ticks: int) -> Any:
    """The numpy path's messages of a block, filed by ``InFlight.add``."""
    msgs, ok, all_ok, _ = tickkernel.sends_numpy(off, fr, k0, np.zeros((2, 0), dtype=np.int64))
    flight = InFlight(ticks)
    flight.add(msgs)
    return flight, ok, np.array(all_ok, dtype=np.bool_)


def test_the_numpy_sends_are_the_cells_that_fly_in_tick_then_lane_order() -> None:
    off = np.array([[3, links.LOST, 1], [links.UNSENT, 2, 5]], dtype=np.int64)
    fr = np.arange(6, dtype=np.float64).reshape(2, 3) / 10
    msgs, ok, all_ok, _ = tickkernel.sends_numpy(off, fr, 40, np.zeros((2, 0), dtype=np.int64))
    assert msgs.sig.tolist() == [40, 40, 41, 41] and msgs.lane.tolist() == [0, 2, 1, 2]
    assert msgs.at.tolist() == [43, 41, 43, 46] and msgs.fr.tolist() == [0.0, 0.2, 0.4, 0.5]
    assert ok.tolist() == [[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]] and all_ok == [False, False]
    every = np.ones((2, 3), dtype=np.int64)
    msgs, _, all_ok, grid = tickkernel.sends_numpy(every, fr, 0, np.zeros((2, 0), np.int64))
    assert all_ok == [True, True] and grid.tolist() == [[0, 0, 0, 1, 1, 1], [0, 1, 2] * 2]
    assert msgs.at.tolist() == [1, 1, 1, 2, 2, 2]


def test_the_numpy_sends_renew_the_kept_grid_when_the_blocks_size_changes() -> None:
    """The (tick, lane) grid ``sends_numpy`` keeps from block to block while every cell
    flies is renewed for a block of another size, whichever way it changed (8 ticks of 2
    lanes after 2 ticks: 16 cells, where 8 / 2 is the old 2 x 2): each block's messages
    are those of a fresh grid."""
    rng = np.random.default_rng(3)
    grid = np.zeros((2, 0), dtype=np.int64)
    for p in (2, 8, 3, 8, 8, 1):
        off = rng.integers(1, 9, (p, 2))
        fr = rng.random((p, 2))
        msgs, _, all_ok, grid = tickkernel.sends_numpy(off, fr, 50, grid)
        want, _, _, _ = tickkernel.sends_numpy(off, fr, 50, np.zeros((2, 0), dtype=np.int64))
        assert all_ok == [True] * p and grid.shape == (2, 2 * p)
        for f in ("sig", "lane", "at", "fr"):
            assert getattr(msgs, f).tolist() == getattr(want, f).tolist(), (p, f)
    assert msgs.sig.tolist() == [50, 50] and msgs.lane.tolist() == [0, 1]


def compiled_sends(off: np.ndarray, fr: np.ndarray, k0: int, ticks: int) -> Any:
    """The compiled path's messages of a block, filed by ``InFlight.add_sends``."""
    loops = tickkernel.loops()
    flight = InFlight(ticks)
    ok, all_ok = flight.add_sends(off, fr, k0, loops["sends_blocks"], loops["sends_file"])
    return flight, ok, all_ok


@needs_numba
@pytest.mark.parametrize("seed", range(20))
def test_the_compiled_sends_are_numpys_in_the_same_order(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # blocks of a power of two (divided by a shift) or not, 2^k - 1 among them
    ticks = [1, 2, 4, 7, 8, 10, 16, 32, 64][seed % 9]
    p, h, k0 = int(rng.integers(1, 40)), int(rng.integers(1, 30)), int(rng.integers(0, 900))
    if seed % 4 == 1:
        k0 = 0  # arrivals in block 0
    off = random_offsets(rng, p, h)
    if seed == 0:
        off[:] = links.LOST  # nothing flies
    fr = rng.random((p, h))
    slow, ok_want, all_want = numpy_sends(off, fr, k0, ticks)
    lo, counts = tickkernel.loops()["sends_blocks"](off, k0, ticks, np.empty(off.shape, np.int32))
    # the first arrival block and each block's count, exactly (no empty blocks around them)
    flying = np.flatnonzero(off.reshape(-1) >= 1)
    blocks = (k0 + flying // h + off.reshape(-1)[flying]) // ticks
    lo_want = int(blocks.min()) if len(blocks) else 0
    counts_want: Any = np.bincount(blocks - lo_want) if len(blocks) else []
    assert (int(lo), counts.tolist()) == (lo_want, list(counts_want)), seed
    fast, ok, all_ok = compiled_sends(off, fr, k0, ticks)
    assert ok.tobytes() == ok_want.tobytes() and all_ok.tolist() == all_want.tolist()
    assert all_ok.dtype == np.bool_
    # a second block's sends after the first's, filed after them in each block
    off2 = random_offsets(rng, p, h)
    fr2 = rng.random((p, h))
    more, _, _, _ = tickkernel.sends_numpy(off2, fr2, k0 + p, np.zeros((2, 0), np.int64))
    slow.add(more)
    loops = tickkernel.loops()
    fast.add_sends(off2, fr2, k0 + p, loops["sends_blocks"], loops["sends_file"])
    for b0 in range(k0 // ticks, (k0 + 2 * p + 80) // ticks + 1):
        x, y = fast.take(b0 * ticks, ticks), slow.take(b0 * ticks, ticks)
        for f in ("sig", "lane", "at", "fr"):
            assert getattr(x, f).tobytes() == getattr(y, f).tobytes(), (seed, b0, f)
    assert fast.all().sig.tolist() == slow.all().sig.tolist() == []


@needs_numba
def test_the_compiled_sends_of_block_0_are_one_block() -> None:
    off = np.array([[1, 2, links.LOST]], dtype=np.int64)
    lo, counts = tickkernel.loops()["sends_blocks"](off, 0, 16, np.empty((1, 3), np.int32))
    assert (int(lo), counts.tolist()) == (0, [2])
    flight, ok, all_ok = compiled_sends(off, np.zeros((1, 3)), 0, 16)
    got = flight.take(0, 16)
    assert (got.sig.tolist(), got.lane.tolist(), got.at.tolist()) == ([0, 0], [0, 1], [1, 2])
    assert ok.tolist() == [[1.0, 1.0, 0.0]] and all_ok.tolist() == [False]


@needs_numba
@pytest.mark.parametrize("ticks", [2, 3])
def test_the_compiled_sends_end_at_the_last_arrivals_block(ticks: int) -> None:
    """The blocks run from the first message's arrival block to the last's: cells that do
    not fly name no block, though their ticks come later than every arrival (the block's
    last ticks send nothing, or lose it)."""
    off = np.full((8, 2), links.UNSENT, dtype=np.int64)
    off[:2] = [[1, 1], [1, links.LOST]]
    off[7, 1] = links.LOST
    lo, counts = tickkernel.loops()["sends_blocks"](off, 0, ticks, np.empty((8, 2), np.int32))
    assert (int(lo), counts.tolist()) == ((0, [2, 1]) if ticks == 2 else (0, [3]))
    flight, ok, all_ok = compiled_sends(off, np.zeros((8, 2)), 0, ticks)
    got = flight.all()
    assert (got.sig.tolist(), got.lane.tolist(), got.at.tolist()) == (
        [0, 0, 1],
        [0, 1, 0],
        [1, 1, 2],
    )
    assert ok.tolist() == [[1.0, 1.0], [1.0, 0.0]] + [[0.0, 0.0]] * 6
    assert all_ok.tolist() == [True] + [False] * 7


@needs_numba
@pytest.mark.parametrize("lanes", [WIDE, 1000])
def test_the_compiled_filing_gives_numpys_wide_energies(lanes: int) -> None:
    rng = np.random.default_rng(lanes)
    c = rng.standard_normal((lanes, 2, 2))
    rings = [Ring(lanes, 8, 0.01, c, True, 0, 4) for _ in range(2)]
    rings[1]._file_loop = tickkernel.loops()["file_tick"]
    for k in range(12):
        msgs = rng.standard_normal((2 * lanes, 2)) * 10.0 ** rng.integers(-3, 3)
        ok = (rng.random(lanes) < 0.8).astype(np.float64)
        for r in rings:
            if k == 6:  # from here E_sent kept every tick, as for the controller
                r._sum_esent()
                r._es_tick = True
            r._file(msgs, bool(ok.all()), ok)
    a, b = rings
    assert a._pool.tobytes() == b._pool.tobytes() and a._epool.tobytes() == b._epool.tobytes()
    assert a._espool.tobytes() == b._espool.tobytes() and a._es_done == b._es_done == 12
    assert (a.flight, a.dissipated, a._k) == (b.flight, b.dissipated, b._k)


@needs_numba
def test_the_compiled_sum_is_numpys_pairwise_sum_at_every_length() -> None:
    rng = np.random.default_rng(5)
    tickkernel.loops()
    from server.tickjit import pairwise_sum as pairwise

    for n in [*range(0, 1100), 2047, 2048, 4000, 4001, 9000, 70001]:
        a = rng.random(n) * 10.0 ** rng.integers(-9, 9, n)
        assert pairwise(a, n) == float(np.add.reduce(a)), n
        if n > 1:  # of a prefix only
            assert pairwise(a, n - 1) == float(np.add.reduce(a[: n - 1])), n
        # numbers of one size, whose sum's rounding depends on the order of the additions
        # (of mixed sizes the largest decide it, and most orders round alike)
        b = 1.0 + rng.random(n)
        assert pairwise(b, n) == float(np.add.reduce(b)), n


@needs_numba
@pytest.mark.parametrize("seed", range(30))
def test_the_compiled_tick_gathers_and_sums_as_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 700)), int(rng.integers(0, 900))
    pool = rng.standard_normal((50 * 2 * h, 2))
    energy = rng.random(50 * h) * 10.0 ** rng.integers(-6, 6, 50 * h)
    args = (
        rng.integers(0, len(pool), 2 * h),
        rng.integers(0, len(energy), h),
        rng.integers(0, len(energy), h),
        bool(rng.random() < 0.5),
        rng.integers(0, len(energy), w),
        rng.random(w) < 0.4,
        bool(rng.random() < 0.5),
    )
    rows, planned, made_ix, made, waste_ix, waste_ph, live = args
    outs = [np.zeros((2 * h, 2)) for _ in range(2)]
    gave = [np.full(h, np.nan) for _ in range(2)]
    want = tickkernel.receive_numpy(
        pool, rows, outs[0], energy, planned, made_ix, made, waste_ix, waste_ph, live,
        np.zeros(0), gave[0],
    )  # fmt: skip
    got = tickkernel.loops()["receive_tick"](
        pool, rows, outs[1], energy, planned, made_ix, made, waste_ix, waste_ph, live,
        np.zeros(max(h, w)), gave[1],
    )  # fmt: skip
    assert outs[0].tobytes() == outs[1].tobytes() and outs[0].tobytes() == pool[rows].tobytes()
    # the energies given, left for the block's sums
    assert gave[0].tobytes() == gave[1].tobytes() == energy[planned].tobytes()
    assert want == tuple(got), seed
    if made and live and w:
        assert want[1] > 0.0 and want[3] == float(np.add.reduce(energy[waste_ix[waste_ph]]))


EVERYTHING: dict[str, Any] = {
    "kind": "scattering",
    "delay": 0.5,
    "delay_model": "random-walk",
    "delay_min": 0.3,
    "delay_max": 0.7,
    "jitter": 0.02,
    "loss": 0.2,
    "loss_burst": 3.0,
    "send_every": 2,
    "scaling": True,
    "tdpa": True,
}


@needs_numba
@pytest.mark.parametrize(
    "channel",
    [
        {**EVERYTHING, "policy": "passive-hold"},
        {**EVERYTHING, "scaling": False, "policy": ["hold", "zero", "passive-hold", "hold"] * 100},
        {"kind": "scattering", "delay": 0.5, "jitter": 0.03, "loss": 0.3, "policy": "hold"},
        # the controller alone (tested ahead), acting on hold's made repeats
        {**EVERYTHING, "scaling": False, "policy": "hold", "send_every": 1},
        {**EVERYTHING, "delay_model": "constant", "jitter": 0.0, "policy": "zero"},
    ],
)
def test_the_kernels_give_the_same_trial_with_every_feature_at_800_lanes(
    channel: dict[str, Any],
) -> None:
    assert trial(400, channel, 150, "numba") == trial(400, channel, 150, "numpy")


def test_many_lanes_take_the_compiled_loops_unless_told_or_without_numba(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    many = arrivalkernel.AUTO_LANES
    monkeypatch.delenv(arrivalkernel.KERNEL_ENV, raising=False)
    assert arrivalkernel.resolve(lanes=many - 1) == "numpy"
    assert arrivalkernel.resolve(lanes=many) == ("numba" if HAVE_NUMBA else "numpy")
    assert arrivalkernel.resolve("numpy", many) == "numpy"  # told
    monkeypatch.setenv(arrivalkernel.KERNEL_ENV, "numpy")
    assert arrivalkernel.resolve(lanes=many) == "numpy"
    monkeypatch.delenv(arrivalkernel.KERNEL_ENV)

    def missing(name: str) -> Any:
        raise ImportError(f"No module named {name!r}")

    arrivalkernel.loops.cache_clear()
    monkeypatch.setattr(importlib, "import_module", missing)
    try:
        assert arrivalkernel.resolve(lanes=many) == "numpy"
    finally:
        arrivalkernel.loops.cache_clear()
    assert tickkernel.loop("sync_block", "numpy") is None


@needs_numba
@pytest.mark.parametrize(
    "channel",
    [
        {"loss": 0.2, "loss_burst": 3.0},
        {"loss": 0.2, "loss_burst": 3.0, "send_every": [1, 2, 3, 2, 4]},  # phases, no flips
        {"loss": 0.5, "loss_burst": 1.5, "send_every": [1, 2, 3, 2, 1]},  # flips (a + b > 1)
        {"loss": [0.5, 0.0, 0.3, 0.5, 0.2], "loss_burst": [1.5, 1.0, 4.0, 1.0, 2.0]},
    ],
)
def test_the_compiled_loss_chain_is_numpys(channel: dict[str, Any]) -> None:
    s = Scenario.parse(
        {"robots": {"count": 5}, "channel": {"kind": "scattering", "delay": 0.5, **channel}}
    )
    spec = links.LinkSpec.for_channel(s)
    seed = np.random.SeedSequence(12)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(arrivalkernel.KERNEL_ENV, "numba")
        fast = links.Schedule(spec, s.sim.dt, seed)
        mp.setenv(arrivalkernel.KERNEL_ENV, "numpy")
        slow = links.Schedule(spec, s.sim.dt, seed)
    assert fast._losses._loop is not None and slow._losses._loop is None
    assert fast._losses._flips == (channel["loss_burst"] != 3.0)  # a lane of 0.5 in bursts of 1.5
    lost = 0
    for k0 in (0, 5, fast.chunk - 3, 3 * fast.chunk + 1, 2 * fast.chunk):  # 2: out of order
        for x, y in zip(fast.block(k0, 40), slow.block(k0, 40), strict=True):
            assert x.tobytes() == y.tobytes(), k0
        lost += int((slow.block(k0, 40)[0] == links.LOST).sum())
    assert lost > 0


def test_every_compiled_tick_loop_is_cached_without_fast_math_or_bounds_checks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """What server/tickjit.py asks numba for, each loop, by a stand-in that records it (a
    fresh copy of the module, so this holds without numba and under NUMBA_DISABLE_JIT)."""
    asked: list[tuple[dict[str, Any], str]] = []

    class Stand:
        @staticmethod
        def njit(**options: Any) -> Any:
            def compiled(f: Any) -> tuple[str, Any]:
                asked.append((options, f.__name__))
                return ("compiled", f)

            return compiled

    monkeypatch.setattr(importlib, "import_module", lambda name: Stand)
    path = Path(tickkernel.__file__).with_name("tickjit.py")
    spec = importlib.util.spec_from_file_location(
        "server.tickjit", path
    )  # (mutmut's mutants go by it)
    assert spec is not None and spec.loader is not None
    copy = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(copy)
    loops = ["_leaf", "pairwise_sum", "receive_tick", "file_tick", "csr_product", "bucket_ends"]
    for name in [*loops, "by_block", "sends_blocks", "sends_file"]:
        assert getattr(copy, name)[0] == "compiled", name
    options = {"cache": True, "fastmath": False, "boundscheck": False}
    assert [o for o, _ in asked] == [options] * 9


@needs_numba
@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_sparse_product_is_scipys(seed: int) -> None:
    """``csr_product`` (the channel's B V under the compiled kernel) against scipy's own
    product, to the bit: rows with no entry, duplicate entries, either index width, zeros
    and values of every size in V."""
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    m, n = int(rng.integers(1, 300)), int(rng.integers(1, 300))
    nnz = int(rng.integers(0, 4 * m))
    rows, cols = rng.integers(0, m, nnz), rng.integers(0, n, nnz)
    vals = rng.standard_normal(nnz) * 10.0 ** rng.integers(-8, 8, nnz)
    b = sp.csr_matrix((vals, (rows, cols)), shape=(m, n))
    if seed % 2:  # duplicates kept and columns unsorted (scipy's loop takes them as given)
        order = np.argsort(rows, kind="stable")
        ptr = np.searchsorted(rows[order], np.arange(m + 1))
        b = sp.csr_matrix((vals[order], cols[order], ptr), shape=(m, n))
    if seed % 3 == 0:
        b.indptr, b.indices = b.indptr.astype(np.int64), b.indices.astype(np.int64)
    x = rng.standard_normal((n, 2)) * 10.0 ** rng.integers(-8, 8, (n, 2))
    x[rng.random((n, 2)) < 0.2] = 0.0
    y = np.full((m, 2), np.nan)
    tickkernel.loops()["csr_product"](b.indptr, b.indices, b.data, x, y)
    assert y.tobytes() == (b @ x).tobytes()
