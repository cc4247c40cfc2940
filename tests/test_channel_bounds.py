"""The channel at its edges: the blocks of a half-edge without a line, the dense/sparse
boundary, the full error messages, a moving reference over lines of unequal length, and
the hand-over to the link layer from lines of unequal length (server/channel.py)."""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

from server import channel as channel_mod
from server.channel import Channel, edge_blocks
from server.lanes import LaneRules, Links
from server.scenario import Scenario
from server.simulation import Simulation
from tests.reference_links import Arrivals
from tests.test_channel import SMALL, scenario, wiggle
from tests.test_channel_links import constant, rows, with_links

MIXED = [0.01, 0.05, 0.0, 0.02, 0.0, 0.03]  # two edges without a line


def small(**channel: Any) -> Scenario:
    return scenario(**SMALL, channel={"kind": "scattering", "delay": MIXED, **channel})


def rules(edges: int, policy: str) -> LaneRules:
    return LaneRules.for_edges([policy] * edges, [False] * edges, [False] * edges)


def linked(s: Scenario, ticks: int = 10) -> Simulation:
    """A simulation of ``s`` with its link layer on from tick 0, lossless, constant."""
    sim = Simulation(s)
    return with_links(sim, Links(constant(sim, ticks), 5, rules(sim.network.n_edges, "zero")))


@pytest.mark.parametrize("kind", ["direct", "delayed", "scattering"])
def test_a_half_edge_without_a_line_sends_nothing(kind: str) -> None:
    a, b = np.array([0.5, 2.0]), np.array([0.2, 0.3])
    gx, gs, mx, ms = edge_blocks(kind, a, b, 1.5, True, False)  # type: ignore[arg-type]
    gain = 0.5 if kind == "scattering" else 1.0
    m = np.array([[[0.5, -0.2], [0.2, 0.0]], [[2.0, -0.3], [0.3, 0.0]]])  # [[a, -b], [b, 0]]
    np.testing.assert_array_equal(gx, -gain * m)
    np.testing.assert_array_equal(gs, gain * m)
    np.testing.assert_array_equal(mx, np.zeros((2, 2, 2)))
    np.testing.assert_array_equal(ms, np.zeros((2, 2, 2)))


# -- errors, each message in full ----------------------------------------------------------


@pytest.mark.parametrize("bad", [-0.01, math.inf, math.nan])
def test_a_delay_that_is_negative_or_not_finite_is_named_in_full(bad: float) -> None:
    ch = Simulation(small()).channel
    delays = [0.01, 0.05, bad, 0.02, 0.04, 0.03]
    with pytest.raises(ValueError) as err:
        ch.retime(np.array(delays))
    assert str(err.value) == f"delays: expected finite values >= 0 (s), got {delays}"


def test_retime_under_the_link_layer_says_so_in_full() -> None:
    sim = linked(small())
    with pytest.raises(ValueError) as err:
        sim.channel.retime(np.zeros(6))
    assert str(err.value) == "retime: the link layer is on; change the delay with set_links"


def test_set_links_refusals_are_named_in_full() -> None:
    direct = Simulation(scenario(**SMALL, channel={"kind": "direct", "delay": 0.0}))
    with pytest.raises(ValueError) as err:
        direct.channel.set_links(Links(constant(direct, 10), 5, rules(6, "zero")))
    assert str(err.value) == "set_links: a direct channel has no links (kind = 'direct')"
    sim = Simulation(small())
    with pytest.raises(ValueError) as err:
        sim.channel.set_links(Links(constant(sim, 10), 5, rules(2, "zero")))
    assert str(err.value) == "set_links: expected rules for 12 lanes, got 4"
    assert not sim.channel.links_active


def test_links_active_is_a_bool_off_and_on() -> None:
    sim = Simulation(small())
    assert sim.channel.links_active is False
    assert linked(small()).channel.links_active is True


# -- the link layer -----------------------------------------------------------------------


@pytest.mark.parametrize("history", ["steady", "zero"])
def test_switching_on_over_a_mixed_line_is_building_with_the_links(history: str) -> None:
    """set_links at tick 0 over lines of unequal length, two edges without one: each edge
    gets at least one tick and the history, as a channel built with the links does."""
    s = small(history=history)
    u = wiggle(200)
    built = linked(s, 200)
    sim = Simulation(s)
    sim.channel.set_links(Links(constant(sim, 200), 5, rules(6, "zero")))
    assert sim.channel.links_active
    np.testing.assert_array_equal(sim.channel.edge_ticks, [1, 5, 0, 2, 0, 3])
    np.testing.assert_array_equal(rows(sim, u), rows(built, u))


