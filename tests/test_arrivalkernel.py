"""The receiver's compiled loops (server/arrivalkernel.py) against the numpy path, the
reference: the same plans, schedules and trials to the bit, on random link mixes at 6 and
at 800 lanes; and which kernel a receiver takes.

The comparisons need numba (the ``numba`` extra, which the test extras install): without
it they skip, saying so.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import Any

import numpy as np
import pytest

import server
from server import arrivalkernel, arrivals, chunkkernel
from server.arrivalkernel import KERNEL_ENV, resolve
from server.arrivals import LaneKinds, Messages, Slots
from server.batchkernel import KernelUnavailable
from server.blocksums import BlockSums
from server.inflight import InFlight
from server.lanes import EMPTY
from server.scenario import Scenario
from server.simulation import Simulation
from tests.test_batchkernel import HAVE_NUMBA, needs_numba

POLICY_NAMES = ("zero", "hold", "passive-hold")


def random_channel(rng: np.random.Generator, edges: int) -> dict[str, Any]:
    """A link mix: a delay model, jitter, bursty loss, send_every, a policy per edge,
    scaling and the controller (each on or off at random)."""
    ch: dict[str, Any] = {"kind": "scattering", "delay": 0.5}
    model = str(rng.choice(["constant", "uniform", "random-walk", "steps"]))
    if model in ("uniform", "random-walk"):
        ch.update(delay_model=model, delay_min=0.3, delay_max=0.7)
    elif model == "steps":
        ch.update(delay_model="steps", delay_steps=[[0.0, 0.5], [0.3, 0.2], [0.6, 0.7]])
    if rng.random() < 0.6:
        ch["jitter"] = float(rng.choice([0.01, 0.03]))
    if rng.random() < 0.7:
        ch["loss"] = float(rng.uniform(0.1, 0.4))
        ch["loss_burst"] = float(rng.choice([1.0, 3.0]))
    if rng.random() < 0.4:
        ch["send_every"] = int(rng.integers(2, 4))
    ch["policy"] = [str(rng.choice(POLICY_NAMES)) for _ in range(edges)]
    ch["scaling"] = bool(rng.random() < 0.5)
    ch["tdpa"] = bool(rng.random() < 0.5)
    return ch


def trial(robots: int, channel: dict[str, Any], ticks: int, kernel: str) -> list[bytes]:
    """Every sample, the link state's arrays, S_ch and D of a trial run with ``kernel``."""
    s = Scenario.parse(
        {
            "field": {"width": 14.0, "height": 14.0},
            "robots": {"count": robots, "initial": [7.0, 7.0], "accessible": [1, 2]},
            "reference": {"position": [3.5, 3.5]},
            "channel": channel,
            "sim": {"plant": "kinematic", "seed": 7},
        }
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(KERNEL_ENV, kernel)
        sim = Simulation(s)
    rx = sim.channel._rx
    assert rx is not None and rx.kernel == kernel
    row = sim.layout.empty()
    got = []
    for k in range(ticks):
        sim.step((0.05 * np.sin(k / 9), 0.02), row)
        got.append(row.tobytes())
        if k % 37 == 0:  # counters read in the middle of a block too
            got.append(rx.observer.tobytes() + rx.held.tobytes())
    ls = sim.channel.link_state()
    got += [np.asarray(getattr(ls, f)).tobytes() for f in vars(ls)]
    got.append(np.array([sim.channel.wave_energy, sim.channel.dissipated]).tobytes())
    return got


@needs_numba
@pytest.mark.parametrize("seed", range(8))
def test_the_kernels_give_the_same_trial_at_6_lanes(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ch = random_channel(rng, 3)
    assert trial(3, ch, 400, "numba") == trial(3, ch, 400, "numpy"), ch


@needs_numba
@pytest.mark.parametrize("seed", range(3))
def test_the_kernels_give_the_same_trial_at_800_lanes(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    ch = random_channel(rng, 400)
    assert trial(400, ch, 120, "numba") == trial(400, ch, 120, "numpy"), ch


def random_plan_inputs(
    seed: int, lanes: int = 0, ticks: int = 0, count: int = -1
) -> tuple[Any, ...]:
    """A block's messages (crowded cells, ties of the arrival time) and random lane kinds;
    ``lanes``, ``ticks`` and ``count`` (messages) chosen when given."""
    rng = np.random.default_rng(seed)
    h, p, k0 = int(rng.integers(1, 30)), int(rng.integers(1, 20)), int(rng.integers(0, 500))
    h, p = lanes or h, ticks or p
    n = int(rng.integers(0, 4 * p * h))
    sends = rng.choice(np.arange(k0 - 60, k0 + p), size=n)
    lane = rng.integers(0, h, n)
    # one message a (send tick, lane)
    key = np.unique(sends * h + lane)
    rng.shuffle(key)
    if count >= 0:
        key = rng.choice(np.arange((k0 - 60) * h, (k0 + p) * h), size=count, replace=False)
    sig, lane = key // h, key % h
    at = k0 + rng.integers(0, p, len(key))
    fr = rng.integers(0, 3, len(key)) * 0.004  # many ties
    scal = rng.random(h) < rng.choice([0.0, 0.5, 1.0])
    rep = rng.random(h) < 0.5
    made = rep & (rng.random(h) < 0.7)
    ph = ~rep & (rng.random(h) < 0.5)
    kinds = LaneKinds(scal, rep, made, ph, ph & ~scal)
    su = np.where(rng.random(h) < 0.3, EMPTY, k0 - rng.integers(1, 80, h))
    newest = np.maximum(su, np.where(rng.random(h) < 0.5, su, k0 - rng.integers(1, 20, h)))
    msgs = Messages(
        sig.astype(np.int64), lane.astype(np.int64), at.astype(np.int64), fr.astype(np.float64)
    )
    live, tdpa = bool(rng.random() < 0.3), bool(rng.random() < 0.4)
    return (
        k0,
        p,
        msgs,
        kinds,
        su.astype(np.int64),
        newest.astype(np.int64),
        Slots(128, h),
        live,
        tdpa,
    )


def plain_plan_inputs(seed: int) -> tuple[Any, ...]:
    """``random_plan_inputs`` with no lane that can make the plan special (no passive-hold
    lane, no controller, no live reservoir), and on odd seeds no lane that makes repeats."""
    k0, p, msgs, kinds, su, newest, slots, _, _ = random_plan_inputs(seed)
    no = np.zeros_like(kinds.ph)
    made = kinds.made if seed % 2 == 0 else no
    return (k0, p, msgs, LaneKinds(kinds.scaling, kinds.repeat, made, no, no), su, newest, slots)


def assert_same_plan(want: arrivals.Plan, got: arrivals.Plan, seed: int) -> None:
    """Every field the same numbers (the compiled plan's pool indices may be int32)."""
    for name in [*vars(want), "count"]:
        a, b = getattr(want, name), getattr(got, name)
        if name == "special":
            assert (a is None) == (b is None)
            if a is None:
                continue
            for part in vars(a):
                x, y = getattr(a, part), getattr(b, part)
                assert x.dtype.kind == y.dtype.kind and x.shape == y.shape, (seed, part)
                assert np.array_equal(x, y), (seed, part)
        elif isinstance(a, np.ndarray):
            assert a.dtype.kind == b.dtype.kind and a.shape == b.shape, (seed, name)
            assert np.array_equal(a, b), (seed, name)
        elif name != "messages":
            assert a == b, (seed, name)
            if isinstance(a, list):  # made: bools, as numpy's (not 0.0 and 1.0)
                assert [type(x) for x in a] == [type(x) for x in b], (seed, name)


@needs_numba
@pytest.mark.parametrize("seed", range(60))
def test_the_compiled_plan_is_numpys_plan(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    args: tuple[Any, ...] = (
        random_plan_inputs(seed) if seed < 40 else (*plain_plan_inputs(seed), False, False)
    )
    if seed % 3 == 0:  # int64 pool indices, as for pools too large for int32
        monkeypatch.setattr(arrivalkernel, "IDX_MAX", 0)
    want, got = arrivals.plan(*args), arrivalkernel.plan(*args)
    assert got.rows.dtype == (np.int64 if seed % 3 == 0 else np.int32)
    assert_same_plan(want, got, seed)


@needs_numba
def test_a_planner_reuses_its_buffers_and_gives_each_block_its_plan() -> None:
    """One Planner, block after block of different sizes and kinds (its scratch, left as
    the last plan filled it, is filled anew first): each plan as a fresh one."""
    planner = arrivalkernel.Planner()
    for seed in range(30):
        args = random_plan_inputs(seed % 7 if seed < 14 else seed)
        want = arrivals.plan(*args)
        got = planner.plan(*args)
        assert_same_plan(want, got, seed)


@needs_numba
def test_a_planner_keeps_its_buffers_while_they_hold_the_block_and_grows_them_by_a_quarter(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Buffers are made anew only for more ticks, other lanes, another index width or more
    messages than they hold (then a quarter more than asked for); a shorter block or fewer
    messages after a longer one (whose scratch then holds more than the block) still gives
    numpy's plan, and wide pool indices are int64."""
    planner = arrivalkernel.Planner()

    def check(seed: int, ticks: int, count: int) -> arrivals.Plan:
        args = random_plan_inputs(seed, lanes=6, ticks=ticks, count=count)
        got = planner.plan(*args)
        assert_same_plan(arrivals.plan(*args), got, seed)
        return got

    check(1, 8, 100)
    ix, waste = planner._ix, planner._waste
    check(2, 8, 100)  # the same size: the same buffers
    assert planner._ix is ix and planner._waste is waste
    check(3, 8, 110)  # more messages: room for a quarter more
    assert planner._ix is ix and planner._waste is not waste
    waste = planner._waste
    assert waste.shape[1] == 125
    check(4, 8, 125)
    assert planner._waste is waste
    check(5, 3, 40)  # fewer ticks and messages: the same buffers, the plan of 3 ticks
    assert planner._ix is ix and planner._waste is waste
    for seed in range(6, 16):  # after a plan of fewer messages, one of more
        check(seed, 3 + seed % 6, [125, 7, 0, 90][seed % 4])
    assert planner._ix is ix and planner._ix.dtype == np.int32
    monkeypatch.setattr(arrivalkernel, "IDX_MAX", 0)  # another width: buffers anew
    got = check(20, 8, 100)
    assert planner._ix is not ix and got.planned.dtype == got.waste_ix.dtype == np.int64


@needs_numba
def test_pool_indices_are_int32_up_to_idx_max_and_the_ring_within_int32(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The largest pool index of the plan, (zero + 1) * 2H (E_sent's and the rows' pools),
    at IDX_MAX: int32; one more: int64. A ring and block reaching 2**31 send ticks (the
    scratch's int32) are refused."""
    args = list(random_plan_inputs(7, lanes=5, ticks=6))
    slots: Slots = args[6]
    top = (slots.zero + 1) * 2 * slots.lanes
    for limit, idx in [(top, np.int32), (top - 1, np.int64)]:
        monkeypatch.setattr(arrivalkernel, "IDX_MAX", limit)
        got = arrivalkernel.Planner().plan(*args)
        assert got.planned.dtype == got.rows.dtype == idx, limit
        assert_same_plan(arrivals.plan(*args), got, limit)
    for ring, ticks in [(2**31, 0), (2**31, 1), (2**30, 2**30)]:
        args[1], args[6] = ticks, Slots(ring, 5)
        with pytest.raises(ValueError, match=r"^plan: expected a ring and block within int32"):
            arrivalkernel.plan(*args)


def lane_kinds(h: int, **on: list[int]) -> LaneKinds:
    """Lane kinds with the named ones (scaling, repeat, made, ph, ph_repeat) on the lanes
    listed, the others off."""
    rows = {f: np.zeros(h, dtype=np.bool_) for f in ("scaling", "repeat", "made", "ph")}
    rows["ph_repeat"] = np.zeros(h, dtype=np.bool_)
    for f, where in on.items():
        rows[f][where] = True
    return LaneKinds(rows["scaling"], rows["repeat"], rows["made"], rows["ph"], rows["ph_repeat"])


@needs_numba
def test_the_compiled_plan_of_special_lanes_without_repeats_is_numpys() -> None:
    """No lane repeats: with the controller each lane's ``prev`` is the last used before
    the tick (numpy's); a passive-hold lane whose messages were all used leaves the plan
    not live, an unused message on another lane too (it goes to D), one unused on it makes
    it live; one message unused in all is found."""
    h, p, k0 = 3, 5, 200
    # one message a cell on lanes 0 and 2, and on lane 1 two in one cell (one unused)
    sig = [190, 191, 192, 193, 194, 180, 185, 195, 196, 197, 198, 199]
    lane = [0, 0, 0, 0, 0, 1, 1, 2, 2, 2, 2, 2]
    at = [200, 201, 202, 203, 204, 202, 202, 200, 201, 202, 203, 204]
    ints = [np.array(v, dtype=np.int64) for v in (sig, lane, at)]
    msgs = Messages(ints[0], ints[1], ints[2], np.zeros(12))
    su = np.array([150, 150, EMPTY], dtype=np.int64)
    newest = np.array([160, 150, 170], dtype=np.int64)
    slots = Slots(128, h)
    cases = [
        (lane_kinds(h), True, False),  # the controller alone
        (lane_kinds(h, scaling=[1]), True, False),
        (lane_kinds(h, ph=[0], ph_repeat=[0]), False, False),  # lane 0's all used
        (lane_kinds(h, ph=[1]), False, True),  # lane 1's unused: live
    ]
    for case, (kinds, tdpa, live) in enumerate(cases):
        args = (k0, p, msgs, kinds, su, newest, slots, False, tdpa)
        want, got = arrivals.plan(*args), arrivalkernel.plan(*args)
        assert_same_plan(want, got, case)
        assert want.live == live and len(want.waste_ix) == 1, case
        assert (want.special is not None) == (tdpa or live), case


@needs_numba
@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_plan_writes_the_special_lanes_cells_only_where_it_can_read_them(
    seed: int,
) -> None:
    """Without a controller, a live reservoir or a passive-hold lane the plan writes no
    ``used``, ``prev``, ``gap``, ``ph_rep``, nor ``made_ix`` without made repeats; with
    one of them, all (each of those cells then is as numpy's plan's)."""
    k0, p, m, kd, su, newest, slots = plain_plan_inputs(seed)
    h = slots.lanes
    made = bool(kd.made.any())

    def run(kinds: LaneKinds, live: bool, tdpa: bool, special: bool) -> tuple[Any, ...]:
        ix = np.full((6, p, h), -7, dtype=np.int64)
        flags = np.zeros((2, p, h), dtype=np.bool_)
        flags[1] = True
        gap = np.full((p, h), -7.0)
        rows = np.empty((p, 2, h), dtype=np.int64)
        kind_rows = np.array([kinds.scaling, kinds.repeat, kinds.made, kinds.ph, kinds.ph_repeat])
        arrivalkernel.loops()["plan_cells"](
            m.at, m.lane, m.sig, m.fr, k0, kind_rows, su, newest, slots.mask, slots.held,
            slots.zero, live, tdpa, special, bool(kinds.made.any()),
            np.full((p, h, 3), 3, dtype=np.int32), np.full((p, h), 9.0),  # any: filled first
            np.empty((2, p, h), dtype=np.int64), ix, rows, flags, gap,
            np.empty(p, dtype=np.bool_), np.empty((3, len(m.sig) + 1), dtype=np.int64),
            np.empty(len(m.sig) + 1, dtype=np.bool_), np.empty((2, p + 1), dtype=np.int64),
            np.zeros(len(m.sig) + 1, dtype=np.bool_),
        )  # fmt: skip
        return ix, flags, gap

    ix, flags, gap = run(kd, False, False, False)
    assert (ix[1:3] == -7).all() and (gap == -7.0).all() and flags[1].all()
    assert (ix[3] != -7).all() if made else (ix[3] == -7).all(), seed
    # a controller, a live reservoir or one passive-hold lane: all of them
    for tdpa, live, ph in [(True, False, 0), (False, True, 0), (False, False, 1)]:
        phs = kd.ph.copy()
        phs[:ph] = True
        kinds = LaneKinds(kd.scaling, kd.repeat, kd.made, phs, kd.ph_repeat)
        ix, flags, gap = run(kinds, live, tdpa, True)
        assert (ix[2] != -7).all() and (gap != -7.0).all()
        assert (ix[1] != -7).all() if made else (ix[1] == -7).all(), seed
        want = arrivals.plan(k0, p, m, kinds, su, newest, slots, live, tdpa)
        if want.special is not None:
            assert np.array_equal(ix[2], want.special.prev)
            assert np.array_equal(gap, want.special.gap)
            assert np.array_equal(flags[1], want.special.ph_repeat)


@needs_numba
@pytest.mark.parametrize("seed", range(12))
def test_the_compiled_block_sums_are_numpys(seed: int) -> None:
    """``block_sums`` against BlockSums' numpy path: the energy given, E_sent seen and the
    observer after the last tick, and the observer's minimum, to the bit; with and without
    lanes that take their own sums."""
    rng = np.random.default_rng(seed)
    h, m, pool = int(rng.integers(1, 40)), int(rng.integers(1, 9)), 300
    planned = rng.integers(0, pool, (m, h))
    newest = rng.integers(0, pool, (m, h))
    energy, esent = rng.random(pool), rng.random(pool) * 3
    given, low = rng.random(h), rng.random(h) - rng.random(h)
    own = None
    if seed % 2:
        lanes = np.flatnonzero(rng.random(h) < 0.5)
        own = (lanes, rng.random((m, len(lanes))))
    slow, fast = BlockSums(h, None), BlockSums(h, arrivalkernel.loops()["block_sums"])
    low_slow, low_fast = low.copy(), low.copy()
    want = slow.run(planned, newest, energy, esent, given, low_slow, own)
    got = fast.run(planned, newest, energy, esent, given, low_fast, own)
    for a, b in zip(want, got, strict=True):
        assert a.tobytes() == b.tobytes(), seed
    assert low_slow.tobytes() == low_fast.tobytes(), seed
    # with the ticks' energies kept (the receiver's receive_tick rows), the same sums
    low_kept = low.copy()
    kept = fast.run(planned, newest, energy, esent, given, low_kept, own, energy[planned])
    for a, b in zip(want, kept, strict=True):
        assert a.tobytes() == b.tobytes(), seed
    assert low_slow.tobytes() == low_kept.tobytes(), seed


@needs_numba
def test_the_compiled_block_sums_of_one_own_lane_and_of_no_tick() -> None:
    """One lane taking its own sums (the controller's): its observer minimum from its own
    given, as numpy's; a block of no ticks leaves the given as it was, the observer's
    minimum too, and sees nothing (zeros)."""
    rng = np.random.default_rng(4)
    h, m, pool = 5, 6, 50
    planned, newest = rng.integers(0, pool, (m, h)), rng.integers(0, pool, (m, h))
    energy, esent = rng.random(pool), rng.random(pool) * 3
    given, low = rng.random(h), np.full(h, 5.0)
    own = (np.array([2]), rng.random((m, 1)) + 4.0)  # its given above the others'
    loop = arrivalkernel.loops()["block_sums"]
    low_slow, low_fast = low.copy(), low.copy()
    want = BlockSums(h, None).run(planned, newest, energy, esent, given, low_slow, own)
    got = BlockSums(h, loop).run(planned, newest, energy, esent, given, low_fast, own)
    for a, b in zip(want, got, strict=True):
        assert a.tobytes() == b.tobytes()
    assert low_slow.tobytes() == low_fast.tobytes()
    assert low_fast[2] == min(esent[newest[:, 2]] - own[1][:, 0])
    none = np.zeros((0, h), dtype=np.int64)
    out = loop(np.zeros((0, h)), none, esent, given, low_fast, np.zeros(0, np.int64), own[1][:0])
    assert [x.tolist() for x in out] == [given.tolist(), [0.0] * h, [0.0] * h]
    assert low_fast.tobytes() == low_slow.tobytes()


@needs_numba
def test_filing_by_block_is_numpys_stable_order() -> None:
    rng = np.random.default_rng(3)
    at = rng.integers(40, 400, 5000)
    n = len(at)
    msgs = Messages(np.arange(n), rng.integers(0, 9, n), at, rng.random(n))
    fast, slow = (
        InFlight(16, arrivalkernel.loops()["by_block"]),
        InFlight(16),
    )
    fast.add(msgs)
    slow.add(msgs)
    for k0 in range(32, 416, 16):
        a, b = fast.take(k0, 16), slow.take(k0, 16)
        for f in ("sig", "lane", "at", "fr"):
            assert getattr(a, f).tolist() == getattr(b, f).tolist(), (k0, f)


def test_the_kernel_is_the_environments_else_numpy(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(KERNEL_ENV, raising=False)
    assert resolve() == "numpy"  # even with numba installed: its loading stalls a live tick
    if HAVE_NUMBA:
        monkeypatch.setenv(KERNEL_ENV, "numba")
        assert resolve() == "numba"
    monkeypatch.setenv(KERNEL_ENV, "numpy")
    assert resolve() == "numpy"
    if HAVE_NUMBA:
        assert resolve("numba") == "numba"  # told beats the environment
    monkeypatch.setenv(KERNEL_ENV, "fortran")
    with pytest.raises(ValueError, match=r"HRN_LINK_KERNEL: expected one of numpy, numba, got"):
        resolve()
    with pytest.raises(ValueError, match=r"^kernel: expected one of numpy, numba, got 'c'"):
        resolve("c")


def test_without_numba_a_receiver_takes_numpy_and_asking_for_numba_says_how_to_get_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def missing(name: str) -> Any:
        raise ImportError(f"No module named {name!r}")

    monkeypatch.delenv(KERNEL_ENV, raising=False)
    arrivalkernel.loops.cache_clear()
    monkeypatch.setattr(importlib, "import_module", missing)
    try:
        assert resolve() == "numpy"
        with pytest.raises(KernelUnavailable, match=r"needs numba: pip install -e '\.\[numba\]'"):
            resolve("numba")
        monkeypatch.setenv(KERNEL_ENV, "numba")
        with pytest.raises(KernelUnavailable, match="HRN_LINK_KERNEL=numba needs numba"):
            resolve()
    finally:
        arrivalkernel.loops.cache_clear()


def test_every_loop_is_compiled_cached_without_fast_math_or_bounds_checks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """What numba is asked for, by a stand-in that records it (so this holds without numba
    and under NUMBA_DISABLE_JIT): fast-math would reassociate the sums, and the bits would
    no longer be numpy's."""
    asked: list[dict[str, Any]] = []

    class Stand:
        @staticmethod
        def njit(**options: Any) -> Any:
            asked.append(options)
            return lambda f: ("compiled", f)

    # the filing is server/tickjit.py's (it shares its prefix sum with tickkernel's sends)
    tickjit = types.SimpleNamespace(by_block="tickjit's by_block")
    monkeypatch.setitem(sys.modules, "server.tickjit", tickjit)
    monkeypatch.setattr(server, "tickjit", tickjit, raising=False)
    arrivalkernel.loops.cache_clear()
    monkeypatch.setattr(importlib, "import_module", lambda name: Stand)
    checked: list[Any] = []
    agree = True
    monkeypatch.setattr(chunkkernel, "draws_agree", lambda d: checked.append(d) or agree)
    try:
        got: dict[str, Any] = dict(arrivalkernel.loops())
        assert asked == [{"cache": True, "fastmath": False, "boundscheck": False}]
        assert set(got) == {*arrivalkernel._PYTHON, "by_block"}
        assert checked == [got["draw_rows"]]  # the compiled draw is what is checked
        assert got.pop("by_block") == "tickjit's by_block"
        assert all(v == ("compiled", arrivalkernel._PYTHON[k]) for k, v in got.items())
        # numba's draws not numpy's: the loops that draw are left out (numpy draws)
        arrivalkernel.loops.cache_clear()
        agree = False
        assert set(arrivalkernel.loops()) == {*arrivalkernel._PYTHON, "by_block"} - set(
            chunkkernel.DRAWING
        )
    finally:
        arrivalkernel.loops.cache_clear()


def test_where_numbas_draws_differ_the_schedule_draws_by_numpy(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A loop of DRAWING missing from the loaded loops (their draws differed) is None, as for
    numpy; any other loop is still required; numpy takes none."""
    loaded = {"plan_cells": len, "loss_chain": len}
    monkeypatch.setattr(arrivalkernel, "loops", lambda: loaded)
    assert arrivalkernel.loop("affine_arrivals", "numba") is None
    assert arrivalkernel.loop("loss_chain", "numba") is len
    assert arrivalkernel.loop("plan_cells", "numba") is len
    assert arrivalkernel.loop("plan_cells", "numpy") is None
    with pytest.raises(KeyError):
        arrivalkernel.loop("block_sums", "numba")


def test_prefetch_does_nothing_in_python_and_compiles_to_a_prefetch() -> None:
    """``prefetch`` as Python leaves its array as it was; compiled (server/tickjit.py's
    overload), a loop that calls it is LLVM's prefetch of the element's line and still
    leaves the array as it was."""
    a = np.arange(10.0)
    assert arrivalkernel.prefetch(a, 3) is None and a.tolist() == list(np.arange(10.0))
    numba = pytest.importorskip("numba")
    if numba.config.DISABLE_JIT:
        return
    from server import tickjit  # registers the overload

    assert tickjit.prefetch is arrivalkernel.prefetch

    @numba.njit
    def ask_all(x: Any) -> float:
        for j in range(len(x)):
            arrivalkernel.prefetch(x, j)
        return float(x.sum())

    assert ask_all(a) == 45.0 and a.tolist() == list(np.arange(10.0))
    ir = next(iter(ask_all.inspect_llvm().values()))
    assert "llvm.prefetch" in ir
