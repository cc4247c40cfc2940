"""The receiver planning blocks of ticks from its schedule (server/arrivals.py), against the
slow receiver of tests/reference_links.py, lane by lane and tick by tick: the same waves, the
same counters and energies, whether they are read every tick (in the middle of a block) or
only at the end (summed a block at a time)."""

from __future__ import annotations

import numpy as np
import pytest

from server import arrivals, links
from server.arrivals import LaneKinds, Messages, Slots
from server.lanes import EMPTY, POLICIES, LaneRules
from server.receiver import BLOCK, Receiver, block_ticks
from server.scenario import Scenario
from tests.reference_links import Arrivals, Lane, random_arrivals
from tests.test_receiver import rules_of

DT = 0.01
NAMES = ("emitted", "given", "reservoir", "observer", "observer_min")
COUNTS = ("sent", "lost", "dropped", "held", "actions")
#: Blocks of this many ticks in most tests (the slow receiver is slow); the last block short.
SMALL = 40


def compare(
    seed: int,
    every_tick: bool,
    lanes: int = 6,
    ticks: int = 3 * SMALL + 17,
    policy: str = "zero",
    scaling: bool = False,
    tdpa: bool = False,
    mix: bool = False,
    jitter: float = 0.0,
    loss: float = 0.0,
    burst: float = 1.0,
    send_every: int = 1,
    energetic: bool = True,
    base: int = 4,
    block: int = SMALL,
) -> Receiver:
    """Run a scheduled receiver and the slow one on the same waves; compare each tick's
    waves, and the counters every tick (``every_tick``) or at the end."""
    rng = np.random.default_rng(seed)
    rules = rules_of(rng, lanes, mix, policy, scaling, tdpa)
    c = np.zeros((lanes, 2, 2))
    c[:, 0, :] = rng.normal(0, 0.3, (lanes, 2))
    d0 = rng.integers(1, base + 1, lanes)
    sched = random_arrivals(rng, ticks, lanes, d0, jitter, loss, burst, send_every)
    depth = max(sched.max_ticks, int(d0.max()))
    rx = Receiver(rules, depth, DT, c, energetic, 0, sched, block)
    hist = rng.normal(0, 1, (int(d0.max()), lanes, 2, 2))
    rx.preload(hist, d0.astype(np.int64))
    slow = [
        Lane(
            POLICIES[int(rules.policy[h])],
            bool(rules.scaling[h]),
            bool(rules.tdpa[h]),
            c[h],
            DT,
            energetic,
        )
        for h in range(lanes)
    ]
    for h, lane in enumerate(slow):
        lane.preload(0, [hist[i, h] for i in range(int(d0[h]))])
    out = np.zeros((lanes, 2, 2))
    for k in range(ticks):
        rx.receive(out)
        u_slow = np.array([lane.receive(k) for lane in slow])
        np.testing.assert_allclose(out, u_slow, rtol=0, atol=1e-12, err_msg=f"tick {k}")
        if every_tick:
            check(rx, slow, f"tick {k}")
        msgs = 0.5 * out[::-1] + rng.normal(0, 0.5, (lanes, 2, 2))
        offsets, times = sched.emit(k)
        rx.send(msgs)
        for h, lane in enumerate(slow):
            lane.send(k, msgs[h], int(offsets[h]), float(times[h]))
    check(rx, slow, "the end")
    return rx


def check(rx: Receiver, slow: list[Lane], when: str) -> None:
    for name in NAMES:
        np.testing.assert_allclose(
            getattr(rx, name),
            [getattr(lane, name) for lane in slow],
            rtol=1e-12,
            atol=1e-12,
            err_msg=f"{name} at {when}",
        )
    for name in COUNTS:
        assert getattr(rx, name).tolist() == [getattr(lane, name) for lane in slow], (name, when)
    assert rx.sigma_used.tolist() == [
        lane.sigma_used if lane.sigma_used > -1e18 else -(2**62) for lane in slow
    ], when
    assert rx.dissipated == pytest.approx(
        sum(lane.dissipated for lane in slow), rel=1e-12, abs=1e-12
    ), when
    assert rx.flight == pytest.approx(sum(lane.in_flight for lane in slow), rel=1e-12, abs=1e-12)
    assert rx.stored == pytest.approx(
        sum(lane.in_flight + lane.reservoir for lane in slow), rel=1e-12, abs=1e-12
    )


