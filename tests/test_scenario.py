"""Scenario files: defaults, loading, overrides, and every refusal naming its field."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar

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


# -- every cross-field check of scenario.check, at its boundary --------------------------------


def merged(base: dict[str, Any], patch: dict[str, Any]) -> dict[str, Any]:
    """base with patch's tables merged in (one level deep)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for key, value in patch.items():
        if isinstance(value, dict):
            out.setdefault(key, {}).update(value)
        else:
            out[key] = value
    return out


class TestCrossFieldChecksAtTheirBoundaries:
    """Each check of ``scenario.check``: the value just inside its bound passes and the value
    just outside is refused at the field named, so a loosened or removed check fails here.
    A three-robot line on a 3.5 x 2.5 field, bodies of radius 0.1, kinematic plant."""

    BASE: ClassVar[dict[str, Any]] = {
        "robots": {
            "count": 3,
            "radius": 0.1,
            "initial": [[1.0, 1.0], [2.0, 1.0], [1.0, 2.0]],
            "offsets": [[0.0, 0.0]] * 3,
            "accessible": [1],
        },
        "graph": {"edges": [[1, 2], [2, 3]]},
        "channel": {"kind": "scattering", "delay": 0.1},
        "sim": {"plant": "kinematic"},
    }

    def ok(self, patch: dict[str, Any]) -> Scenario:
        return Scenario.parse(merged(self.BASE, patch))

    def bad(self, patch: dict[str, Any], field: str, *words: str) -> scenario.Problem:
        return refused(merged(self.BASE, patch), field, *words)

    def robot(self, i: int, x: float, y: float) -> dict[str, Any]:
        initial = [list(p) for p in self.BASE["robots"]["initial"]]
        initial[i - 1] = [x, y]
        return {"robots": {"initial": initial}}

    def test_edge_ids_between_1_and_count(self) -> None:
        self.ok({"graph": {"edges": [[1, 2], [2, 3]]}})
        self.bad({"graph": {"edges": [[1, 2], [2, 4]]}}, "graph.edges[1]", "robots.count = 3")
        self.bad({"graph": {"edges": [[0, 2], [2, 3]]}}, "graph.edges[0]", "between 1 and")

    def test_self_loop(self) -> None:
        self.bad({"graph": {"edges": [[1, 2], [2, 3], [3, 3]]}}, "graph.edges[2]", "self-loop")

    def test_duplicate_edge(self) -> None:
        self.ok({"graph": {"edges": [[1, 2], [2, 3], [3, 1]]}})
        self.bad({"graph": {"edges": [[1, 2], [2, 3], [3, 2]]}}, "graph.edges[2]", "duplicate")

    def test_connected(self) -> None:
        self.bad({"graph": {"edges": [[1, 2]]}}, "graph.edges", "connected", "{3}")
        self.ok(
            {
                "robots": {"count": 1, "initial": [1.0, 1.0], "offsets": [[0, 0]]},
                "graph": {"edges": []},
            }
        )

    @pytest.mark.parametrize("gain", ["a", "b"])
    def test_one_gain_per_edge(self, gain: str) -> None:
        self.ok({"graph": {gain: [0.5, 0.7]}})
        self.bad({"graph": {gain: [0.5, 0.7, 0.9]}}, f"graph.{gain}", "expected 2 values")
        self.bad({"graph": {gain: [0.5]}}, f"graph.{gain}", "expected 2 values")

    def test_one_delay_per_edge(self) -> None:
        assert self.ok({"channel": {"delay": [0.1, 0.2]}}).per_edge(0.0) == [0.0, 0.0]
        self.bad({"channel": {"delay": [0.1, 0.2, 0.3]}}, "channel.delay", "expected 2 values")
        self.bad({"channel": {"delay": [0.1]}}, "channel.delay", "expected 2 values")

    def test_direct_has_no_delay(self) -> None:
        self.ok({"channel": {"kind": "direct", "delay": [0.0, 0.0]}})
        self.bad({"channel": {"kind": "direct", "delay": [0.0, 1e-9]}}, "channel.delay", "direct")

    def test_accessible(self) -> None:
        self.ok({"robots": {"accessible": [1, 3]}})
        self.bad({"robots": {"accessible": []}}, "robots.accessible", "at least one")
        self.bad({"robots": {"accessible": [1, 4]}}, "robots.accessible[1]", "between 1 and 3")
        self.bad({"robots": {"accessible": [0]}}, "robots.accessible[0]", "between 1 and 3")
        self.bad({"robots": {"accessible": [2, 2]}}, "robots.accessible", "once")

    def test_one_initial_point_or_one_per_robot(self) -> None:
        self.ok({"robots": {"initial": [1.0, 1.0], "offsets": [[0, 0], [0.5, 0], [1.0, 0]]}})
        self.bad({"robots": {"initial": [[1, 1], [2, 1]]}}, "robots.initial", "expected 3")
        self.bad({"robots": {"initial": [[1, 1], [2, 1], [1, 2], [2, 2]]}}, "robots.initial")

    def test_one_offset_per_robot(self) -> None:
        self.bad({"robots": {"offsets": [[0, 0]] * 2}}, "robots.offsets", "expected 3")
        self.bad({"robots": {"offsets": [[0, 0]] * 4}}, "robots.offsets", "expected 3")

    @pytest.mark.parametrize(
        ("lo", "hi"),
        [
            ([3.0, 2.0], [3.5, 2.5]),  # touching the top right corner: inside
            ([0.0, 0.0], [0.5, 0.5]),  # touching the bottom left corner: inside
        ],
    )
    def test_obstacle_inside_the_field(self, lo: list[float], hi: list[float]) -> None:
        self.ok({"obstacles": [{"kind": "box", "min": lo, "max": hi}]})
        for axis in (0, 1):
            for corner, step in ((lo, -1e-9), (hi, 1e-9)):
                if corner[axis] in (0.0, 3.5, 2.5):
                    moved = [list(lo), list(hi)]
                    moved[0 if corner is lo else 1][axis] += step
                    self.bad(
                        {"obstacles": [{"kind": "box", "min": moved[0], "max": moved[1]}]},
                        "obstacles[0]",
                        "inside the field",
                    )

    def test_box_max_exceeds_min_on_both_axes(self) -> None:
        self.ok({"obstacles": [{"kind": "box", "min": [3.0, 2.0], "max": [3.01, 2.01]}]})
        for hi in ([3.0, 2.1], [3.1, 2.0]):
            self.bad(
                {"obstacles": [{"kind": "box", "min": [3.0, 2.0], "max": hi}]},
                "obstacles[0].max",
                "exceed",
            )

    @pytest.mark.parametrize(
        ("inside", "outside"),
        [
            ([0.0, 1.0], [-1e-9, 1.0]),
            ([3.5, 1.0], [3.5 + 1e-9, 1.0]),
            ([1.0, 0.0], [1.0, -1e-9]),
            ([1.0, 2.5], [1.0, 2.5 + 1e-9]),
        ],
    )
    def test_q_r_inside_the_field(self, inside: list[float], outside: list[float]) -> None:
        self.ok({"reference": {"position": inside}})
        self.bad({"reference": {"position": outside}}, "reference.position", "q_r", "inside")

    @pytest.mark.parametrize(
        ("inside", "outside"),
        [
            ([0.1, 1.0], [0.1 - 1e-9, 1.0]),
            ([3.4, 1.0], [3.4 + 1e-9, 1.0]),
            ([1.5, 0.1], [1.5, 0.1 - 1e-9]),
            ([1.5, 2.4], [1.5, 2.4 + 1e-9]),
        ],
    )
    def test_bodies_start_inside_the_field(self, inside: list[float], outside: list[float]) -> None:
        self.ok(self.robot(2, *inside))
        self.bad(self.robot(2, *outside), "robots.initial (robot 2)", "inside the field")

    def test_the_body_is_q_plus_d(self) -> None:
        """q_i(0) is inside, but the body at q_i(0) + d_i is not."""
        self.ok({"robots": {"offsets": [[-0.875, 0.0], [0, 0], [0, 0]]}})  # body at x = 0.125
        self.bad(
            {"robots": {"offsets": [[-0.90625, 0.0], [0, 0], [0, 0]]}},  # x = 0.09375
            "robots.initial (robot 1)",
            "inside the field",
        )

    def test_bodies_start_clear_of_obstacles(self) -> None:
        # robot 1's body reaches x = 1.1; a box from x = 1.1 only touches it
        self.ok({"obstacles": [{"kind": "box", "min": [1.1, 0.5], "max": [1.5, 1.5]}]})
        self.bad(
            {"obstacles": [{"kind": "box", "min": [1.1 - 1e-6, 0.5], "max": [1.5, 1.5]}]},
            "robots.initial (robot 1)",
            "inside obstacles[0]",
        )

    def test_bodies_start_apart(self) -> None:
        """Two bodies exactly 2 radii apart touch and pass; a hair closer they overlap."""
        self.ok(self.robot(3, 1.2, 1.0) | {"graph": {"edges": [[1, 2], [2, 3]]}})
        p = self.bad(self.robot(3, 1.2 - 1e-6, 1.0), "robots.offsets", "overlapping")
        assert p.value == [1, 3]

    def test_replay_needs_a_file(self) -> None:
        self.bad({"operator": {"model": "replay"}}, "operator.file", "replay")

    def test_waypoint_times(self) -> None:
        points = [[1.0, 1.0], [2.0, 2.0]]
        self.ok({"operator": {"model": "waypoints", "points": points, "times": [1.0, 1.0]}})
        self.bad(
            {"operator": {"model": "waypoints", "points": points, "times": [1.0]}},
            "operator.times",
            "expected 2 values",
        )
        self.bad(
            {"operator": {"model": "waypoints", "points": points, "times": [1.0, 0.999]}},
            "operator.times",
            "not decrease",
        )

    def test_velocity_script(self) -> None:
        rows = [[0.0, 0.1, 0.0], [0.0, 0.0, 0.1]]
        self.ok({"operator": {"model": "waypoints", "velocities": rows}})
        self.bad(
            {"operator": {"model": "waypoints", "velocities": rows, "points": [[1.0, 1.0]]}},
            "operator.velocities",
            "not both",
        )
        self.bad(
            {"operator": {"model": "waypoints", "velocities": [[1.0, 0, 0], [0.5, 0, 0]]}},
            "operator.velocities",
            "time order",
        )

    @pytest.mark.parametrize(
        ("speeds", "top"),
        [
            ({"robots": {"max_speed": 2.0}}, 2.0),  # the robots' own cap
            ({"operator": {"vmax": 0.5}}, 1.0),  # at least 1 m/s without one
            ({"operator": {"vmax": 4.0}}, 4.0),  # else the operator's limit
        ],
    )
    def test_pymunk_tick_moves_a_robot_less_than_its_radius(
        self, speeds: dict[str, Any], top: float
    ) -> None:
        dt = 0.1 / top  # dt x speed = radius: the bound itself passes
        pymunk = {"sim": {"plant": "pymunk", "dt": dt}}
        self.ok(merged(speeds, pymunk))
        p = self.bad(merged(speeds, {"sim": {"plant": "pymunk", "dt": dt * 1.001}}), "sim.dt")
        assert f"({top} m/s)" in p.message and "robots.radius = 0.1" in p.message
        self.ok(merged(speeds, {"sim": {"plant": "kinematic", "dt": dt * 1.001}}))


