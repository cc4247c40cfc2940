"""q_r(t) inside the simulation (server/simulation.py with server/reference.py): the qr
columns, S_rob against q_r(t), and W with the reference's supply (docs/model.md, "A moving
reference")."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.metrics import from_rows
from server.reference import Motion
from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import Simulation

SOME = settings(max_examples=12, deadline=None, derandomize=True, database=None)
STEPS = {"motion": "steps", "interval": 3.0, "moves": 5, "jump": [0.3, 0.5]}


def make(reference: dict[str, Any], channel: dict[str, Any] | None = None, **sim: Any) -> Scenario:
    return Scenario.parse(
        {
            "reference": reference,
            "channel": channel or {},
            "sim": {"plant": "kinematic", "duration": 20.0, **sim},
        }
    )


def run(s: Scenario, gain: float = 0.5, ticks: int | None = None) -> tuple[Simulation, Any]:
    """Steps a proportional law toward q_r(t) (as the operators will see it), u_h capped."""
    sim = Simulation(s)
    total = ticks if ticks is not None else round(s.sim.duration / s.sim.dt)
    rows = sim.layout.empty(total)
    for k in range(total):
        u = np.clip(gain * (sim.qr_view - sim.z_view), -0.2, 0.2)
        sim.step(u, rows[k])
    return sim, rows


def old_excess(rows: Any, layout: RowLayout, q_r: Any, m: float, dt: float) -> Any:
    """S[k] - S[0] - W[k] measured against the fixed starting q_r, as before the reference
    could move: S_rob and W recomputed from the rows' q, xi, z and u_h."""
    q, xi = layout.positions(rows), layout.integrals(rows)
    s = 0.5 * (((q - q_r) ** 2).sum(axis=(1, 2)) + (xi**2).sum(axis=(1, 2))) / m
    s = s + rows[:, layout.S_ch]
    supply = dt * ((rows[:, layout.z] - q_r) * rows[:, layout.u_h]).sum(axis=1)
    w = np.concatenate([[0.0], np.cumsum(supply)[:-1]])
    return s - s[0] - w


def test_a_fixed_reference_has_no_qr_columns_and_its_view_is_q_r() -> None:
    sim = Simulation(make({}))
    assert sim.layout == RowLayout(6) and not sim.motion.moving
    assert sim.qr_view is sim.q_r
    np.testing.assert_array_equal(sim.qr, [0.55, 0.60])
    assert sim.qr is not sim.q_r
    assert Simulation(make({}), live=True).layout.qr is None


@pytest.mark.parametrize("live", [False, True])
def test_a_moving_reference_adds_the_qr_columns_live_or_not(live: bool) -> None:
    sim = Simulation(make(STEPS), live=live)
    assert sim.layout.qr is not None and sim.layout.extras[-1] == "qr"
    assert sim.layout.columns()[sim.layout.qr] == ["qr_x", "qr_y"]


def test_the_qr_columns_and_the_view_follow_the_motion_tick_by_tick() -> None:
    s = make(STEPS, seed=4)
    sim = Simulation(s)
    motion = Motion.of(s)
    rows = sim.layout.empty(2000)
    seen = []
    for k in range(2000):
        seen.append(sim.qr)
        assert sim.qr_view.tolist() == list(motion.at(k))
        sim.step((0.01, 0.0), rows[k])
    np.testing.assert_array_equal(rows[:, sim.layout.qr], motion.block(0, 2000))
    np.testing.assert_array_equal(np.array(seen), motion.block(0, 2000))
    np.testing.assert_array_equal(sim.q_r, [0.55, 0.60])  # q_r stays the start
    assert len(np.unique(rows[:, sim.layout.qr], axis=0)) == 6  # start + 5 jumps


def test_s_rob_is_measured_against_the_reference_of_its_tick() -> None:
    s = make({"motion": "path", "points": [[1.0, 1.2], [2.0, 1.0]], "times": [4.0, 8.0]})
    sim, rows = run(s, ticks=1200)
    rl = sim.layout
    q, xi, qr = rl.positions(rows), rl.integrals(rows), rows[:, rl.qr]
    want = 0.5 * (((q - qr[:, None]) ** 2).sum(axis=(1, 2)) + (xi**2).sum(axis=(1, 2))) / 2
    np.testing.assert_allclose(rows[:, rl.S_rob], want, rtol=1e-12, atol=1e-14)
    assert sim.robot_storage() == pytest.approx(
        0.5 * (((sim.q - sim.qr) ** 2).sum() + (sim.xi**2).sum()) / 2, rel=1e-12
    )


