"""The passive-hold reservoirs and the passivity controller (server/passivity.py) at their
edges, on schedules chosen here (docs/model.md, "Receiving over a link"): what a controlled
lane does before anything arrived and on a lossless link, and a passive-hold lane repeating
a wave at rest. The lane-by-lane comparison with the slow receiver is in test_arrivals and
test_receiver."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.lanes import LaneRules
from server.passivity import Passivity
from server.receiver import Receiver
from tests.reference_links import LOST, Arrivals, random_arrivals

DT = 0.01
LANES = 4


def rest_waves(value: float) -> np.ndarray:
    """c_h, shape (H, 2, 2): lane h at rest at value + h in its q part."""
    c = np.zeros((LANES, 2, 2))
    c[:, 0, :] = value + np.arange(LANES)[:, None]
    return c


def tick_calls(mp: pytest.MonkeyPatch) -> list[int]:
    """Count the ticks ``Passivity.tick`` runs (the ones ``ahead`` could not pass)."""
    calls = [0]
    tick = Passivity.tick

    def counted(self: Passivity, *args: Any) -> float:
        calls[0] += 1
        return tick(self, *args)

    mp.setattr(Passivity, "tick", counted)
    return calls


def test_a_controlled_lane_that_has_received_nothing_gives_c_and_damps_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Nothing given, nothing seen: the test ahead passes every tick (0 is not above 0), so
    ``tick`` never runs."""
    calls = tick_calls(monkeypatch)
    ticks, delay = 8, 3
    sched = Arrivals(np.full((ticks, LANES), delay, dtype=np.int64), np.zeros((ticks, LANES)))
    c = rest_waves(0.5)
    rx = Receiver(LaneRules.uniform(LANES, "zero", False, True), delay, DT, c, True, 0, sched)
    out = np.zeros((LANES, 2, 2))
    sent: list[np.ndarray] = []
    for k in range(ticks):
        rx.receive(out)
        # nothing until the first wave arrives (zero energy given, none seen: nothing to damp)
        np.testing.assert_array_equal(out, c if k < delay else sent[k - delay])
        m = c + 0.1 * (k + 1)
        sent.append(m)
        rx.send(m)
    assert rx.actions.tolist() == [0] * LANES
    assert rx.dissipated == 0.0
    assert calls == [0]


