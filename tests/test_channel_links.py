"""The channel under the link layer: today's numbers on a link that loses nothing, the
energy identity with D, live switching, and passivity per policy (docs/model.md,
"Receiving over a link")."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server import channel as channel_module
from server import coupling, headless
from server.arrivalkernel import KERNEL_ENV
from server.channel import Channel
from server.lanes import POLICIES, LaneRules, Links
from server.operator import make_operator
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


LOSSLESS = [
    ("scattering", p, sc, td) for p in POLICIES for sc in (False, True) for td in (False, True)
] + [("delayed", "hold", False, False)]  # delayed: states, held; no scaling, no tdpa


@pytest.mark.parametrize(("kind", "policy", "scaling", "tdpa"), LOSSLESS)
def test_a_link_that_loses_nothing_gives_todays_numbers(
    kind: str, policy: str, scaling: bool, tdpa: bool
) -> None:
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
    sim = with_links(
        Simulation(s),
        Links(constant(Simulation(s), 300), 5, LaneRules.uniform(12, "zero", False, False)),
    )
    ref = with_links(
        Simulation(s),
        Links(constant(Simulation(s), 300), 5, LaneRules.uniform(12, "zero", False, False)),
    )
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
        Simulation(small()),
        Links(constant(Simulation(small()), 10), 5, LaneRules.uniform(12, "zero", False, False)),
    )
    with pytest.raises(ValueError, match="set_links"):
        sim.channel.retime(np.zeros(6))


def test_a_direct_channel_refuses_links() -> None:
    s = scenario(**SMALL, channel={"kind": "direct", "delay": 0.0})
    sim = Simulation(s)
    with pytest.raises(ValueError, match="direct"):
        sim.channel.set_links(
            Links(constant(sim, 10), 5, LaneRules.uniform(12, "zero", False, False))
        )


# -- passivity over link models (hypothesis; scenario keys, kinematic plant) --------------

SOME = settings(max_examples=12, deadline=None, derandomize=True, database=None)


@st.composite
def link_keys(draw: st.DrawFn) -> dict[str, Any]:
    """A channel with a random delay model, jitter, bursty loss and send_every."""
    model = draw(st.sampled_from(["constant", "uniform", "steps", "random-walk"]))
    ch: dict[str, Any] = {"delay": draw(st.sampled_from([0.0, 0.05, 0.2]))}
    if model in ("uniform", "random-walk"):
        lo = draw(st.sampled_from([0.0, 0.03, 0.1]))
        ch |= {
            "delay": lo,
            "delay_model": model,
            "delay_min": lo,
            "delay_max": lo + draw(st.sampled_from([0.05, 0.3])),
        }
    elif model == "steps":
        ch |= {
            "delay_model": "steps",
            "delay_steps": [[1.0, 0.3], [2.5, 0.02], [4.0, 0.25], [6.0, 0.0]],
        }
    ch["jitter"] = draw(st.sampled_from([0.0, 0.005, 0.03]))
    ch["loss"] = draw(st.sampled_from([0.0, 0.1, 0.3]))
    ch["loss_burst"] = draw(st.sampled_from([1, 3]))
    ch["send_every"] = draw(st.sampled_from([1, 1, 3]))
    ch["jitter"] = (
        ch["jitter"]
        if (ch["jitter"] or ch["loss"] or ch["send_every"] > 1 or model != "constant")
        else 0.01
    )
    return ch


def run_linked(
    channel: dict[str, Any], seed: int, seconds: float = 8.0, **graph: Any
) -> tuple[np.ndarray, Simulation]:
    s = scenario(
        sim={"seed": seed, "duration": seconds},
        graph={"a": 2.0, "b": 1.0, **graph},
        channel=channel,
        operator={"gain": 0.5, "vmax": 0.2},
    )
    sim = Simulation(s)
    assert sim.channel.links_active
    op = make_operator(s)
    out = np.array(
        [
            sim.step(op.command(k * sim.dt, sim.z_view, sim.q_r)).row.copy()
            for k in range(round(seconds / sim.dt))
        ]
    )
    return out, sim


def excess(rows: np.ndarray, sim: Simulation) -> float:
    rl = sim.layout
    return float((rows[:, rl.S_rob] + rows[:, rl.S_ch] - sim.s0 - rows[:, rl.W]).max())


@SOME
@given(link_keys(), st.sampled_from(["zero", "passive-hold"]), st.booleans(), st.integers(0, 1000))
def test_zero_and_passive_hold_keep_the_network_passive(
    ch: dict[str, Any], policy: str, scaling: bool, seed: int
) -> None:
    rows_, sim = run_linked({**ch, "policy": policy, "scaling": scaling}, seed)
    assert excess(rows_, sim) <= 1e-3
    assert sim.channel.link_state().observer_min.min() >= -1e-9  # passive per lane too


@SOME
@given(link_keys(), st.integers(0, 1000))
def test_the_controller_keeps_every_observer_non_negative(ch: dict[str, Any], seed: int) -> None:
    # Only the observer: a hold may spend the energy of a wave that jitter made late while
    # it still counts in flight (S_ch), so the network's S - S0 <= W can dip (docs/model.md).
    _, sim = run_linked({**ch, "policy": "hold", "tdpa": True}, seed)
    assert sim.channel.link_state().observer_min.min() >= -1e-9


def test_hold_breaks_the_observer_on_a_lossy_link() -> None:
    """lossy-link's case (a = 2, b = 1, 0.5 s, 20% loss in bursts of 3): holding creates
    energy on the links (observers below zero), which zero and the controller do not."""
    lossy = {"delay": 0.5, "loss": 0.2, "loss_burst": 3}
    _, held = run_linked({**lossy, "policy": "hold"}, 1, seconds=20.0)
    _, zeroed = run_linked({**lossy, "policy": "zero"}, 1, seconds=20.0)
    assert held.channel.link_state().observer_min.min() < -1e-3
    assert zeroed.channel.link_state().observer_min.min() >= -1e-9


def test_hold_breaks_passivity_when_the_delay_steps_up_and_down() -> None:
    steps = [[t, 0.1 if i % 2 == 0 else 1.5] for i, t in enumerate(range(0, 20, 5))]
    ch = {"delay": 0.1, "delay_model": "steps", "delay_steps": steps}
    held, sim_h = run_linked({**ch, "policy": "hold"}, 1, seconds=20.0, a=0.2, b=0.05)
    zeroed, sim_z = run_linked({**ch, "policy": "zero"}, 1, seconds=20.0, a=0.2, b=0.05)
    assert excess(held, sim_h) > 0.1
    assert excess(zeroed, sim_z) <= 1e-3


def test_a_held_out_link_stays_passive_under_passive_hold_with_scaling() -> None:
    """Not a shipped scenario: per-edge random-walk and uniform delays, jitter that
    reorders, bursty loss and a slow sender, on the SMALL network."""
    ch = {
        "delay": [0.2, 0.05, 0.4, 0.1, 0.3, 0.0],
        "delay_model": [
            "random-walk",
            "uniform",
            "random-walk",
            "uniform",
            "random-walk",
            "uniform",
        ],
        "delay_min": [0.05, 0.0, 0.1, 0.02, 0.1, 0.0],
        "delay_max": [0.8, 0.3, 1.2, 0.5, 0.9, 0.2],
        "jitter": [0.03, 0.05, 0.02, 0.04, 0.0, 0.05],
        "loss": [0.2, 0.1, 0.3, 0.05, 0.15, 0.25],
        "loss_burst": [4, 1, 2, 3, 5, 2],
        "send_every": [1, 2, 1, 1, 3, 1],
        "policy": "passive-hold",
        "scaling": True,
    }
    s = scenario(**SMALL, sim={"seed": 11}, channel=ch)
    sim = Simulation(s)
    op_u = wiggle(3000, 5)
    out = np.array([sim.step(tuple(uk)).row.copy() for uk in op_u])
    assert excess(out, sim) <= 1e-3
    st_ = sim.channel.link_state()
    assert st_.observer_min.min() >= -1e-9
    assert st_.lost.sum() > 0 and st_.dropped.sum() > 0 and st_.held.sum() > 0


def test_the_summary_has_links_only_when_the_layer_is_on() -> None:
    on = scenario(sim={"duration": 2.0}, channel={"delay": 0.1, "loss": 0.2})
    off = scenario(sim={"duration": 2.0}, channel={"delay": 0.1})
    res = headless.run(on)
    assert "links" not in headless.run(off).summary
    links_ = res.summary["links"]
    assert [e["edge"] for e in links_["edges"]] == ["1-2", "2-3", "3-4", "4-5", "5-6", "1-6"]
    assert sum(sum(e["lost"]) for e in links_["edges"]) > 0
    sim = Simulation(on)
    layout = sim.layout
    assert layout.D is not None
    # D in the row is the channel's D / m of that tick; the last row's is the summary's
    # before the last tick
    assert res.rows[-1, layout.D] <= links_["dissipated"] + 1e-12
    assert res.rows[0, layout.D] == 0.0


def test_a_live_change_to_the_same_scenario_changes_nothing() -> None:
    """set_links(scenario) from the current tick: the new schedule draws what the old one
    would have, the messages in flight stay, the counters go on."""
    s = scenario(**SMALL, sim={"seed": 3}, channel={"delay": 0.05, "jitter": 0.02, "loss": 0.2})
    u = wiggle(400)
    ref = Simulation(s)
    want = rows(ref, u)
    sim = Simulation(s)
    first = rows(sim, u[:170])
    sim.channel.set_links(s)
    got = np.concatenate([first, rows(sim, u[170:])])
    np.testing.assert_array_equal(got, want)
    a, b = sim.channel.link_state(), ref.channel.link_state()
    assert a.sent.tolist() == b.sent.tolist() and a.lost.tolist() == b.lost.tolist()


def test_a_deeper_ring_keeps_every_message_where_it_arrives() -> None:
    """A live change that needs a deeper ring moves what is in flight to its arrival tick."""
    s = small(delay=0.04)
    rng = np.random.default_rng(9)
    sched = random_arrivals(rng, 600, 12, 4, jitter=2.0, loss=0.1, burst=2.0)
    rules = LaneRules.uniform(12, "passive-hold", False, False)
    deep = with_links(Simulation(s), Links(sched, 40, rules))
    shallow = with_links(Simulation(s), Links(sched, sched.max_ticks, rules))
    u = wiggle(600)
    want = rows(deep, u)
    first = rows(shallow, u[:250])
    shallow.channel.set_links(Links(sched, 40, rules))
    np.testing.assert_array_equal(np.concatenate([first, rows(shallow, u[250:])]), want)


def test_a_lane_that_leaves_passive_hold_gives_its_reservoir_to_d() -> None:
    s = small(delay=0.04)
    rng = np.random.default_rng(2)
    sched = random_arrivals(rng, 400, 12, 4, jitter=2.0)
    sim = with_links(
        Simulation(s),
        Links(sched, sched.max_ticks, LaneRules.uniform(12, "passive-hold", False, False)),
    )
    s_ch0 = sim.channel.wave_energy
    rows(sim, wiggle(200))
    kept = float(sim.channel.link_state().reservoir.sum())
    before = sim.channel.dissipated
    assert kept > 0
    sim.channel.set_links(
        Links(sched, sched.max_ticks, LaneRules.uniform(12, "zero", False, False))
    )
    assert sim.channel.dissipated == pytest.approx(before + kept, rel=1e-12)
    assert sim.channel.link_state().reservoir.sum() == 0.0
    rows(sim, wiggle(200, 2))
    st_ = sim.channel.link_state()
    lhs = sim.channel.wave_energy - s_ch0
    rhs = float(st_.emitted.sum() - st_.given.sum()) - sim.channel.dissipated
    assert lhs == pytest.approx(rhs, abs=1e-11)


def test_the_scenario_s_rules_reach_each_lane() -> None:
    """Per-edge policy, scaling and tdpa lists: both lanes of edge e get edge e's."""
    pol = ["zero", "hold", "passive-hold", "zero", "hold", "passive-hold"]
    sc = [True, False, True, False, False, True]
    td = [False, True, True, False, True, False]
    s = small(policy=pol, scaling=sc, tdpa=td, loss=0.1)
    rx = Simulation(s).channel._rx
    assert rx is not None
    assert [POLICIES[p] for p in rx.rules.policy] == pol + pol
    assert rx.rules.scaling.tolist() == sc + sc and rx.rules.tdpa.tolist() == td + td
    one = Simulation(small(policy="hold", scaling=True, tdpa=True, loss=0.1)).channel._rx
    assert one is not None
    assert (
        set(one.rules.policy.tolist()) == {1} and one.rules.scaling.all() and one.rules.tdpa.all()
    )


