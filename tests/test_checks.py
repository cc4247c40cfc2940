"""Cross-field checks (server/checks.py), called directly on a scenario that passed the
model's field checks. The refusals through ``Scenario.parse`` are in tests/test_scenario.py."""

from __future__ import annotations

import itertools
import random

from server.checks import _first_overlap, _point_in_polygon, check
from server.scenario import Scenario


def test_the_default_scenario_has_no_cross_field_problem() -> None:
    assert check(Scenario()) == []


def test_check_lists_every_problem_of_a_scenario_that_passed_its_field_checks() -> None:
    # Each field is valid on its own; together they are not.
    s = Scenario.model_validate(
        {
            "robots": {"count": 3, "accessible": [4, 4], "initial": [[1.0, 1.0]]},
            "graph": {"edges": [[1, 2], [1, 2]]},
            "operator": {"model": "replay"},
        }
    )
    fields = [p.field for p in check(s)]
    assert fields == [
        "graph.edges[1]",
        "robots.accessible[0]",
        "robots.accessible[1]",
        "robots.accessible",
        "robots.initial",
        "operator.file",
    ], fields


def _first_overlap_pairwise(bodies: list[tuple[float, float]], r: float) -> tuple[int, int] | None:
    limit = (2 * r) ** 2 * (1 - 1e-9)
    for i, j in itertools.combinations(range(len(bodies)), 2):
        dx, dy = bodies[i][0] - bodies[j][0], bodies[i][1] - bodies[j][1]
        if dx * dx + dy * dy < limit:
            return i, j
    return None


def test_the_k_d_tree_finds_the_same_first_pair_as_every_pair_in_order() -> None:
    rng = random.Random(7)
    for n, r in [(301, 0.004), (400, 0.002), (800, 0.001), (350, 0.0001)]:
        bodies = [(rng.uniform(0, 1), rng.uniform(0, 1)) for _ in range(n)]
        assert _first_overlap(bodies, r) == _first_overlap_pairwise(bodies, r), (n, r)


def _graph_problems(count: int, edges: list[list[int]]) -> list[tuple[object, str]]:
    s = Scenario.model_validate({"robots": {"count": count}, "graph": {"edges": edges}})
    return [(p.value, p.message) for p in check(s) if p.field == "graph.edges"]


def test_a_disconnected_graph_echoes_up_to_20_edges_then_their_count() -> None:
    chain20 = [[i, i + 1] for i in range(1, 21)]  # robots 1..21 joined, 22 alone
    groups = "{" + ", ".join(map(str, range(1, 22))) + "}; {22}"
    message = "the graph must be connected; separate groups of robots: "
    assert _graph_problems(22, chain20) == [(chain20, message + groups)]
    chain21 = [[i, i + 1] for i in range(1, 22)]  # robots 1..22 joined, 23 alone
    groups = "{" + ", ".join(map(str, range(1, 23))) + "}; {23}"
    assert _graph_problems(23, chain21) == [("21 edges", message + groups)]


def test_a_disconnected_graph_names_its_first_five_groups() -> None:
    assert _graph_problems(7, [[1, 2]]) == [
        (
            [[1, 2]],
            "the graph must be connected; separate groups of robots: {1, 2}; {3}; {4}; {5}; {6}",
        )
    ]
    assert _graph_problems(6, [[1, 2]]) == [
        (
            [[1, 2]],
            "the graph must be connected; separate groups of robots: {1, 2}; {3}; {4}; {5}; {6}",
        )
    ]


def _topic_problems(cmd: str, pose: str) -> list[tuple[str, object, str]]:
    s = Scenario.model_validate(
        {"driver": {"kind": "rosbridge", "cmd_topic": cmd, "pose_topic": pose}}
    )
    return [(p.field, p.value, p.message) for p in check(s) if p.field.endswith("_topic")]


def test_each_bad_topic_template_is_named_with_its_template_and_the_other_still_checked() -> None:
    nested, wide = "/r{i:{i}}/cmd_vel", "/r{i:>33}/pose"
    width = "a field width of 33 in the template; the limit is MAX_TOPIC_WIDTH = 32"
    assert _topic_problems(nested, wide) == [
        ("driver.cmd_topic", nested, "no field inside a field's format"),
        ("driver.pose_topic", wide, width),
    ]
    assert _topic_problems(wide, nested) == [
        ("driver.cmd_topic", wide, width),
        ("driver.pose_topic", nested, "no field inside a field's format"),
    ]
    assert _topic_problems("/r{i:>32}/cmd_vel", "/r{i:032d}/pose") == []


def test_a_point_is_inside_a_slanted_polygon_as_its_geometry_says() -> None:
    # A triangle x > 0, y > 0, x + y < 4 and a diamond |x - 2| + |y - 2| < 2, both moved off
    # the origin, on a grid of points that includes the heights of their vertices.
    ox, oy = 10.0, 20.0
    triangle = [(ox, oy), (ox + 4, oy), (ox, oy + 4)]
    diamond = [(ox + 2, oy), (ox + 4, oy + 2), (ox + 2, oy + 4), (ox, oy + 2)]
    checked = 0
    for i, j in itertools.product(range(-3, 28), repeat=2):
        x, y = -0.5 + i * 0.17, -0.5 + j * 0.25
        if min(abs(x), abs(y), abs(x + y - 4)) > 1e-6:
            assert _point_in_polygon(ox + x, oy + y, triangle) == (x > 0 and y > 0 and x + y < 4)
        if abs(abs(x - 2) + abs(y - 2) - 2) > 1e-6:
            assert _point_in_polygon(ox + x, oy + y, diamond) == (abs(x - 2) + abs(y - 2) < 2)
        checked += 1
    assert checked == 31 * 31