B = TestCrossFieldChecksAtTheirBoundaries
_t = B()
FIELD = "[0, 3.5] x [0, 2.5]"
#: (patch of B.BASE, field, the value that arrived, the whole message): what each
#: cross-field refusal says, word for word.
REFUSALS: list[tuple[dict[str, Any], str, Any, str]] = [
    (
        {"graph": {"edges": [[1, 2], [2, 4]]}},
        "graph.edges[1]",
        [2, 4],
        "robot ids must be between 1 and robots.count = 3",
    ),
    (
        {"graph": {"edges": [[1, 2], [2, 3], [3, 3]]}},
        "graph.edges[2]",
        [3, 3],
        "self-loops are not allowed: an edge joins two robots",
    ),
    (
        {"graph": {"edges": [[1, 2], [2, 3], [3, 2]]}},
        "graph.edges[2]",
        [3, 2],
        "duplicate edge: each pair is listed once",
    ),
    (
        {"graph": {"edges": [[1, 2]]}},
        "graph.edges",
        [[1, 2]],
        "the graph must be connected; separate groups of robots: {1, 2}; {3}",
    ),
    (
        {
            "robots": {"count": 2, "initial": [[1, 1], [2, 1]], "offsets": [[0, 0]] * 2},
            "graph": {"edges": []},
        },
        "graph.edges",
        [],
        "the graph must be connected; separate groups of robots: {1}; {2}",
    ),
    (
        {"graph": {"a": [0.5, 0.7, 0.9]}},
        "graph.a",
        [0.5, 0.7, 0.9],
        "one gain per edge: expected 2 values, or a single number",
    ),
    (
        {"channel": {"delay": [0.1, 0.2, 0.3]}},
        "channel.delay",
        [0.1, 0.2, 0.3],
        "one delay per edge: expected 2 values, or a single number",
    ),
    (
        {"channel": {"kind": "direct", "delay": [0.0, 1e-9]}},
        "channel.delay",
        [0.0, 1e-9],
        "kind 'direct' has no delay: set channel.delay = 0, or kind 'scattering' or 'delayed'",
    ),
    (
        {"robots": {"accessible": []}},
        "robots.accessible",
        [],
        "at least one robot must be accessible",
    ),
    (
        {"robots": {"accessible": [1, 4]}},
        "robots.accessible[1]",
        4,
        "robot ids must be between 1 and 3",
    ),
    ({"robots": {"accessible": [2, 2]}}, "robots.accessible", [2, 2], "each robot is listed once"),
    (
        {"robots": {"initial": [[1, 1], [2, 1]]}},
        "robots.initial",
        [(1.0, 1.0), (2.0, 1.0)],
        "one point for all robots, or one per robot: expected 3 points",
    ),
    (
        {"robots": {"offsets": [[0, 0]] * 2}},
        "robots.offsets",
        [(0.0, 0.0), (0.0, 0.0)],
        "one offset per robot: expected 3 points",
    ),
    (
        {"obstacles": [{"kind": "box", "min": [3.0, 2.0], "max": [3.6, 2.5]}]},
        "obstacles[0]",
        {"kind": "box", "min": [3.0, 2.0], "max": [3.6, 2.5]},
        f"obstacles must lie inside the field {FIELD}",
    ),
    (
        {"obstacles": [{"kind": "box", "min": [3.0, 2.0], "max": [3.1, 2.0]}]},
        "obstacles[0].max",
        [3.1, 2.0],
        "max must exceed min on both axes",
    ),
    (
        {"reference": {"position": [3.6, 1.0]}},
        "reference.position",
        [3.6, 1.0],
        f"q_r must lie inside the field {FIELD}",
    ),
    (
        _t.robot(2, 3.45, 1.0),
        "robots.initial (robot 2)",
        [3.45, 1.0],
        f"robot 2's body (q_i(0) + d_i, radius 0.1) must start inside the field {FIELD}",
    ),
    (
        {"robots": {"offsets": [[0.0, -0.9375], [0, 0], [0, 0]]}},
        "robots.initial (robot 1)",
        [1.0, 0.0625],
        f"robot 1's body (q_i(0) + d_i, radius 0.1) must start inside the field {FIELD}",
    ),
    (
        {"obstacles": [{"kind": "box", "min": [1.05, 0.5], "max": [1.5, 1.5]}]},
        "robots.initial (robot 1)",
        [1.0, 1.0],
        "robot 1 would start inside obstacles[0] (box); move the robot or the obstacle",
    ),
    (
        _t.robot(3, 1.1, 1.0),
        "robots.offsets",
        [1, 3],
        "robots 1 and 3 would start overlapping (bodies closer than 2 x radius = 0.2)",
    ),
    (
        _t.robot(2, 1.0, 1.125),
        "robots.offsets",
        [1, 2],
        "robots 1 and 2 would start overlapping (bodies closer than 2 x radius = 0.2)",
    ),
    (
        {"operator": {"model": "replay"}},
        "operator.file",
        None,
        "model 'replay' needs operator.file (a samples.csv)",
    ),
    (
        {"operator": {"model": "waypoints", "points": [[1, 1], [2, 2]], "times": [1.0]}},
        "operator.times",
        [1.0],
        "one time per point: expected 2 values",
    ),
    (
        {"operator": {"model": "waypoints", "points": [[1, 1], [2, 2]], "times": [1.0, 0.5]}},
        "operator.times",
        [1.0, 0.5],
        "times must not decrease",
    ),
    (
        {"operator": {"model": "waypoints", "velocities": [[0, 0.1, 0]], "points": [[1, 1]]}},
        "operator.velocities",
        [[0.0, 0.1, 0.0]],
        "give either points (targets) or velocities (a script), not both",
    ),
    (
        {"operator": {"model": "waypoints", "velocities": [[1.0, 0, 0], [0.5, 0, 0]]}},
        "operator.velocities",
        [[1.0, 0.0, 0.0], [0.5, 0.0, 0.0]],
        "rows [t, vx, vy] must be in time order",
    ),
    (
        {"sim": {"plant": "pymunk", "dt": 0.2}},
        "sim.dt",
        0.2,
        "with the pymunk plant a tick must move a robot less than its radius: dt x speed "
        "(1.0 m/s) must stay below robots.radius = 0.1",
    ),
]