def test_under_the_links_the_sparse_operator_equals_the_dense(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = small()
    u = wiggle(150)
    dense = rows(linked(s, 150), u)
    monkeypatch.setattr(channel_mod, "DENSE_LIMIT", 0)
    sim = linked(s, 150)
    assert sim.channel._op_dense is None and sim.channel._op_sparse is not None
    np.testing.assert_allclose(rows(sim, u), dense, rtol=1e-12, atol=1e-13)


def test_a_live_change_to_longer_links_deepens_the_ring() -> None:
    """New links whose delay is over what the ring holds (a ring spans its depth and a block,
    2048 ticks here): the ring grows to their max_ticks, and every message still arrives as
    in a ring deep enough from the start."""
    s = small(delay=0.02)
    far, ticks = 2100, 2300
    u = wiggle(ticks)
    late = Arrivals(np.full((ticks - 100, 12), far), np.zeros((ticks - 100, 12)), 100)
    got = []
    for depth in (2, far):
        sim = Simulation(s)
        with_links(sim, Links(constant(sim, 100), depth, rules(6, "zero")))
        first = rows(sim, u[:100])
        sim.channel.set_links(Links(late, far, rules(6, "zero")))
        got.append(np.concatenate([first, rows(sim, u[100:])]))
    np.testing.assert_array_equal(got[0], got[1])


# -- a moving reference -------------------------------------------------------------------

MOVES = (0, 1, 3, 4, 9, 30, 31, 59)  # before the line is full, tick by tick, after a lap


@pytest.mark.parametrize("history", ["steady", "zero"])
@pytest.mark.parametrize("delay", [0.05, MIXED, [0.05, 0.01, 0.03, 0.05, 0.02, 0.04]])
def test_moving_the_reference_is_the_energy_counted_afresh_at_any_tick(
    delay: Any, history: str
) -> None:
    """Lines of one length (the kept sums) or of unequal ones, some without a line: each
    move changes S_ch by what it returns, to what a count afresh gives, and the running
    count stays the count afresh over the ticks after it."""
    sim = Simulation(small(delay=delay, history=history))
    ch = sim.channel
    rng = np.random.default_rng(3)
    u = wiggle(60)
    for k in range(60):
        if k in MOVES:
            before = ch.wave_energy
            q = rng.uniform(0.2, 1.8, 2)
            delta = ch.move_reference(q)
            fresh = copy.deepcopy(ch)
            fresh._recount_energy()
            assert ch.wave_energy == pytest.approx(fresh.wave_energy, rel=1e-12, abs=1e-15)
            assert delta == pytest.approx(ch.wave_energy - before, rel=1e-12, abs=1e-15)
            assert abs(delta) > 1e-6
            np.testing.assert_array_equal(ch.q_r, q)
        sim.step(tuple(u[k]))
    running = ch.wave_energy
    ch._recount_energy()
    assert running == pytest.approx(ch.wave_energy, rel=1e-10)


@pytest.mark.parametrize("delay", [0.0, MIXED])
def test_a_retime_after_the_reference_moved_measures_against_the_reference_now(
    delay: Any,
) -> None:
    """A channel that had no waves when q_r moved (no line, here or on some edges) still
    keeps q_r: the lines a retime builds then measure S_ch against the reference now, as a
    channel built there would."""
    sim = Simulation(small(delay=delay))
    ch = sim.channel
    u = wiggle(40)
    for k in range(20):
        sim.step(tuple(u[k]))
    q = np.array([1.4, 0.9])
    ch.move_reference(q)
    np.testing.assert_array_equal(ch.q_r, q)
    ch.retime(np.array([0.03] * 6))
    running = ch.wave_energy
    fresh = Channel(
        sim.network, ch.kind, np.array([0.03] * 6), ch.sigma, ch.history, sim.dt, sim.state, q
    )
    fresh._line[:] = ch._line
    fresh._k = ch._k
    fresh._recount_energy()
    assert running == pytest.approx(fresh.wave_energy, rel=1e-12)
    for k in range(20, 40):
        sim.step(tuple(u[k]))
    running = ch.wave_energy
    ch._recount_energy()
    assert running == pytest.approx(ch.wave_energy, rel=1e-10)
