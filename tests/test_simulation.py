"""The closed loop against the paper: eigenvalues, passivity, Proposition 1, and the naive
scheme's failure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server import headless, scenario
from server.network import Network
from server.operator import Proportional
from server.scenario import Scenario
from server.simulation import Simulation, columns
from tests import reference

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def test_delay_free_decay_rate_matches_the_eigenvalues() -> None:
    s = Scenario.parse(
        {
            "robots": {
                "initial": [[1.0, 1.0], [1.5, 1.2], [2.0, 0.8], [2.2, 1.6], [1.4, 1.8], [0.9, 1.5]]
            },
            "channel": {"kind": "direct", "delay": 0.0},
            "graph": {"a": 1.0, "b": 0.3},
            "sim": {"plant": "kinematic", "dt": 0.001},
        }
    )
    net = Network.from_scenario(s)
    eig = np.linalg.eigvals(net.direct_system())
    # Consensus modes sit at 0; the slowest of the rest sets the decay of disagreement.
    rate = max(e.real for e in eig if abs(e) > 1e-9)
    sim = Simulation(s)
    spread = []
    for k in range(30_000):
        sim.step((0.0, 0.0))
        if k % 1000 == 0:
            q = sim.q
            spread.append(np.linalg.norm(q - q.mean(axis=0)))
    # Late in the run the slowest mode dominates: fit log(spread) = rate t + c.
    t = np.arange(len(spread)) * 1.0
    slope = np.polyfit(t[15:], np.log(spread[15:]), 1)[0]
    assert slope == pytest.approx(rate, rel=0.02)


def test_paper_gains_have_a_slow_mode() -> None:
    """The paper's a = 0.2, b = 0.05 on the ring: the slowest mode has a time constant of
    minutes' order, which is why the robots take minutes to gather."""
    net = Network.from_scenario(Scenario())
    eig = np.linalg.eigvals(net.direct_system())
    slowest = max(e.real for e in eig if abs(e) > 1e-9)
    assert 70 < -1 / slowest < 80  # the issue: "a slow mode of about 75 s"


@pytest.mark.parametrize("name", ["paper-no-delay", "paper-delay", "why-scattering"])
def test_energy_inequality_on_shipped_scenarios(name: str) -> None:
    s = scenario.load(SCENARIOS / f"{name}.toml", ["sim.plant=kinematic"])
    result = headless.run(s, duration=300)
    rows = result.rows
    excess = rows[:, -3] + rows[:, -2] - (rows[0, -3] + rows[0, -2]) - rows[:, -1]
    assert excess.max() < 1e-3
    assert result.summary["metrics"]["passivity_excess"] == pytest.approx(excess.max())
    # The balance is not trivially satisfied: storage really moves.
    assert rows[:, -3].min() < 0.5 * rows[0, -3]


def test_naive_delayed_scheme_breaks_the_energy_balance() -> None:
    s = scenario.load(SCENARIOS / "why-scattering.toml", ["channel.kind=delayed"])
    assert headless.run(s, duration=100).summary["metrics"]["passivity_excess"] > 1.0


@pytest.mark.parametrize("delay", [0.1, 1.0, 5.0])
def test_proposition_1_every_robot_reaches_q_r(delay: float) -> None:
    s = Scenario.parse(
        {
            "graph": {"a": 2.0, "b": 1.0},
            "channel": {"kind": "scattering", "delay": delay},
            "sim": {"plant": "kinematic", "duration": 300.0},
            "operator": {"model": "proportional", "gain": 0.5, "vmax": 0.2},
        }
    )
    result = headless.run(s)
    q = result.rows[-1, 5:17].reshape(6, 2)
    err = np.linalg.norm(q - np.array(s.reference.position), axis=1)
    assert err.max() < 0.05
    assert result.summary["metrics"]["arrival_time"] is not None


def test_delayed_fails_on_why_scattering() -> None:
    base = scenario.load(SCENARIOS / "why-scattering.toml")
    ok = headless.run(base, duration=200)
    bad = headless.run(
        base.model_copy(update={"channel": base.channel.model_copy(update={"kind": "delayed"})}),
        duration=300,
    )
    q_r = np.array(base.reference.position)

    def err(rows: np.ndarray, t: float) -> float:
        q = rows[round(t / base.sim.dt) - 1, 5:17].reshape(6, 2)
        return float(np.linalg.norm(q - q_r, axis=1).max())

    assert err(ok.rows, 200) < 1e-5
    assert err(bad.rows, 200) > 0.5  # docs/model.md: still 0.8 m off after 200 s
    assert bad.summary["metrics"]["arrival_time"] is None