@pytest.mark.parametrize(("patch", "field", "value", "message"), REFUSALS)
def test_each_cross_field_refusal_says_what_arrived_and_what_is_allowed(
    patch: dict[str, Any], field: str, value: Any, message: str
) -> None:
    found = problems(merged(B.BASE, patch))
    assert [(p.field, p.value, p.message) for p in found] == [(field, value, message)]


class TestFieldErrorsWordForWord:
    """What the model's own checks say, as the 422 body and the CLI show it: the field (table
    path, list indices, no pydantic union member names), the value that arrived, the rule."""

    @pytest.mark.parametrize(
        ("data", "field", "value", "message"),
        [
            (
                {"robot": {}},
                "robot",
                {},
                "unknown key in the top level; allowed: channel, description, display, driver, "
                "field, graph, name, obstacles, operator, reference, robots, sim",
            ),
            (
                {"robots": {"cont": 3}},
                "robots.cont",
                3,
                "unknown key in robots; allowed: accessible, count, initial, max_speed, offsets, "
                "radius",
            ),
            (
                {"obstacles": [{"kind": "box", "min": [1, 1], "max": [2, 2], "colour": "red"}]},
                "obstacles[0].colour",
                "red",
                "unknown key in obstacles[0]",
            ),
            (
                {"graph": {"a": math.inf}},
                "graph.a",
                "inf",
                "must be a finite number (no inf or nan)",
            ),
            ({"sim": {"dt": 0}}, "sim.dt", 0, "must be > 0.0"),
            ({"sim": {"dt": 2.0}}, "sim.dt", 2.0, "must be <= 1.0"),
            ({"channel": {"delay": -1}}, "channel.delay", -1, "must be >= 0.0"),
            (
                {"channel": {"kind": "wireless"}},
                "channel.kind",
                "wireless",
                "must be one of 'direct', 'delayed' or 'scattering'",
            ),
            (
                {"obstacles": [{"kind": "star"}]},
                "obstacles[0]",
                {"kind": "star"},
                "obstacle kind must be one of 'box', 'circle', 'segment', 'polygon'",
            ),
        ],
    )
    def test_model_errors(self, data: dict[str, Any], field: str, value: Any, message: str) -> None:
        found = problems(data)
        assert [(p.field, p.as_dict()["value"], p.message) for p in found] == [
            (field, value, message)
        ]

    def test_positions_in_nested_lists_and_union_members_are_dropped(self) -> None:
        found = problems({"graph": {"edges": [[1, 2], [2, "x"]]}})
        assert [(p.field, p.value) for p in found] == [("graph.edges[1][1]", "x")]
        found = problems({"channel": {"delay": [0.1, -1, 0, 0, 0, 0]}})
        assert [(p.field, p.value) for p in found][-1] == ("channel.delay[1]", -1)
        assert found[-1].message == "must be >= 0.0"

    def test_driver_keys_are_listed(self) -> None:
        (p,) = problems({"driver": {"kind": "udp", "hots": "x"}})
        assert p.field == "driver.hots" and p.value == "x"
        assert p.message.startswith("unknown key in driver; allowed: base_radius, baud, ")

    def test_overrides_say_what_is_wrong(self) -> None:
        with pytest.raises(ScenarioError) as info:
            scenario.loads("[graph]\na = 0.2\n", overrides=["graph.a.x=1"])
        assert info.value.source == "scenario"
        assert [(p.field, p.value, p.message) for p in info.value.problems] == [
            ("graph.a.x", 1, "'a' is not a table, cannot set 'graph.a.x'")
        ]
        for bad in ("name", "=1", " = 2"):
            with pytest.raises(ScenarioError) as info:
                scenario.parse_override(bad)
            (p,) = info.value.problems
            assert (info.value.source, p.field, p.value) == ("--set", "--set", bad)
            assert p.message == "expected key=value, e.g. channel.delay=1.0"

    def test_a_file_that_cannot_be_read_is_named(self, tmp_path: Path) -> None:
        path = tmp_path / "none.toml"
        with pytest.raises(ScenarioError) as info:
            scenario.load(path)
        (p,) = info.value.problems
        assert (info.value.source, p.field, p.value) == (str(path), "file", str(path))
        assert p.message.startswith("cannot read: ") and "No such file" in p.message
        path.write_text("[sim]\ndt = 0.5\n")
        assert scenario.load(path, ["sim.plant=kinematic"]).sim.dt == 0.5


