"""The channel under the link layer: today's numbers on a link that loses nothing, the
energy identity with D, live switching, and passivity per policy (docs/model.md,
"Receiving over a link")."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from server.channel import Channel
from server.receiver import POLICIES, LaneRules, Links
from server.scenario import Scenario
from server.simulation import Simulation
from tests.reference_links import Arrivals, random_arrivals
from tests.test_channel import SMALL, scenario, wiggle


def small(**channel: Any) -> Scenario:
    return scenario(**SMALL, channel={"delay": [0.01, 0.05, 0.03, 0.02, 0.04, 0.03], **channel})


def constant(sim: Simulation, ticks: int, start: int = 0) -> Arrivals:
    d = np.tile(np.maximum(sim.channel.edge_ticks, 1), 2)
    return Arrivals(np.tile(d, (ticks, 1)), np.zeros((ticks, len(d))), start)


def with_links(sim: Simulation, links: Links) -> Simulation:
    """``sim`` with its channel rebuilt under ``links`` from tick 0."""
    s, ch = sim.scenario, sim.channel
    x0 = sim.state.copy()
    sim.channel = Channel(
        sim.network,
        ch.kind,
        np.array(s.per_edge(s.channel.delay)),
        ch.sigma,
        ch.history,
        sim.dt,
        x0,
        sim.q_r,
        links,
    )
    sim.s0 = sim.storage()
    return sim


def rows(sim: Simulation, u: np.ndarray) -> np.ndarray:
    return np.array([sim.step(tuple(uk)).row.copy() for uk in u])


@pytest.mark.parametrize("policy", POLICIES)
@pytest.mark.parametrize(
    ("scaling", "tdpa"), [(False, False), (True, False), (False, True), (True, True)]
)
@pytest.mark.parametrize("kind", ["scattering", "delayed"])
def test_a_link_that_loses_nothing_gives_todays_numbers(
    policy: str, scaling: bool, tdpa: bool, kind: str
) -> None:
    if kind == "delayed" and (scaling or tdpa or policy != "hold"):
        pytest.skip("delayed: states are held, no scaling or tdpa")
    u = wiggle(400)
    s = small(kind=kind, history="zero" if scaling else "steady")
    today = rows(Simulation(s), u)
    sim = Simulation(s)
    e = sim.network.n_edges
    rules = LaneRules.for_edges([policy] * e, [scaling] * e, [tdpa] * e)
    linked = rows(with_links(sim, Links(constant(sim, 400), 5, rules)), u)
    assert sim.channel.links_active
    n = sim.n
    np.testing.assert_array_equal(linked[:, : 5 + 4 * n], today[:, : 5 + 4 * n])
    np.testing.assert_allclose(linked[:, -3:], today[:, -3:], rtol=1e-12, atol=1e-14)
    st = sim.channel.link_state()
    assert st.actions.sum() == 0 and st.lost.sum() == 0 and st.held.sum() == 0
    assert sim.channel.dissipated == pytest.approx(0.0, abs=1e-12)


def test_switching_the_links_on_keeps_what_is_in_flight() -> None:
    """A lossless link switched on at tick 150 goes on exactly as the constant lines."""
    u = wiggle(400)
    s = small()
    today = rows(Simulation(s), u)
    sim = Simulation(s)
    first = rows(sim, u[:150])
    e = sim.network.n_edges
    sim.channel.set_links(
        Links(
            constant(sim, 250, start=150),
            5,
            LaneRules.for_edges(["hold"] * e, [True] * e, [True] * e),
        )
    )
    assert sim.channel.links_active
    rest = rows(sim, u[150:])
    n = sim.n
    got = np.concatenate([first, rest])
    np.testing.assert_array_equal(got[:, : 5 + 4 * n], today[:, : 5 + 4 * n])
    np.testing.assert_allclose(got[:, -2], today[:, -2], rtol=1e-11)


def test_a_live_change_of_rules_keeps_the_messages_in_flight() -> None:
    u = wiggle(300)
    s = small()
    sim = with_links(Simulation(s), Links(constant(Simulation(s), 300), 5, LaneRules.uniform(12)))
    ref = with_links(Simulation(s), Links(constant(Simulation(s), 300), 5, LaneRules.uniform(12)))
    a = rows(sim, u[:100])
    sim.channel.set_links(
        Links(constant(sim, 200, start=100), 40, LaneRules.uniform(12, "passive-hold", True, True))
    )
    b = rows(sim, u[100:])
    np.testing.assert_array_equal(np.concatenate([a, b])[:, :-3], rows(ref, u)[:, :-3])


def identity_run(
    seed: int, policy: str, scaling: bool, tdpa: bool, ticks: int = 500
) -> tuple[Simulation, np.ndarray, list[float]]:
    s = small(delay=0.04)
    sim = Simulation(s)
    rng = np.random.default_rng(seed)
    e = sim.network.n_edges
    sched = random_arrivals(
        rng, ticks, 2 * e, 4, jitter=2.0, loss=0.25, burst=3.0, send_every=1 + seed % 2
    )
    with_links(
        sim,
        Links(sched, sched.max_ticks, LaneRules.for_edges([policy] * e, [scaling] * e, [tdpa] * e)),
    )
    m = sim.network.m
    got, resid = [], []
    s_ch0 = sim.channel.wave_energy
    for uk in wiggle(ticks, seed):
        got.append(sim.step(tuple(uk)).row.copy())
        st = sim.channel.link_state()
        lhs = sim.channel.wave_energy - s_ch0
        rhs = float(st.emitted.sum() - st.given.sum()) - sim.channel.dissipated
        resid.append(lhs - rhs)
    assert m > 0
    return sim, np.array(got), resid


@pytest.mark.parametrize("policy", POLICIES)
@pytest.mark.parametrize("scaling", [False, True])
def test_energy_identity_with_d_every_tick(policy: str, scaling: bool) -> None:
    """S_ch[k] m - S_ch[0] m = Emitted[k] - Given[k] - D[k] to rounding."""
    _, _, resid = identity_run(3, policy, scaling, tdpa=False)
    assert max(abs(r) for r in resid) < 1e-11


def test_the_observer_never_goes_negative_under_tdpa() -> None:
    sim, _, _ = identity_run(4, "hold", False, tdpa=True)
    st = sim.channel.link_state()
    assert st.observer_min.min() >= -1e-9
    assert st.actions.sum() > 0


def test_the_link_state_is_per_edge_and_direction() -> None:
    sim, _, _ = identity_run(5, "zero", False, tdpa=False)
    st = sim.channel.link_state()
    e = sim.network.n_edges
    assert st.observer.shape == (e, 2) and st.sent.shape == (e, 2)
    assert (st.sent + 0 >= st.lost).all() and st.lost.sum() > 0
    rx = sim.channel._rx
    assert rx is not None
    assert st.lost[:, 1].tolist() == rx.lost[e:].tolist()  # column 1: what side j receives


def test_an_inactive_channel_reports_zeros() -> None:
    sim = Simulation(small())
    st = sim.channel.link_state()
    assert not sim.channel.links_active and sim.channel.dissipated == 0.0
    assert st.observer.shape == (6, 2) and st.sent.sum() == 0
    assert sim.link_summary() is None


def test_retime_under_the_link_layer_says_to_use_set_links() -> None:
    sim = with_links(
        Simulation(small()), Links(constant(Simulation(small()), 10), 5, LaneRules.uniform(12))
    )
    with pytest.raises(ValueError, match="set_links"):
        sim.channel.retime(np.zeros(6))


def test_a_direct_channel_refuses_links() -> None:
    s = scenario(**SMALL, channel={"kind": "direct", "delay": 0.0})
    sim = Simulation(s)
    with pytest.raises(ValueError, match="direct"):
        sim.channel.set_links(Links(constant(sim, 10), 5, LaneRules.uniform(12)))