def test_rows_follow_the_csv_layout() -> None:
    s = Scenario.parse({"sim": {"plant": "kinematic"}})
    sim = Simulation(s)
    frame = sim.step((0.1, -0.05))
    cols = columns(6)
    assert len(frame.row) == len(cols)
    assert cols[:5] == ["t", "z_x", "z_y", "uh_x", "uh_y"]
    assert cols[5:7] == ["q1_x", "q1_y"] and cols[17:19] == ["xi1_x", "xi1_y"]
    assert cols[-3:] == ["S_rob", "S_ch", "W"]
    assert frame.t == 0.0 and tuple(frame.u_h) == (0.1, -0.05)
    np.testing.assert_allclose(frame.q, np.tile([2.6, 1.6], (6, 1)))
    # The next sample carries the new state: only the accessible robots moved.
    nxt = sim.sample()
    moved = np.linalg.norm(nxt.q - frame.q, axis=1) > 0
    assert moved.tolist() == [False, False, True, True, False, False]
    np.testing.assert_allclose(nxt.z, [2.6 + 0.001, 1.6 - 0.0005])


def test_max_speed_caps_each_robot() -> None:
    s = Scenario.parse({"robots": {"max_speed": 0.05}, "sim": {"plant": "kinematic"}})
    sim = Simulation(s)
    before = sim.q
    sim.step((0.2, 0.0))
    step = np.linalg.norm(sim.q - before, axis=1)
    assert step.max() == pytest.approx(0.05 * 0.01)


def test_non_finite_command_is_refused_and_nothing_moves() -> None:
    sim = Simulation(Scenario.parse({"sim": {"plant": "kinematic"}}))
    q = sim.q
    with pytest.raises(ValueError, match="finite"):
        sim.step((float("nan"), 0.0))
    np.testing.assert_array_equal(sim.q, q)
    assert sim.k == 0


def test_deterministic_for_a_seed() -> None:
    s = Scenario.parse({"operator": {"noise": 0.05}, "sim": {"plant": "kinematic"}})
    a = headless.run(s, duration=20).rows
    b = headless.run(s, duration=20).rows
    np.testing.assert_array_equal(a, b)
    c = headless.run(
        s.model_copy(update={"sim": s.sim.model_copy(update={"seed": 7})}), duration=20
    ).rows
    assert not np.array_equal(a, c)


def test_operator_sees_only_z() -> None:
    """The operator model's interface carries time, z and q_r, nothing about single robots."""
    op = Proportional(gain=1.0, vmax=10.0, dt=0.01)
    assert op.command(0.0, np.array([1.0, -2.0]), np.zeros(2)) == (-1.0, 2.0)


# -- whole runs against the reference, column by column ---------------------------------------

RING5 = {
    "robots": {
        "count": 5,
        "initial": [[1.0, 1.0], [1.3, 0.8], [1.6, 1.2], [0.8, 1.6], [1.2, 1.5]],
        "offsets": [[0, 0]] * 5,
        "accessible": [2, 5],
        "radius": 0.01,
    },
    "graph": {
        "edges": [[1, 2], [2, 3], [3, 4], [4, 1], [2, 5], [3, 5]],
        "a": [0.5, 1.0, 0.3, 2.0, 0.7, 1.1],
        "b": [0.2, 0.4, 1.0, 0.3, 0.5, 0.05],
    },
    "reference": {"position": [0.4, 0.5]},
    "operator": {"model": "proportional", "gain": 2.0, "vmax": 0.3},
    "sim": {"plant": "kinematic", "dt": 0.01},
}


def assert_rows_equal(rows: np.ndarray, ref: np.ndarray, n: int) -> None:
    """Every column of samples.csv, by name, to rounding error."""
    for c, name in enumerate(columns(n)):
        np.testing.assert_allclose(rows[:, c], ref[:, c], atol=1e-11, rtol=1e-11, err_msg=name)


@pytest.mark.parametrize(
    "name", ["paper-no-delay", "paper-delay", "paper-delay-naive", "why-scattering"]
)
def test_shipped_scenarios_match_the_reference_in_every_column(name: str) -> None:
    s = scenario.load(SCENARIOS / f"{name}.toml", ["sim.plant=kinematic"])
    ticks = 300
    rows = headless.run(s, duration=ticks * s.sim.dt).rows
    assert_rows_equal(rows, reference.run_rows(s, ticks), s.robots.count)
    # The operator saturates early (vmax): u_h is capped, not proportional, there.
    assert np.hypot(rows[0, 3], rows[0, 4]) == pytest.approx(s.operator.vmax)