#: (driver table, field, the value that arrived, the whole message) on the default six robots
DRIVER_REFUSALS: list[tuple[dict[str, Any], str, Any, str]] = [
    (
        {"kind": "udp", "baud": 9600},
        "driver.baud",
        9600,
        "not used by kind 'udp' (only by omni-serial); kind 'udp' takes: command_timeout, host, "
        "kind, listen_host, listen_port, max_accel, max_speed, mode, pose_timeout, send_port",
    ),
    (
        {"kind": "rosbridge", "url": "http://x:9090"},
        "driver.url",
        "http://x:9090",
        "a websocket URL: ws://host:port or wss://...",
    ),
    (
        {"kind": "rosbridge", "cmd_topic": "/r{j}/cmd"},
        "driver.cmd_topic",
        "/r{j}/cmd",
        "a topic template whose only placeholder is {i}, the 1-based robot id, e.g. "
        "'/robot{i}/cmd_vel' (KeyError('j'))",
    ),
    (
        {"kind": "rosbridge", "pose_topic": "/pose"},
        "driver.pose_topic",
        "/pose",
        "the 6 robots need one topic each: put {i} (the 1-based robot id) in the template, "
        "e.g. '/robot{i}/cmd_vel'",
    ),
    (
        {"kind": "rosbridge", "mode": "closed", "pose_topic": None},
        "driver.pose_topic",
        None,
        "mode 'closed' needs a pose topic per robot",
    ),
    (
        {"kind": "rosbridge", "listen_port": 5000},
        "driver.listen_port",
        5000,
        "not used by kind 'rosbridge' (only by udp, omni-serial); kind 'rosbridge' takes: "
        "cmd_frame, cmd_topic, command_timeout, kind, max_accel, max_speed, mode, pose_timeout, "
        "pose_topic, url",
    ),
    (
        {"kind": "rosbridge", "mode": "closed", "cmd_frame": "world", "pose_topic": None},
        "driver.pose_topic",
        None,
        "mode 'closed' needs a pose topic per robot",
    ),
    (
        {"kind": "rosbridge", "cmd_frame": "body", "pose_topic": None},
        "driver.pose_topic",
        None,
        "cmd_frame 'body' (needs headings) needs a pose topic per robot",
    ),
    (
        {"kind": "omni-serial", "wheel_angles": [0, 90]},
        "driver.wheel_angles",
        [0.0, 90.0],
        "3 or 4 wheel angles (degrees from the body x axis)",
    ),
    (
        {"kind": "omni-serial", "wheel_angles": [0, 72, 144, 216, 288]},
        "driver.wheel_angles",
        [0.0, 72.0, 144.0, 216.0, 288.0],
        "3 or 4 wheel angles (degrees from the body x axis)",
    ),
    (
        {"kind": "omni-serial", "wheel_angles": [0, 120, 360]},
        "driver.wheel_angles",
        [0.0, 120.0, 360.0],
        "each wheel at its own angle",
    ),
    (
        {"kind": "omni-serial", "mode": "closed", "pose_source": "none"},
        "driver.pose_source",
        "none",
        "mode 'closed' needs poses: 'serial' or 'udp'",
    ),
]


