"""The vectorised receiver against the slow one of tests/reference_links.py, lane by lane,
and the energy identity of docs/model.md, "Receiving over a link"."""

from __future__ import annotations

import numpy as np
import pytest

from server.lanes import POLICIES, LaneRules
from server.receiver import Receiver
from server.ring import WIDE
from tests.reference_links import Lane, random_arrivals
from tests.test_batchkernel import needs_numba

DT = 0.01


def rules_of(
    rng: np.random.Generator, lanes: int, mix: bool, policy: str, scaling: bool, tdpa: bool
) -> LaneRules:
    e = lanes // 2
    if not mix:
        return LaneRules.for_edges([policy] * e, [scaling] * e, [tdpa] * e)
    return LaneRules.for_edges(
        [POLICIES[i] for i in rng.integers(0, 3, e)],
        list(rng.integers(0, 2, e).astype(bool)),
        list(rng.integers(0, 2, e).astype(bool)),
    )


def run_both(
    seed: int,
    lanes: int = 6,
    ticks: int = 300,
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
) -> tuple[Receiver, list[Lane], list[tuple[np.ndarray, np.ndarray, float, float]]]:
    """Run the vectorised and the slow receiver on the same random waves; return both and,
    per tick, (u vectorised, u slow, stored, dissipated) of the vectorised one."""
    rng = np.random.default_rng(seed)
    rules = rules_of(rng, lanes, mix, policy, scaling, tdpa)
    c = np.zeros((lanes, 2, 2))
    c[:, 0, :] = rng.normal(0, 0.3, (lanes, 2))
    d0 = rng.integers(1, base + 1, lanes)
    sched = random_arrivals(rng, ticks, lanes, d0, jitter, loss, burst, send_every)
    depth = max(sched.max_ticks, int(d0.max()))
    rx = Receiver(rules, depth, DT, c, energetic, 0)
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
    trace = []
    for k in range(ticks):
        rx.receive(out)
        u_slow = np.array([lane.receive(k) for lane in slow])
        trace.append((out.copy(), u_slow, rx.stored, rx.dissipated))
        for name in ("given", "reservoir", "observer", "observer_min"):
            np.testing.assert_allclose(
                getattr(rx, name),
                [getattr(lane, name) for lane in slow],
                rtol=1e-12,
                atol=1e-12,
                err_msg=f"{name} at tick {k}",
            )
        assert rx.held.tolist() == [lane.held for lane in slow], k
        assert rx.dropped.tolist() == [lane.dropped for lane in slow], k
        assert rx.sigma_used.tolist() == [
            lane.sigma_used if lane.sigma_used > -1e18 else -(2**62) for lane in slow
        ], k
        # waves that depend on what was received, as the coupling's do
        msgs = 0.5 * out[::-1] + rng.normal(0, 0.5, (lanes, 2, 2))
        offsets, times = sched.emit(k)
        rx.send(msgs, offsets, times)
        for h, lane in enumerate(slow):
            lane.send(k, msgs[h], int(offsets[h]), float(times[h]))
    return rx, slow, trace


CASES = [
    {"policy": p, "scaling": s, "tdpa": t, "jitter": j, "loss": lo, "burst": b, "send_every": se}
    for p in POLICIES
    for s in (False, True)
    for t in (False, True)
    for (j, lo, b, se) in ((1.5, 0.0, 1.0, 1), (0.0, 0.3, 3.0, 1), (2.0, 0.2, 2.0, 3))
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(str(v) for v in c.values()))
def test_matches_the_slow_receiver(case: dict[str, object]) -> None:
    for seed in (1, 2):
        rx, slow, trace = run_both(seed, **case)  # type: ignore[arg-type]
        check_same(rx, slow, trace)


@pytest.mark.parametrize("seed", range(8))
def test_matches_the_slow_receiver_with_a_rule_per_edge(seed: int) -> None:
    rx, slow, trace = run_both(
        seed, lanes=10, mix=True, jitter=1.5, loss=0.25, burst=2.0, send_every=1 + seed % 3
    )
    check_same(rx, slow, trace)


def test_states_are_held_when_missing() -> None:
    rx, slow, trace = run_both(3, jitter=1.0, loss=0.3, burst=3.0, policy="hold", energetic=False)
    check_same(rx, slow, trace)
    assert rx.dissipated == 0.0 and rx.stored == 0.0
    assert int(rx.held.sum()) > 0