@pytest.mark.parametrize("kind", ["delayed", "scattering"])
@pytest.mark.parametrize("history", ["steady", "zero"])
@pytest.mark.parametrize("max_speed", [None, 0.12])
def test_per_edge_delays_match_the_reference_in_every_column(
    kind: str, history: str, max_speed: float | None
) -> None:
    data = {
        **RING5,
        "robots": {**RING5["robots"], "max_speed": max_speed},
        "channel": {
            "kind": kind,
            "history": history,
            "sigma": 0.7,
            "delay": [0.01, 0.05, 0.0, 0.02, 0.04, 0.03],
        },
    }
    s = Scenario.parse(data)
    rows = headless.run(s, duration=3.0).rows
    assert_rows_equal(rows, reference.run_rows(s, len(rows)), s.robots.count)
    if max_speed is not None:  # the cap really bit, on more than one robot
        speeds = np.linalg.norm(np.diff(rows[:, 5:15].reshape(-1, 5, 2), axis=0), axis=2) / 0.01
        assert (speeds.max(axis=0) > max_speed - 1e-9).sum() >= 2


def test_speed_cap_keeps_the_direction_of_a_diagonal_command() -> None:
    """A diagonal command on one free robot is capped by its length (the L2 norm)."""
    s = Scenario.parse(
        {
            "robots": {
                "count": 2,
                "initial": [[1.0, 1.0], [1.0, 1.0]],
                "offsets": [[0, 0], [0.3, 0]],
                "accessible": [1, 2],
                "max_speed": 0.1,
            },
            "graph": {"edges": [[1, 2]]},
            "channel": {"kind": "direct", "delay": 0.0},
            "sim": {"plant": "kinematic", "dt": 0.01},
        }
    )
    sim = Simulation(s)
    sim.step((0.3, 0.3))
    step = (sim.q - np.array([[1.0, 1.0]] * 2)) / 0.01
    np.testing.assert_allclose(step, [[0.1 / np.sqrt(2)] * 2] * 2, rtol=1e-12)


# -- the core's other faces: sample(), storage(), s0, the plant it is given --------------------


def test_sample_is_the_row_the_next_step_returns() -> None:
    s = Scenario.parse({**RING5, "channel": {"kind": "scattering", "delay": 0.05}})
    sim = Simulation(s)
    for _ in range(37):
        sim.step((0.05, -0.02))
    out = np.full(len(columns(5)), np.nan)
    peek = sim.sample((0.2, -0.1), out=out)
    assert peek.row is out
    stepped = sim.step((0.2, -0.1)).row
    np.testing.assert_allclose(out, stepped, rtol=1e-14, atol=0)  # S_rob: two roundings
    ref = reference.run_rows(s, 38, np.array([[0.05, -0.02]] * 37 + [[0.2, -0.1]]))
    assert_rows_equal(out[None], ref[-1:], 5)
    assert (peek.t, peek.s_rob, peek.s_ch, peek.w) == (out[0], out[-3], out[-2], out[-1])
    np.testing.assert_array_equal(peek.xi, out[15:25].reshape(5, 2))


def test_storage_and_s0_are_the_references() -> None:
    s = Scenario.parse({**RING5, "channel": {"kind": "scattering", "delay": 0.2}})
    u = np.tile([0.1, 0.05], (60, 1))
    ref = reference.run_rows(s, 60, u)
    sim = Simulation(s)
    assert sim.s0 == pytest.approx(ref[0, -3] + ref[0, -2], rel=1e-12)
    for uk in u[:59]:
        sim.step(tuple(uk))
    assert sim.robot_storage() == pytest.approx(ref[-1, -3], rel=1e-12)
    assert sim.storage() == pytest.approx(ref[-1, -3] + ref[-1, -2], rel=1e-12)
    assert ref[-1, -2] > 0.1 * ref[-1, -3] > 0  # both terms count


@pytest.mark.parametrize("bad", [(float("nan"), 0.0), (0.0, float("nan")), (0.0, float("inf"))])
def test_either_component_non_finite_is_refused(bad: tuple[float, float]) -> None:
    sim = Simulation(Scenario.parse({"sim": {"plant": "kinematic"}}))
    with pytest.raises(ValueError, match="finite"):
        sim.step(bad)
    assert sim.k == 0


