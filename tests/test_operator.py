"""Operator models: the proportional law and its variants, waypoints, replay, the CLI spec."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from server import headless
from server.operator import (
    Proportional,
    Replay,
    Waypoints,
    make_operator,
    parse_spec,
    saturate,
    with_operator,
)
from server.scenario import Scenario, ScenarioError


def test_saturate_caps_speed_and_keeps_direction() -> None:
    assert saturate(0.3, 0.4, 1.0) == (0.3, 0.4)
    vx, vy = saturate(3.0, 4.0, 0.2)
    assert math.hypot(vx, vy) == pytest.approx(0.2)
    assert vx / vy == pytest.approx(0.75)


def test_proportional_law() -> None:
    op = Proportional((1.0, 1.0), gain=0.5, vmax=0.2, dt=0.01)
    assert op.command(0.0, np.array([0.9, 1.2])) == pytest.approx((0.05, -0.1))
    far = op.command(0.01, np.array([-5.0, 1.0]))
    assert math.hypot(*far) == pytest.approx(0.2) and far[0] > 0


def test_reaction_delay_sees_old_z() -> None:
    op = Proportional((0.0, 0.0), gain=1.0, vmax=10.0, dt=0.01, reaction_delay=0.05)
    out = [op.command(k * 0.01, np.array([float(k), 0.0]))[0] for k in range(10)]
    # For the first 5 ticks it still sees z(0) = 0; then z five ticks old.
    assert out[:6] == [0.0] * 6
    assert out[6:] == [-1.0, -2.0, -3.0, -4.0]


def test_lag_is_first_order() -> None:
    op = Proportional((1.0, 0.0), gain=1.0, vmax=10.0, dt=0.01, lag=0.5)
    z = np.zeros(2)
    u = [op.command(k * 0.01, z)[0] for k in range(50)]
    assert u[-1] == pytest.approx(1.0 - math.exp(-50 * 0.01 / 0.5), rel=1e-9)
    assert all(a < b for a, b in itertools.pairwise(u))


def test_noise_is_seeded() -> None:
    def run(seed: int) -> list[tuple[float, float]]:
        op = Proportional((1.0, 0.0), gain=0.1, vmax=10.0, dt=0.01, noise=0.05, seed=seed)
        return [op.command(0.0, np.zeros(2)) for _ in range(20)]

    assert run(3) == run(3)
    assert run(3) != run(4)
    assert np.std([u[1] for u in run(3)]) > 0.01


def test_waypoints_visit_targets_in_order_then_q_r() -> None:
    op = Waypoints((0.0, 0.0), [(1.0, 0.0), (1.0, 1.0)], reach=0.1, gain=1.0, vmax=10.0, dt=0.01)
    assert op.command(0, np.array([0.0, 0.0])) == pytest.approx((1.0, 0.0))
    assert op.command(0, np.array([0.95, 0.0])) == pytest.approx((0.05, 1.0))
    assert op.index == 1
    assert op.command(0, np.array([1.0, 0.95])) == pytest.approx((-1.0, -0.95))
    assert op.index == 2


def test_replay_reproduces_a_recorded_run(tmp_path: Path) -> None:
    s = Scenario.parse({"sim": {"plant": "kinematic"}, "operator": {"noise": 0.02}})
    first = headless.run(s, duration=30)
    headless.write(first, tmp_path / "a")
    replayed = with_operator(s, f"replay:file={tmp_path / 'a' / 'samples.csv'}")
    second = headless.run(replayed, duration=30)
    np.testing.assert_allclose(second.rows[:, 3:5], first.rows[:, 3:5], atol=1e-12)
    np.testing.assert_allclose(second.rows[:, 5:-3], first.rows[:, 5:-3], atol=1e-10)


def test_replay_refuses_a_file_without_the_columns(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ScenarioError, match="uh_x"):
        Replay(bad)


def test_spec_parsing() -> None:
    assert parse_spec("proportional:gain=0.5,vmax=0.2") == {
        "model": "proportional",
        "gain": 0.5,
        "vmax": 0.2,
    }
    assert parse_spec("waypoints:points=[[1.6,2.0],[0.5,0.6]],reach=0.1") == {
        "model": "waypoints",
        "points": [[1.6, 2.0], [0.5, 0.6]],
        "reach": 0.1,
    }
    assert parse_spec("replay:file=out/samples.csv")["file"] == "out/samples.csv"
    with pytest.raises(ScenarioError, match="expected MODEL:key=value"):
        parse_spec("proportional:gain")


def test_spec_is_validated_like_the_scenario() -> None:
    s = Scenario()
    with pytest.raises(ScenarioError, match=r"operator\.gain: must be > 0"):
        with_operator(s, "proportional:gain=-1")
    with pytest.raises(ScenarioError, match=r"operator\.model"):
        with_operator(s, "telepathy:gain=1")
    with pytest.raises(ScenarioError, match="unknown key in operator"):
        with_operator(s, "proportional:gian=1")
    op = make_operator(with_operator(s, "proportional:gain=0.25"))
    assert isinstance(op, Proportional) and op.gain == 0.25 and op.vmax == 0.2


def test_waypoints_on_a_timetable() -> None:
    op = Waypoints(
        (0.0, 0.0),
        [(1.0, 0.0), (2.0, 0.0)],
        reach=0.1,
        times=[0.0, 5.0],
        gain=1.0,
        vmax=10.0,
        dt=0.01,
    )
    z = np.array([1.0, 0.0])  # at the first point, but its time is not up
    assert op.command(1.0, z) == pytest.approx((0.0, 0.0))
    assert op.command(5.0, z) == pytest.approx((1.0, 0.0))  # second point from t = 5
    assert op.command(6.0, np.array([2.0, 0.0])) == pytest.approx((-2.0, 0.0))  # then q_r


def test_velocity_script() -> None:
    op = Waypoints(
        (0.0, 0.0),
        [],
        reach=0.1,
        velocities=[(0.0, 0.1, 0.0), (2.0, 0.0, -0.5)],
        gain=1.0,
        vmax=0.2,
        dt=0.01,
    )
    z = np.zeros(2)
    assert op.command(0.0, z) == pytest.approx((0.1, 0.0))
    assert op.command(1.99, z) == pytest.approx((0.1, 0.0))
    assert op.command(2.0, z) == pytest.approx((0.0, -0.2))  # capped at vmax


def test_waypoint_options_are_validated() -> None:
    s = Scenario()
    with pytest.raises(ScenarioError, match="one time per point"):
        with_operator(s, "waypoints:points=[[1,1]],times=[0,1]")
    with pytest.raises(ScenarioError, match="not both"):
        with_operator(s, "waypoints:points=[[1,1]],velocities=[[0,0.1,0]]")
    with pytest.raises(ScenarioError, match="time order"):
        with_operator(s, "waypoints:velocities=[[5,0.1,0],[1,0,0]]")
    op = make_operator(with_operator(s, "waypoints:velocities=[[0,0.1,0]]"))
    assert isinstance(op, Waypoints) and op.script == [(0.0, 0.1, 0.0)]