@pytest.mark.parametrize(
    "reference",
    [
        STEPS,
        {"motion": "path", "points": [[1.2, 1.0], [0.8, 1.4]], "times": [3.0, 9.0]},
        {"motion": "multisine", "frequencies": [0.05, 0.2, 0.7], "amplitude": 0.05},
    ],
)
def test_w_carries_the_reference_supply_so_the_direct_balance_is_the_old_one(
    reference: dict[str, Any],
) -> None:
    # Without delay the network conserves sum_i q_i but for the operator's input, so S - S0
    # - W against q_r(t) is exactly the old quantity against the starting q_r.
    s = make(reference, {"kind": "direct", "delay": 0.0}, seed=2)
    sim, rows = run(s)
    rl = sim.layout
    new = rows[:, rl.S_rob] + rows[:, rl.S_ch] - rows[0, rl.S_rob] - rows[0, rl.S_ch]
    new = new - rows[:, rl.W]
    old = old_excess(rows, rl, sim.q_r, 2.0, s.sim.dt)
    np.testing.assert_allclose(new, old, rtol=0, atol=1e-12)
    # and q_r moved enough for a wrong W to show
    moved = np.abs(rows[:, rl.qr] - sim.q_r).max()
    assert moved > 0.05


def test_the_reference_supply_is_the_jump_of_s_rob_at_a_fixed_state() -> None:
    s = make({**STEPS, "interval": 0.5, "moves": 1})
    sim = Simulation(s)
    for _ in range(49):
        sim.step((0.03, -0.01))
    w0, z = sim.w, sim.z
    before = sim.robot_storage()
    q_r = sim.qr
    sim.step((0.03, -0.01))  # tick 49 -> 50: the state moves, then q_r jumps
    jumped = sim.robot_storage()
    sim._qr_now[:] = q_r  # the same state against the old q_r
    at_old = sim.robot_storage()
    sim._qr_now[:] = Motion.of(s).at(50)
    assert sim.w - w0 == pytest.approx(
        0.01 * float((z - q_r) @ [0.03, -0.01]) + (jumped - at_old), rel=1e-12, abs=1e-15
    )
    assert abs(jumped - at_old) > 1e-3 and before != jumped


def test_passivity_holds_with_scattering_and_a_steps_reference() -> None:
    s = make(
        {"motion": "steps", "interval": 15.0, "moves": 8, "jump": [0.3, 0.5]},
        {"kind": "scattering", "delay": 0.5},
        duration=150.0,
        seed=1,
    )
    sim, rows = run(s)
    m = from_rows(rows, sim.layout, sim.q_r, 0.05, s.sim.dt)
    fixed = make({}, {"kind": "scattering", "delay": 0.5}, duration=150.0)
    ref_sim, ref_rows = run(fixed)
    ref = from_rows(ref_rows, ref_sim.layout, ref_sim.q_r, 0.05, s.sim.dt)
    # O(h) as for a fixed reference (2.2e-5 on the shipped scenarios), not O(jump^2).
    assert m["passivity_excess"] < 1e-4 and ref["passivity_excess"] < 1e-4
    assert np.abs(rows[:, sim.layout.qr] - sim.q_r).max() > 0.5


@SOME
@given(seed=st.integers(0, 10**6), gain=st.floats(0.05, 2.0), delay=st.floats(0.0, 0.4))
def test_passivity_holds_for_any_steps_draw_and_gain(seed: int, gain: float, delay: float) -> None:
    s = make(
        {"motion": "steps", "interval": 2.0, "moves": 6, "jump": [0.2, 0.6]},
        {"kind": "scattering", "delay": delay},
        duration=14.0,
        seed=seed,
    )
    sim, rows = run(s, gain=gain)
    m = from_rows(rows, sim.layout, sim.q_r, 0.05, s.sim.dt)
    assert m["passivity_excess"] < 1e-4


def test_the_reference_does_not_shift_the_links_or_the_noise() -> None:
    # Its own stream: the same links with and without a moving reference draw the same.
    links = {
        "kind": "scattering",
        "delay": 0.2,
        "delay_model": "uniform",
        "delay_min": 0.1,
        "delay_max": 0.3,
    }
    a = Simulation(make({}, links, seed=9))
    b = Simulation(make(STEPS, links, seed=9))
    for _ in range(300):
        a.step((0.0, 0.0))
        b.step((0.0, 0.0))
    np.testing.assert_array_equal(a.state, b.state)