def test_the_plant_given_is_the_plant_used() -> None:
    from server.plant import KinematicPlant

    s = Scenario.parse({"sim": {"plant": "kinematic"}})
    eta = np.array(s.initial_list()) + np.array(s.offset_list())
    plant = KinematicPlant(eta + 0.5, n_obstacles=0)  # bodies elsewhere than the scenario's
    sim = Simulation(s, plant=plant)
    assert sim.plant is plant and sim.scenario is s
    sim.step((0.0, 0.0))
    np.testing.assert_allclose(sim.eta, eta + 0.5, atol=1e-12)
    with pytest.raises(ValueError, match="plant has 2 robots, the scenario 6"):
        Simulation(s, plant=KinematicPlant(eta[:2], n_obstacles=0))


def test_default_plants_count_the_obstacles_and_agree_free_of_contact() -> None:
    data = {"obstacles": [{"kind": "circle", "center": [0.5, 2.0], "radius": 0.1}] * 2}
    kin = Simulation(Scenario.parse({**data, "sim": {"plant": "kinematic"}}))
    phys = Simulation(Scenario.parse({**data, "sim": {"plant": "pymunk"}}))
    for sim in (kin, phys):
        assert sim.contacts().as_dict()["obstacle_events"] == [0, 0]
        for _ in range(30):
            sim.step((0.1, 0.0))
    np.testing.assert_allclose(phys.q, kin.q, atol=1e-9)


def test_a_single_robot_without_edges_follows_the_operator() -> None:
    s = Scenario.parse(
        {
            "robots": {"count": 1, "initial": [1.0, 1.0], "offsets": [[0, 0]], "accessible": [1]},
            "graph": {"edges": []},
            "sim": {"plant": "kinematic"},
        }
    )
    rows = headless.run(s, duration=0.5).rows
    assert_rows_equal(rows, reference.run_rows(s, len(rows)), 1)
    assert rows[-1, 5] < 1.0 and rows[-1, 6] < 1.0  # toward q_r = (0.55, 0.6)


# -- live link changes (Simulation.apply_links) ------------------------------------------------


def _fast(**channel: object) -> Scenario:
    return Scenario.parse(
        {
            "sim": {"plant": "kinematic", "dt": 0.01, "duration": 10.0},
            "graph": {"a": 2.0, "b": 1.0},
            "channel": {"delay": 0.2, **channel},
        }
    )


def _changed(s: Scenario, **channel: object) -> Scenario:
    return Scenario.parse({**s.model_dump(), "channel": {**s.channel.model_dump(), **channel}})


def test_apply_links_without_the_layer_is_a_retime_with_todays_numbers() -> None:
    s = _fast()
    a, b = Simulation(s), Simulation(s)
    for _ in range(30):
        a.step((0.1, 0.0))
        b.step((0.1, 0.0))
    new = _changed(s, delay=0.5)
    a.apply_links(new)
    b.channel.retime(np.full(6, 0.5))
    assert not a.channel.links_active and a.scenario is new
    for _ in range(80):
        np.testing.assert_array_equal(a.step((0.1, 0.0)).row, b.step((0.1, 0.0)).row)


def test_apply_links_switches_the_layer_on_and_keeps_it_on() -> None:
    s = _fast()
    sim = Simulation(s)
    for _ in range(30):
        sim.step((0.1, 0.0))
    lossy = _changed(s, loss=0.3, policy="hold")
    sim.apply_links(lossy)
    assert sim.channel.links_active
    for _ in range(300):
        sim.step((0.1, 0.0))
    lost = sim.channel.link_state().lost
    assert lost.sum() > 0  # messages sent after the change are lost at 30 %
    # Back to a lossless constant delay: the layer stays on (what is in flight stays), and
    # a later delay change goes through it, not through retime (which would refuse).
    calm = _changed(lossy, loss=0.0)
    sim.apply_links(calm)
    sim.apply_links(_changed(calm, delay=0.4))
    assert sim.channel.links_active
    before = sim.channel.link_state().lost.sum()
    for _ in range(200):
        sim.step((0.1, 0.0))
    assert sim.channel.link_state().lost.sum() == before


def test_apply_links_leaves_an_unchanged_channel_alone() -> None:
    s = _fast(loss=0.2)
    sim = Simulation(s)
    for _ in range(10):
        sim.step()
    rx = sim.channel._rx
    same = Scenario.parse(s.model_dump())
    sim.apply_links(same)
    assert sim.channel._rx is rx and sim.scenario is same