CASES = [
    {"policy": p, "scaling": s, "tdpa": t, "jitter": j, "loss": lo, "burst": b, "send_every": se}
    for p in POLICIES
    for s in (False, True)
    for t in (False, True)
    for (j, lo, b, se) in ((1.5, 0.0, 1.0, 1), (0.0, 0.3, 3.0, 1), (2.0, 0.2, 2.0, 3))
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(str(v) for v in c.values()))
def test_a_scheduled_receiver_matches_the_slow_one(case: dict[str, object]) -> None:
    compare(1, True, **case)  # type: ignore[arg-type]
    compare(2, False, **case)  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", range(6))
def test_a_scheduled_receiver_matches_with_a_rule_per_edge(seed: int) -> None:
    compare(
        seed,
        seed % 2 == 0,
        lanes=10,
        mix=True,
        jitter=1.5,
        loss=0.25,
        burst=2.0,
        send_every=1 + seed % 3,
    )


def test_a_scheduled_receiver_holds_states() -> None:
    rx = compare(3, True, jitter=1.0, loss=0.3, burst=3.0, policy="hold", energetic=False)
    assert rx.dissipated == 0.0 and rx.stored == 0.0
    assert int(rx.held.sum()) > 0


def test_long_silences_repeat_the_last_wave_from_before_the_block() -> None:
    """A hold through more ticks than the ring keeps: the wave comes from the held slot."""
    lanes, ticks = 4, 6 * BLOCK
    off = np.ones((ticks, lanes), dtype=np.int64)
    off[5 : 5 + 3 * BLOCK] = -1  # lost for three blocks
    sched = Arrivals(off, np.zeros((ticks, lanes)))
    rules = LaneRules.uniform(lanes, "hold", False, False)
    rx = Receiver(rules, 1, DT, np.zeros((lanes, 2, 2)), True, 0, sched)
    rx.preload(np.ones((1, lanes, 2, 2)), np.ones(lanes, dtype=np.int64))
    out = np.zeros((lanes, 2, 2))
    sent: list[np.ndarray] = []
    for k in range(ticks):
        rx.receive(out)
        if 6 <= k < 5 + 3 * BLOCK:
            np.testing.assert_array_equal(out, sent[4])  # the last one that arrived
        m = np.full((lanes, 2, 2), float(k + 2))
        sent.append(m)
        rx.send(m)
    assert rx.held.tolist() == [3 * BLOCK] * lanes


def test_a_schedule_of_rows_that_ends_plans_only_what_it_has() -> None:
    sched = random_arrivals(np.random.default_rng(0), 10, 4, 2)
    rx = Receiver(LaneRules.uniform(4, "zero", False, False), 3, DT, np.zeros((4, 2, 2)), True, 0)
    rx.set_schedule(sched)
    out = np.zeros((4, 2, 2))
    for _ in range(10):
        rx.receive(out)
        rx.send(out + 1.0)
    assert rx.sent.tolist() == [10] * 4
    with pytest.raises(IndexError):
        rx.receive(out)


def test_send_says_what_it_expects() -> None:
    sched = random_arrivals(np.random.default_rng(0), 10, 4, 2)
    rules = LaneRules.uniform(4, "zero", False, False)
    rx = Receiver(rules, 3, DT, np.zeros((4, 2, 2)), True, 0, sched)
    out = np.zeros((4, 2, 2))
    rx.receive(out)
    with pytest.raises(
        ValueError, match=r"^send: the receiver reads its schedule; give no offsets$"
    ):
        rx.send(out, *sched.emit(0))
    plain = Receiver(rules, 3, DT, np.zeros((4, 2, 2)), True, 0)
    plain.receive(out)
    with pytest.raises(
        ValueError, match=r"^send: expected the arrival offsets and times of this tick$"
    ):
        plain.send(out)
    with pytest.raises(ValueError, match=r"^send: expected the arrival offsets and times"):
        plain.send(out, np.ones(4, dtype=np.int64))
    with pytest.raises(
        ValueError, match=r"^send_rows: the receiver has no schedule; use send with offsets$"
    ):
        plain.send_rows(np.zeros((8, 2)))


