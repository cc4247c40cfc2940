"""The three couplings against the paper's equations, the zero-delay identity, the steady
history, the dense/sparse operators and live retiming."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from server import channel as channel_mod
from server.channel import edge_blocks
from server.scenario import Scenario
from server.simulation import Simulation
from tests.reference import run_reference, run_rows


def scenario(**tables: Any) -> Scenario:
    data: dict[str, Any] = {"sim": {"plant": "kinematic", "dt": 0.01}}
    for key, value in tables.items():
        data.setdefault(key, {}).update(value)
    return Scenario.parse(data)


def simulate(s: Scenario, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sim = Simulation(s)
    n = sim.n
    rows = np.array([sim.step(tuple(uk)).row for uk in u] + [sim.sample().row])
    return rows[:, 5 : 5 + 2 * n].reshape(-1, n, 2), rows


def wiggle(ticks: int, seed: int = 1) -> np.ndarray:
    """An operator input with some of everything: shape (ticks, 2), m/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(ticks)[:, None] * 0.01
    return 0.15 * np.sin(t * np.array([0.7, 1.3])) + 0.02 * rng.standard_normal((ticks, 2))


SMALL = {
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
}


DELAYS: list[Any] = [0.0, 0.03, [0.01, 0.05, 0.0, 0.02, 0.04, 0.03]]


