"""Scenario files: defaults, loading, overrides, and every refusal naming its field."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from server import scenario
from server.scenario import PAPER_OFFSETS, Scenario, ScenarioError

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def problems(data: dict[str, Any]) -> list[scenario.Problem]:
    with pytest.raises(ScenarioError) as info:
        Scenario.parse(data)
    return info.value.problems


def refused(data: dict[str, Any], field: str, *words: str) -> scenario.Problem:
    found = problems(data)
    match = [p for p in found if p.field.startswith(field)]
    assert match, f"no problem at {field}: {[str(p) for p in found]}"
    for w in words:
        assert any(w in p.message for p in match), (w, [str(p) for p in match])
    return match[0]


def test_defaults_are_the_papers_experiment() -> None:
    s = Scenario()
    assert s.robots.count == 6 and s.robots.accessible == [3, 4]
    assert s.offset_list() == list(PAPER_OFFSETS)
    assert s.initial_list() == [(2.6, 1.6)] * 6
    assert (s.graph.a, s.graph.b, s.channel.sigma) == (0.2, 0.05, 1.0)
    assert (s.channel.kind, s.channel.delay) == ("scattering", 0.5)
    assert s.reference.position == (0.55, 0.60)
    assert s.edge_list() == [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 1)]
    assert scenario.loads("") == s


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_scenarios_load_and_say_what_they_show(path: Path) -> None:
    s = scenario.load(path)
    assert s.name == path.stem
    assert s.description
    assert path.read_text().lstrip().startswith("#"), "each shipped scenario opens with comments"


def test_resolved_scenario_round_trips_through_toml() -> None:
    s = scenario.load(SCENARIOS / "paper-delay.toml").resolved()
    again = scenario.loads(s.to_toml())
    assert again == s


def test_overrides_use_the_same_validation() -> None:
    s = scenario.loads("", overrides=["channel.delay=1.0", "graph.a=2", "channel.kind=delayed"])
    assert (s.channel.delay, s.graph.a, s.channel.kind) == (1.0, 2.0, "delayed")
    s = scenario.loads("", overrides=["reference.position=[1.0, 1.2]"])
    assert s.reference.position == (1.0, 1.2)
    with pytest.raises(ScenarioError, match=r"channel\.delay: must be >= 0"):
        scenario.loads("", overrides=["channel.delay=-1"])
    with pytest.raises(ScenarioError, match="expected key=value"):
        scenario.loads("", overrides=["channel.delay"])
    with pytest.raises(ScenarioError, match="unknown key in channel; allowed: delay"):
        scenario.loads("", overrides=["channel.dealy=1"])


def test_bad_toml_says_where() -> None:
    with pytest.raises(ScenarioError, match=r"not valid TOML.*line 2"):
        scenario.loads("[robots]\ncount = = 3\n")


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read"):
        scenario.load(tmp_path / "nope.toml")


def test_disconnected_graph() -> None:
    p = refused(
        {"graph": {"edges": [[1, 2], [2, 3], [4, 5], [5, 6]]}},
        "graph.edges",
        "connected",
        "{1, 2, 3}",
        "{4, 5, 6}",
    )
    assert p.value == [[1, 2], [2, 3], [4, 5], [5, 6]]


def test_self_loop() -> None:
    refused(
        {"graph": {"edges": [[1, 2], [2, 2], [2, 3], [3, 4], [4, 5], [5, 6]]}},
        "graph.edges[1]",
        "self-loop",
    )


def test_duplicate_edge_either_way_round() -> None:
    refused(
        {"graph": {"edges": [[1, 2], [2, 1], [2, 3], [3, 4], [4, 5], [5, 6]]}},
        "graph.edges[1]",
        "duplicate",
    )


def test_out_of_range_robot_id_in_an_edge() -> None:
    p = refused({"graph": {"edges": [[1, 2], [2, 7]]}}, "graph.edges[1]", "between 1 and")
    assert p.value == [2, 7]
    refused({"graph": {"edges": [[0, 1]]}}, "graph.edges[0]", "between 1 and")


def test_accessible_set() -> None:
    refused({"robots": {"accessible": []}}, "robots.accessible", "at least one")
    refused({"robots": {"accessible": [3, 9]}}, "robots.accessible[1]", "between 1 and 6")
    refused({"robots": {"accessible": [3, 3]}}, "robots.accessible", "once")


@pytest.mark.parametrize("field", ["graph.a", "graph.b", "channel.sigma", "sim.dt"])
@pytest.mark.parametrize("value", [0, -1.5])
def test_non_positive_gains_sigma_and_dt(field: str, value: float) -> None:
    table, key = field.split(".")
    p = refused({table: {key: value}}, field, "> 0")
    assert p.value == value


def test_per_edge_gain_must_be_positive_and_counted() -> None:
    refused({"graph": {"a": [0.2, 0.2, -0.1, 0.2, 0.2, 0.2]}}, "graph.a", "> 0")
    refused({"graph": {"b": [0.1, 0.1]}}, "graph.b", "expected 6 values")


def test_negative_delay() -> None:
    assert refused({"channel": {"delay": -0.5}}, "channel.delay", ">= 0").value == -0.5
    refused({"channel": {"delay": [0.5, -0.1, 0, 0, 0, 0]}}, "channel.delay", ">= 0")
    refused({"channel": {"delay": [0.5]}}, "channel.delay", "expected 6 values")


def test_direct_has_no_delay() -> None:
    refused({"channel": {"kind": "direct", "delay": 0.5}}, "channel.delay", "direct")


def test_offsets_and_initial_counts() -> None:
    refused({"robots": {"offsets": [[0, 0]] * 5}}, "robots.offsets", "expected 6")
    refused({"robots": {"initial": [[1, 1]] * 7}}, "robots.initial", "expected 6")


@pytest.mark.parametrize("value", [float("inf"), float("nan"), float("-inf")])
def test_non_finite_numbers(value: float) -> None:
    refused({"reference": {"position": [value, 0.5]}}, "reference.position", "finite")
    refused({"graph": {"a": value}}, "graph.a")
    refused({"sim": {"duration": value}}, "sim.duration")


def test_non_finite_in_toml_text() -> None:
    with pytest.raises(ScenarioError, match=r"channel\.delay: must be a finite number"):
        scenario.loads("[channel]\ndelay = inf\n")


def test_obstacles_outside_the_field() -> None:
    refused(
        {"obstacles": [{"kind": "box", "min": [3.0, 0.5], "max": [4.0, 1.0]}]},
        "obstacles[0]",
        "inside the field",
    )
    refused(
        {"obstacles": [{"kind": "circle", "center": [0.05, 1.0], "radius": 0.1}]},
        "obstacles[0]",
        "inside the field",
    )
    refused(
        {"obstacles": [{"kind": "segment", "a": [1, 1], "b": [1, 3]}]},
        "obstacles[0]",
        "inside the field",
    )
    refused(
        {"obstacles": [{"kind": "polygon", "points": [[1, 1], [2, 1], [1.5, -1]]}]},
        "obstacles[0]",
        "inside the field",
    )


def test_unknown_obstacle_kind_and_box_order() -> None:
    refused({"obstacles": [{"kind": "star", "center": [1, 1]}]}, "obstacles[0]", "kind")
    refused(
        {"obstacles": [{"kind": "box", "min": [2, 1], "max": [1, 2]}]}, "obstacles[0].max", "exceed"
    )


@pytest.mark.parametrize(
    "ob",
    [
        {"kind": "box", "min": [2.1, 1.6], "max": [2.4, 2.0]},
        {"kind": "circle", "center": [2.95, 1.5], "radius": 0.05},
        {"kind": "segment", "a": [2.0, 1.775], "b": [3.2, 1.775], "thickness": 0.01},
        {"kind": "polygon", "points": [[2.5, 1.3], [2.7, 1.3], [2.6, 1.5]]},
    ],
)
def test_robot_starting_inside_an_obstacle(ob: dict[str, Any]) -> None:
    refused({"obstacles": [ob]}, "robots.initial (robot", "inside obstacles[0]")


def test_robot_starting_outside_the_field() -> None:
    refused({"robots": {"initial": [3.4, 1.6]}}, "robots.initial (robot 1)", "inside the field")


def test_robots_starting_on_top_of_each_other() -> None:
    refused({"robots": {"offsets": [[0, 0]] * 6}}, "robots.offsets", "overlapping")


def test_unknown_keys_name_the_table_and_the_allowed_keys() -> None:
    p = refused({"robots": {"cuont": 6}}, "robots.cuont", "unknown key in robots", "count")
    assert p.value == 6
    refused({"robot": {}}, "robot", "unknown key in the top level")
    refused(
        {"obstacles": [{"kind": "box", "min": [1, 1], "max": [2, 2], "color": "red"}]},
        "obstacles[0].color",
        "unknown key",
    )


def test_every_problem_is_reported_at_once() -> None:
    found = problems({"graph": {"a": -1, "b": 0}, "channel": {"sigma": 0, "kind": "fast"}})
    assert {p.field for p in found} == {"graph.a", "graph.b", "channel.sigma", "channel.kind"}
    kind = next(p for p in found if p.field == "channel.kind")
    assert "'direct', 'delayed' or 'scattering'" in kind.message and kind.value == "fast"


def test_error_text_names_field_value_and_allowed() -> None:
    with pytest.raises(ScenarioError) as info:
        Scenario.parse({"sim": {"dt": -0.01}})
    text = str(info.value)
    assert "sim.dt" in text and "-0.01" in text and "> 0" in text
    assert info.value.problems[0].as_dict() == {
        "field": "sim.dt",
        "value": -0.01,
        "message": "must be > 0.0",
    }


def test_large_networks_get_a_grid_formation() -> None:
    s = Scenario.parse(
        {
            "field": {"width": 30, "height": 30},
            "robots": {"count": 100, "initial": [15, 15], "accessible": [1]},
        }
    )
    offs = s.offset_list()
    assert len(offs) == 100 and len(set(offs)) == 100


def test_unknown_key_in_an_optional_table_lists_the_allowed_keys() -> None:
    refused(
        {"driver": {"kind": "udp", "mode": "mirror", "bogus": 1}},
        "driver.bogus",
        "unknown key in driver",
        "pose_timeout",
    )


# == budgets, bounds and the cross-field checks without a test (issue 8 repro 4, issue 9) =====
#
# Each budget is tested at its boundary: the largest scenario under the limit passes, one
# step over is refused naming the field and the limit, so a loosened limit fails a test.


KINEMATIC: dict[str, Any] = {"sim": {"plant": "kinematic"}}


def _with(data: dict[str, Any], **tables: dict[str, Any]) -> dict[str, Any]:
    out = {k: dict(v) for k, v in data.items()}
    for k, v in tables.items():
        out[k] = {**out.get(k, {}), **v}
    return out


class TestBudgets:
    def test_the_349_tib_request_is_refused_naming_the_fields_and_limits(self) -> None:
        # Issue 8 repro 4: dt = 1e-6 s with T = 1e6 s once tried to allocate 349 TiB.
        found = {
            p.field: p.message for p in problems({"sim": {"dt": 1e-6}, "channel": {"delay": 1e6}})
        }
        assert "MAX_DELAY_SLOTS = 10,000,000" in found["channel.delay"]
        assert "12,000,000,000,000 delay-line slots" in found["channel.delay"]
        assert "MAX_TICKS = 36,000,000" in found["sim.duration"]

    def test_a_studys_scenarios_pass(self) -> None:
        Scenario.parse({})  # the paper: dt 0.01 s, T 0.5 s, 600 s
        Scenario.parse({"sim": {"dt": 0.001, "duration": 3600.0}, "channel": {"delay": 5.0}})

    def test_delay_slots_at_the_limit(self) -> None:
        # 6 robots on a ring: 12 half-edges; dt = 1e-3 s (kinematic: no pymunk dt bound).
        depth = scenario.MAX_DELAY_SLOTS // 12  # ticks of delay that still fit
        at = _with(KINEMATIC, sim={"plant": "kinematic", "dt": 1e-3, "duration": 10.0})
        Scenario.parse(_with(at, channel={"delay": depth * 1e-3}))
        refused(
            _with(at, channel={"delay": (depth + 1) * 1e-3}),
            "channel.delay",
            "MAX_DELAY_SLOTS",
            f"{depth + 1:,} ticks x 12 half-edges",
        )

    def test_the_longest_of_per_edge_delays_counts(self) -> None:
        depth = scenario.MAX_DELAY_SLOTS // 12 + 1
        data = _with(KINEMATIC, sim={"plant": "kinematic", "dt": 1e-3, "duration": 10.0})
        data["channel"] = {"delay": [0.5] * 5 + [depth * 1e-3]}
        refused(data, "channel.delay", "MAX_DELAY_SLOTS")

    def test_a_direct_channel_allocates_no_delay_line(self) -> None:
        Scenario.parse({"channel": {"kind": "direct", "delay": 0.0}, "sim": {"dt": 1e-4}})

    def test_ticks_at_the_limit(self) -> None:
        dt = 0.01
        Scenario.parse({"sim": {"dt": dt, "duration": scenario.MAX_TICKS * dt}})
        refused(
            {"sim": {"dt": dt, "duration": scenario.MAX_TICKS * dt * 1.001}},
            "sim.duration",
            "MAX_TICKS = 36,000,000",
        )

    def test_sample_values_at_the_limit(self) -> None:
        # 100 robots: 408 values a tick; the ticks that fit under MAX_SAMPLE_VALUES.
        cols = 8 + 4 * 100
        ticks = scenario.MAX_SAMPLE_VALUES // cols
        base = {
            "robots": {"count": 100, "radius": 0.01, "accessible": [1]},
            "field": {"width": 50.0, "height": 50.0},
            "reference": {"position": [10.0, 10.0]},
            "sim": {"plant": "kinematic", "dt": 0.01},
        }
        Scenario.parse(_with(base, sim={"duration": ticks * 0.01}))
        refused(
            _with(base, sim={"duration": (ticks + 100) * 0.01}),
            "sim.duration",
            "MAX_SAMPLE_VALUES",
            f"{cols} sample values",
        )

    def test_reaction_delay_ticks_at_the_limit(self) -> None:
        dt = 0.01
        Scenario.parse({"operator": {"reaction_delay": scenario.MAX_REACTION_TICKS * dt}})
        refused(
            {"operator": {"reaction_delay": (scenario.MAX_REACTION_TICKS + 1) * dt}},
            "operator.reaction_delay",
            "MAX_REACTION_TICKS",
        )

    def test_limits_apply_to_overrides_too(self) -> None:
        with pytest.raises(ScenarioError) as info:
            scenario.loads("", overrides=["sim.dt=1e-6", "channel.delay=1e6"])
        assert "MAX_DELAY_SLOTS" in str(info.value)


class TestBounds:
    @pytest.mark.parametrize(
        ("field", "value", "limit"),
        [
            ("operator.vmax", 1e308, "MAX_SPEED"),
            ("operator.noise", 101.0, "MAX_SPEED"),
            ("robots.max_speed", 1e9, "MAX_SPEED"),
            ("operator.gain", 1e308, "MAX_GAIN"),
            ("display.drag_gain", 1e5, "MAX_GAIN"),
            ("graph.a", 1e5, "MAX_GAIN"),
            ("graph.b", 1e5, "MAX_GAIN"),
            ("channel.sigma", 1e300, "MAX_GAIN"),
            ("field.width", 1e6, "MAX_LENGTH"),
            ("robots.radius", 1e6, "MAX_LENGTH"),
            ("reference.tolerance", 1e6, "MAX_LENGTH"),
            ("operator.reach", 1e6, "MAX_LENGTH"),
            ("sim.seed", 2**53, "MAX_SEED"),
        ],
    )
    def test_a_value_over_its_bound_names_the_limit(
        self, field: str, value: float, limit: str
    ) -> None:
        table, key = field.split(".")
        refused({table: {key: value}}, field, f"(the limit {limit})")

    def test_coordinates_are_bounded(self) -> None:
        refused({"reference": {"position": [1e300, 0.5]}}, "reference.position", "MAX_LENGTH")
        refused({"robots": {"initial": [-1e300, 0.5]}}, "robots.initial", "MAX_LENGTH")

    def test_each_bound_is_inclusive(self) -> None:
        Scenario.parse({"operator": {"vmax": scenario.MAX_SPEED}, "sim": {"plant": "kinematic"}})
        Scenario.parse({"operator": {"gain": scenario.MAX_GAIN}})
        Scenario.parse({"sim": {"seed": scenario.MAX_SEED}})


class TestCrossFieldChecks:
    """The cross-field checks of ``scenario.check`` that had no test of their own."""

    @pytest.mark.parametrize("q_r", [[-0.01, 1.0], [3.51, 1.0], [1.0, -0.01], [1.0, 2.51]])
    def test_q_r_outside_the_field_is_refused(self, q_r: list[float]) -> None:
        refused({"reference": {"position": q_r}}, "reference.position", "inside the field")

    @pytest.mark.parametrize("q_r", [[0.0, 0.0], [3.5, 2.5]])
    def test_q_r_on_the_field_edge_is_accepted(self, q_r: list[float]) -> None:
        Scenario.parse({"reference": {"position": q_r}})

    def test_pymunk_step_bound_at_its_boundary(self) -> None:
        # Default radius 0.06 m, speed max(1 m/s, vmax): dt x speed may reach the radius.
        Scenario.parse({"sim": {"dt": 0.06}})
        p = refused({"sim": {"dt": 0.0601}}, "sim.dt", "below robots.radius = 0.06")
        assert p.value == 0.0601
        # The kinematic plant cannot tunnel: no bound.
        Scenario.parse({"sim": {"dt": 0.5, "plant": "kinematic"}})

    def test_pymunk_step_bound_uses_the_robots_speed_cap(self) -> None:
        # robots.max_speed = 4 m/s: 0.06 / 4 = 0.015 s is the longest step.
        Scenario.parse({"robots": {"max_speed": 4.0}, "sim": {"dt": 0.015}})
        refused({"robots": {"max_speed": 4.0}, "sim": {"dt": 0.0151}}, "sim.dt", "4.0 m/s")

    def test_pymunk_step_bound_uses_a_fast_operator(self) -> None:
        Scenario.parse({"operator": {"vmax": 3.0}, "sim": {"dt": 0.02}})
        refused({"operator": {"vmax": 3.0}, "sim": {"dt": 0.0201}}, "sim.dt", "3.0 m/s")

    def test_replay_needs_a_file(self) -> None:
        refused({"operator": {"model": "replay"}}, "operator.file", "needs operator.file")

    def test_waypoint_times_one_per_point_and_in_order(self) -> None:
        pts = [[1.0, 1.0], [2.0, 1.0]]
        refused({"operator": {"points": pts, "times": [1.0]}}, "operator.times", "expected 2")
        refused(
            {"operator": {"points": pts, "times": [2.0, 1.0]}}, "operator.times", "not decrease"
        )
        Scenario.parse({"operator": {"points": pts, "times": [1.0, 1.0]}})

    def test_velocity_script_alone_and_in_time_order(self) -> None:
        rows = [[0.0, 0.1, 0.0], [1.0, 0.0, 0.1]]
        refused(
            {"operator": {"points": [[1.0, 1.0]], "velocities": rows}},
            "operator.velocities",
            "not both",
        )
        refused({"operator": {"velocities": rows[::-1]}}, "operator.velocities", "in time order")
        Scenario.parse({"operator": {"velocities": rows}})

    def test_per_edge_delay_count(self) -> None:
        refused({"channel": {"delay": [0.5, 0.5]}}, "channel.delay", "expected 6 values")


class TestNesting:
    def test_a_deeply_nested_toml_file_is_a_scenario_error(self) -> None:
        with pytest.raises(ScenarioError) as info:
            scenario.loads("x = " + "[" * 20_000 + "]" * 20_000)
        assert info.value.problems[0].field == "toml" and "deeply" in str(info.value)


class TestDriverCrossFieldChecks:
    """The [driver] checks of ``scenario._check_driver`` that had no test of their own."""

    def test_each_wheel_at_its_own_angle(self) -> None:
        refused(
            {"driver": {"kind": "omni-serial", "wheel_angles": [90.0, 210.0, 450.0]}},
            "driver.wheel_angles",
            "each wheel at its own angle",
        )

    def test_omni_serial_carries_at_most_255_robot_ids(self) -> None:
        data = {
            "robots": {"count": 256, "radius": 0.01, "accessible": [1]},
            "field": {"width": 20.0, "height": 20.0},
            "reference": {"position": [1.0, 1.0]},
            "sim": {"plant": "kinematic"},
        }
        Scenario.parse(data)
        refused({**data, "driver": {"kind": "omni-serial"}}, "robots.count", "1..255")
        Scenario.parse(
            {**data, "robots": {**data["robots"], "count": 255}, "driver": {"kind": "omni-serial"}}
        )

    def test_body_frame_commands_need_poses_even_in_mirror_mode(self) -> None:
        refused(
            {"driver": {"kind": "rosbridge", "pose_topic": None}},
            "driver.pose_topic",
            "cmd_frame 'body'",
        )
        Scenario.parse({"driver": {"kind": "rosbridge", "pose_topic": None, "cmd_frame": "world"}})

    def test_a_deeply_nested_document_is_a_scenario_error_and_echoed_shallow(self) -> None:
        deep: Any = 1
        for _ in range(5000):
            deep = {"x": deep}
        p = refused({"sim": deep}, "sim.x", "unknown key")
        assert str(p).count("{") <= scenario.ECHO_DEPTH + 1
        with pytest.raises(ScenarioError) as info:
            scenario.apply_overrides({"sim": deep}, {"sim.dt": 0.01})
        assert "deeply" in str(info.value)


class TestOverlapAtScale:
    def test_overlapping_bodies_are_found_in_a_large_network_too(self) -> None:
        # Once skipped above 2000 robots (the pairwise check was O(n^2)); now a k-d tree.
        n = 2500
        offsets = [[0.003 * (i % 50) - 0.075, 0.003 * (i // 50) - 0.075] for i in range(n)]
        data = {
            "robots": {"count": n, "radius": 0.001, "accessible": [1], "initial": [5.0, 5.0]},
            "field": {"width": 10.0, "height": 10.0},
            "reference": {"position": [1.0, 1.0]},
            "sim": {"plant": "kinematic", "duration": 10.0},
        }
        Scenario.parse({**data, "robots": {**data["robots"], "offsets": offsets}})
        offsets[2400] = [offsets[7][0] + 0.0015, offsets[7][1]]  # 1.5 mm from robot 8
        p = refused(
            {**data, "robots": {**data["robots"], "offsets": offsets}},
            "robots.offsets",
            "robots 8 and 2401 would start overlapping",
        )
        assert p.value == [8, 2401]


class TestTopicTemplates:
    """A topic template is formatted once per robot: it cannot be made to fill the memory."""

    @pytest.mark.parametrize(
        ("template", "words"),
        [
            ("/r{i:>1000000000}/cmd_vel", "MAX_TOPIC_WIDTH = 32"),
            ("/r{i:{i}}/cmd_vel", "no field inside"),
            ("/r{i}" + "x" * 300, "at most 200 characters"),
        ],
    )
    def test_a_template_that_would_grow_without_bound_is_refused(
        self, template: str, words: str
    ) -> None:
        refused({"driver": {"kind": "rosbridge", "cmd_topic": template}}, "driver.cmd_topic", words)

    def test_a_padded_id_is_a_template(self) -> None:
        Scenario.parse({"driver": {"kind": "rosbridge", "cmd_topic": "/robot{i:02d}/cmd_vel"}})
        Scenario.parse({"driver": {"kind": "rosbridge", "cmd_topic": "/r{i:>32}"}})