def check_same(
    rx: Receiver, slow: list[Lane], trace: list[tuple[np.ndarray, np.ndarray, float, float]]
) -> None:
    for k, (u, u_slow, _, _) in enumerate(trace):
        np.testing.assert_allclose(u, u_slow, rtol=0, atol=1e-12, err_msg=f"tick {k}")
    for name in ("emitted", "given", "reservoir", "observer", "observer_min"):
        np.testing.assert_allclose(
            getattr(rx, name),
            [getattr(lane, name) for lane in slow],
            rtol=1e-12,
            atol=1e-12,
            err_msg=name,
        )
    for name in ("sent", "lost", "dropped", "held", "actions"):
        assert getattr(rx, name).tolist() == [getattr(lane, name) for lane in slow], name
    assert rx.dissipated == pytest.approx(
        sum(lane.dissipated for lane in slow), rel=1e-12, abs=1e-12
    )
    assert rx.flight == pytest.approx(sum(lane.in_flight for lane in slow), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("case", CASES[::5], ids=lambda c: "-".join(str(v) for v in c.values()))
def test_energy_identity_holds_every_tick(case: dict[str, object]) -> None:
    """stored[k] - stored[0] = Emitted[k] - Given[k] - D[k], tick by tick."""
    rng = np.random.default_rng(7)
    lanes, ticks = 8, 400
    rules = rules_of(
        rng, lanes, False, str(case["policy"]), bool(case["scaling"]), bool(case["tdpa"])
    )
    c = np.zeros((lanes, 2, 2))
    c[:, 0, :] = 0.4
    sched = random_arrivals(
        rng,
        ticks,
        lanes,
        5,
        float(case["jitter"]),
        float(case["loss"]),
        float(case["burst"]),
        int(case["send_every"]),  # type: ignore[arg-type]
    )
    rx = Receiver(rules, sched.max_ticks + 5, DT, c, True, 0)
    rx.preload(rng.normal(0, 1, (5, lanes, 2, 2)), np.full(lanes, 5, dtype=np.int64))
    s0 = rx.stored
    out = np.zeros((lanes, 2, 2))
    for k in range(ticks):
        rx.receive(out)
        lhs = rx.stored - s0
        rhs = float(rx.emitted.sum() - rx.given.sum()) - rx.dissipated
        assert lhs == pytest.approx(rhs, abs=1e-11), k
        rx.send(out + rng.normal(0, 0.3, out.shape), *sched.emit(k))


def test_bad_rules_are_named() -> None:
    with pytest.raises(
        ValueError, match=r"channel.policy: expected one of .*'zero'.*got 'sometimes'"
    ):
        LaneRules.for_edges(["zero", "sometimes"], [False, False], [False, False])
    with pytest.raises(ValueError, match="one value per edge each, got 2, 1, 2"):
        LaneRules.for_edges(["zero", "hold"], [False], [False, True])
    rx = Receiver(LaneRules.uniform(4, "zero", False, False), 3, DT, np.zeros((4, 2, 2)), True, 0)
    with pytest.raises(ValueError, match="rules: expected 4 lanes, got 6"):
        rx.set_rules(LaneRules.uniform(6, "zero", False, False))
    with pytest.raises(ValueError, match=r"offset: expected shape \(4, 2, 2\), got \(4, 2\)"):
        Receiver(LaneRules.uniform(4, "zero", False, False), 3, DT, np.zeros((4, 2)), True, 0)
    with pytest.raises(ValueError, match="preload: 5 messages for a ring of 3"):
        rx.preload(np.zeros((5, 4, 2, 2)), np.full(4, 5, dtype=np.int64))
    assert LaneRules.uniform(4, "hold", True, False).lanes == 4


def test_preload_refuses_more_messages_in_flight_than_it_is_given() -> None:
    rx = Receiver(LaneRules.uniform(4, "zero", False, False), 3, DT, np.zeros((4, 2, 2)), True, 0)
    with pytest.raises(ValueError, match=r"^preload: 2 messages for a ring of 3$"):
        rx.preload(np.zeros((2, 4, 2, 2)), np.full(4, 3, dtype=np.int64))


def test_a_lane_with_nothing_preloaded_counts_from_zero() -> None:
    """No history: on a lossless link of one tick, each lane gives out exactly what its
    sender emitted before, and its observer stays at 0."""
    rng = np.random.default_rng(5)
    lanes, ticks = 4, 50
    c = np.zeros((lanes, 2, 2))
    c[:, 0, :] = 0.2
    rx = Receiver(LaneRules.uniform(lanes, "zero", False, True), 1, DT, c, True, 0)
    rx.preload(np.zeros((1, lanes, 2, 2)), np.zeros(lanes, dtype=np.int64))
    out = np.zeros((lanes, 2, 2))
    last = np.zeros(lanes)
    for _ in range(ticks):
        rx.receive(out)
        m = rng.normal(0, 1, (lanes, 2, 2))
        last = 0.5 * DT * ((m - c) ** 2).sum(axis=(1, 2))
        rx.send(m, np.ones(lanes, dtype=np.int64), np.zeros(lanes))
    np.testing.assert_allclose(rx.given, rx.emitted - last, rtol=1e-14)
    np.testing.assert_allclose(rx.observer, 0.0, atol=1e-14)
    assert rx.actions.tolist() == [0] * lanes and rx.dissipated == 0.0


def test_emitted_counts_every_wave_across_a_change_of_the_controller() -> None:
    """E_sent is summed every tick under the controller, later without it: switching it off
    between two ticks loses no wave."""
    rng = np.random.default_rng(9)
    lanes = 4
    c = np.zeros((lanes, 2, 2))
    rx = Receiver(LaneRules.uniform(lanes, "zero", False, True), 2, DT, c, True, 0)
    rx.preload(np.zeros((1, lanes, 2, 2)), np.ones(lanes, dtype=np.int64))
    out = np.zeros((lanes, 2, 2))
    total = np.zeros(lanes)
    for k in range(12):
        if k == 5:
            rx.set_rules(LaneRules.uniform(lanes, "zero", False, False))
        rx.receive(out)
        m = rng.normal(0, 1, (lanes, 2, 2))
        total += 0.5 * DT * (m**2).sum(axis=(1, 2))
        rx.send(m, np.ones(lanes, dtype=np.int64), np.zeros(lanes))
    np.testing.assert_allclose(rx.emitted, total, rtol=1e-14)


def test_the_counts_are_integers() -> None:
    rx, slow, _ = run_both(4, lanes=4, ticks=30, loss=0.3, burst=2.0)
    for name in ("sent", "lost", "dropped", "held", "actions", "sigma_used"):
        a = getattr(rx, name)
        assert (a.dtype, a.shape) == (np.dtype(np.int64), (4,)), name
    assert rx.sent.tolist() == [lane.sent for lane in slow]


@pytest.mark.parametrize("lanes", [WIDE - 2, WIDE])
def test_the_energy_emitted_is_the_slow_lanes_sum(lanes: int) -> None:
    """Each wave's energy (h/2)|m - c|^2, summed as the slow lane sums it: to the bit from
    WIDE lanes on (four elementwise passes), to rounding below (einsum)."""
    rng = np.random.default_rng(lanes)
    c = rng.normal(0, 0.3, (lanes, 2, 2))
    rx = Receiver(LaneRules.uniform(lanes, "zero", False, False), 3, DT, c, True, 0)
    slow = [Lane("zero", False, False, c[h], DT, True) for h in range(lanes)]
    out = np.zeros((lanes, 2, 2))
    ok = np.full(lanes, 3, dtype=np.int64)
    for k in range(5):
        rx.receive(out)
        msgs = rng.normal(0, 1.0, (lanes, 2, 2))
        rx.send(msgs, ok, np.zeros(lanes))
        for h, lane in enumerate(slow):
            lane.send(k, msgs[h], 3, 0.0)
    want = [lane.emitted for lane in slow]
    if lanes >= WIDE:
        assert rx.emitted.tolist() == want
    else:
        np.testing.assert_allclose(rx.emitted, want, rtol=1e-14)


@pytest.mark.parametrize("scheduled", [False, True])
def test_waves_that_all_fly_cost_nothing_at_any_width(scheduled: bool) -> None:
    """A lossless link (every message sent, none lost) dissipates nothing: D stays exactly
    0, whether the arrivals come with ``send`` or from the schedule, also on WIDE lanes
    (where a dot product with the flags would not be the sum's order)."""
    rng = np.random.default_rng(8)
    lanes, ticks = WIDE, 12
    c = rng.standard_normal((lanes, 2, 2))
    rules = LaneRules.uniform(lanes, "zero", False, False)
    sched = random_arrivals(rng, ticks, lanes, 2) if scheduled else None
    rx = Receiver(rules, 4, DT, c, True, 0, schedule=sched, kernel="numpy")
    out = np.zeros((lanes, 2, 2))
    for _ in range(ticks):
        rx.receive(out)
        m = rng.standard_normal((lanes, 2, 2))
        if scheduled:
            rx.send(m)
        else:
            rx.send(m, np.full(lanes, 2, dtype=np.int64), rng.uniform(0, DT, lanes))
    assert rx.dissipated == 0.0 and rx.flight > 0.0


def test_a_lane_with_nothing_preloaded_gives_what_a_new_receiver_gives() -> None:
    """docs/model.md: a preloaded lane h holds count_h messages; a lane of count 0 holds
    none, so what it gives (on a lane that holds its last wave) and counts is what a
    receiver that was never preloaded gives, whatever ``msgs`` holds in its column."""
    rng = np.random.default_rng(6)
    lanes, ticks = 4, 8
    c = rng.standard_normal((lanes, 2, 2))
    rules = LaneRules.uniform(lanes, "hold", False, False)
    plain = Receiver(rules, 3, DT, c, True, 0)
    loaded = Receiver(rules, 3, DT, c, True, 0)
    count = np.array([2, 0, 1, 0])
    loaded.preload(rng.standard_normal((2, lanes, 2, 2)), count)
    empty = count == 0
    got, want = np.zeros((lanes, 2, 2)), np.zeros((lanes, 2, 2))
    for k in range(ticks):
        loaded.receive(got)
        plain.receive(want)
        assert np.array_equal(got[empty], want[empty]), k
        m = rng.standard_normal((lanes, 2, 2))
        offsets = np.full(lanes, 3, dtype=np.int64)
        times = np.zeros(lanes)
        loaded.send(m, offsets, times)
        plain.send(m, offsets, times)
    for name in ("given", "observer", "observer_min", "sigma_used", "held"):
        a, b = getattr(loaded, name), getattr(plain, name)
        assert np.array_equal(a[empty], b[empty]), name


@needs_numba
@pytest.mark.parametrize("lanes", [4, WIDE])
def test_the_numba_kernel_takes_every_compiled_loop(
    lanes: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``kernel="numba"`` (and, unset, from AUTO_LANES lanes on) runs each stage's compiled
    loop, the wide filing from WIDE lanes on, also after a live change in the middle of a
    block and after a schedule is set later (the same bits as numpy's, test_arrivalkernel:
    only which runs is checked here)."""
    from server import arrivalkernel, tickkernel

    monkeypatch.delenv("HRN_LINK_KERNEL", raising=False)
    ak, tk = arrivalkernel.loops(), tickkernel.loops()
    rules = LaneRules.uniform(lanes, "hold", False, True)
    c = np.zeros((lanes, 2, 2))

    def check(rx: Receiver) -> None:
        assert rx.kernel == "numba"
        assert rx._block_sums._loop is ak["block_sums"]
        assert rx._by_block is ak["by_block"] and rx._flight._order is ak["by_block"]
        assert isinstance(getattr(rx._planner, "__self__", None), arrivalkernel.Planner)
        assert rx._sends_of == (tk["sends_blocks"], tk["sends_file"])
        assert rx._sync_loop is tk["sync_block"]
        assert rx._tick is tk["receive_tick"] and rx._pas._ahead_loop is tk["controller_ahead"]
        assert rx._file_loop is (tk["file_tick"] if lanes >= WIDE else None)

    sched = random_arrivals(np.random.default_rng(1), 20, lanes, 2)
    rx = Receiver(rules, 3, DT, c, True, 0, schedule=sched, kernel="numba")
    check(rx)
    out = np.zeros((lanes, 2, 2))
    rx.receive(out)
    rx.send(out)
    rx.set_rules(rules)  # a live change in the middle of the block
    check(rx)
    later = Receiver(rules, 3, DT, c, True, 0, kernel="numba")
    later.set_schedule(sched)
    check(later)
    wide = LaneRules.uniform(arrivalkernel.AUTO_LANES, "hold", False, False)
    assert Receiver(wide, 3, DT, np.zeros((wide.lanes, 2, 2)), True, 0).kernel == "numba"


def test_the_numpy_kernel_takes_numpys_stages() -> None:
    from server import arrivals, tickkernel

    rules = LaneRules.uniform(WIDE, "hold", False, True)
    rx = Receiver(rules, 3, DT, np.zeros((WIDE, 2, 2)), True, 0, kernel="numpy")
    assert rx.kernel == "numpy" and rx._planner is arrivals.plan
    assert rx._block_sums._loop is None and rx._by_block is None and rx._sends_of is None
    assert rx._sync_loop is tickkernel.sync_numpy and rx._tick is tickkernel.receive_numpy
    assert rx._file_loop is None and rx._pas._ahead_loop is None


@needs_numba
def test_a_link_of_states_gives_the_same_trial_by_either_kernel() -> None:
    """``delayed`` sends states, not waves: every lane holds what it last got, and the lane
    kinds the compiled plan reads (one row each, none of them missing) give numpy's trial to
    the bit under jitter, bursty loss and a message every other tick."""
    from tests.test_arrivalkernel import trial

    states = {
        "kind": "delayed",
        "delay": 0.3,
        "jitter": 0.02,
        "loss": 0.3,
        "loss_burst": 2.0,
        "send_every": 2,
    }
    assert trial(6, states, 200, "numba") == trial(6, states, 200, "numpy")