@pytest.mark.parametrize(
    ("kind", "delay"),
    [("direct", 0.0)] + [(k, d) for k in ("delayed", "scattering") for d in DELAYS],
)
@pytest.mark.parametrize("history", ["steady", "zero"])
def test_matches_the_papers_equations(kind: str, history: str, delay: Any) -> None:
    s = scenario(**SMALL, channel={"kind": kind, "history": history, "delay": delay, "sigma": 0.7})
    u = wiggle(150)
    q, rows = simulate(s, u)
    q_ref, xi_ref, e_ref = run_reference(s, u)
    n = s.robots.count
    xi = rows[:, 5 + 2 * n : 5 + 4 * n].reshape(-1, n, 2)
    np.testing.assert_allclose(q, q_ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(xi, xi_ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(rows[:, -2], e_ref, atol=1e-11, rtol=1e-11)


def test_scattering_at_zero_delay_is_direct_at_half_gain() -> None:
    base = {"robots": SMALL["robots"], "graph": {"edges": SMALL["graph"]["edges"]}}
    a = np.array(SMALL["graph"]["a"])
    b = np.array(SMALL["graph"]["b"])
    scat = scenario(**base, channel={"kind": "scattering", "delay": 0.0})
    scat = scat.model_copy(
        update={"graph": scat.graph.model_copy(update={"a": a.tolist(), "b": b.tolist()})}
    )
    half = scat.model_copy(
        update={
            "channel": scat.channel.model_copy(update={"kind": "direct"}),
            "graph": scat.graph.model_copy(update={"a": (a / 2).tolist(), "b": (b / 2).tolist()}),
        }
    )
    u = wiggle(400)
    q_s, rows_s = simulate(scat, u)
    q_d, rows_d = simulate(half, u)
    np.testing.assert_allclose(q_s, q_d, atol=1e-13, rtol=0)
    np.testing.assert_allclose(rows_s[:, 5:-3], rows_d[:, 5:-3], atol=1e-13, rtol=0)
    # and it is not the full-gain direct scheme
    full = half.model_copy(update={"graph": scat.graph})
    q_f, _ = simulate(full, u)
    assert np.abs(q_f - q_s).max() > 1e-4


def test_closed_form_solves_the_scattering_loop() -> None:
    """r_ij from the closed form satisfies the implicit definitions s1, s2 exactly."""
    rng = np.random.default_rng(3)
    a, b, sigma = np.array([0.4, 2.0]), np.array([0.3, 1.0]), 1.7
    kappa = math.sqrt(2 * sigma)
    for side_i in (True, False):
        gx, gs, mx, ms = edge_blocks("scattering", a, b, sigma, side_i, delayed=True)
        for e in range(2):
            m = np.array([[a[e], -b[e]], [b[e], 0.0]])
            x, s_in = rng.standard_normal(2), rng.standard_normal(2)
            p = gx[e] @ x + gs[e] @ s_in
            out = mx[e] @ x + ms[e] @ s_in
            r = np.linalg.solve(m, p) + x  # p = M (r - x)
            if side_i:  # s-_ij = (-p - sigma r)/kappa in, s+_ij = (-p + sigma r)/kappa out
                np.testing.assert_allclose(s_in, (-p - sigma * r) / kappa, atol=1e-12)
                np.testing.assert_allclose(out, (-p + sigma * r) / kappa, atol=1e-12)
            else:  # s+_ji = (p + sigma r)/kappa in, s-_ji = (p - sigma r)/kappa out
                np.testing.assert_allclose(s_in, (p + sigma * r) / kappa, atol=1e-12)
                np.testing.assert_allclose(out, (p - sigma * r) / kappa, atol=1e-12)


@pytest.mark.parametrize("kind", ["delayed", "scattering"])
@pytest.mark.parametrize("delay", [0.01, 0.5, [0.2, 0.0, 0.7, 0.1, 0.3, 0.9]])
def test_steady_history_keeps_robots_at_rest(kind: str, delay: Any) -> None:
    s = scenario(channel={"kind": kind, "delay": delay})
    sim = Simulation(s)
    q0 = sim.q
    for _ in range(200):
        sim.step((0.0, 0.0))
    np.testing.assert_allclose(sim.q, q0, atol=1e-14, rtol=0)
    np.testing.assert_allclose(sim.xi, 0.0, atol=1e-14)


def test_zero_history_makes_robots_lurch_toward_the_origin() -> None:
    s = scenario(channel={"kind": "scattering", "delay": 0.5, "history": "zero"})
    sim = Simulation(s)
    start = np.linalg.norm(sim.q, axis=1)
    for _ in range(50):
        sim.step((0.0, 0.0))
    assert (np.linalg.norm(sim.q, axis=1) < start - 1e-4).all()


def test_sparse_operator_equals_dense(monkeypatch: pytest.MonkeyPatch) -> None:
    s = scenario(
        **SMALL, channel={"kind": "scattering", "delay": [0.01, 0.05, 0.0, 0.02, 0.04, 0.03]}
    )
    u = wiggle(120)
    _, rows_dense = simulate(s, u)
    monkeypatch.setattr(channel_mod, "DENSE_LIMIT", 0)
    sim = Simulation(s)
    assert sim.channel._op_dense is None
    _, rows_sparse = simulate(s, u)
    np.testing.assert_allclose(rows_sparse, rows_dense, atol=1e-13, rtol=1e-13)


def test_energy_bookkeeping_matches_the_reference_over_many_laps() -> None:
    """The running S_ch (what enters minus what leaves, per tick) stays equal to the
    reference's sum over the waves in flight, over many laps of the delay lines."""
    s = scenario(
        **SMALL, channel={"kind": "scattering", "delay": [0.01, 0.05, 0.0, 0.02, 0.04, 0.03]}
    )
    u = wiggle(500)
    _, rows = simulate(s, u)
    _, _, e_ref = run_reference(s, u)
    np.testing.assert_allclose(rows[:, -2], e_ref, rtol=1e-10, atol=1e-14)
    assert e_ref.max() - e_ref.min() > 5e-3  # the storage really moves


@pytest.mark.parametrize("new", [0.0, 0.2, 1.0, [0.1, 0.0, 0.3, 0.2, 0.05, 0.4]])
def test_retime_keeps_the_state_and_recounts_energy(new: Any) -> None:
    s = scenario(**SMALL, channel={"kind": "scattering", "delay": 0.5})
    sim = Simulation(s)
    u = wiggle(300)
    for uk in u[:150]:
        sim.step(tuple(uk))
    x = sim.state.copy()
    delays = np.full(6, new) if np.isscalar(new) else np.array(new)
    sim.channel.retime(delays)
    np.testing.assert_array_equal(sim.state, x)
    for uk in u[150:]:
        sim.step(tuple(uk))
    assert np.isfinite(sim.state).all()
    tracked = sim.channel.wave_energy
    sim.channel._recount_energy()
    assert tracked == pytest.approx(sim.channel.wave_energy, rel=1e-9, abs=1e-14)


def test_retime_to_a_longer_delay_holds_the_oldest_wave() -> None:
    """Robots in motion, the delay goes from 0.1 s to 0.4 s: each half-edge hears the oldest
    wave in flight for the 30 extra ticks, then the others in the order they were sent."""
    s = scenario(**SMALL, channel={"kind": "scattering", "delay": 0.1})
    sim = Simulation(s)
    ch = sim.channel
    u = wiggle(200)
    for uk in u[:100]:
        sim.step(tuple(uk))
    # slot k % 10 holds what is heard at tick k: the waves in flight, oldest first
    in_flight = [ch._line[(ch._k + i) % 10].copy() for i in range(10)]
    assert np.abs(in_flight[1] - in_flight[0]).max() > 1e-4  # they differ: robots move
    ch.retime(np.full(6, 0.4))
    heard = []
    for uk in u[100:140]:
        sim.step(tuple(uk))
        heard.append(ch._v[ch._msg_rows].copy())
    expected = [in_flight[0]] * 31 + in_flight[1:]
    np.testing.assert_array_equal(np.array(heard), np.array(expected))


@pytest.mark.parametrize("bad", [np.full(6, 1e9), np.full(5, 0.2), np.full(6, np.nan)])
def test_a_retime_that_cannot_be_built_leaves_the_channel_as_it_was(bad: Any) -> None:
    """Issue 8, repro 4: a delay of 1e9 s left the delay lines half-rebuilt (the next tick
    died with an IndexError). The new lines are built first and swapped in whole."""
    s = scenario(channel={"kind": "scattering", "delay": 0.3})
    sim, twin = Simulation(s), Simulation(s)
    u = wiggle(200)
    for uk in u[:100]:
        sim.step(tuple(uk))
        twin.step(tuple(uk))
    with pytest.raises((MemoryError, ValueError)):
        sim.channel.retime(bad)
    for uk in u[100:]:
        np.testing.assert_array_equal(sim.step(tuple(uk)).row, twin.step(tuple(uk)).row)
    assert sim.channel.wave_energy == twin.channel.wave_energy


@pytest.mark.parametrize("kind", ["delayed", "scattering"])
@pytest.mark.parametrize("history", ["steady", "zero"])
@pytest.mark.parametrize(
    "new",
    [
        [0.2, 0.03, 0.0, 0.1, 0.45, 0.3],  # shorter, longer, to zero, from zero, ...
        [0.6, 0.6, 0.6, 0.6, 0.6, 0.6],  # every line longer (uniform)
        [0.1, 0.1, 0.1, 0.1, 0.1, 0.1],  # every line shorter (uniform)
    ],
)
def test_live_retime_with_robots_in_motion_matches_the_reference(
    kind: str, history: str, new: list[float]
) -> None:
    """A delay change mid-run keeps the waves in flight, newest last (Channel.retime), the
    same as the reference's queues; every column of the rows after it agrees."""
    old = [0.3, 0.5, 0.2, 0.0, 0.25, 0.4]
    s = scenario(**SMALL, channel={"kind": kind, "history": history, "delay": old})
    u = wiggle(300)
    sim = Simulation(s)
    rows = []
    for k, uk in enumerate(u):
        if k == 150:
            sim.channel.retime(np.array(new))
        rows.append(sim.step(tuple(uk)).row.copy())
    ref = run_rows(s, len(u), u, retimes={150: new})
    got = np.array(rows)
    for c in range(got.shape[1]):
        np.testing.assert_allclose(got[:, c], ref[:, c], atol=1e-11, rtol=1e-11, err_msg=f"col {c}")
    # the robots were moving when the delays changed
    assert np.abs(got[150, 5:15] - got[140, 5:15]).max() > 1e-3


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ([0.0] * 6, [0.2, 0.03, 0.0, 0.1, 0.45, 0.01]),  # no line at all, then lines
        ([0.01, 0.02, 0.01, 0.03, 0.01, 0.05], [0.2, 0.0, 0.04, 0.01, 0.3, 0.1]),  # 1-tick lines
        ([0.2, 0.05, 0.3, 0.1, 0.15, 0.25], [0.0] * 6),  # every line, all different, then none
    ],
)
def test_retime_from_and_to_no_line_and_one_tick_lines(old: list[float], new: list[float]) -> None:
    s = scenario(**SMALL, channel={"kind": "scattering", "delay": old})
    u = wiggle(240)
    sim = Simulation(s)
    rows = []
    for k, uk in enumerate(u):
        if k == 120:
            sim.channel.retime(np.array(new))
        rows.append(sim.step(tuple(uk)).row.copy())
    ref = run_rows(s, len(u), u, retimes={120: new})
    np.testing.assert_allclose(np.array(rows), ref, atol=1e-11, rtol=1e-11)
    np.testing.assert_array_equal(sim.channel.edge_ticks, np.rint(np.array(new) / 0.01))


def test_direct_channel_ignores_delays_and_reports_no_ticks() -> None:
    """kind 'direct' has no delay lines, whatever delays it is handed."""
    s = scenario(**SMALL, channel={"kind": "direct", "delay": 0.0})
    sim = Simulation(s)
    ch = sim.channel
    ch.retime(np.full(6, 0.5))
    assert ch.edge_ticks.tolist() == [0] * 6
    u = wiggle(100)
    rows = np.array([sim.step(tuple(uk)).row for uk in u])
    np.testing.assert_allclose(rows, run_rows(s, 100, u), atol=1e-12, rtol=1e-12)


def test_wrong_number_of_delays_is_named() -> None:
    sim = Simulation(scenario(**SMALL, channel={"kind": "scattering", "delay": 0.1}))
    with pytest.raises(ValueError, match=r"delays: expected shape \(6,\), got \(5,\)"):
        sim.channel.retime(np.zeros(5))