@pytest.mark.parametrize(("driver", "field", "value", "message"), DRIVER_REFUSALS)
def test_each_driver_refusal_says_what_arrived_and_what_is_allowed(
    driver: dict[str, Any], field: str, value: Any, message: str
) -> None:
    found = problems({"driver": driver})
    assert [(p.field, p.value, p.message) for p in found] == [(field, value, message)]


@pytest.mark.parametrize(
    "driver",
    [
        {"kind": "rosbridge", "url": "wss://lab:9090", "mode": "closed", "cmd_frame": "body"},
        {"kind": "rosbridge", "url": "ws://lab:9090", "pose_topic": None, "cmd_frame": "world"},
        {"kind": "omni-serial", "wheel_angles": [0, 90, 180, 270], "mode": "closed"},
        {"kind": "omni-serial", "wheel_angles": [30, 150, 270]},
        {"kind": "udp", "mode": "closed"},
    ],
)
def test_driver_tables_that_pass(driver: dict[str, Any]) -> None:
    s = Scenario.parse({"driver": driver})
    assert s.driver is not None and s.driver.kind == driver["kind"]


def test_omni_serial_carries_at_most_255_robots() -> None:
    def table(n: int) -> dict[str, Any]:
        return {
            "field": {"width": 40.0, "height": 40.0},
            "robots": {"count": n, "radius": 0.05, "initial": [20.0, 20.0], "accessible": [1]},
            "driver": {"kind": "omni-serial"},
            "sim": {"plant": "kinematic"},
        }

    Scenario.parse(table(255))
    found = problems(table(256))
    assert [(p.field, p.value, p.message) for p in found] == [
        ("robots.count", 256, "omni-serial frames carry robot ids 1..255")
    ]