def test_a_sparse_b_applied_by_scipys_loop_is_b_at_v(monkeypatch: pytest.MonkeyPatch) -> None:
    """Under the link layer a sparse B is applied by the loop ``B @ V`` calls, into the
    channel's own output (``_couple_links``): the same trial, to the bit, as by ``@``."""
    from tests.test_arrivalkernel import trial

    jitter = {"kind": "scattering", "delay": 0.5, "jitter": 0.02, "loss": 0.1}
    many = {"count": 120, "initial": [7.0, 7.0], "accessible": [1, 2]}
    s = Scenario.parse({"field": {"width": 14.0, "height": 14.0}, "robots": many})
    assert 2 * s.robots.count > channel_module.DENSE_LIMIT  # B is sparse there
    assert coupling._csr_matvecs is not None
    direct = trial(120, jitter, 60, "numpy")
    monkeypatch.setattr(coupling, "_csr_matvecs", None)
    assert direct == trial(120, jitter, 60, "numpy")


@pytest.mark.parametrize("links", [False, True])
def test_b_is_applied_one_way_with_and_without_links(
    links: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A sparse B is applied by the channel's one product on the constant-delay path and
    under the link layer alike: the compiled ``csr_product`` when the lanes' kernel is numba,
    scipy's loop with numpy, and both give the same trial to the bit."""
    pytest.importorskip("numba")
    channel = {"kind": "scattering", "delay": 0.5}
    if links:
        channel["jitter"] = 0.02
    many = {"count": 120, "initial": [7.0, 7.0], "accessible": [1, 2]}
    s = Scenario.parse(
        {"field": {"width": 14.0, "height": 14.0}, "robots": many, "channel": channel}
    )
    runs = {}
    for kernel in ("numpy", "numba"):
        monkeypatch.setenv(KERNEL_ENV, kernel)
        sim = Simulation(s)
        assert sim.channel.links_active == links
        assert sim.channel._apply.__name__ == ("by_kernel" if kernel == "numba" else "by_scipy")
        row = sim.layout.empty()
        got = []
        for k in range(40):
            sim.step((0.05 * np.sin(k / 9), 0.02), row)
            got.append(row.tobytes())
        runs[kernel] = got
    assert runs["numpy"] == runs["numba"]


def test_the_product_follows_the_receivers_kernel_rule(monkeypatch: pytest.MonkeyPatch) -> None:
    """Told nothing, a channel takes the compiled product from AUTO_LANES lanes on (when numba
    is installed), as its receivers take their loops (``arrivalkernel.resolve``), and
    scipy's loop below that."""
    pytest.importorskip("numba")
    from server.arrivalkernel import AUTO_LANES

    monkeypatch.delenv(KERNEL_ENV, raising=False)
    for robots, name in ((AUTO_LANES // 2 + 10, "by_kernel"), (120, "by_scipy")):
        many = {"count": robots, "initial": [7.0, 7.0], "accessible": [1, 2]}
        s = Scenario.parse(
            {
                "field": {"width": 14.0, "height": 14.0},
                "robots": many,
                "channel": {"kind": "scattering", "delay": 0.5},
            }
        )
        sim = Simulation(s)
        assert (sim.channel._h >= AUTO_LANES) == (name == "by_kernel")
        assert sim.channel._apply.__name__ == name