def test_blocks_are_shorter_for_many_lanes() -> None:
    assert block_ticks(12) == BLOCK
    assert block_ticks(2000) == 16
    assert block_ticks(10**7) == 4


def test_a_default_block_matches_too() -> None:
    compare(5, False, ticks=BLOCK + 50, jitter=1.5, loss=0.2, burst=2.0, mix=True, lanes=8, block=0)


def test_messages_join_and_filter() -> None:
    a = Messages(np.array([1, 2]), np.array([0, 1]), np.array([3, 4]), np.array([0.1, 0.2]))
    both = a + Messages.none()
    assert both.sig.tolist() == [1, 2]
    kept = both.where(np.array([False, True]))
    assert (kept.sig.tolist(), kept.lane.tolist(), kept.at.tolist(), kept.fr.tolist()) == (
        [2],
        [1],
        [4],
        [0.2],
    )


def test_a_ring_that_is_not_a_power_of_two_is_refused() -> None:
    with pytest.raises(ValueError, match=r"^ring: expected a power of two, got 12$"):
        Slots(12, 4)


def test_read_gives_what_emit_gives_tick_by_tick() -> None:
    s = Scenario.parse(
        {
            "sim": {"plant": "kinematic", "dt": DT, "seed": 7},
            "channel": {"delay": 0.05, "jitter": 0.02, "loss": 0.2},
        }
    )
    spec = links.LinkSpec.for_channel(s)
    sched = links.Schedule(spec, DT, links.seed(s, "channel"))
    k0, ticks = 37, 90
    off, fr = arrivals.read(sched, k0, ticks, spec.lanes)
    emitted = [
        links.Schedule(spec, DT, links.seed(s, "channel")).emit(k) for k in range(k0, k0 + ticks)
    ]
    np.testing.assert_array_equal(off, [e[0] for e in emitted])
    np.testing.assert_array_equal(fr, [e[1] for e in emitted])
    assert off.shape == (ticks, spec.lanes)


def test_read_of_rows_that_end_gives_what_there_is_and_refuses_none() -> None:
    sched = random_arrivals(np.random.default_rng(0), 10, 4, 2)
    off, fr = arrivals.read(sched, 7, 8, 4)
    np.testing.assert_array_equal(off, sched.offsets[7:])
    np.testing.assert_array_equal(fr, sched.times[7:])
    with pytest.raises(IndexError):
        arrivals.read(sched, 10, 8, 4)


def test_the_candidate_does_not_depend_on_the_order_of_the_messages() -> None:
    """Lane 0 (scaling): the newest sent; lane 1: the last to arrive, the later sent on a
    tie; in whatever order the messages are listed."""
    h, slots = 2, Slots(16, 2)
    scal = np.array([True, False])
    no = np.zeros(h, dtype=np.bool_)
    kinds = LaneKinds(scal, no, no, no, no)
    sig = np.array([5, 3, 7, 6, 2])
    lane = np.array([0, 0, 1, 1, 1])
    fr = np.array([0.001, 0.009, 0.002, 0.002, 0.001])
    empty = np.full(h, EMPTY, dtype=np.int64)
    for order in ([0, 1, 2, 3, 4], [1, 0, 3, 2, 4], [0, 1, 4, 2, 3]):
        o = np.array(order)
        msgs = Messages(sig[o], lane[o], np.full(5, 10), fr[o])
        pl = arrivals.plan(10, 2, msgs, kinds, empty, empty, slots, False, False)
        assert pl.cand[0].tolist() == [5, 7], order
        assert pl.cand[1].tolist() == [EMPTY, EMPTY], order
        assert pl.count[0].tolist() == [2, 3], order
        assert sorted(pl.waste_lane.tolist()) == [0, 1, 1], order