class TestGeometryAndDefaults:
    """Obstacle geometry at the touching distance (one robot of radius 0.125 at (1, 1):
    exactly representable numbers, so touching is exact), obstacles poking out of each wall,
    and the defaults a scenario spells out when resolved."""

    @staticmethod
    def one(obstacle: dict[str, Any]) -> dict[str, Any]:
        return {
            "robots": {"count": 1, "radius": 0.125, "initial": [1.0, 1.0], "offsets": [[0, 0]]},
            "robots_accessible": None,
            "obstacles": [obstacle],
            "sim": {"plant": "kinematic"},
        }

    def hits(self, obstacle: dict[str, Any]) -> bool:
        data = self.one(obstacle)
        data.pop("robots_accessible")
        data["robots"]["accessible"] = [1]
        try:
            Scenario.parse(data)
        except ScenarioError as exc:
            fields = {p.field for p in exc.problems}
            assert fields == {"robots.initial (robot 1)"}, exc
            return True
        return False

    @pytest.mark.parametrize(
        ("touching", "overlapping"),
        [
            (
                {"kind": "box", "min": [1.125, 0.5], "max": [1.5, 1.5]},
                {"kind": "box", "min": [1.124, 0.5], "max": [1.5, 1.5]},
            ),
            (
                {"kind": "box", "min": [0.5, 1.125], "max": [1.5, 1.5]},
                {"kind": "box", "min": [0.5, 1.124], "max": [1.5, 1.5]},
            ),
            (
                {"kind": "circle", "center": [1.25, 1.0], "radius": 0.125},
                {"kind": "circle", "center": [1.2499, 1.0], "radius": 0.125},
            ),
            (
                {
                    "kind": "circle",
                    "center": [1.078, 1.104],
                    "radius": 0.0001,
                },  # 0.13 away, diagonal
                {"kind": "circle", "center": [1.072, 1.096], "radius": 0.0001},  # 0.12 away
            ),
            (
                {"kind": "segment", "a": [1.25, 0.5], "b": [1.25, 1.5], "thickness": 0.25},
                {"kind": "segment", "a": [1.2499, 0.5], "b": [1.2499, 1.5], "thickness": 0.25},
            ),
            (  # x + y = 2.5: 0.354 from (1, 1); reach 0.125 + 0.2 = 0.325 clears it
                {"kind": "segment", "a": [1.0, 1.5], "b": [1.5, 1.0], "thickness": 0.4},
                {"kind": "segment", "a": [1.0, 1.5], "b": [1.5, 1.0], "thickness": 0.5},
            ),
            (  # the nearest point is the end (1.3, 0.85), 0.335 away, not the line's (1.3, 1)
                {"kind": "segment", "a": [1.3, 0.5], "b": [1.3, 0.85], "thickness": 0.4},
                {"kind": "segment", "a": [1.3, 0.5], "b": [1.3, 0.85], "thickness": 0.44},
            ),
            (  # a segment that is a point
                {"kind": "segment", "a": [1.25, 1.0], "b": [1.25, 1.0], "thickness": 0.25},
                {"kind": "segment", "a": [1.2, 1.0], "b": [1.2, 1.0], "thickness": 0.25},
            ),
            (
                {"kind": "polygon", "points": [[1.125, 0.5], [1.5, 0.5], [1.5, 1.5], [1.125, 1.5]]},
                {"kind": "polygon", "points": [[1.124, 0.5], [1.5, 0.5], [1.5, 1.5], [1.124, 1.5]]},
            ),
            (  # robot well inside a quadrilateral, far from every edge
                {"kind": "polygon", "points": [[2.0, 0.2], [3.0, 0.3], [3.2, 2.2], [2.0, 2.3]]},
                {"kind": "polygon", "points": [[0.2, 0.2], [3.0, 0.3], [3.2, 2.2], [0.4, 2.3]]},
            ),
            (  # inside a triangle, far from its edges
                {"kind": "polygon", "points": [[0.2, 1.5], [3.0, 1.6], [0.5, 2.3]]},
                {"kind": "polygon", "points": [[0.2, 0.2], [3.0, 0.3], [0.5, 2.3]]},
            ),
        ],
    )
    def test_touching_passes_and_overlapping_is_refused(
        self, touching: dict[str, Any], overlapping: dict[str, Any]
    ) -> None:
        assert not self.hits(touching)
        assert self.hits(overlapping)

    @pytest.mark.parametrize(
        ("inside", "outside"),
        [
            (
                {"kind": "circle", "center": [0.125, 2.0], "radius": 0.125},
                {"kind": "circle", "center": [0.1249, 2.0], "radius": 0.125},
            ),
            (
                {"kind": "circle", "center": [3.375, 2.0], "radius": 0.125},
                {"kind": "circle", "center": [3.3751, 2.0], "radius": 0.125},
            ),
            (
                {"kind": "circle", "center": [2.0, 0.125], "radius": 0.125},
                {"kind": "circle", "center": [2.0, 0.1249], "radius": 0.125},
            ),
            (
                {"kind": "circle", "center": [2.0, 2.375], "radius": 0.125},
                {"kind": "circle", "center": [2.0, 2.3751], "radius": 0.125},
            ),
            (
                {"kind": "segment", "a": [0.25, 2.0], "b": [1.5, 2.0], "thickness": 0.5},
                {"kind": "segment", "a": [0.25, 2.0], "b": [1.5, 2.0], "thickness": 0.5001},
            ),
            (
                {"kind": "segment", "a": [2.0, 2.0], "b": [3.25, 2.0], "thickness": 0.5},
                {"kind": "segment", "a": [2.0, 2.0], "b": [3.25, 2.0], "thickness": 0.5001},
            ),
            (
                {"kind": "segment", "a": [2.5, 0.25], "b": [2.5, 1.0], "thickness": 0.5},
                {"kind": "segment", "a": [2.5, 0.25], "b": [2.5, 1.0], "thickness": 0.5001},
            ),
            (
                {"kind": "segment", "a": [2.5, 1.5], "b": [2.5, 2.25], "thickness": 0.5},
                {"kind": "segment", "a": [2.5, 1.5], "b": [2.5, 2.25], "thickness": 0.5001},
            ),
        ],
    )
    def test_obstacles_touching_a_wall_pass_and_poking_out_are_refused(
        self, inside: dict[str, Any], outside: dict[str, Any]
    ) -> None:
        data = self.one(inside)
        data.pop("robots_accessible")
        data["robots"]["accessible"] = [1]
        Scenario.parse(data)
        data["obstacles"] = [outside]
        (p,) = problems(data)
        assert p.field == "obstacles[0]" and "inside the field" in p.message

    @pytest.mark.parametrize(
        ("n", "edges"),
        [
            (1, []),
            (2, [(1, 2)]),
            (3, [(1, 2), (2, 3), (3, 1)]),
            (4, [(1, 2), (2, 3), (3, 4), (4, 1)]),
        ],
    )
    def test_the_default_graph_is_the_ring(self, n: int, edges: list[tuple[int, int]]) -> None:
        s = Scenario.parse(
            {
                "robots": {"count": n, "radius": 0.05, "accessible": [1]},
                "sim": {"plant": "kinematic"},
            }
        )
        assert s.edge_list() == edges

    def test_other_counts_get_a_centred_grid_three_radii_apart(self) -> None:
        s = Scenario.parse({"robots": {"count": 5, "radius": 0.1, "accessible": [1]}})
        # 5 robots: 3 columns, 2 rows, spacing 0.3 m, centred on q_i(0)
        expected = [(-0.3, 0.15), (0.0, 0.15), (0.3, 0.15), (-0.3, -0.15), (0.0, -0.15)]
        got = [c for p in s.offset_list() for c in p]
        assert got == pytest.approx([c for p in expected for c in p])

    def test_resolved_spells_out_the_defaults(self) -> None:
        s = Scenario.parse({"robots": {"count": 5, "radius": 0.1, "accessible": [1]}})
        r = s.resolved()
        assert r.robots.offsets == s.offset_list() and r.graph.edges is not None
        assert [tuple(e) for e in r.graph.edges] == s.edge_list()
        assert s.robots.offsets is None and s.graph.edges is None  # the original is unchanged

    def test_bad_toml_is_named_with_its_source(self) -> None:
        with pytest.raises(ScenarioError) as info:
            scenario.loads("[sim\n", source="mine.toml")
        (p,) = info.value.problems
        assert (info.value.source, p.field, p.value) == ("mine.toml", "toml", None)
        assert p.message.startswith("not valid TOML: ")
        with pytest.raises(ScenarioError) as info:
            scenario.loads("[sim]\ndt = 0\n", source="mine.toml")
        assert info.value.source == "mine.toml"