def test_a_lossless_controlled_link_leaves_large_waves_untouched(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The sender's E_sent and the receiver's given are running sums of the same energies;
    with large waves they differ by more than 1e-12 / E_sent, never by 1e-12 E_sent. Each
    fresh wave's energy is then the observer's to within rounding, inside the slack: the
    test ahead passes it, and ``tick`` never runs."""
    calls = tick_calls(monkeypatch)
    ticks, delay = 300, 2
    rng = np.random.default_rng(4)
    sched = Arrivals(np.full((ticks, LANES), delay, dtype=np.int64), np.zeros((ticks, LANES)))
    c = rest_waves(0.0)
    rx = Receiver(LaneRules.uniform(LANES, "hold", False, True), delay, DT, c, True, 0, sched)
    hist = rng.normal(0, 1e3, (delay, LANES, 2, 2))
    rx.preload(hist, np.full(LANES, delay, dtype=np.int64))
    sent = list(hist)
    out = np.zeros((LANES, 2, 2))
    for k in range(ticks):
        rx.receive(out)
        np.testing.assert_array_equal(out, sent[k], err_msg=f"tick {k}")
        m = rng.normal(0, 1e3, (LANES, 2, 2))
        sent.append(m)
        rx.send(m)
    assert rx.actions.tolist() == [0] * LANES
    assert rx.dissipated == 0.0
    assert float(rx.observer_min.min()) > -1e-12 * float(rx.emitted.min())
    assert calls == [0]


def test_passive_hold_repeating_a_wave_at_rest_gives_c_and_pays_nothing() -> None:
    """Lane by lane: a wave c + 1 is in flight; at tick 2 a wave c + 2 (sent at 0) and c
    itself (sent at 1, arriving later in the tick) arrive: c is used, c + 2 goes to the
    reservoir; then nothing more comes and c (energy 0) is repeated."""
    ticks = 8
    off = np.full((ticks, LANES), -1, dtype=np.int64)  # lost from tick 2 on
    off[0], off[1] = 2, 1
    times = np.zeros((ticks, LANES))
    times[0], times[1] = 0.001, 0.005
    c = rest_waves(0.25)
    rules = LaneRules.uniform(LANES, "passive-hold", False, False)
    rx = Receiver(rules, 2, DT, c, True, 0, Arrivals(off, times))
    rx.preload((c + 1.0)[None], np.ones(LANES, dtype=np.int64))
    out = np.zeros((LANES, 2, 2))
    got = []
    for k in range(ticks):
        rx.receive(out)
        got.append(out.copy())
        rx.send(c + 2.0 if k == 0 else c)
    np.testing.assert_array_equal(got[0], c + 1.0)
    for k in range(1, ticks):  # tick 1: an empty reservoir pays nothing; from 2 on: c itself
        np.testing.assert_array_equal(got[k], c, err_msg=f"tick {k}")
    e2 = 0.5 * DT * 16.0  # (h/2)|2 (1, 1, 1, 1)|^2
    np.testing.assert_allclose(rx.reservoir, [e2] * LANES, rtol=1e-15)
    assert rx.dropped.tolist() == [1] * LANES
    assert rx.held.tolist() == [ticks - 2] * LANES
    assert rx.given.tolist() == pytest.approx([0.5 * DT * 4.0] * LANES, rel=1e-15)


def run_controlled(
    seed: int, mix: bool, ph: bool = False
) -> tuple[list[np.ndarray], Receiver, int, int]:
    """A receiver whose lanes hold and are controlled (or a rule per edge, some lanes not
    controlled; no passive-hold: its reservoirs make each tick's arithmetic due), on a lossy,
    jittery schedule, with waves that depend on what it gave; its waves each tick, itself,
    how many ticks ``Passivity.tick`` ran and on how many the controller acted.

    ``ph``: passive-hold lanes without the controller beside controlled ``hold`` lanes, on
    a constant delay with losses (nothing arrives unused: their reservoirs stay empty, so
    the controller's test still runs ahead, over lanes of which some are not controlled)."""
    rng = np.random.default_rng(seed)
    lanes, ticks = 8, 400
    if ph:
        rules = LaneRules.for_edges(
            ["passive-hold", "hold", "passive-hold", "hold"],
            [False] * 4,
            [False, True, False, True],
        )
    elif mix:
        rules = LaneRules.for_edges(
            # Edge 2 holds without the controller: a lane whose test would act, were it
            # controlled.
            ["hold", "zero", "hold", "zero"],
            [False, True, False, False],
            [True, False, False, True],
        )
    else:
        rules = LaneRules.uniform(lanes, "hold", False, True)
    c = np.zeros((lanes, 2, 2))
    c[:, 0, :] = rng.normal(0, 0.3, (lanes, 2))
    d0 = rng.integers(3, 9, lanes)
    sched = random_arrivals(rng, ticks, lanes, d0, 1.5, 0.3, 2.0, 1)
    if ph:
        off = np.where(rng.random((ticks, lanes)) < 0.3, LOST, d0[None, :])
        sched = Arrivals(off.astype(np.int64), np.zeros((ticks, lanes)))
    depth = max(sched.max_ticks, int(d0.max()))
    rx = Receiver(rules, depth, DT, c, True, 0, sched, 64)
    rx.preload(rng.normal(0, 1, (int(d0.max()), lanes, 2, 2)), d0.astype(np.int64))
    calls = [0]
    tick = Passivity.tick

    def counted(self: Passivity, *args: Any) -> float:
        calls[0] += 1
        return tick(self, *args)

    out = np.zeros((lanes, 2, 2))
    got = []
    acted = 0
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Passivity, "tick", counted)
        for _ in range(ticks):
            before = int(rx.actions.sum())  # the array the controller counts into
            rx.receive(out)
            acted += int(rx.actions.sum()) > before
            got.append(out.copy())
            rx.send(0.5 * out[::-1] + rng.normal(0, 0.5, (lanes, 2, 2)))
    return got, rx, calls[0], acted


@pytest.mark.parametrize(("mix", "ph"), [(False, False), (True, False), (False, True)])
@pytest.mark.parametrize("seed", range(3))
def test_testing_ticks_ahead_gives_what_the_tick_by_tick_controller_gives_bitwise(
    seed: int, mix: bool, ph: bool
) -> None:
    """``Passivity.ahead`` (the controller's test over every tick whose waves were sent)
    against ``Passivity.tick`` run at every tick: the same waves, energies and counts, to
    the bit, and ``tick`` runs only where the controller acts."""
    fast, rx, ticked, acted = run_controlled(seed, mix, ph)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Passivity, "ahead", lambda self, pl, i, energy, esent: i)
        slow, ref, every, acted_slow = run_controlled(seed, mix, ph)
    assert every == len(slow)
    for k, (a, b) in enumerate(zip(fast, slow, strict=True)):
        np.testing.assert_array_equal(a, b, err_msg=f"tick {k}")
    for name in ("given", "observer", "observer_min", "emitted", "reservoir"):
        np.testing.assert_array_equal(getattr(rx, name), getattr(ref, name), err_msg=name)
    assert rx.actions.tolist() == ref.actions.tolist()
    assert (rx.dissipated, rx.stored) == (ref.dissipated, ref.stored)
    # the controller acted, and tick ran on far fewer ticks than every one
    assert int(rx.actions.sum()) > 0
    assert ticked < len(fast) // 2
    # exactly: ``tick`` runs on the ticks where the controller acts, and on no other
    assert acted == acted_slow > 0
    assert ticked == acted