def test_a_hold_repeats_the_wave_used_at_the_first_tick_of_a_block() -> None:
    """Messages arrive at even ticks only; a block starts at an even tick, so its tick 1
    repeats what its tick 0 used (not what was used before the block)."""
    lanes, ticks = 4, 3 * SMALL
    off = np.ones((ticks, lanes), dtype=np.int64)
    off[::2] = -1  # sent at even ticks: lost; at odd ticks: arrive at the next (even) tick
    sched = Arrivals(off, np.zeros((ticks, lanes)))
    rules = LaneRules.uniform(lanes, "hold", False, False)
    rx = Receiver(rules, 1, DT, np.zeros((lanes, 2, 2)), True, 0, sched, SMALL)
    rx.preload(np.ones((1, lanes, 2, 2)), np.ones(lanes, dtype=np.int64))
    out = np.zeros((lanes, 2, 2))
    sent: list[np.ndarray] = []
    for k in range(ticks):
        rx.receive(out)
        if k >= 2:
            last = k - 1 if k % 2 == 0 else k - 2  # sent at an odd tick, arrived at the next
            np.testing.assert_array_equal(out, sent[last], err_msg=f"tick {k}")
        m = np.full((lanes, 2, 2), float(k + 2))
        sent.append(m)
        rx.send(m)
    assert rx.held.tolist() == [ticks // 2] * lanes


@pytest.mark.parametrize("change", ["rules", "schedule"])
@pytest.mark.parametrize("at", [SMALL + 13, SMALL + 1])
def test_a_live_change_in_the_middle_of_a_block_to_the_same_link_changes_nothing(
    change: str, at: int
) -> None:
    """A change at tick ``at`` plans from there: the next plan is of ticks at .. at + P - 1,
    across two of the flight's blocks (at SMALL + 1 one tick into the first, where a block
    that starts a whole number of blocks in is taken whole), and gives what no change gives."""
    rng = np.random.default_rng(11)
    lanes, ticks = 6, 3 * SMALL
    rules = LaneRules.for_edges(["passive-hold", "hold", "zero"], [True, False, False], [True] * 3)
    sched = random_arrivals(rng, ticks, lanes, 3, jitter=1.5, loss=0.2, burst=2.0)
    c = np.zeros((lanes, 2, 2))
    c[:, 0, :] = 0.3
    hist = rng.normal(0, 1, (3, lanes, 2, 2))
    both = []
    for _ in range(2):
        rx = Receiver(rules, sched.max_ticks + 3, DT, c, True, 0, sched, SMALL)
        rx.preload(hist, np.full(lanes, 3, dtype=np.int64))
        both.append(rx)
    changed, kept = both
    msgs = rng.normal(0, 1, (ticks, lanes, 2, 2))
    out_a, out_b = np.zeros((lanes, 2, 2)), np.zeros((lanes, 2, 2))
    for k in range(ticks):
        if k == at:
            if change == "rules":
                changed.set_rules(rules)
            else:
                changed.set_schedule(sched)
        changed.receive(out_a)
        kept.receive(out_b)
        np.testing.assert_array_equal(out_a, out_b, err_msg=f"tick {k}")
        changed.send(msgs[k] + 0.5 * out_a)
        kept.send(msgs[k] + 0.5 * out_b)
    for name in (*NAMES, *COUNTS):
        np.testing.assert_allclose(
            getattr(changed, name), getattr(kept, name), rtol=1e-13, atol=1e-13, err_msg=name
        )
    assert changed.dissipated == pytest.approx(kept.dissipated, rel=1e-13, abs=1e-13)


@pytest.mark.parametrize("seed", range(4))
def test_best_of_cells_is_each_cells_largest_key_then_sig(seed: int) -> None:
    """Against a plain loop over the messages, in any order (a shuffled order makes the
    scatters' first winners wrong, so the rounds matter), with ties of the key."""
    rng = np.random.default_rng(seed)
    n, size = 600, 150
    cell = rng.integers(0, size, n)
    # distinct sigs within a cell: a message is (cell, sig) once
    sig = rng.permutation(n).astype(np.int64)
    key = rng.integers(0, 4, n).astype(np.float64)  # many ties
    for k in (None, key):
        want = np.full(size, -1)
        for i in range(n):
            w = want[cell[i]]
            mine = (sig[i],) if k is None else (k[i], sig[i])
            theirs = None if w < 0 else ((sig[w],) if k is None else (k[w], sig[w]))
            if theirs is None or mine > theirs:
                want[cell[i]] = i
        got = arrivals.best_of_cells(cell, size, sig, k)
        assert got.tolist() == want.tolist()
    assert arrivals.best_of_cells(cell[:0], size, sig[:0]).tolist() == [-1] * size


@pytest.mark.parametrize("shape", [(16, 2000), (3, 40), (1024, 12), (1, 9), (0, 5)])
def test_accumulate_rows_is_numpys_accumulate_to_the_bit(shape: tuple[int, int]) -> None:
    """Row by row (wide, short) or numpy's own (tall): the same numbers, into a new array,
    into ``out`` and in place; a running sum of floats keeps each column's order."""
    rng = np.random.default_rng(7)
    floats = rng.standard_normal(shape) * 10.0 ** rng.integers(-8, 8, shape)
    ints = rng.integers(-(2**40), 2**40, shape)
    for ufunc in (np.add, np.maximum):
        for a in (floats, ints):
            want = ufunc.accumulate(a, axis=0)
            got = arrivals.accumulate_rows(ufunc, a)
            assert got.dtype == want.dtype and got.shape == want.shape
            assert got.tobytes() == want.tobytes()
            out = np.full_like(a, 3)
            assert arrivals.accumulate_rows(ufunc, a, out) is out
            assert out.tobytes() == want.tobytes()
            inplace = a.copy()
            arrivals.accumulate_rows(ufunc, inplace, inplace)
            assert inplace.tobytes() == want.tobytes()
    wide = shape[1] >= arrivals.ROW_BY_ROW * shape[0]
    assert wide == (shape in ((16, 2000), (3, 40), (1, 9), (0, 5)))


@pytest.mark.parametrize(
    "channel",
    [
        {"delay_model": "uniform", "delay_min": 0.3, "delay_max": 0.7, "jitter": 0.02},
        {"loss": 0.2, "loss_burst": 3.0, "policy": "hold", "tdpa": True},
        {"jitter": 0.02, "loss": 0.2, "loss_burst": 3.0, "policy": "passive-hold"},
        {"delay_model": "random-walk", "delay_min": 0.3, "delay_max": 0.7, "scaling": True},
    ],
)
def test_a_wide_receiver_sums_row_by_row_to_the_same_bits(
    channel: dict[str, object], monkeypatch: pytest.MonkeyPatch
) -> None:
    """400 robots on a ring (800 lanes, blocks of 32 ticks: the running maxima and sums go
    row by row) against the same trial with numpy's accumulate everywhere: every sample,
    D, S_ch and counter to the bit."""
    from server.simulation import Simulation

    s = Scenario.parse(
        {
            "field": {"width": 14.0, "height": 14.0},
            "robots": {"count": 400, "initial": [7.0, 7.0], "accessible": [1, 2]},
            "reference": {"position": [3.5, 3.5]},
            "channel": {"kind": "scattering", "delay": 0.5, **channel},
            "sim": {"plant": "kinematic"},
        }
    )

    def run() -> list[bytes]:
        sim = Simulation(s)
        row = sim.layout.empty()
        got = []
        for k in range(90):
            sim.step((0.05 * np.sin(k / 9), 0.02), row)
            got.append(row.tobytes())
        ls = sim.channel.link_state()
        got += [np.asarray(getattr(ls, f)).tobytes() for f in vars(ls)]
        got.append(repr((sim.channel.wave_energy, sim.channel.dissipated)).encode())
        return got

    assert block_ticks(800) * arrivals.ROW_BY_ROW <= 800
    wide = run()
    monkeypatch.setattr(arrivals, "ROW_BY_ROW", 10**9)
    assert run() == wide