class TestWhereAnErrorIs:
    """pydantic's union members ("circle", "float", "tuple[...]") never show in a field path;
    its own message is kept for type errors; the source names the file or the caller."""

    @pytest.mark.parametrize(
        ("data", "field"),
        [
            (
                {"obstacles": [{"kind": "circle", "center": [1, 1], "radius": -1}]},
                "obstacles[0].radius",
            ),
            (
                {"obstacles": [{"kind": "segment", "a": [1, 1], "b": [2, 2], "thickness": -1}]},
                "obstacles[0].thickness",
            ),
            (
                {"obstacles": [{"kind": "polygon", "points": [[1, 1], [2, "x"], [1, 2]]}]},
                "obstacles[0].points[1][1]",
            ),
            (
                {"obstacles": [{"kind": "box", "min": [1, 1], "max": [2, "y"]}]},
                "obstacles[0].max[1]",
            ),
            ({"graph": {"a": "x"}}, "graph.a"),
            ({"robots": {"initial": [1.0, "x"]}}, "robots.initial[1]"),
        ],
    )
    def test_union_members_are_not_in_the_path(self, data: dict[str, Any], field: str) -> None:
        assert problems(data)[0].field == field

    def test_type_errors_keep_pydantics_words(self) -> None:
        (p,) = problems({"robots": {"count": "six"}})
        assert (p.field, p.value) == ("robots.count", "six")
        assert p.message.startswith("Input should be a valid integer")

    def test_the_source_is_named_in_every_error(self, tmp_path: Path) -> None:
        path = tmp_path / "mine.toml"
        path.write_text("[reference]\nposition = [9.0, 1.0]\n")  # a cross-field problem
        for call, source in (
            (lambda: scenario.load(path), str(path)),
            (lambda: scenario.loads(path.read_text(), source="text"), "text"),
            (lambda: scenario.load(tmp_path / "missing.toml"), str(tmp_path / "missing.toml")),
        ):
            with pytest.raises(ScenarioError) as info:
                call()
            assert info.value.source == source
        path.write_text("[sim]\ndt = 0\n")  # a field problem
        with pytest.raises(ScenarioError) as info:
            scenario.load(path)
        assert info.value.source == str(path)
        two = problems({"sim": {"dt": 0}, "channel": {"kind": "x"}})
        text = str(ScenarioError("here", two))
        assert text.splitlines() == ["here: 2 problem(s)", *(f"  - {p}" for p in two)]


