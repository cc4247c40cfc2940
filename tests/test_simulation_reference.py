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


def excess(rows: Any, layout: RowLayout) -> Any:
    """S[k] - S[0] - W[k] of every row."""
    s = rows[:, layout.S_rob] + rows[:, layout.S_ch]
    return s - s[0] - rows[:, layout.W]


def fixed_excess(s: Scenario, rows: Any, layout: RowLayout, q_r: Any) -> Any:
    """S[k] - S[0] - W[k] against the fixed starting q_r, as before the reference could move:
    the same commands replayed on the same network with q_r fixed there (the robots'
    motion does not depend on q_r)."""
    still = s.model_copy(
        update={"reference": s.reference.model_copy(update={"motion": "none", "position": q_r})}
    )
    sim = Simulation(still)
    out = sim.layout.empty(len(rows))
    for k, u in enumerate(rows[:, layout.u_h]):
        sim.step(u, out[k])
    np.testing.assert_array_equal(out[:, sim.layout.x], rows[:, layout.x])
    return excess(out, sim.layout)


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


MOTIONS = [
    STEPS,
    {"motion": "path", "points": [[1.2, 1.0], [0.8, 1.4]], "times": [3.0, 9.0]},
    {"motion": "multisine", "frequencies": [0.05, 0.2, 0.7], "amplitude": 0.05},
]
CHANNELS = [
    {"kind": "direct", "delay": 0.0},
    {"kind": "scattering", "delay": 0.5},
    {"kind": "scattering", "delay": [0.5, 0.2, 0.0, 0.31, 0.5, 0.05]},
    {"kind": "scattering", "delay": 0.3, "history": "zero"},
]


@pytest.mark.parametrize("reference", MOTIONS)
@pytest.mark.parametrize("channel", CHANNELS)
def test_w_carries_the_reference_supply_so_the_balance_is_the_old_one(
    reference: dict[str, Any], channel: dict[str, Any]
) -> None:
    # The move of q_r changes S at a fixed state (S_rob, and S_ch through the waves'
    # offsets); counted as supply, S - S0 - W against q_r(t) is exactly the old quantity
    # against the starting q_r, whose bound the network's passivity gives.
    s = make(reference, channel, seed=2)
    sim, rows = run(s)
    rl = sim.layout
    np.testing.assert_allclose(
        excess(rows, rl), fixed_excess(s, rows, rl, tuple(sim.q_r)), rtol=0, atol=1e-11
    )
    # and q_r moved enough for a wrong W to show
    moved = np.abs(rows[:, rl.qr] - sim.q_r).max()
    assert moved > 0.05


def test_the_reference_supply_is_the_jump_of_s_rob_at_a_fixed_state() -> None:
    # Direct coupling: no waves, so the jump of S is the jump of S_rob.
    s = make({**STEPS, "interval": 0.5, "moves": 1}, {"kind": "direct", "delay": 0.0})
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


@pytest.mark.parametrize("channel", CHANNELS[1:])
def test_moving_the_channels_reference_is_its_energy_counted_afresh(
    channel: dict[str, Any],
) -> None:
    sim = Simulation(make({}, channel))
    for k in range(173):
        sim.step((0.05 * np.sin(k / 9), 0.03))
    ch = sim.channel
    before = ch.wave_energy
    delta = ch.move_reference(np.array([1.4, 0.9]))
    moved = ch.wave_energy
    ch._recount_energy()
    assert moved == pytest.approx(ch.wave_energy, rel=1e-12)
    assert delta == pytest.approx(moved - before, rel=1e-12) and abs(delta) > 1e-4
    np.testing.assert_array_equal(sim.q_r, [0.55, 0.60])  # not the simulation's array
    # and the next ticks go on counting against it as a channel built there would
    for _ in range(120):
        sim.step((0.02, -0.04))
    running = ch.wave_energy
    ch._recount_energy()
    assert running == pytest.approx(ch.wave_energy, rel=1e-9)


def test_a_channel_without_waves_has_no_reference_to_move() -> None:
    for channel in (
        {"kind": "direct", "delay": 0.0},
        {"kind": "delayed", "delay": 0.2},
        {"kind": "scattering", "delay": 0.0},
    ):
        sim = Simulation(make({}, channel))
        sim.step((0.1, 0.0))
        assert sim.channel.move_reference(np.array([1.0, 1.0])) == 0.0


@pytest.mark.parametrize("delays", [[0.3] * 6, [0.5, 0.2, 0.0, 0.31, 0.5, 0.05]])
def test_a_live_delay_change_keeps_the_moving_offsets_counted(delays: list[float]) -> None:
    s = make(MOTIONS[1], {"kind": "scattering", "delay": 0.5})
    sim = Simulation(s)
    for k in range(400):
        sim.step((0.05 * np.sin(k / 7), -0.02))
        if k == 150:
            sim.channel.retime(np.array(delays))
    ch = sim.channel
    running = ch.wave_energy
    ch._recount_energy()
    assert running == pytest.approx(ch.wave_energy, rel=1e-9)
    np.testing.assert_array_equal(ch.q_r, sim.qr)


def test_a_receiver_keeps_the_starting_reference_as_its_rest_waves() -> None:
    # Under the link layer the offsets are also what a receiver gives when no wave came
    # (the dynamics): they stay at the start, also for links switched on after q_r moved.
    steps = {**STEPS, "interval": 0.5, "moves": 2}
    lossy = {"kind": "scattering", "delay": 0.3, "loss": 0.2}
    plain = make(steps, {"kind": "scattering", "delay": 0.3})
    for sim, switch in ((Simulation(make(steps, lossy)), False), (Simulation(plain), True)):
        for k in range(160):
            sim.step((0.02, 0.01))
            if switch and k == 120:
                sim.apply_links(make(steps, lossy))
        assert np.abs(sim.qr - sim.q_r).max() > 0.1  # q_r has moved twice
        fresh = Simulation(make({"position": list(sim.q_r)}, lossy)).channel
        rx, want = sim.channel._rx, fresh._rx
        assert rx is not None and want is not None
        np.testing.assert_array_equal(rx._c, want._c)
        assert sim.channel.move_reference(np.array([2.0, 2.0])) == 0.0
