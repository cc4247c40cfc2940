"""What each shipped scenario says it shows, checked."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from server import headless, scenario
from server.operator import with_operator

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
WAYPOINTS = "waypoints:points=[[2.3,2.05],[0.75,2.05]],reach=0.08"


def test_paper_delay_reaches_q_r_in_600_s() -> None:
    s = scenario.load(SCENARIOS / "paper-delay.toml")
    m = headless.run(s, duration=600).summary["metrics"]
    assert m["arrival_time"] is not None and m["arrival_time"] < 600
    assert m["final_max_error"] < s.reference.tolerance
    assert m["contacts"]["total_events"] == 0


def test_no_delay_arrives_sooner_than_delay() -> None:
    """The paper's comparison: the delay makes the robots arrive later."""
    fast = headless.run(scenario.load(SCENARIOS / "paper-no-delay.toml", ["sim.plant=kinematic"]))
    slow = headless.run(scenario.load(SCENARIOS / "paper-delay.toml", ["sim.plant=kinematic"]))
    t_fast = fast.summary["metrics"]["arrival_time"]
    t_slow = slow.summary["metrics"]["arrival_time"]
    assert t_fast is not None and t_slow is not None and t_fast < t_slow


def test_paper_scenarios_have_a_clear_way_so_physics_equals_kinematics() -> None:
    for name in ("paper-no-delay", "paper-delay", "paper-delay-naive"):
        s = scenario.load(SCENARIOS / f"{name}.toml")
        assert s.sim.plant == "pymunk" and not s.obstacles
        phys = headless.run(s, duration=300)
        kin = headless.run(
            s.model_copy(update={"sim": s.sim.model_copy(update={"plant": "kinematic"})}),
            duration=300,
        )
        assert phys.summary["metrics"]["contacts"]["total_events"] == 0
        np.testing.assert_allclose(phys.rows, kin.rows, atol=1e-9, rtol=0)


def test_obstacle_course_proportional_gets_stuck() -> None:
    s = scenario.load(SCENARIOS / "obstacle-course.toml")
    m = headless.run(s).summary["metrics"]
    assert m["arrival_time"] is None
    assert m["final_z_error"] > 0.5
    assert sum(m["contacts"]["obstacle_events"][:2]) > 0  # pressed into the corner


def test_obstacle_course_waypoints_get_through() -> None:
    s = with_operator(scenario.load(SCENARIOS / "obstacle-course.toml"), WAYPOINTS)
    m = headless.run(s).summary["metrics"]
    assert m["arrival_time"] is not None
    assert m["final_max_error"] < s.reference.tolerance
    assert m["contacts"]["total_events"] == 0