def test_every_bad_edge_and_every_bad_topic_is_reported_at_once() -> None:
    found = problems({"graph": {"edges": [[1, 2], [2, 9], [0, 3], [3, 4], [4, 5], [5, 6]]}})
    assert [p.field for p in found] == ["graph.edges[1]", "graph.edges[2]"]
    found = problems({"driver": {"kind": "rosbridge", "cmd_topic": "/c{x}", "pose_topic": "/p{y}"}})
    assert [p.field for p in found] == ["driver.cmd_topic", "driver.pose_topic"]


def test_set_splits_at_the_first_equals_sign_and_parse_names_its_default_source() -> None:
    assert scenario.parse_override('name="a=b"') == ("name", "a=b")
    assert scenario.parse_override("description=x=y") == ("description", "x=y")
    with pytest.raises(ScenarioError) as info:
        Scenario.parse({"sim": {"dt": 0}})
    assert info.value.source == "scenario"
    with pytest.raises(ScenarioError) as info:
        Scenario.parse({"reference": {"position": [9.0, 1.0]}})
    assert info.value.source == "scenario"


def test_every_robot_and_every_pair_is_checked() -> None:
    """Two robots outside the field are both named; two self-loops too; an overlap that
    does not involve robot 1 is found."""
    b = TestCrossFieldChecksAtTheirBoundaries
    found = problems(merged(b.BASE, {"robots": {"initial": [[5.0, 1.0], [6.0, 1.0], [1.0, 2.0]]}}))
    assert [p.field for p in found] == ["robots.initial (robot 1)", "robots.initial (robot 2)"]
    found = problems(merged(b.BASE, {"graph": {"edges": [[1, 1], [2, 2], [1, 2], [2, 3]]}}))
    assert [p.field for p in found] == ["graph.edges[0]", "graph.edges[1]"]
    found = problems(merged(b.BASE, {"robots": {"initial": [[1.0, 1.0], [2.0, 1.0], [2.1, 1.0]]}}))
    assert [(p.field, p.value) for p in found] == [("robots.offsets", [2, 3])]
